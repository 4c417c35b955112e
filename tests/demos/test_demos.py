"""Run every demo at --size tiny, in-process on all ranks, and check its summary."""

import importlib.util
import math
from pathlib import Path

from mpi4py import MPI

import pytest

DEMOS = sorted((Path(__file__).resolve().parents[2] / "demos").glob("*.py"))
comm = MPI.COMM_WORLD


def _swarm_flow(s: dict) -> None:
    assert s["count_balanced"]
    assert s["removed_outside"] == 0
    assert (
        s["count_out"]
        == s["count_in"]
        + s["population"]["split"]
        + s["population"]["injected"]
        - s["population"]["deleted"]
    )
    assert s["count_in"] == 10 * 10 * 2 * 6
    assert s["min_per_cell"] >= s["parameters"]["min_per_cell"]
    assert s["max_per_cell"] <= s["parameters"]["max_per_cell"]
    assert s["compared_particles"] > 0.9 * s["count_in"]
    # Measured 4.9e-5 (max) and 1.6e-5 (rms) with RK4, T = 4, 60 steps, the same on
    # 1, 2 and 3 ranks; a first-order or broken integrator is off by > 1e-2.
    assert 0 < s["return_error_max"] < 1e-4
    assert 0 < s["return_error_rms"] < 4e-5
    if s["ranks"] > 1:
        assert s["migrated"] > 0


def _particle_poisson(s: dict) -> None:
    # Measured (tiny: 8x8 P1 triangles, k = 100 in a disc, reference P2 on 32x32)
    # identically (to 1e-12) on 1, 2 and 3 ranks: DG0 midpoint energy error 0.8284,
    # DG0 cell average 0.4430; particles 0.4454-0.5269 (4 and 16 per cell, volume /
    # voronoi / moment:1).  Margins: 1e-3 relative on the regression values (room for
    # refinements of the weight schemes), physics relations with wide margins.
    assert s["cells"] == 128 and s["cut_cells"] == 30
    mid, avg = s["baselines"]["DG0 midpoint"], s["baselines"]["DG0 average"]
    assert math.isclose(mid["energy_rel_err"], 0.82835, rel_tol=1e-3)
    assert math.isclose(avg["energy_rel_err"], 0.44304, rel_tol=1e-3)
    expected = {  # (per_cell, scheme): (L2, energy), measured
        (4, "volume"): (0.20825, 0.50304),
        (4, "voronoi"): (0.19414, 0.52693),
        (4, "moment:1"): (0.19309, 0.52427),
        (16, "volume"): (0.22334, 0.44613),
        (16, "voronoi"): (0.21832, 0.44537),
        (16, "moment:1"): (0.22126, 0.44702),
    }
    rows = {(r["per_cell"], r["scheme"]): r for r in s["particles"]}
    assert set(rows) == set(expected)
    for key, (l2, en) in expected.items():
        assert math.isclose(rows[key]["l2_rel_err"], l2, rel_tol=1e-3), key
        assert math.isclose(rows[key]["energy_rel_err"], en, rel_tol=1e-3), key
        # particles resolve the cut cells: far better than one material per cell
        assert rows[key]["energy_rel_err"] < 0.7 * mid["energy_rel_err"], key
    for scheme in ("volume", "voronoi", "moment:1"):  # 16/cell is near the cell-average limit
        assert abs(rows[(16, scheme)]["energy_rel_err"] / avg["energy_rel_err"] - 1) < 0.02


def _shear_bands(s: dict) -> None:
    # tiny: 32 x 8 squares x 4 P2-P1 triangles, 16 particles per triangle, 10 steps of
    # dt = 0.003 to 3 % strain.
    assert s["steps"] == 10 and abs(s["strain_end"] - 0.03) < 1e-12
    assert s["particles_initial"] == 32 * 8 * 4 * 16
    assert s["removed"] == 0  # periodic wrap: no particle leaves the box
    assert s["nonlinear_unconverged_steps"] == []  # every step's Picard converged
    snaps = s["snapshots"]
    assert [sn["strain"] for sn in snaps] == [0.006, 0.03]
    eps = [sn["max_plastic_strain"] for sn in snaps]
    # seeds start at plastic strain 1; measured EPS_TINY on 1, 2 and 3 ranks (they agree
    # to 1e-12; the tolerance leaves room for round-off amplified by Picard stopping at a
    # solution change of 1e-2)
    for got, ref in zip(eps, SHEAR_BANDS_EPS_TINY):
        assert math.isclose(got, ref, rel_tol=1e-8), (got, ref)
    assert eps[1] > eps[0] > 1.0
    for sn in snaps:
        assert 1 <= sn["picard_iterations_per_step"] <= s["parameters"]["picard_max_it"]
        assert sn["krylov_iterations_per_step"] >= sn["picard_iterations_per_step"]
        assert sn["ridge_pixels"] > 50
        assert sn["picard_unconverged_steps"] == 0
        # a dominant band family sub-parallel to the shear direction (paper: ~5 deg)
        assert any(abs(a) <= 10.0 for a in sn["dominant_angles_deg"]), sn["dominant_angles_deg"]


# (1.007961668768, 1.046606541686) while div v was integrated at the particles,
# (1.007641914969, 1.045102319278) before the sample's viscosity floor eta_min = 1 (it
# bites in early Picard iterates only; the converged ones stay above 2.5)
SHEAR_BANDS_EPS_TINY = (1.007641952478, 1.045102593935)

#: Per-demo checks of the summary, by demo name; demos without an entry get the
#: generic checks only.
CHECKS = {
    "swarm_flow": _swarm_flow,
    "particle_poisson": _particle_poisson,
    "shear_bands": _shear_bands,
}


def _check_for(stem: str):
    """The summary check of a demo: an entry of CHECKS, or ``check(summary)`` from
    ``tests/demos/check_<stem>.py`` (one file per demo keeps demo checks independent)."""
    if stem in CHECKS:
        return CHECKS[stem]
    path = Path(__file__).with_name(f"check_{stem}.py")
    if path.exists():
        return _load(path).check
    return lambda s: None


def _load(path: Path):
    spec = importlib.util.spec_from_file_location(f"demo_{path.stem}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("path", DEMOS, ids=[p.stem for p in DEMOS])
def test_demo_tiny(path, tmp_path):
    out = comm.bcast(tmp_path, root=0) / path.stem
    mod = _load(path)
    assert hasattr(mod, "main"), f"demo {path.name} must define main(argv=None) -> dict"
    summary = mod.main(["--size", "tiny", "--output", str(out)])
    assert isinstance(summary, dict)
    for key in ("versions", "parameters", "ranks"):
        assert key in summary, f"summary of {path.stem} lacks {key!r}"
    assert summary["ranks"] == comm.size
    assert "dolfinx" in summary["versions"]
    for v in summary.values():
        if isinstance(v, float):
            assert math.isfinite(v)
    if comm.rank == 0:
        assert (out / "summary.json").exists()
    _check_for(path.stem)(summary)


def test_demos_found():
    assert any(p.stem == "swarm_flow" for p in DEMOS)
