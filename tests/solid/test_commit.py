"""SolidSolver commits state only after a successful increment: a failed increment
(cut-back, final failure, a raising material, a failed commit) leaves every particle
field, the particles and the mesh bit for bit as before it. Serial and MPI."""

from mpi4py import MPI

import numpy as np
import pytest
from dolfinx import mesh

from mpic_fenicsx import Swarm
from mpic_fenicsx.materials.j2 import J2Material, J2Phase, LinearHardening
from mpic_fenicsx.solvers.solid import (
    DisplacementBC,
    IncrementDiverged,
    IncrementFailed,
    SolidSolver,
    StepResult,
)

comm = MPI.COMM_WORLD
E, NU, SY, H = 200.0, 0.3, 0.5, 2.0
SHEAR = 0.3  # top displacement per unit load time


def _shear_bcs():
    bottom = DisplacementBC(lambda x: np.isclose(x[1], 0), None, name="bottom")

    def top_value(x, t0, t1):
        v = np.zeros((2, x.shape[1]))
        v[0] = SHEAR * (t1 - t0)
        return v

    return [bottom, DisplacementBC(lambda x: np.isclose(x[1], 1), top_value, name="top")]


class Fragile(J2Material):
    """J2 with a strain limit: an update whose total shear F_01 exceeds ``limit`` on any
    particle raises ``error`` (a cut-back by default); counts calls."""

    def __init__(self, *args, limit=np.inf, error=RuntimeError, ranks=None, **kwargs):
        super().__init__(*args, **kwargs)
        self.limit, self.error, self.ranks = limit, error, ranks
        self.solver = None
        self.calls = 0

    def update(self, f, be_n, eps_p_n, phase=None, tangent=True):
        self.calls += 1
        F = f @ self.solver.swarm.fields["F"]
        here = self.ranks is None or comm.rank in self.ranks
        if here and len(F) and np.abs(F[:, 0, 1]).max() > self.limit:
            raise self.error(f"shear {np.abs(F[:, 0, 1]).max():.3f} above the limit {self.limit}")
        return super().update(f, be_n, eps_p_n, phase, tangent)


def _solver(mode="follow", **kw):
    msh = mesh.create_rectangle(comm, [[0, 0], [1, 1]], [3, 3], mesh.CellType.triangle)
    sw = Swarm.fill(msh, 6, seed=3)
    mat = Fragile(J2Phase(E, NU, LinearHardening(SY, H)), **kw.pop("material", {}))
    s = SolidSolver(sw, mat, mode=mode, bcs=_shear_bcs(), **kw)
    mat.solver = s
    return s


def _state(s: SolidSolver) -> dict:
    """Bitwise copy of everything a step may change, on this rank."""
    sw = s.swarm
    out = {
        "x": sw.x.copy(),
        "X": sw.X.copy(),
        "cells": sw.cells.copy(),
        "ids": sw.ids.copy(),
        "mesh_x": s.mesh.geometry.x.copy(),
    }
    out.update({f"field:{k}": v.copy() for k, v in sw.fields.items()})
    return out


def _assert_same(a: dict, b: dict) -> None:
    assert sorted(a) == sorted(b)
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
        assert np.array_equal(a[k].view(np.uint8), b[k].view(np.uint8)), f"{k} changed"


def _plastic(s: SolidSolver) -> float:
    return comm.allreduce(float(s.swarm.fields["eps_p"].max(initial=0.0)), op=MPI.MAX)


@pytest.mark.parametrize("mode", ["follow", "reset"])
def test_failed_step_keeps_the_state_bitwise(mode):
    """A step that fails after every cut-back leaves the state of the last step."""
    s = _solver(mode, max_cutbacks=2, material={"limit": 0.1})
    s.step(0.1)
    s.step(0.2)  # max F_01 = 0.065 < 0.1, plastic (yield at ~0.004), committed
    assert s.t == pytest.approx(0.2) and _plastic(s) > 0.03
    before = _state(s)
    calls = s.material.calls
    with pytest.raises(IncrementFailed, match=r"reached t = 0\.2 with 0 sub-increment") as e:
        s.step(1.0)  # 0.2 -> 1, -> 0.6, -> 0.4: all above the limit (max F_01 0.127 at 0.4)
    assert s.material.calls > calls
    assert e.value.t_reached == 0.2 and e.value.committed == [] and e.value.t_target == 1.0
    assert s.t == 0.2
    _assert_same(before, _state(s))
    assert [r.t1 for r in s.history if not r.converged] == pytest.approx([1.0, 0.6, 0.4])
    # and the solver carries on from there as if nothing had happened
    s.step(0.25)
    assert s.t == pytest.approx(0.25)
    ref = _solver(mode)
    for t in (0.1, 0.2, 0.25):
        ref.step(t)
    assert np.allclose(s.swarm.fields["stress"], ref.swarm.fields["stress"], rtol=0, atol=1e-12)


