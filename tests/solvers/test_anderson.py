"""Anderson acceleration: the mixer on linear maps, and Picard steps of a yielding scene."""

from mpi4py import MPI

import numpy as np
import pytest
from shear_box import shear_box_loop

from mpic_fenicsx.solvers.anderson import AndersonMixer

COMM = MPI.COMM_WORLD


def _linear_map(n: int, seed: int = 3):
    """A contraction G(x) = M x + c on R^n (spectral radius 0.95), and its fixed point."""
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    M = q @ np.diag(np.linspace(-0.5, 0.95, n)) @ q.T
    c = rng.normal(size=n)
    return M, c, np.linalg.solve(np.eye(n) - M, c)


def _owned(n: int) -> slice:
    """This rank's contiguous share of n global entries."""
    lo = COMM.rank * n // COMM.size
    return slice(lo, (COMM.rank + 1) * n // COMM.size)


def _iterate(mixer, n_u: int, n_p: int, tol: float, max_it: int = 500):
    """Anderson (or plain, mixer None) iterations on two distributed blocks of a linear map."""
    n = n_u + n_p
    M, c, xs = _linear_map(n)
    su, sp = _owned(n_u), _owned(n_p)
    x = [np.zeros(su.stop - su.start), np.zeros(sp.stop - sp.start)]
    for k in range(1, max_it + 1):
        full = np.zeros(n)
        full[su] = x[0]
        full[n_u + sp.start : n_u + sp.stop] = x[1]
        full = COMM.allreduce(full, op=MPI.SUM)
        gfull = M @ full + c
        g = [gfull[su], gfull[n_u + sp.start : n_u + sp.stop]]
        if np.linalg.norm(gfull - full) < tol:
            return k, gfull, xs
        x = g if mixer is None else mixer.mix(x, g, [len(x[0]), len(x[1])], [1.0, 1e-4])
    return max_it, gfull, xs


def test_anderson_is_exact_on_a_linear_map_of_small_dimension():
    # with depth >= n, Anderson on an affine map is GMRES: exact after n + 1 mixed iterates,
    # seen at the (n + 2)-th evaluation; measured: 11 (the last, nearly parallel difference
    # is dropped by the condition limit), 10 with max_condition=1e14
    k, g, xs = _iterate(AndersonMixer(COMM, depth=8), 5, 3, 1e-9)
    assert k <= 8 + 3
    assert np.linalg.norm(g - xs) < 1e-8 * np.linalg.norm(xs)


def test_anderson_beats_plain_iteration_on_a_slow_contraction():
    k_plain, _, xs = _iterate(None, 40, 20, 1e-8)
    k_aa, g1, _ = _iterate(AndersonMixer(COMM, depth=10), 40, 20, 1e-8)
    # measured: plain 364, Anderson(10) 48
    assert k_plain > 300 and k_aa < 60
    assert np.linalg.norm(g1 - xs) < 1e-6 * np.linalg.norm(xs)


def test_mixer_bad_input():
    with pytest.raises(ValueError, match="depth=0"):
        AndersonMixer(COMM, depth=0)
    with pytest.raises(ValueError, match="max_condition"):
        AndersonMixer(COMM, max_condition=float("nan"))
    with pytest.raises(ValueError, match="one entry per block"):
        AndersonMixer(COMM).mix([np.zeros(2)], [np.zeros(2), np.zeros(1)], [2], [1.0])


def _loop(**kw):
    """The unregularised yielding shear box (``shear_box``), Picard to a change of 1e-4."""
    return shear_box_loop(picard_rtol=1e-4, picard_max_it=200, **kw)


def _velocity_norm(loop):
    u = loop.solver.u.x.array
    n = loop.solver.V.dofmap.index_map.size_local * loop.solver.V.dofmap.index_map_bs
    return np.sqrt(COMM.allreduce(float(u[:n] @ u[:n]), op=MPI.SUM))


def test_anderson_picard_reaches_the_plain_solution_in_fewer_iterations():
    plain, fast = _loop(), _loop(picard_acceleration="anderson", anderson_depth=5)
    rp = [plain.step() for _ in range(3)]
    ra = [fast.step() for _ in range(3)]
    assert all(r["picard_converged"] for r in rp + ra)
    its_p = sum(r["picard_iterations"] for r in rp)
    its_a = sum(r["picard_iterations"] for r in ra)
    # measured (serial): plain 167, Anderson 57 Picard iterations over the three steps
    # (1 + 41 + 125 and 1 + 18 + 38; at rtol 1e-5 plain Picard does not converge in 200
    # iterations of step 3, Anderson takes 1 + 23 + 61)
    assert its_a < 0.5 * its_p
    # both stop at a change of 1e-4 from a slow contraction, so they differ by more than
    # that: measured 5.1e-4 in u, 2.8e-3 in eta_eff, 1.7e-5 in ||u||
    up, ua = plain.solver.u.x.array, fast.solver.u.x.array
    big = COMM.allreduce(float(np.abs(up).max()), op=MPI.MAX)
    diff = COMM.allreduce(float(np.abs(up - ua).max()), op=MPI.MAX)
    assert diff < 3e-3 * big
    # the particle fields belong to the returned solution (not to a mixed iterate)
    eta_p, eta_a = plain.swarm.fields["eta_eff"], fast.swarm.fields["eta_eff"]
    top = COMM.allreduce(float(eta_p.max()), op=MPI.MAX)
    rel = COMM.allreduce(float(np.abs(eta_p - eta_a).max()), op=MPI.MAX) / top
    assert rel < 1e-2
    assert abs(_velocity_norm(plain) - _velocity_norm(fast)) < 1e-4 * _velocity_norm(plain)


def test_picard_acceleration_bad_input():
    with pytest.raises(ValueError, match="picard_acceleration='aitken'"):
        _loop(picard_acceleration="aitken")
    with pytest.raises(ValueError, match="depth=0"):
        _loop(picard_acceleration="anderson", anderson_depth=0)
    with pytest.raises(ValueError, match="picard_norm='residual'"):
        _loop(picard_acceleration="anderson", picard_norm="residual")
    with pytest.raises(ValueError, match="nonlinear='newton'"):
        _loop(picard_acceleration="anderson", nonlinear="newton")
