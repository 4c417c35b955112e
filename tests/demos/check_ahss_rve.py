"""Summary checks of ``demos/ahss_rve.py --size tiny`` (loaded by tests/demos/test_demos.py).

Measured at --size tiny (4 x 4 grid, 4 random particles per cell, weights corrected to the
exact phase volume of every cell (RVE(phase_volumes=True)); body-fitted gmsh
cells with h = 0.25; strains 0.2/1/2 %; FE² strip of 2 macro particles to 0.4 %), the
same on 1, 2 and 3 ranks (the RVEs live on COMM_SELF; the strip agrees to 1e-9).
Regression margins 1e-4 relative (room for round-off and solver-floor changes; a
change of the particle weights, the phase layout or the RVE BCs moves these by > 1e-3),
physics relations with wide margins.
"""

import itertools
import math

#: effective von Mises stress (GPa) at the three strains, measured
VON_MISES_TINY = {
    "DP/linear/MPIC": (0.498391, 0.865208, 1.192571),
    "DP/linear/FEM": (0.511116, 0.887524, 1.208980),
    "DP/periodic/MPIC": (0.483712, 0.787950, 1.077901),
    "DP/periodic/FEM": (0.508200, 0.770105, 1.003902),
    "TRIP/linear/MPIC": (0.502062, 0.725056, 0.874424),
    "TRIP/linear/FEM": (0.510160, 0.689965, 0.823386),
    "TRIP/periodic/MPIC": (0.489359, 0.698643, 0.851591),
    "TRIP/periodic/FEM": (0.507066, 0.650298, 0.756861),
}
#: reaction of the clamped FE² strip (GPa x unit length) at 0.1 % and 0.4 %, measured
STRIP_REACTION_TINY = (0.2526272, 0.8375764)


def check(s: dict) -> None:
    curves = s["curves"]
    assert set(curves) == set(VON_MISES_TINY)
    body_fitted = s["fem_mesh"] == "body-fitted gmsh"
    for key, ref in VON_MISES_TINY.items():
        c = curves[key]
        vm = c["von_mises"]
        # hardening
        assert len(vm) == 3 and all(b > a for a, b in itertools.pairwise(vm)), (key, vm)
        if key.endswith("MPIC") or body_fitted:
            for got, want in zip(vm, ref):
                assert math.isclose(got, want, rel_tol=1e-4), (key, got, want)
        # realised phase fractions: exact on the body-fitted mesh and, with the cell-wise phase
        # volumes of the particle weights, for the random particles
        tol = 1e-9 if (key.endswith("FEM") and body_fitted) or key.endswith("MPIC") else 0.012
        assert max(abs(a - b) for a, b in zip(c["fractions"], c["target_fractions"])) < tol, (
            key,
            c["fractions"],
        )
    for steel in ("DP", "TRIP"):
        for method in ("MPIC", "FEM"):
            lin = curves[f"{steel}/linear/{method}"]["von_mises"]
            per = curves[f"{steel}/periodic/{method}"]["von_mises"]
            # periodic BCs are the softer bound once the cell flows (beyond 1 %)
            assert per[-1] < lin[-1], (steel, method, per, lin)
    # DP (23 % martensite) is harder than TRIP (8 % martensite, 15 % austenite)
    assert curves["DP/periodic/FEM"]["von_mises"][-1] > curves["TRIP/periodic/FEM"]["von_mises"][-1]
    # MPIC vs FEM within the tiny resolution's 17 % (measured 2-13 %)
    assert max(s["mpic_vs_fem_rel_diff"].values()) < 0.2, s["mpic_vs_fem_rel_diff"]

    strip = s["fe2_strip"]
    assert strip["macro_particles"] == 2
    for got, want in zip(strip["reaction"], STRIP_REACTION_TINY):
        assert math.isclose(got, want, rel_tol=1e-4), (got, want)
    assert len(strip["von_mises"]) == 2 and min(strip["eps_p"]) > 0
    # clamped end: a non-homogeneous field (measured plastic strains 1.2e-3 and 5.4e-4)
    assert max(strip["eps_p"]) > 1.5 * min(strip["eps_p"])
    reuse = s["fe2_reuse"]
    none = reuse["none"]
    assert none["rve_solves"] == none["tangents"] == 20 and none["macro_iterations"] == 8
    # (a): measured error 4.6e-4, 10 solves, 8 skipped
    a = reuse["a_skip_elastic"]
    assert (
        a["skipped"] > 0 and a["rve_solves"] < none["rve_solves"] and a["reaction_rel_err"] < 2e-3
    )
    # (b): exact response (2.5e-12), half the tangents (the elastic step's)
    b = reuse["b_shared_elastic_tangent"]
    assert (
        b["rve_solves"] == none["rve_solves"]
        and b["tangents"] == 10
        and b["reaction_rel_err"] < 1e-8
    )
    # (c): more macro iterations (11 vs 8), 6 tangents, converged response (5.5e-11)
    c = reuse["c_modified_newton"]
    assert c["tangents"] < none["tangents"] and c["macro_iterations"] > none["macro_iterations"]
    assert c["reaction_rel_err"] < 1e-6
