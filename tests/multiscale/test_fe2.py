"""FE²: a tiny macro strip whose particles own RVEs; same response on 1/2/3 ranks,
one-phase FE² equals the direct J2 macro solve, reuse policies, state in fields."""

from mpi4py import MPI

import numpy as np
import pytest
from dolfinx import mesh

from mpic_fenicsx import Swarm
from mpic_fenicsx.materials.j2 import J2Material, J2Phase, SwiftHardening
from mpic_fenicsx.multiscale import RVE, dp_unit_cell
from mpic_fenicsx.multiscale.fe2 import FE2Material, FE2Solver
from mpic_fenicsx.solvers.solid import DisplacementBC, SolidSolver

comm = MPI.COMM_WORLD
E, NU = 210.0, 0.3
FERRITE = J2Phase(E, NU, SwiftHardening(0.500, 93.0, 0.21))
MARTENSITE = J2Phase(E, NU, SwiftHardening(2.550, 800.0, 0.20))
STRAINS = [0.001, 0.006]


def _bcs(length):
    return [
        DisplacementBC(lambda x: np.isclose(x[0], 0.0), None, components=[0], name="left"),
        DisplacementBC(
            lambda x: np.isclose(x[0], 0.0) & np.isclose(x[1], 0.0),
            None,
            components=[1],
            name="pin",
        ),
        DisplacementBC(
            lambda x: np.isclose(x[0], length),
            lambda x, t0, t1: np.vstack(
                [np.full(x.shape[1], (t1 - t0) * length), np.zeros(x.shape[1])]
            ),
            components=[0],
            name="right",
        ),
    ]


def macro_strip(material_factory, fe2=True):
    msh = mesh.create_rectangle(comm, [[0, 0], [3, 1]], [3, 1], mesh.CellType.triangle)
    sw = Swarm.gauss(msh, 1)
    mat = material_factory(sw)
    cls = FE2Solver if fe2 else SolidSolver
    solver = cls(sw, mat, degree=1, mode="follow", bcs=_bcs(3.0), rtol=1e-9)
    out = []
    for s in STRAINS:
        solver.step(s)
        out.append(solver.history[-1].reactions["right"][0])
    ids = comm.allgather(sw.ids)
    st = comm.allgather(sw.fields["stress"])
    order = np.argsort(np.concatenate(ids))
    return np.array(out), np.concatenate(st)[order], solver, mat


def dp_fe2(sw, **kw):
    rve = RVE(
        J2Material([FERRITE, MARTENSITE]),
        phase=dp_unit_cell(),
        n=4,
        bc="periodic",
        per_cell=4,
        seed=1,
    )
    return FE2Material(rve, sw, **kw)


def test_same_response_on_any_rank_count():
    R, S, solver, _mat = macro_strip(dp_fe2)
    # compare against a serial solve done on rank 0 with COMM_SELF
    if comm.rank == 0:
        msh = mesh.create_rectangle(MPI.COMM_SELF, [[0, 0], [3, 1]], [3, 1], mesh.CellType.triangle)
        sw = Swarm.gauss(msh, 1)
        s1 = FE2Solver(sw, dp_fe2(sw), degree=1, mode="follow", bcs=_bcs(3.0), rtol=1e-9)
        R1 = []
        for s in STRAINS:
            s1.step(s)
            R1.append(s1.history[-1].reactions["right"][0])
        S1 = sw.fields["stress"][np.argsort(sw.ids)]
        data = (np.array(R1), S1)
    else:
        data = None
    R1, S1 = comm.bcast(data, root=0)
    assert np.allclose(R, R1, rtol=1e-9, atol=0)
    assert np.allclose(S, S1, rtol=0, atol=1e-9 * np.abs(S1).max())
    assert comm.allreduce(int(np.any(solver.swarm.fields["rve_plastic"] > 0)), op=MPI.MAX) == 1


