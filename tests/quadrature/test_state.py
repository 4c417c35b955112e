"""The quadrature state of a swarm: shared, lazy, local; and the traps it closes."""

from mpi4py import MPI

import dolfinx
import dolfinx.fem.petsc
import numpy as np
import pytest
import ufl
from dolfinx import fem, mesh

import mpic_fenicsx
from mpic_fenicsx import Swarm
from mpic_fenicsx.quadrature import codegen
from mpic_fenicsx.quadrature.state import quadrature_state

comm = MPI.COMM_WORLD


def _sum(a) -> float:
    return comm.allreduce(fem.assemble_scalar(a), op=MPI.SUM)


class _Tripwire:
    """Stands in for a communicator: any use fails the test."""

    def __getattr__(self, name):
        raise AssertionError(f"communicator used: {name}")


def test_one_state_shared_by_forms_and_expressions():
    msh = mesh.create_unit_square(comm, 6, 6)
    sw = Swarm.fill(msh, 6, seed=3)
    V = fem.functionspace(msh, ("Lagrange", 2))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    f = fem.Function(V)
    f.interpolate(lambda x: x[0] * x[1])
    mass = mpic_fenicsx.form(u * v * sw.dx)
    stiff = mpic_fenicsx.form(ufl.inner(ufl.grad(u), ufl.grad(v)) * sw.dx)
    st = quadrature_state(sw)
    sw.x = sw.x + 1e-3 * np.array([1.0, 0.5])  # the particles move a little
    sw.relocate()
    r0, t0 = st.rebuilds, st.tabulations
    fem.assemble_matrix(mass)
    fem.assemble_matrix(stiff)
    g = sw.evaluate(ufl.grad(f))
    # one rebuild for the new swarm version; P2 tabulated once at order 0 and once at
    # order 1, shared by both forms and the expression
    assert st.rebuilds - r0 == 1
    assert st.tabulations - t0 == 2
    # the shared tables give the right numbers: grad(xy) = (y, x) at the particles
    assert np.allclose(g, sw.x[:, ::-1], atol=1e-12)
    # nothing changed: no rebuild, no tabulation
    fem.assemble_matrix(mass)
    assert (st.rebuilds, st.tabulations) == (r0 + 1, t0 + 2)


def test_field_edits_in_place_are_seen_without_rebuild():
    msh = mesh.create_unit_square(comm, 4, 4)
    sw = Swarm.gauss(msh, 2)
    sw.add_field("k", value=1.0)
    sw.add_field("phase", dtype=np.int32, value=1)
    M1 = mpic_fenicsx.form(sw.ufl_field("k") * sw.dx)
    M2 = mpic_fenicsx.form(sw.ufl_field("phase") * sw.dx)
    assert np.isclose(_sum(M1), 1.0) and np.isclose(_sum(M2), 1.0)
    b1, b2 = M1.data_block.rebuilds, M2.data_block.rebuilds
    sw.fields["k"][:] = 3.0
    sw.fields["phase"][:] = 2
    assert np.isclose(_sum(M1), 3.0, rtol=1e-14)
    assert np.isclose(_sum(M2), 2.0, rtol=1e-14)
    # the int32 field is read in place by the kernel (converted per cell): no copy to refresh
    assert (M1.data_block.rebuilds, M2.data_block.rebuilds) == (b1, b2)
    # an int32 field and a float64 field in one form: 2 * 3 on every particle
    M3 = mpic_fenicsx.form(sw.ufl_field("phase") * sw.ufl_field("k") * sw.dx)
    assert np.isclose(_sum(M3), 6.0, rtol=1e-14)


def test_getters_and_evaluate_never_communicate():
    msh = mesh.create_unit_square(comm, 4, 4)
    sw = Swarm.fill(msh, 4, seed=1)
    sw.add_field("phase", dtype=np.int32, value=1)
    V = fem.functionspace(msh, ("Lagrange", 1))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    a = mpic_fenicsx.form(sw.ufl_field("phase") * u * v * sw.dx)
    f = fem.Function(V)
    f.interpolate(lambda x: 1.0 + x[0])
    sw.x = sw.x * 0.999 + 5e-4
    sw.relocate()
    saved = sw.comm
    if comm.rank == 0:  # one rank alone, with a communicator that must not be touched
        sw.comm = _Tripwire()
        try:
            assert a.rank == 2
            assert len(a.function_spaces) == 2
            vals = sw.evaluate(f * sw.ufl_field("phase"))
            assert np.allclose(vals, 1.0 + sw.x[:, 0], atol=1e-12)
            sw.add_field("eta", value=2.0)
            sw.remove_field("eta")
            a._cpp_object
        finally:
            sw.comm = saved
    # set_weights is collective (it agrees on the scheme and on moment fallbacks); the
    # rebuild it causes is local
    sw.set_weights("voronoi")
    if comm.rank == 0:
        sw.comm = _Tripwire()
        try:
            a._cpp_object
        finally:
            sw.comm = saved
    comm.barrier()


