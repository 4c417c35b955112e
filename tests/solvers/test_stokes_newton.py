"""Newton for yielding Stokes flow: Picard start, line search, SPD tangent, caps reported.

The problem: a periodic simple-shear box (4 x 1, 16 x 4 squares of four triangles, 12
random particles per triangle) of Drucker-Prager material (viscosity 100, cohesion 90,
friction 0.3, buoyancy 20) with a weak disc (cohesion 36) at its centre. About half of
the particles yield at the solution, and the yield stress depends on the pressure.
"""

from mpi4py import MPI

import numpy as np
import pytest
import ufl
from dolfinx import fem
from shear_box import shear_box_solver

from mpic_fenicsx.materials import Material

COMM = MPI.COMM_WORLD


def _l2(msh, a):
    dxh = ufl.dx(domain=msh, metadata={"quadrature_degree": 6})
    return np.sqrt(msh.comm.allreduce(fem.assemble_scalar(fem.form(ufl.inner(a, a) * dxh))))


def _max(a):
    return COMM.allreduce(float(np.abs(a).max()) if a.size else 0.0, op=MPI.MAX)


def _problem(eta_vp: float):
    sw, rh, st = shear_box_solver(
        [
            Material("sample", eta=100.0, rho=20.0, cohesion=90.0, friction=0.3, eta_vp=eta_vp),
            Material("seed", eta=100.0, rho=20.0, cohesion=36.0, friction=0.3, eta_vp=eta_vp),
        ]
    )
    coeffs = {"material": sw.ufl_field("material"), "p": st.p}
    st.solve()  # the viscous solution: the common initial guess
    return sw, rh, st, lambda D: rh.ufl_viscosity(D, coeffs)


def _yield_fraction(sw, rh, st):
    ev = rh.evaluate(sw.fields, sw.evaluate(ufl.sym(ufl.grad(st.u))), sw.evaluate(st.p).reshape(-1))
    return COMM.allreduce(int(ev["yielding"].sum())) / COMM.allreduce(sw.num_local)


def test_newton_converges_where_picard_stalls():
    """Regularised Drucker-Prager (eta_vp = 2): Newton from two Picard iterations reaches
    1e-8 in <= 12 iterations, quadratically at the end; Picard alone is at > 1e-2 after 15
    and says so (converged False, hit_cap True); Newton's solution is a Picard fixed point."""
    sw, rh, st, visc = _problem(2.0)
    info = st.solve_newton(visc, rtol=1e-8, max_it=12, picard_it=2)
    r = info["relative_residual_history"]
    # measured (1 and 2 ranks): 9 iterations, 1.3e-4 -> 1.4e-9 in the last one
    assert info["converged"] and not info["hit_cap"] and info["picard_iterations"] == 2
    assert info["newton_iterations"] <= 12 and r[-1] <= 1e-8
    assert r[-2] < 1e-3 and r[-1] <= 10 * r[-2] ** 2  # quadratic
    assert 0.3 < _yield_fraction(sw, rh, st) < 0.9
    u_newton = st.u.x.array.copy()
    un = fem.Function(st.V)
    un.x.array[:] = u_newton
    # one Picard step from Newton's solution moves it by round-off only
    step = st.solve_newton(visc, rtol=0.0, atol=0.0, max_it=1, picard_it=1, on_fail="return")
    assert step["hit_cap"] and not step["converged"]
    assert _l2(sw.mesh, st.u - un) <= 1e-7 * _l2(sw.mesh, un)
    # Picard alone, from the same start
    sw, rh, st, visc = _problem(2.0)
    pic = st.solve_newton(visc, rtol=1e-8, max_it=15, picard_it=15, on_fail="return")
    assert not pic["converged"] and pic["hit_cap"] and pic["reason"] == "DIVERGED_MAX_IT"
    assert pic["picard_iterations"] == 15 and pic["relative_residual_history"][-1] > 1e-2
    assert st.last_info is pic