def test_one_phase_fe2_equals_direct_j2():
    def one_phase(sw):
        return FE2Material(
            RVE(J2Material([FERRITE]), n=2, bc="periodic", particles="regular", per_cell=4), sw
        )

    R, S, _, _ = macro_strip(one_phase)
    Rd, Sd, _, _ = macro_strip(lambda sw: J2Material([FERRITE]), fe2=False)
    assert np.allclose(R, Rd, rtol=1e-8)
    assert np.allclose(S, Sd, rtol=0, atol=1e-8 * np.abs(Sd).max())


def test_reset_rve_close_to_follow_at_small_strain():
    """FE² with particle-in-cell RVEs: at 0.6 % the grid has hardly moved, so moving the
    particles instead of the grid changes the reactions only through the re-fitted
    weights; a completing reset RVE is refused (its state would change size)."""

    def dp(mode):
        return lambda sw: FE2Material(
            RVE(
                J2Material([FERRITE, MARTENSITE]),
                phase=dp_unit_cell(),
                n=4,
                particles="regular",
                per_cell=9,
                mode=mode,
                complete_moments=None,
            ),
            sw,
        )

    R0, _, _, _ = macro_strip(dp("follow"))
    R1, _, _, m1 = macro_strip(dp("reset"))
    assert np.abs(R1 - R0).max() < 1e-5 * np.abs(R0).max(), (R0, R1)
    assert comm.allreduce(m1.stats["solves"]) > 0
    msh = mesh.create_rectangle(MPI.COMM_SELF, [[0, 0], [1, 1]], [1, 1], mesh.CellType.triangle)
    rve = RVE(J2Material([FERRITE]), n=2, per_cell=9, mode="reset")
    with pytest.raises(ValueError, match="fixed size"):
        FE2Material(rve, Swarm.gauss(msh, 1))


@pytest.mark.parametrize(
    "policy",
    [dict(skip_tol=2e-3), dict(shared_elastic_tangent=True), dict(modified_newton=True)],
    ids=["a", "b", "c"],
)
def test_reuse_policies_close_to_full(policy):
    R0, _, _, m0 = macro_strip(dp_fe2)
    R1, _, _solver, m1 = macro_strip(lambda sw: dp_fe2(sw, **policy))
    err = np.abs(R1 - R0).max() / np.abs(R0).max()
    # (a) linearises the skipped elastic steps; (c) converges linearly and SolidSolver's
    # stagnation floor (residual <= 1e-6 ref, decrease < 2x) accepts it early
    tol = {"skip_tol": 5e-2, "modified_newton": 5e-3}.get(next(iter(policy)), 1e-7)
    assert err < tol, err
    if "skip_tol" in policy:
        assert comm.allreduce(m1.stats["skipped"]) > 0
    else:
        assert comm.allreduce(m1.stats["tangents"]) < comm.allreduce(m0.stats["tangents"])


def test_state_is_in_the_swarm_and_survives_checkpoint(tmp_path):
    _, _, solver, mat = macro_strip(dp_fe2)
    sw = solver.swarm
    path = comm.bcast(str(tmp_path / "fe2.h5") if comm.rank == 0 else None, root=0)
    sw.checkpoint(path)
    sw2 = Swarm.restart(path, sw.mesh)

    def by_id(swarm):
        ids = np.concatenate(comm.allgather(swarm.ids))
        st = np.concatenate(comm.allgather(swarm.fields["rve_state"]))
        return st[np.argsort(ids)]

    assert np.array_equal(by_id(sw), by_id(sw2))
    # a restored state gives the same RVE response as the original one (same particle id)
    if sw.num_local:
        pid = sw.ids[0]
        q = np.flatnonzero(sw2.ids == pid)
        if len(q):
            out = []
            for swarm, i in ((sw, 0), (sw2, q[0])):
                mat.rve.set_state(swarm.fields["rve_state"][i])
                out.append(mat.rve.solve(swarm.fields["F"][i], tangent=False, commit=False).P)
            assert np.array_equal(out[0], out[1])


