"""TimeLoop(nonlinear="newton"): Newton steps on the rheology's UFL stress, caps reported."""

import warnings

from mpi4py import MPI

import numpy as np
import pytest
from dolfinx import mesh

from mpic_fenicsx import Swarm
from mpic_fenicsx.materials import Material, Rheology
from mpic_fenicsx.solvers import StokesSolver, bcs
from mpic_fenicsx.solvers.timestepping import TimeLoop

COMM = MPI.COMM_WORLD


def _loop(eta_vp=2.0, **kw):
    """Viscoelastic-plastic (Drucker-Prager, softening, regularised) shear box with a weak disc."""
    msh = mesh.create_rectangle(
        COMM, [[0, 0], [4, 1]], [16, 4], mesh.CellType.triangle, diagonal=mesh.DiagonalType.crossed
    )
    sw = Swarm.fill(msh, 12, seed=5)
    sw.set_weights("moment:1")
    vep = dict(
        eta=100.0,
        rho=20.0,
        mu=2e4,
        friction=0.3,
        softening=0.2,
        eps_0=0.0,
        eps_1=1.0,
        eta_vp=eta_vp,
    )
    rh = Rheology(
        [Material("sample", cohesion=90.0, **vep), Material("seed", cohesion=36.0, **vep)]
    )
    sw.add_field("material", dtype=np.int32)
    x = sw.x
    sw.fields["material"][:] = ((x[:, 0] - 2.0) ** 2 + (x[:, 1] - 0.5) ** 2 < 0.15**2).astype(
        np.int32
    )
    rh.allocate(sw)
    st = StokesSolver(sw, [bcs.simple_shear(0.5), bcs.periodic_x()], solver="direct")
    return TimeLoop(
        st,
        rh,
        courant=0.25,
        dt_max=0.01,
        dt_e=0.01,
        relocate_policy="clamp",
        progress=False,
        nonlinear="newton",
        **kw,
    )


def test_newton_steps_converge_and_stress_history_builds():
    loop = _loop()
    recs = [loop.step() for _ in range(3)]
    # measured (serial): 0 (the first step starts from the converged pre-solve), 8, 9
    assert all(r["picard_converged"] for r in recs)
    assert all(r["picard_iterations"] <= 14 for r in recs) and recs[-1]["picard_iterations"] >= 2
    assert all(r["residual"] <= 1e-8 for r in recs)
    assert loop.summary()["picard_unconverged_steps"] == 0
    th = loop.swarm.fields["tau_hat"]
    big = COMM.allreduce(float(np.abs(th).max()) if th.size else 0.0, op=MPI.MAX)
    assert big > 10.0  # the elastic history follows the converged stress
    assert COMM.allreduce(int(recs[-1]["n_yielding"] > 0)) == COMM.size


def test_newton_cap_is_reported_or_raises():
    loop = _loop(eta_vp=0.0, newton_options={"max_it": 2, "picard_it": 1})
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always", RuntimeWarning)
        r = loop.step()
    assert not r["picard_converged"] and r["picard_iterations"] == 2 and r["residual"] > 1e-8
    assert loop.summary()["picard_unconverged_steps"] == 1
    if COMM.rank == 0:
        assert any("Newton did not reach rtol=1e-08 in 2 iterations" in str(m.message) for m in w)
    strict = _loop(eta_vp=0.0, newton_options={"max_it": 2}, on_picard_fail="raise")
    with pytest.raises(RuntimeError, match="Newton did not reach"):
        strict.step()
    with pytest.raises(ValueError, match="nonlinear='secant'"):
        TimeLoop(strict.solver, strict.rheology, dt_e=0.01, nonlinear="secant")
    with pytest.raises(ValueError, match="on_fail"):
        TimeLoop(strict.solver, strict.rheology, dt_e=0.01, newton_options={"on_fail": "raise"})
