"""TimeLoop: Courant dt, periodic advection, records, output, checkpoint/restart."""

import math
import warnings

from mpi4py import MPI

import dolfinx
import numpy as np
import pytest

from mpic_fenicsx import PopulationControl, Swarm
from mpic_fenicsx.materials.composite import Material, Rheology
from mpic_fenicsx.solvers import StokesSolver, periodic_x, simple_shear
from mpic_fenicsx.solvers.timestepping import (
    TimeLoop,
    function_by_coordinates,
    restart_swarm,
    set_function_by_coordinates,
)
from mpic_fenicsx.swarm.advect import wrap_periodic

comm = MPI.COMM_WORLD
pytestmark = pytest.mark.filterwarnings("ignore:step .*Picard did not reach:RuntimeWarning")
L, H = 2.0, 1.0


def _mesh():
    return dolfinx.mesh.create_rectangle(
        comm, [[0.0, 0.0], [L, H]], [8, 4], dolfinx.mesh.CellType.quadrilateral
    )


RHEOLOGY = Rheology(
    [
        Material("sample", eta=100.0, mu=1e3, cohesion=60.0, friction=0.3, softening=0.2),
        Material("weak", eta=10.0),
    ]
)


def _scene(mesh, swarm=None, population=True):
    if swarm is None:
        swarm = Swarm.fill(mesh, 6, layout="random", seed=3)
        swarm.add_field("material", dtype=np.int32)
        x = swarm.x
        swarm.fields["material"][:] = (
            (x[:, 0] - 1.0) ** 2 + (x[:, 1] - 0.5) ** 2 < 0.15**2
        ).astype(np.int32)
        RHEOLOGY.allocate(swarm)
    swarm.set_weights("moment:1")
    solver = StokesSolver(swarm, [simple_shear(0.5), periodic_x()], solver="direct")
    pc = PopulationControl(3, 12, seed=5) if population else None
    loop = TimeLoop(
        solver,
        RHEOLOGY,
        courant=0.5,
        dt_max=0.05,
        dt_e=0.05,
        order=2,
        population=pc,
        picard_rtol=2e-3,
        picard_max_it=12,
        progress=False,
    )
    return swarm, solver, loop


def _by_id(swarm, names):
    ids = np.concatenate(comm.allgather(swarm.ids))
    o = np.argsort(ids)
    out = {"ids": ids[o], "x": np.concatenate(comm.allgather(swarm.x))[o]}
    for k in names:
        out[k] = np.concatenate(comm.allgather(swarm.fields[k]))[o]
    return out


def test_wrap_periodic():
    x = np.array([[-0.5, 0.1], [2.0, 0.2], [2.25, 0.3], [1.0, 0.4], [-1e-18, 0.5]])
    wrap_periodic(x, {0: (0.0, 2.0)})
    assert np.all((x[:, 0] >= 0) & (x[:, 0] < 2.0))
    assert np.allclose(x[:4, 0], [1.5, 0.0, 0.25, 1.0])
    assert np.allclose(x[:, 1], [0.1, 0.2, 0.3, 0.4, 0.5])
    with pytest.raises(ValueError, match="lo < hi"):
        wrap_periodic(x, {0: (1.0, 1.0)})
    with pytest.raises(ValueError, match="axis"):
        wrap_periodic(x, {3: (0.0, 1.0)})


def test_periodic_advection_keeps_particles():
    mesh = _mesh()
    swarm = Swarm.fill(mesh, 4, seed=1)
    n0 = swarm.num_global
    from mpic_fenicsx.swarm.advect import advect

    def u(x, t):
        return np.stack([np.full(len(x), 1.0), np.zeros(len(x))], axis=1)

    x0 = np.concatenate(comm.allgather(swarm.x))[
        np.argsort(np.concatenate(comm.allgather(swarm.ids)))
    ]
    for _ in range(5):
        c = advect(swarm, u, 0.3, order=4, periodic={0: (0.0, L)})
        assert c.removed == 0
    assert swarm.num_global == n0
    x1 = _by_id(swarm, [])["x"]
    shift = np.mod(x1[:, 0] - x0[:, 0], L)
    assert np.allclose(
        np.minimum(shift, L - shift),
        np.mod(1.5, L) if np.mod(1.5, L) < L / 2 else L - 1.5,
        atol=1e-12,
    )
    assert np.allclose(x1[:, 1], x0[:, 1])