def test_bad_material():
    msh = mesh.create_unit_square(MPI.COMM_SELF, 1, 1)
    sw = Swarm.gauss(msh, 1)
    with pytest.raises(TypeError, match="FE2Material"):
        FE2Solver(sw, J2Material([FERRITE]))
    with pytest.raises(ValueError, match="refresh_ratio"):
        dp_fe2(sw, modified_newton=True, refresh_ratio=0.0)
    rve3 = RVE(J2Material([FERRITE]), n=1, cell="hexahedron", particles="gauss", per_cell=1)
    with pytest.raises(ValueError, match="3D but the macro mesh is 2D"):
        FE2Material(rve3, sw)


def test_restart_mid_run_equals_uninterrupted(tmp_path):
    """PIC mode (the grid stays, particles move): checkpoint after the first step, restart
    the swarm on a fresh mesh with a new material and solver, take the second step; the
    reactions and particle stresses equal the uninterrupted run's.  The first step
    already yields, so the second depends on the restored RVE history."""
    strains = [0.004, 0.006]

    def run(swarm, msh, steps, t0=0.0):
        solver = FE2Solver(swarm, dp_fe2(swarm), degree=1, mode="reset", bcs=_bcs(3.0), rtol=1e-9)
        solver.t = t0
        R = []
        for s in steps:
            solver.step(s)
            R.append(solver.history[-1].reactions["right"][0])
        return R

    def by_id(swarm, name):
        ids = np.concatenate(comm.allgather(swarm.ids))
        return np.concatenate(comm.allgather(swarm.fields[name]))[np.argsort(ids)]

    def fresh():
        msh = mesh.create_rectangle(comm, [[0, 0], [3, 1]], [3, 1], mesh.CellType.triangle)
        return msh, Swarm.gauss(msh, 1)

    msh, sw = fresh()
    R_full = run(sw, msh, strains)
    msh1, sw1 = fresh()
    R_first = run(sw1, msh1, strains[:1])
    assert comm.allreduce(int(np.any(sw1.fields["rve_plastic"] > 0)), op=MPI.MAX) == 1
    path = comm.bcast(str(tmp_path / "fe2_restart") if comm.rank == 0 else None, root=0)
    sw1.checkpoint(path)
    msh2, _ = fresh()
    sw2 = Swarm.restart(path, msh2)
    R_second = run(sw2, msh2, strains[1:], t0=strains[0])
    assert np.allclose(R_first + R_second, R_full, rtol=1e-12, atol=0)
    S, S2 = by_id(sw, "stress"), by_id(sw2, "stress")
    assert np.allclose(S2, S, rtol=0, atol=1e-12 * np.abs(S).max())
    assert np.array_equal(by_id(sw2, "rve_plastic"), by_id(sw, "rve_plastic"))


def test_failed_macro_step_raises_increment_failed_with_its_progress():
    from mpic_fenicsx.solvers.increments import IncrementFailed

    msh = mesh.create_rectangle(comm, [[0, 0], [3, 1]], [3, 1], mesh.CellType.triangle)
    sw = Swarm.gauss(msh, 1)
    mat = dp_fe2(sw)
    solver = FE2Solver(
        sw, mat, degree=1, mode="follow", bcs=_bcs(3.0), rtol=1e-9, max_iterations=1, max_cutbacks=0
    )
    with pytest.raises(IncrementFailed) as info:
        solver.step(STRAINS[0])  # one Newton iteration cannot converge this step
    e = info.value
    assert (
        e.t_reached == 0.0
        and e.t_target == STRAINS[0]
        and e.result is not None
        and not e.result.converged
    )
    assert solver.t == 0.0 and mat._trial is None
    res = solver.step(STRAINS[0], raise_on_failure=False)
    assert not res.converged and res.t_reached == 0.0 and mat._trial is None
    # the same solver, given its iterations back, takes the step from the untouched state
    solver.max_iterations = 25
    assert solver.step(STRAINS[0]).converged
