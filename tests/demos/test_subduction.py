"""Scene tests of demos/subduction.py (paper §5.2): restart, elastic limit, particle count."""

import importlib.util
import json
import math
from pathlib import Path

from mpi4py import MPI

import numpy as np
import pytest

comm = MPI.COMM_WORLD
pytestmark = pytest.mark.filterwarnings("ignore:step .*Picard did not reach:RuntimeWarning")
DEMO = Path(__file__).resolve().parents[2] / "demos" / "subduction.py"


def _demo():
    spec = importlib.util.spec_from_file_location("demo_subduction_scene", DEMO)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


sub = _demo()


def _run(out: Path, *extra: str) -> dict:
    return sub.main(
        ["--size", "tiny", "--no-figures", "--no-progress", "--output", str(out), *extra]
    )


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """The uninterrupted tiny run of case f (4 steps)."""
    out = comm.bcast(tmp_path_factory.mktemp("sub_base") if comm.rank == 0 else None, root=0)
    return _run(out, "--case", "f", "--checkpoint-at", "2")


def _close(a: float, b: float, rel: float = 1e-9, abs_: float = 1e-12) -> bool:
    return math.isclose(a, b, rel_tol=rel, abs_tol=abs_)


def test_restart_equals_uninterrupted_run(base, tmp_path):
    """Checkpoint after step 2 of 4, continue on a rebuilt scene: the same history."""
    ck = Path(base["parameters"]["output"]) / "f" / "checkpoint"
    out = comm.bcast(tmp_path, root=0)
    got = _run(out, "--case", "f", "--restart", str(ck))
    assert got["steps"] == base["steps"] == 4
    assert _close(got["t_end"], base["t_end"], 1e-14)
    assert len(got["history"]) == len(base["history"]) == 5
    for hg, hb in zip(got["history"], base["history"]):
        for k in ("t", "tip_depth", "trench_x", "v_plate", "wi_core_max"):
            assert _close(hg[k], hb[k], 1e-8, 1e-12), (k, hg[k], hb[k])
        assert hg["num_particles"] == hb["num_particles"]
    # the particles moved: the test is not comparing a frozen state
    assert base["history"][-1]["tip_depth"] > base["history"][0]["tip_depth"] + 1e-3
    assert got["population"] == base["population"]
    assert got["particles_final"] == base["particles_final"]


def test_checkpoint_every_continues_in_place(base, tmp_path):
    """A run that wrote a checkpoint every 3 steps, continued from it into the same
    output with a checkpoint every step (overwriting the one it started from): the
    uninterrupted history, and steps.jsonl lists every step once."""
    out = comm.bcast(tmp_path, root=0)
    _run(out, "--case", "f", "--checkpoint-every", "3")
    ck = out / "f" / "checkpoint"
    got = _run(out, "--case", "f", "--restart", str(ck), "--checkpoint-every", "1")
    assert got["steps"] == 4 and len(got["history"]) == 5
    for hg, hb in zip(got["history"], base["history"]):
        for k in ("t", "tip_depth", "trench_x", "v_plate", "wi_core_max"):
            assert _close(hg[k], hb[k], 1e-8, 1e-12), (k, hg[k], hb[k])
    if comm.rank == 0:
        lines = (out / "f" / "steps.jsonl").read_text().splitlines()
        assert [json.loads(ln)["step"] for ln in lines] == [1, 2, 3, 4]
    with pytest.raises(ValueError, match="checkpoint-every"):
        sub.parse(["--checkpoint-every", "-2"])


def test_huge_modulus_equals_viscous_core(tmp_path):
    """mu -> huge (Maxwell time 1e-8 of dt_e): the viscoelastic case b equals the viscous case a."""
    out = comm.bcast(tmp_path, root=0)
    vis = _run(out / "a", "--case", "a")
    el = _run(out / "b", "--case", "b", "--mu", "1e19")  # alpha = 2.7e4 s = 4e-8 dt_e
    stiff = _run(out / "b0", "--case", "b")  # the real case b differs
    assert el["case_parameters"]["alpha"] < 1e-7 * el["case_parameters"]["dt_e"]
    assert vis["steps"] == el["steps"]
    for hv, he in zip(vis["history"], el["history"]):
        for k in ("t", "tip_depth", "trench_x", "v_plate"):
            assert _close(hv[k], he[k], 1e-6, 1e-9), (k, hv[k], he[k])
    dv = vis["history"][-1]["v_plate"]
    assert abs(stiff["history"][-1]["v_plate"] - dv) > 1e-2 * abs(dv)


def test_particle_count_conserved(base):
    """No particle leaves the box; the count changes only by population control."""
    pop = base["population"]
    assert base["removed"] == 0
    assert base["particles_initial"] == 36 * 6 * 4 * 8
    assert (
        base["particles_final"]
        == base["particles_initial"] + pop["split"] + pop["injected"] - pop["deleted"]
    )
    for h in base["history"]:
        assert h["num_particles"] > 0.9 * base["particles_initial"]