def test_courant_dt_and_records(tmp_path):
    out = comm.bcast(tmp_path, root=0)
    mesh = _mesh()
    _swarm, _solver, loop = _scene(mesh)
    loop.output = out / "run"
    loop.output_times = np.array([0.03])
    assert loop.periodic == {0: (0.0, L)}
    assert math.isclose(loop.h_min, 0.25)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        recs = loop.run(steps=3)
    assert len(recs) == 3 and loop.step_count == 3
    r0 = recs[0]
    # the first step is clipped to the output time 0.03 (< Courant 0.5*0.25/0.5, dt_max, dt_e)
    assert math.isclose(r0["dt"], 0.03) and r0["output"]
    assert math.isclose(recs[1]["dt"], 0.05)  # dt_max and dt_e; Courant gives 0.25
    assert recs[0]["picard_converged"] and recs[0]["residual"] < 2e-3
    for r in recs:
        assert 1 <= r["picard_iterations"] <= 12
        assert len(r["ksp_iterations"]) == r["picard_iterations"]
        assert r["ksp_reason"].startswith("CONVERGED")
        assert r["picard_converged"] == (r["residual"] < 2e-3)
        assert r["relocation"]["removed"] == 0
        assert r["wall_time"] > 0 and r["time_solve"] > 0
        assert r["max_velocity"] == pytest.approx(0.5, rel=0.2)
    assert math.isclose(loop.t, 0.13)
    assert recs[-1]["plastic_strain_max"] > 0
    loop.close()
    if comm.rank == 0:
        assert (out / "run" / "particles.pvd").exists()
        assert (out / "run" / "velocity.bp").exists()
    # Courant limit binds when dt_max is large
    loop.dt_max, loop.dt_e = 10.0, 10.0
    assert math.isclose(loop.choose_dt(), 0.5 * 0.25 / loop.max_velocity())


def test_function_by_coordinates_roundtrip():
    mesh = _mesh()
    _swarm, solver, _loop = _scene(mesh, population=False)
    solver.u.interpolate(lambda x: np.stack([np.sin(x[0]) + x[1] ** 2, x[0] * x[1]]))
    d = function_by_coordinates(solver.u)
    ref = solver.u.x.array.copy()
    solver.u.x.array[:] = 0.0
    set_function_by_coordinates(solver.u, d)
    n = solver.V.dofmap.index_map.size_local * solver.V.dofmap.index_map_bs
    assert np.array_equal(solver.u.x.array[:n], ref[:n])  # owned: bitwise
    assert np.allclose(solver.u.x.array, ref, rtol=0, atol=1e-14)  # ghosts: the owner's value


def test_restart_equals_continuous_run(tmp_path):
    """2N steps == N steps + checkpoint + restart on a rebuilt scene + N steps."""
    path = comm.bcast(tmp_path, root=0) / "ckpt"
    N = 2
    mesh = _mesh()
    names = ["plastic_strain", "tau_hat", "eta_eff", "material"]

    swarm, solver, loop = _scene(mesh)
    loop.run(steps=2 * N)
    ref = _by_id(swarm, names)
    ref_u = function_by_coordinates(solver.u)
    ref_t = loop.t

    swarm, solver, loop = _scene(mesh)
    loop.run(steps=N)
    loop.checkpoint(path)
    del swarm, solver, loop

    swarm2 = restart_swarm(path, mesh)
    swarm2, solver2, loop2 = _scene(mesh, swarm=swarm2)
    loop2.restore(path)
    assert loop2.step_count == N and len(loop2.records) == N
    loop2.run(steps=N)
    got = _by_id(swarm2, names)
    got_u = function_by_coordinates(solver2.u)

    assert math.isclose(loop2.t, ref_t, rel_tol=1e-14)
    assert np.array_equal(got["ids"], ref["ids"])
    assert np.allclose(got["x"], ref["x"], rtol=0, atol=1e-12)
    assert np.array_equal(got["material"], ref["material"])
    for k in ("plastic_strain", "eta_eff", "tau_hat"):
        scale = max(1.0, float(np.abs(ref[k]).max()))
        assert np.allclose(got[k], ref[k], rtol=0, atol=1e-10 * scale), k
    assert ref["plastic_strain"].max() > 0
    if comm.rank == 0:
        assert np.allclose(got_u["values"], ref_u["values"], rtol=0, atol=1e-10)