@pytest.mark.parametrize("mode", ["follow", "reset"])
def test_partial_progress_is_committed_and_reported(mode):
    """Sub-increments that converged stay committed; the error says how far it got and
    the state is exactly the one of the last commit."""

    class Recording(SolidSolver):
        def commit_increment(self):
            super().commit_increment()
            self.committed_state = _state(self)

    msh = mesh.create_rectangle(comm, [[0, 0], [1, 1]], [3, 3], mesh.CellType.triangle)
    sw = Swarm.fill(msh, 6, seed=3)
    mat = Fragile(J2Phase(E, NU, LinearHardening(SY, H)), limit=0.2)
    s = Recording(sw, mat, mode=mode, bcs=_shear_bcs(), max_cutbacks=2)
    mat.solver = s
    # 0 -> 1 fails (F_01 = 0.3), 0 -> 0.5 commits (0.15), 0.5 -> 1 fails, 0.5 -> 0.75
    # fails (0.225): three cut-backs > 2.
    with pytest.raises(IncrementFailed, match=r"reached t = 0\.5 with 1 sub-increment") as e:
        s.step(1.0)
    assert isinstance(e.value, RuntimeError)
    assert s.t == 0.5 and e.value.t_reached == 0.5
    assert [(r.t0, r.t1) for r in e.value.committed] == [(0.0, 0.5)]
    assert [(r.t0, r.t1, r.converged) for r in s.history] == [
        (0.0, 1.0, False),
        (0.0, 0.5, True),
        (0.5, 1.0, False),
        (0.5, 0.75, False),
    ]
    _assert_same(s.committed_state, _state(s))
    ref = _solver(mode)
    ref.step(0.5)  # the committed sub-increment on its own
    for k in ("F", "be", "eps_p", "stress"):
        assert np.allclose(s.swarm.fields[k], ref.swarm.fields[k], rtol=0, atol=1e-12), k
    assert _plastic(s) > 0.08


def test_material_error_on_one_rank_raises_everywhere_and_restores():
    """A material that raises a non-cut-back error on the last rank only: every rank
    raises that error (agreed), with the time reached, and the state is unchanged."""
    bad = comm.size - 1
    s = _solver("follow", material={"limit": 0.05, "error": ValueError, "ranks": [bad]})
    s.step(0.1)  # F_01 = 0.03
    before = _state(s)
    with pytest.raises(ValueError, match=r"above the limit 0\.05") as e:
        s.step(0.3)
    if comm.size > 1:
        assert f"rank(s) {bad} of {comm.size}" in str(e.value)
    assert any("reached t = 0.1" in n for n in getattr(e.value, "__notes__", []))
    assert s.t == pytest.approx(0.1)
    _assert_same(before, _state(s))


@pytest.mark.parametrize("mode", ["follow", "reset"])
def test_failed_commit_restores_particles_fields_and_mesh(mode, monkeypatch):
    """The commit moves the mesh (follow) or relocates the particles (reset) after the
    history fields were written; if that move fails, both are put back."""
    s = _solver(mode)
    s.step(0.2)
    before = _state(s)
    sw = s.swarm
    real = sw.geometry_changed if mode == "follow" else sw.relocate
    moved = {}

    def fail_after_moving(*args, **kwargs):
        real(*args, **kwargs)
        moved["F"] = sw.fields["F"].copy()
        moved["x"] = s.mesh.geometry.x.copy() if mode == "follow" else sw.x.copy()
        raise RuntimeError("no rank has a cell containing the particle (forced)")

    monkeypatch.setattr(
        sw, "geometry_changed" if mode == "follow" else "relocate", fail_after_moving
    )
    with pytest.raises(RuntimeError, match="forced") as e:
        s.step(0.4)
    assert not isinstance(e.value, IncrementFailed)
    # the commit had really written the fields and moved things before it failed
    assert not np.array_equal(moved["F"], before["field:F"])
    key = "mesh_x" if mode == "follow" else "x"
    assert comm.allreduce(int(not np.array_equal(moved["x"], before[key])), op=MPI.MAX) == 1
    assert s.t == pytest.approx(0.2)
    _assert_same(before, _state(s))
    monkeypatch.undo()
    s.step(0.4)  # the solver goes on from the restored state, as one that never failed
    ref = _solver(mode)
    ref.step(0.2)
    ref.step(0.4)
    for k in ("F", "be", "eps_p", "stress"):
        assert np.allclose(sw.fields[k], ref.swarm.fields[k], rtol=0, atol=1e-12), k
    assert np.allclose(sw.x, ref.swarm.x, rtol=0, atol=1e-14)