def test_no_particle_lost_at_walls():
    """A step far beyond the Courant limit throws particles at the walls: the scene's
    clamp policy keeps every one of them inside the box."""
    args = sub.parse(["--size", "tiny", "--case", "f"])
    cfg = dict(sub.SIZES["tiny"])
    par = sub.case_parameters("f")
    scene = sub.Scene(comm, cfg, par, args, None)
    loop = scene.loop
    loop.solve(par["dt_e"])
    n0 = scene.swarm.num_global
    from mpic_fenicsx.swarm.advect import advect

    dt = 20 * loop.h_min / loop.max_velocity()
    counts = advect(scene.swarm, scene.solver.u, dt, order=2, policy=loop.relocate_policy)
    assert counts.removed == 0
    assert comm.allreduce(int(counts.clamped), op=MPI.MAX) > 0
    assert scene.swarm.num_global == n0
    x = scene.swarm.x
    assert np.all(
        (x[:, 0] >= -1e-12)
        & (x[:, 0] <= sub.LX + 1e-12)
        & (x[:, 1] >= -1e-12)
        & (x[:, 1] <= sub.LY + 1e-12)
    )
    ids = np.concatenate(comm.allgather(scene.swarm.ids))
    assert len(np.unique(ids)) == n0


def _synthetic(rate, n=200, dt=1.0, tip=lambda t: 0.99):
    """History with trench fixed, plate velocity rate(t), tip depth tip(t)."""
    return [
        {"t": k * dt, "step": k, "tip_depth": tip(k * dt), "trench_x": 4.0, "v_plate": rate(k * dt)}
        for k in range(n)
    ]


def test_steady_state_detection():
    """Steady only with the slab at the bottom and a constant subduction rate."""
    w = 5.0

    def det(h):
        return sub.steady_state(h, sub.rates(h, w), w, 0.05)

    const = det(_synthetic(lambda t: 0.01))
    assert const is not None and math.isclose(const["v_subduction"], 0.01, rel_tol=1e-12)
    # window: 0.1 / 0.01 = 10 time units; two windows of history are needed
    assert math.isclose(const["window"], 10.0) and 20.0 <= const["t"] <= 21.0
    assert det(_synthetic(lambda t: 0.01, tip=lambda t: 0.5)) is None  # not supported yet
    # accelerating by 2 % per time unit: >= 10 % per window (W >= w = 5)
    assert det(_synthetic(lambda t: 0.01 * math.exp(0.02 * t))) is None
    # oscillating with period W: consecutive window means agree, the trend does not
    assert det(_synthetic(lambda t: 0.01 * (1 + 0.3 * math.sin(2 * math.pi * t / 10.0)))) is None
    late = det(_synthetic(lambda t: 0.01, tip=lambda t: min(0.99, 0.3 + 0.01 * t)))
    # the tip reaches 1 - H/2 at t = 62.5 (record 63); both windows must follow it
    assert late is not None and late["t"] == 83.0
    # the plate (x < x_T) moves in +x at v_P; a trench rolling back over it (towards -x)
    # retreats (v_T = -dx_T/dt > 0) and adds to the plate consumed: v_S = v_P + v_T
    for speed, v_t in ((-0.005, 0.005), (0.005, -0.005)):  # retreating, advancing
        h = _synthetic(lambda t: 0.01)
        for r in h:
            r["trench_x"] = 4.0 + speed * r["t"]
        got = det(h)
        assert math.isclose(got["v_trench"], v_t, rel_tol=1e-9), got
        assert math.isclose(got["v_subduction"], 0.01 + v_t, rel_tol=1e-9), got


def test_sweep_on_rank_groups_equals_single_runs(base, tmp_path):
    """``--sweep --groups G`` runs the cases on G sub-communicators at once; each case
    gives what it gives on the whole communicator (the results do not depend on the
    partition), and the sweep summary collects them."""
    out = comm.bcast(tmp_path, root=0)
    groups = min(2, comm.size)
    sw = _run(out, "--sweep", "--cases", "a,f", "--groups", str(groups), "--max-steps", "1")
    assert sorted(sw["sweep"]) == ["a", "f"] and not sw["missing"]
    f = sw["sweep"]["f"]
    group_of_f = (
        1 if groups == 2 else 0
    )  # cases in order a, f; group g runs cases g, g + groups, ...
    assert f["steps"] == 1 and f["ranks"] == sum(
        r * groups // comm.size == group_of_f for r in range(comm.size)
    )
    assert _close(f["tip_depth_final"], base["history"][1]["tip_depth"], 1e-10), (
        f["tip_depth_final"],
        base["history"][1],
    )
    assert (
        sw["sweep"]["a"]["tip_depth_final"] < f["tip_depth_final"]
    )  # the stiff viscous core sinks slower
    with pytest.raises(ValueError, match="--groups"):
        _run(out, "--sweep", "--cases", "f", "--groups", str(comm.size + 1))
    with pytest.raises(ValueError, match="--cases"):
        _run(out, "--sweep", "--cases", "f,z")