def test_checkpoint_in_place_is_old_or_new_whole(tmp_path, monkeypatch):
    """Overwriting a checkpoint: the new one replaces the old whole (one state file,
    user_data returned); a write stopped after the state file and before the swarm's
    index (a full disk on the last rank) raises on every rank and leaves the old
    checkpoint restorable with its own step count, data and particles."""
    path = comm.bcast(tmp_path, root=0) / "ckpt"
    mesh = _mesh()
    swarm, _, loop = _scene(mesh, population=False)
    loop.run(steps=1)
    loop.checkpoint(path, user_data={"history": [1.5]})
    x1 = _by_id(swarm, [])["x"]
    loop.run(steps=1)
    loop.checkpoint(path, user_data={"history": [1.5, 2.5]})
    if comm.rank == 0:
        assert len(list(path.glob("state*.npz"))) == 1
    _, _, loop2 = _scene(mesh, swarm=restart_swarm(path, mesh), population=False)
    assert loop2.restore(path) == {"history": [1.5, 2.5]} and loop2.step_count == 2

    loop.run(steps=1)
    bad = comm.size - 1
    if comm.rank == bad:

        def full_disk(file, *args, **kwargs):
            raise OSError(28, "No space left on device")

        monkeypatch.setattr(np, "save", full_disk)
    with pytest.raises(OSError, match="No space left on device"):
        loop.checkpoint(path, user_data={"history": [1.5, 2.5, 3.5]})
    monkeypatch.undo()
    comm.barrier()
    if comm.rank == 0:
        assert len(list(path.glob("state*.npz"))) == 1  # the new state file is gone
    sw3 = restart_swarm(path, mesh)
    _, _, loop3 = _scene(mesh, swarm=sw3, population=False)
    assert loop3.restore(path) == {"history": [1.5, 2.5]} and loop3.step_count == 2
    assert not np.array_equal(_by_id(sw3, [])["x"], x1)  # step 2's particles, not step 1's

    with pytest.raises(TypeError, match="JSON"):
        loop.checkpoint(path, user_data={"f": object()})
    _, _, loop4 = _scene(mesh, swarm=restart_swarm(path, mesh), population=False)
    assert loop4.restore(path)["history"] == [1.5, 2.5]


def test_bad_arguments():
    mesh = _mesh()
    _swarm, solver, _ = _scene(mesh, population=False)
    with pytest.raises(ValueError, match="dt_e is required"):
        TimeLoop(solver, RHEOLOGY)
    with pytest.raises(ValueError, match="courant"):
        TimeLoop(solver, RHEOLOGY, dt_e=0.1, courant=0.0)
    with pytest.raises(ValueError, match="order"):
        TimeLoop(solver, RHEOLOGY, dt_e=0.1, order=7)
    with pytest.raises(ValueError, match="on_picard_fail"):
        TimeLoop(solver, RHEOLOGY, dt_e=0.1, on_picard_fail="ignore")
    loop = TimeLoop(solver, RHEOLOGY, dt_e=0.1, progress=False)
    with pytest.raises(ValueError, match="t_end, steps and/or until"):
        loop.run()
    with pytest.raises(TypeError, match="must be callable"):
        loop.run(steps=1, until=3)


def test_run_until_stops_all_ranks_together():
    """``until`` ends the run after the first step at which it is True on any rank; a
    callback that answers True on the last rank only still stops every rank there."""
    mesh = _mesh()
    _, _, loop = _scene(mesh, population=False)
    recs = loop.run(steps=10, until=lambda r: r["step"] >= 2 and comm.rank == comm.size - 1)
    assert [r["step"] for r in recs] == [1, 2]
    assert loop.step_count == 2
    recs = loop.run(t_end=10.0, until=lambda r: r["step"] == 3)
    assert len(recs) == 1 and loop.step_count == 3