@pytest.mark.filterwarnings(
    "ignore::pytest.PytestUnraisableExceptionWarning"
)  # DOLFINx __del__ after a failed __init__
def test_dolfinx_form_with_swarm_measure_names_mpic_form():
    msh = mesh.create_unit_square(comm, 3, 3)
    sw = Swarm.fill(msh, 3)
    V = fem.functionspace(msh, ("Lagrange", 1))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    # In parallel DOLFINx's JIT compiles on rank 0 and raises RuntimeError on every rank,
    # with the message (ours) on rank 0 only.
    exc, msg = (ValueError, "mpic_fenicsx.form") if comm.size == 1 else (RuntimeError, "")
    if comm.rank == 0:
        msg = "mpic_fenicsx.form"
    with pytest.raises(exc, match=msg):
        fem.form(u * v * sw.dx)
    with pytest.raises(exc, match=msg):
        dolfinx.fem.petsc.LinearProblem(
            u * v * sw.dx, v * sw.dx, petsc_options_prefix="t_state_lp_"
        )


def test_dolfinx_problem_accepts_compiled_swarm_forms():
    msh = mesh.create_unit_square(comm, 4, 4)
    sw = Swarm.gauss(msh, 2)
    V = fem.functionspace(msh, ("Lagrange", 1))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    uh = fem.Function(V)
    opts = {"ksp_type": "preonly", "pc_type": "lu"}
    a, L = mpic_fenicsx.form(u * v * sw.dx), mpic_fenicsx.form(2.0 * v * sw.dx)
    p = dolfinx.fem.petsc.LinearProblem(
        a, L, u=uh, petsc_options=opts, petsc_options_prefix="t_state_ok_"
    )
    p.solve()
    assert np.allclose(uh.x.array, 2.0, atol=1e-10)


def test_particle_field_outside_swarm_integral_raises():
    msh = mesh.create_unit_square(comm, 3, 3)
    sw = Swarm.fill(msh, 3)
    sw.add_field("k", value=1.0)
    V = fem.functionspace(msh, ("Lagrange", 1))
    v = ufl.TestFunction(V)
    k = sw.ufl_field("k")
    with pytest.raises(ValueError, match=r"'k'.*not over the swarm measure"):
        mpic_fenicsx.form(k * v * ufl.dx + v * sw.dx)
    # DOLFINx's compiler succeeds (on placeholder points), then asks for the C++ object
    with pytest.raises(ValueError, match=r"mpic_fenicsx\.form"):
        fem.form(k * v * ufl.dx)


@pytest.mark.parametrize("how", ["call", "keywords"])
def test_tagged_subdomains_match_dolfinx(how):
    msh = mesh.create_unit_square(comm, 6, 6)
    tdim = msh.topology.dim
    nc = msh.topology.index_map(tdim).size_local
    mid = dolfinx.mesh.compute_midpoints(msh, tdim, np.arange(nc, dtype=np.int32))
    marker = (
        np.where(mid[:, 0] < 0.5, 1, 2).astype(np.int32) + (mid[:, 1] > 0.7).astype(np.int32) * 2
    )
    tags = mesh.meshtags(msh, tdim, np.arange(nc, dtype=np.int32), marker)
    sw = Swarm.gauss(msh, 2)
    V = fem.functionspace(msh, ("Lagrange", 1))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    x = ufl.SpatialCoordinate(msh)
    dxg = ufl.Measure("dx", domain=msh, subdomain_data=tags, metadata={"quadrature_degree": 2})
    for i in (1, 2, 3, 4):
        dxs = (
            sw.dx(i, subdomain_data=tags)
            if how == "call"
            else sw.dx(subdomain_data=tags, subdomain_id=i)
        )
        A = fem.assemble_matrix(mpic_fenicsx.form(u * v * dxs + x[0] * u * v * dxs))
        B = fem.assemble_matrix(fem.form(u * v * dxg(i) + x[0] * u * v * dxg(i)))
        A.scatter_reverse()
        B.scatter_reverse()
        diff = comm.allreduce(
            float(np.abs((A.to_scipy() - B.to_scipy()).toarray()).max(initial=0.0)), op=MPI.MAX
        )
        norm = comm.allreduce(float(np.abs(B.to_scipy().toarray()).max(initial=0.0)), op=MPI.MAX)
        assert norm > 1e-3 and diff < 1e-12 * norm
    # two subdomains and the whole domain in one form
    s = _sum(
        mpic_fenicsx.form(
            x[1] * sw.dx(1, subdomain_data=tags) + x[1] * sw.dx(3, subdomain_data=tags)
        )
    )
    ref = _sum(fem.form(x[1] * dxg(1) + x[1] * dxg(3)))
    assert abs(s - ref) < 1e-13 and ref > 0.05


def test_compile_failure_on_one_rank_is_raised_everywhere(monkeypatch):
    from mpic_fenicsx.quadrature import forms

    msh = mesh.create_unit_square(comm, 3, 3)
    sw = Swarm.fill(msh, 3)
    V = fem.functionspace(msh, ("Lagrange", 3))
    v = ufl.TestFunction(V)

    def broken(comm_, source, cdef, key=None):
        raise RuntimeError("C compiler failed: disk full")

    if comm.rank == comm.size - 1:
        monkeypatch.setattr(forms, "compile_module", broken)
    # a form never compiled before in this process
    with pytest.raises(RuntimeError, match="disk full"):
        mpic_fenicsx.form(ufl.sin(ufl.SpatialCoordinate(msh)[0]) ** 3 * v * sw.dx)


def test_ffcx_assumptions_hold():
    codegen.check_ffcx_assumptions()
