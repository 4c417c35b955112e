"""TimeLoop(nonlinear="newton"): Newton steps on the rheology's UFL stress, caps reported."""

import warnings

from mpi4py import MPI

import numpy as np
import pytest
from shear_box import shear_box_loop

from mpic_fenicsx.solvers.timestepping import TimeLoop

COMM = MPI.COMM_WORLD


def _loop(eta_vp=2.0, **kw):
    """The regularised yielding shear box (``shear_box``) solved by Newton."""
    return shear_box_loop(eta_vp=eta_vp, nonlinear="newton", **kw)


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