def test_huge_load_is_cut_back_without_touching_the_state():
    """An increment that inverts particles (huge load) is cut back; the final failure
    leaves the last committed state."""
    global SHEAR
    s = _solver("follow", max_cutbacks=1, max_iterations=8)
    s.step(0.05)
    before = _state(s)
    old, SHEAR = SHEAR, 400.0
    try:
        with pytest.raises(IncrementFailed, match=r"reached t = 0\.05 with 0"):
            s.step(1.0)
    finally:
        SHEAR = old
    _assert_same(before, _state(s))


class StepLimited(J2Material):
    """J2 that rejects (cut-back) an increment whose incremental shear exceeds ``limit``."""

    def __init__(self, *args, limit=np.inf, **kwargs):
        super().__init__(*args, **kwargs)
        self.limit = limit

    def update(self, f, be_n, eps_p_n, phase=None, tangent=True):
        if len(f) and np.abs(f[:, 0, 1]).max() > self.limit:
            raise IncrementDiverged(
                f"incremental shear {np.abs(f[:, 0, 1]).max():.3f} above {self.limit}"
            )
        return super().update(f, be_n, eps_p_n, phase, tangent)


@pytest.mark.parametrize("mode", ["follow", "reset"])
def test_step_regrows_after_cutbacks_and_reports_how_far_it_got(mode):
    """Increments above 0.15 of the load time are rejected: 0.5 and 0.25 fail, 0.125 +
    0.125 pass, the size doubles again (0.25 fails), 0.125 + 0.125 pass. The StepResult
    says so."""
    msh = mesh.create_rectangle(comm, [[0, 0], [1, 1]], [3, 3], mesh.CellType.triangle)
    s = SolidSolver(
        Swarm.fill(msh, 6, seed=3),
        StepLimited(J2Phase(E, NU, LinearHardening(SY, H)), limit=0.15 * SHEAR),
        mode=mode,
        bcs=_shear_bcs(),
        max_cutbacks=2,
    )
    res = s.step(0.5)
    assert isinstance(res, StepResult) and res.converged and res.t_reached == 0.5 == s.t
    assert [(r.t0, r.t1) for r in res] == [(0, 0.125), (0.125, 0.25), (0.25, 0.375), (0.375, 0.5)]
    assert [(r.t0, r.t1) for r in res.failed] == [(0, 0.5), (0, 0.25), (0.25, 0.5)]
    assert res.cutbacks == 3 and len(res) == 4 and s.last_step is res
    # without regrowth (regrow_after larger than the step) the size stays at 0.125
    s2 = SolidSolver(
        Swarm.fill(
            mesh.create_rectangle(comm, [[0, 0], [1, 1]], [3, 3], mesh.CellType.triangle), 6, seed=3
        ),
        StepLimited(J2Phase(E, NU, LinearHardening(SY, H)), limit=0.15 * SHEAR),
        mode=mode,
        bcs=_shear_bcs(),
        max_cutbacks=2,
        regrow_after=10,
    )
    res2 = s2.step(0.5)
    assert res2.cutbacks == 2 and len(res2) == 4
    for k in ("F", "be", "eps_p", "stress"):
        assert np.allclose(s.swarm.fields[k], s2.swarm.fields[k], rtol=0, atol=1e-12), k


def test_step_without_raising_returns_the_unconverged_result():
    s = _solver("follow", max_cutbacks=1, material={"limit": 0.1})
    s.step(0.2)
    before = _state(s)
    res = s.step(1.0, raise_on_failure=False)
    assert not res.converged and res.t_reached == 0.2 == s.t and res.t_target == 1.0
    assert len(res) == 0 and res.cutbacks == 2 and "cut-backs" in res.reason
    _assert_same(before, _state(s))


def test_line_search_keeps_full_newton_steps_that_decrease_the_residual():
    """Shear to 0.3 in one increment with and without the line search: every Newton step
    decreases the residual, so the line search takes them all; same state, quadratic."""
    out = []
    for ls in (False, True):
        s = _solver("follow", line_search=ls, rtol=1e-12)
        s.step(1.0)
        out.append(s)
    plain, ls = out
    rec = ls.history[-1]
    assert rec.converged and len(rec.line_search) == rec.iterations - 1 >= 2
    assert all(a == 1.0 for a in rec.line_search)
    for k in ("F", "be", "eps_p", "stress"):
        assert np.allclose(plain.swarm.fields[k], ls.swarm.fields[k], rtol=0, atol=1e-10), k
    from mpic_fenicsx.solvers.solid import newton_rates

    assert max(newton_rates(rec.residuals, 1e-12)) >= 1.8