def test_anderson_picard_converges_to_the_newton_solution():
    """Anderson-mixed Picard (depth 2) on the regularised problem reaches 1e-8 in <= 100
    iterations (measured 85 on 1 and 2 ranks, 93 on 3; plain Picard is at 3.1e-4 after
    150) at Newton's solution."""
    _sw, _rh, st, visc = _problem(2.0)
    st.solve_newton(visc, rtol=1e-10, max_it=15, picard_it=2)
    u_newton = st.u.x.array.copy()
    _sw, _rh, st, visc = _problem(2.0)
    aa = st.solve_newton(visc, rtol=1e-8, max_it=100, picard_it=100, picard_acceleration="anderson")
    assert aa["converged"] and aa["picard_iterations"] == aa["newton_iterations"] <= 100
    assert _max(st.u.x.array - u_newton) <= 1e-7 * _max(u_newton)  # measured 5e-9 to 6e-9
    _sw, _rh, st, visc = _problem(2.0)
    plain = st.solve_newton(visc, rtol=1e-8, max_it=100, picard_it=100, on_fail="return")
    assert plain["hit_cap"] and plain["relative_residual_history"][-1] > 1e-5
    with pytest.raises(ValueError, match="picard_acceleration='aitken'"):
        st.solve_newton(visc, picard_it=2, picard_acceleration="aitken")
    with pytest.raises(ValueError, match="needs picard_it > 0"):
        st.solve_newton(visc, picard_acceleration="anderson")
    with pytest.raises(ValueError, match="depth=0"):
        st.solve_newton(visc, picard_it=2, picard_acceleration="anderson", anderson_depth=0)


def test_unregularised_and_spd_tangent():
    """Without regularisation Newton still converges on this problem (semismooth, the
    last step quadratic); the SPD tangent (Fraters et al.) with safety factor 1 reaches
    the same solution, with 0.9 it is a modified Newton that converges linearly."""
    _sw, _rh, st, visc = _problem(0.0)
    ex = st.solve_newton(visc, rtol=1e-8, max_it=20, picard_it=2)
    r = ex["relative_residual_history"]
    assert ex["converged"] and ex["newton_iterations"] <= 18  # measured: 15
    # quadratic last step, or the round-off floor (1.5e-4, 1.1e-8, 2.2e-14 with div v by Gauss)
    assert r[-2] < 1e-3 and (r[-1] <= 10 * r[-2] ** 2 or r[-1] < 1e-13)
    u_ex = st.u.x.array.copy()  # the meshes of _problem are built alike: the same dofs
    _sw, _rh, st, visc = _problem(0.0)
    sp = st.solve_newton(visc, rtol=1e-8, max_it=30, picard_it=2, spd=1.0)
    assert sp["converged"] and sp["newton_iterations"] <= 26  # measured: 19
    assert _max(st.u.x.array - u_ex) <= 1e-6 * _max(u_ex)
    _sw, _rh, st, visc = _problem(0.0)
    s9 = st.solve_newton(visc, rtol=1e-8, max_it=20, picard_it=2, spd=0.9, on_fail="return")
    h = np.array(s9["relative_residual_history"])
    assert s9["hit_cap"] and 1e-5 < h[-1] < 1e-2  # measured: 1.9e-3 after 20
    rate = h[-1] / h[-6]
    assert 0.2 < rate < 0.9  # linear: about 0.85 per iteration, measured ratio 0.45 over 5


def test_cap_is_reported_and_arguments_checked():
    _sw, _rh, st, visc = _problem(2.0)
    with pytest.raises(RuntimeError, match="DIVERGED_MAX_IT after 3 iterations"):
        st.solve_newton(visc, rtol=1e-12, max_it=3)
    assert st.last_info["hit_cap"] and not st.last_info["converged"]
    for kw, match in (
        (dict(spd=1.5), "spd=1.5"),
        (dict(picard_it=-1), "picard_it=-1"),
        (dict(on_fail="warn"), "on_fail='warn'"),
        (dict(max_backtracks=1.5), "max_backtracks=1.5"),
        (dict(residual_reference=0.0), "residual_reference=0.0"),
    ):
        with pytest.raises(ValueError, match=match):
            st.solve_newton(visc, **kw)
    with pytest.raises(ValueError, match="viscosity= too"):
        st.solve_newton(stress=lambda D: 2 * visc(D) * D, picard_it=2)