@pytest.mark.parametrize("s", [0.1, 1.0, 1e2])
def test_maxwell_simple_shear_through_the_time_loop(s):
    """A Maxwell box in simple shear (rate 1, periodic in x) through StokesSolver +
    TimeLoop: with integrator='exponential' tau_xy at every particle matches
    eta (1 - exp(-mu t/eta)) at t = 5 eta/mu to 1 %, for mu dt_e/eta = s; the moresi
    scheme's lag (relaxation time eta/mu + dt_e) puts it off by more than 1 % at s = 1.
    The Weissenberg number shear rate x eta/mu is 0.01, so the Jaumann rotation of the
    history (which the 1D curve ignores) changes tau_xy by O(1e-4) only."""
    eta, mu = 1.0, 100.0
    tM = eta / mu
    dt_e = s * tM
    dt = min(dt_e, tM / 5)
    nsteps = round(5 * tM / dt)
    err = {}
    for integrator in ("exponential", "moresi"):
        mesh = dolfinx.mesh.create_rectangle(
            comm, [[0.0, 0.0], [L, H]], [4, 2], dolfinx.mesh.CellType.triangle
        )
        sw = Swarm.fill(mesh, 16, layout="regular")
        sw.set_weights("moment:1")
        rh = Rheology([Material("maxwell", eta=eta, mu=mu)], integrator=integrator)
        sw.add_field("material", dtype=np.int32)
        rh.allocate(sw)
        sw.add_field("tau", shape=(2, 2))  # Rheology.advance stores the stress of the step
        st = StokesSolver(sw, [simple_shear(0.5), periodic_x()], solver="direct")
        loop = TimeLoop(
            st, rh, dt_max=dt, dt_e=dt_e, progress=False, picard_rtol=1e-8, picard_max_it=2
        )
        loop.run(steps=nsteps)
        assert math.isclose(loop.t, 5 * tM, rel_tol=1e-12)
        exact = eta * (1.0 - math.exp(-mu * loop.t / eta))
        txy = sw.fields["tau"][:, 0, 1]
        local = float(np.abs(txy / exact - 1).max()) if txy.size else 0.0
        err[integrator] = comm.allreduce(local, op=MPI.MAX)
    assert err["exponential"] < 0.01, err
    if s == 1.0:
        assert err["moresi"] > 0.01, err


def _sinking_blob(nsteps: int, coupling: str, T: float = 20.0) -> tuple[np.ndarray, np.ndarray]:
    """A smooth dense blob sinking in a closed box; particle positions (by id) at T."""
    from mpic_fenicsx.solvers import bcs

    msh = dolfinx.mesh.create_unit_square(MPI.COMM_WORLD, 10, 10)
    sw = Swarm.fill(msh, 12, layout="random", seed=1)
    sw.add_field("eta_eff", value=1.0)
    sw.add_field("rho", value=0.0)
    sw.fields["rho"][:] = np.exp(-((sw.x[:, 0] - 0.5) ** 2 + (sw.x[:, 1] - 0.7) ** 2) / 0.02)
    sw.set_weights("moment:1")
    S = StokesSolver(sw, bcs=[bcs.free_slip("all")], solver="direct")
    loop = TimeLoop(S, None, courant=1e9, dt_max=T / nsteps, coupling=coupling, progress=False)
    loop.run(steps=nsteps)
    assert all(r["picard_iterations"] == 1 for r in loop.records)  # a linear problem: one solve
    ids = np.concatenate(MPI.COMM_WORLD.allgather(sw.ids))
    x = np.concatenate(MPI.COMM_WORLD.allgather(sw.x))
    order = np.argsort(ids)
    return ids[order], x[order]


def test_predictor_corrector_coupling_converges_faster_in_dt():
    """The particle paths of the coupled flow-transport problem against a run with 16x
    smaller steps (rms distance over the particles): the explicit coupling is first
    order (the error halves with dt), the predictor-corrector one is about 3x more
    accurate at the same dt here (10^2 cells, 12 particles each; 4-8x in max norm on
    16^2 cells with 16 each). The jumps of the particle weights as particles cross cell
    boundaries keep its observed order between 1.2 and 1.9, not 2."""
    ids, ref = _sinking_blob(96, "predictor_corrector")
    err = {}
    for c in ("explicit", "predictor_corrector"):
        for n in (6, 12):
            i, x = _sinking_blob(n, c)
            assert np.array_equal(i, ids)  # no particle lost or created
            err[c, n] = float(
                np.sqrt((np.linalg.norm(x - ref, axis=1) ** 2).mean())
            )  # rms over particles
    assert err["explicit", 6] > 1e-4  # the blob moved: the errors are not round-off
    assert 1.6 < err["explicit", 6] / err["explicit", 12] < 2.6, err
    for n in (6, 12):
        assert err["predictor_corrector", n] < 0.5 * err["explicit", n], err
