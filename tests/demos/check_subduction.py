"""Regression numbers of ``demos/subduction.py --size tiny`` (case f, 4 steps)."""

import itertools
import math

# Measured on 1, 2 and 3 ranks (36 x 6 squares x 4 P2-P1 triangles, 8 particles per
# triangle, dt = dt_e = 2.22 t0, Anderson-mixed Picard to a solution change of 1e-3);
# they agree to 1e-12. The divergence terms are integrated by Gauss (StokesSolver's
# default), so the constant pressure is an exact null vector of the closed box. With
# plain Picard to 1e-2 (the earlier default) the numbers were tip depth 0.27331295027,
# trench 4.2147075084, Wi 2.0618968677, v_plate 9.3519494528e-04, v_trench
# 1.6356750234e-03: the tip and Wi move by 1e-3 and 2e-3, the trench rate by 3 %.
TIP_DEPTH = (0.25115139382, 0.27302820215)  # initial, after 4 steps
TRENCH_X = (
    4.2294565917,
    4.2150607240,
)  # slab at 125 km depth: the bent tip steepens, the trench retreats
WI_CORE_MAX = 2.0577921391
V_PLATE = 9.3537633488e-04  # mean over the window (4 steps)
V_TRENCH = 1.5855881293e-03  # retreat: minus the least-squares slope of x_T over the window
RTOL = 1e-8  # round-off, amplified by Picard stopping at a solution change of 1e-3


def check(s: dict) -> None:
    """Assert the tiny summary of the subduction demo."""
    assert s["case"] == "f" and s["steps"] == 4
    assert math.isclose(
        s["t_end"], 4 * 2e4 / 9000.0, rel_tol=1e-12
    )  # dt = dt_e, not Courant-limited yet
    assert s["particles_initial"] == 36 * 6 * 4 * 8
    pop = s["population"]
    assert s["removed"] == 0
    assert (
        s["particles_final"]
        == s["particles_initial"] + pop["split"] + pop["injected"] - pop["deleted"]
    )
    assert s["picard_unconverged_steps"] == 0
    assert not s["reached_steady_state"] and s["steady_state"] is None
    assert math.isclose(s["tip_depth_initial"], TIP_DEPTH[0], rel_tol=RTOL)
    assert math.isclose(s["tip_depth_final"], TIP_DEPTH[1], rel_tol=RTOL)
    assert math.isclose(s["trench_x_initial"], TRENCH_X[0], rel_tol=RTOL)
    assert math.isclose(s["trench_x_final"], TRENCH_X[1], rel_tol=RTOL)
    assert math.isclose(s["wi_core_max"], WI_CORE_MAX, rel_tol=RTOL)
    r = s["rates_final"]
    assert math.isclose(r["v_plate"], V_PLATE, rel_tol=RTOL)
    assert math.isclose(r["v_trench"], V_TRENCH, rel_tol=RTOL)
    assert math.isclose(r["v_subduction"], r["v_plate"] + r["v_trench"], rel_tol=1e-12)
    # physics: the slab sinks, the plate moves towards the trench
    assert r["v_tip"] > 0 and r["v_plate"] > 0
    depths = [d for _, d in s["tip_depth_curve"]]
    assert all(b > a for a, b in itertools.pairwise(depths))
    assert math.isclose(s["case_parameters"]["alpha_kyr"], 2160.0)
