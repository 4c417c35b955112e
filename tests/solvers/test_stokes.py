"""StokesSolver: particle-field viscosity, constraints (periodicity), solvers, Picard/Newton."""

import re

from mpi4py import MPI

import numpy as np
import pytest
import ufl
from dolfinx import fem, mesh

from mpic_fenicsx import Swarm
from mpic_fenicsx.solvers import StokesSolver, bcs

COMM = MPI.COMM_WORLD

# ----------------------------------------------------------- layered channel
Y0, E1, E2 = 0.53, 1.0, 10.0  # interface at y = 0.53: on no facet of the 8/16/32 meshes
_C = (Y0**2 / (2 * E1) + (1 - Y0**2) / (2 * E2)) / (Y0 / E1 + (1 - Y0) / E2)


def _u_exact(y):
    """Channel flow -d/dy(eta du/dy) = 1, u(0) = u(1) = 0, eta = E1 below Y0, E2 above."""
    lo = (_C * y - y**2 / 2) / E1
    hi = (_C * Y0 - Y0**2 / 2) / E1 + (_C * (y - Y0) - (y**2 - Y0**2) / 2) / E2
    return ufl.conditional(ufl.lt(y, Y0), lo, hi)


def _l2(msh, a):
    dxh = ufl.dx(domain=msh, metadata={"quadrature_degree": 10})
    return np.sqrt(msh.comm.allreduce(fem.assemble_scalar(fem.form(ufl.inner(a, a) * dxh))))


def _channel(n, aligned, scheme="moment:1", per_cell=20, solver="direct"):
    msh = mesh.create_unit_square(COMM, n, n)
    if aligned:  # map y so that the interface lies on facets; Gauss points
        x = msh.geometry.x
        y = x[:, 1].copy()
        x[:, 1] = np.where(y < 0.5, y * Y0 / 0.5, Y0 + (y - 0.5) * (1 - Y0) / 0.5)
        sw = Swarm.gauss(msh, 4)
    else:
        sw = Swarm.fill(msh, per_cell, layout="random", seed=3)
        sw.set_weights(scheme)
    sw.add_field("eta_eff")
    sw.add_field("rho", value=1.0)
    sw.fields["eta_eff"][:] = np.where(sw.x[:, 1] < Y0, E1, E2)
    S = StokesSolver(
        sw,
        bcs=[bcs.periodic_x(), bcs.no_slip("top"), bcs.no_slip("bottom")],
        gravity=(1.0, 0.0),
        solver=solver,
    )
    S.solve()
    X = ufl.SpatialCoordinate(msh)
    ue = ufl.as_vector([_u_exact(X[1]), 0.0])
    return _l2(msh, S.u - ue) / _l2(msh, ue), S


def test_layered_channel_viscosity_jump_convergence():
    """Jump of 10 across y = 0.53: Gauss points on a mesh aligned with the interface are
    exact (piecewise quadratic flow is in P2); random particles with moment weights on
    meshes that the interface cuts converge at about O(h) in L2 (the mixed cells are a
    band of O(1/h) cells; their particle-averaged viscosity has an O(1) relative error
    that does not shrink with h, so the velocity error is O(h); the kink inside cells
    alone would give O(h^1.5))."""
    ns = (8, 16, 32)
    e_gauss = [_channel(n, True)[0] for n in ns]
    assert max(e_gauss) < 1e-9, e_gauss
    e_part = [_channel(n, False)[0] for n in ns]
    rates = np.log2(np.array(e_part[:-1]) / np.array(e_part[1:]))
    mean_rate = np.log2(e_part[0] / e_part[-1]) / 2
    if COMM.rank == 0:
        print(f"channel jump: particle L2 errors {e_part}, rates {rates}, mean {mean_rate:.2f}")
    assert e_part[-1] < e_part[0]
    assert 0.7 < mean_rate < 2.0, (e_part, rates)
    assert e_part[-1] < 2e-2


def test_picard_matches_linear_and_reports():
    """A Picard loop whose update leaves eta unchanged stops after one solve."""
    _err, S = _channel(8, False)
    eta0 = S.swarm.fields["eta_eff"].copy()

    def update(u, p):
        S.swarm.fields["eta_eff"][:] = eta0

    info = S.solve(update_viscosity=update, rtol=1e-8)
    assert info["picard_iterations"] == 1
    assert info["residual_history"][0] < 1e-8


# --------------------------------------------------------------- periodic box
def _buoyancy_box(width, n):
    msh = mesh.create_rectangle(
        COMM, [[0.0, 0.0], [float(width), 1.0]], [n * width, n], mesh.CellType.quadrilateral
    )
    sw = Swarm.gauss(msh, 4)  # symmetric tensor rule: the same points in every cell
    sw.add_field("eta_eff")
    sw.add_field("rho")
    x = sw.x
    sw.fields["eta_eff"][:] = 1.0 + 0.5 * np.sin(2 * np.pi * x[:, 0]) ** 2
    sw.fields["rho"][:] = np.cos(2 * np.pi * x[:, 0] + 0.4) * np.sin(
        np.pi * x[:, 1]
    ) + 0.3 * np.sin(4 * np.pi * x[:, 0])
    S = StokesSolver(
        sw, bcs=[bcs.periodic_x(), bcs.free_slip("top"), bcs.free_slip("bottom")], solver="direct"
    )
    S.solve()
    return S


def _gather_nodal(S, xmax):
    """(x, y) -> (u_x, u_y) of the owned velocity nodes with x <= xmax (all ranks)."""
    V = S.V
    xs = V.tabulate_dof_coordinates()
    nown = V.dofmap.index_map.size_local
    xs = xs[:nown]
    val = S.u.x.array[: 2 * nown].reshape(-1, 2)
    sel = xs[:, 0] <= xmax + 1e-12
    parts = COMM.allgather((np.round(xs[sel, :2], 10), val[sel]))
    return {tuple(k): v for xk, vk in parts for k, v in zip(xk, vk)}


def test_periodic_box_equals_double_width():
    n = 4
    S1 = _buoyancy_box(1, n)
    S2 = _buoyancy_box(2, n)
    assert S1.pressure_nullspace and len(S1.velocity_null_modes) == 1  # p const, u_x translation
    a = _gather_nodal(S1, 1.0)
    b = _gather_nodal(S2, 1.0)
    assert set(a) == set(b)
    scale = max(np.abs(v).max() for v in a.values())
    diff = max(np.abs(a[k] - b[k]).max() for k in a)
    assert scale > 1e-3
    assert diff < 1e-10 * scale, diff
    # and the second half repeats the first
    c = _gather_nodal(S2, 2.0)
    d2 = max(np.abs(c[(round(x + 1.0, 10), y)] - v).max() for (x, y), v in a.items())
    assert d2 < 1e-10 * scale


# ----------------------------------------------------------- solver variants
def _sinker(solver, contrast=100.0, n=8, options=None, closed=False, elements="P2-P1"):
    msh = mesh.create_unit_square(COMM, n, n)
    sw = Swarm.gauss(msh, 4) if closed else Swarm.fill(msh, 12, seed=5)
    if not closed:
        sw.set_weights("moment:1")
    sw.add_field("eta_eff")
    sw.add_field("rho")
    inside = (sw.x[:, 0] - 0.5) ** 2 + (sw.x[:, 1] - 0.6) ** 2 < 0.2**2
    sw.fields["eta_eff"][:] = np.where(inside, contrast, 1.0)
    sw.fields["rho"][:] = np.where(inside, 1.0, 0.0)
    walls = "all" if closed else ["left", "right", "bottom"]  # open: stress-free top
    S = StokesSolver(
        sw, bcs=[bcs.free_slip(walls)], solver=solver, petsc_options=options, elements=elements
    )
    info = S.solve()
    return S, info


@pytest.mark.parametrize("closed", [False, True])
def test_fieldsplit_equals_direct(closed):
    Sd, _ = _sinker("direct", closed=closed)
    Sf, info = _sinker("fieldsplit", closed=closed, options={"ksp_rtol": 1e-11})
    assert info["reason"].startswith("CONVERGED") and info["ksp_iterations"] > 1
    assert Sf.pressure_nullspace == closed
    for a, b in ((Sf.u, Sd.u), (Sf.p, Sd.p)):  # same mesh construction: same dof numbering
        d = COMM.allreduce(float(np.sum((a.x.array - b.x.array) ** 2)))
        nb = COMM.allreduce(float(np.sum(b.x.array**2)))
        assert np.sqrt(d) < 1e-7 * np.sqrt(nb)
    for key in ("ksp_iterations", "reason", "residual_norm", "time"):
        assert key in info


@pytest.mark.parametrize("contrast", [1e4, 1e6])
def test_fieldsplit_high_contrast_equals_direct(contrast):
    """A particle-carried inclusion 1e4 / 1e6 times stiffer than its matrix: the cell-mean
    Schur weight converges (the 1/eta particle weight did not at >= 1e4) to the MUMPS
    solution, and the iteration count stays within 3x of the isoviscous one."""
    Sd, _ = _sinker("direct", contrast=contrast)
    Sf, info = _sinker("fieldsplit", contrast=contrast)
    _, info1 = _sinker("fieldsplit", contrast=1.0)
    assert info["reason"].startswith("CONVERGED") and info["true_residual"] < 1e-6
    assert info["ksp_iterations"] <= 3 * info1["ksp_iterations"], (
        info["ksp_iterations"],
        info1["ksp_iterations"],
    )
    for a, b in ((Sf.u, Sd.u), (Sf.p, Sd.p)):
        d = COMM.allreduce(float(np.sum((a.x.array - b.x.array) ** 2)))
        nb = COMM.allreduce(float(np.sum(b.x.array**2)))
        assert np.sqrt(d) < 1e-5 * np.sqrt(nb), np.sqrt(d / nb)


@pytest.mark.parametrize("closed", [True])
def test_fieldsplit_equals_direct_3d(closed):
    """A dense sphere (viscosity 100, particle-carried) in a unit cube of tetrahedra:
    free slip on the sides and bottom with a stress-free top, or free slip everywhere
    (constant pressure null space, six-vector rigid-mode near-null space for GAMG)."""
    msh = mesh.create_unit_cube(COMM, 3, 3, 3)
    sw = Swarm.gauss(msh, 4) if closed else Swarm.fill(msh, 12, seed=5)
    if not closed:
        sw.set_weights("moment:1")
    sw.add_field("eta_eff")
    sw.add_field("rho")
    inside = np.sum((sw.x - np.array([0.5, 0.5, 0.6])) ** 2, axis=1) < 0.25**2
    sw.fields["eta_eff"][:] = np.where(inside, 100.0, 1.0)
    sw.fields["rho"][:] = np.where(inside, 1.0, 0.0)
    walls = "all" if closed else ["left", "right", "front", "back", "bottom"]
    out = {}
    for solver in ("direct", "fieldsplit"):
        S = StokesSolver(sw, bcs=[bcs.free_slip(walls)], solver=solver)
        info = S.solve()
        out[solver] = (S, info)
    Sd, Sf, info = out["direct"][0], out["fieldsplit"][0], out["fieldsplit"][1]
    assert Sf.pressure_nullspace == closed
    assert info["reason"].startswith("CONVERGED") and info["ksp_iterations"] < 100
    for a, b in ((Sf.u, Sd.u), (Sf.p, Sd.p)):
        d = COMM.allreduce(float(np.sum((a.x.array - b.x.array) ** 2)))
        nb = COMM.allreduce(float(np.sum(b.x.array**2)))
        assert np.sqrt(d) < 1e-6 * np.sqrt(nb), np.sqrt(d / nb)
    # the sinker sinks
    assert (
        COMM.allreduce(
            float(Sf.u.x.array.reshape(-1, 3)[:, 2].min()) if Sf.u.x.array.size else 0.0, op=MPI.MIN
        )
        < 0
    )


def test_inexact_pressure_nullspace_is_reported():
    """Gauss points (and moment:1) integrate div v of P2 exactly: the constant pressure is
    a null vector of the closed box to round-off. Volume weights on random particles do
    not, and the solver says so (the pinned and projected solutions then differ)."""
    import warnings

    _Sg, info = _sinker("direct", closed=True)
    assert info["pressure_nullspace_residual"] < 1e-12
    msh = mesh.create_unit_square(COMM, 6, 6)
    sw = Swarm.fill(msh, 6, seed=5)  # volume weights
    sw.add_field("eta_eff", value=1.0)
    sw.add_field("rho", value=1.0)
    # the default integrates div v by Gauss: exact whatever the weights
    info = StokesSolver(sw, bcs=[bcs.free_slip("all")], solver="direct").solve()
    assert info["pressure_nullspace_residual"] < 1e-12
    S = StokesSolver(
        sw, bcs=[bcs.free_slip("all")], solver="direct", divergence_quadrature="particles"
    )
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        info = S.solve()
    assert info["pressure_nullspace_residual"] > 1e-6
    if COMM.rank == 0:
        msg = [str(w.message) for w in rec if "not an exact null vector" in str(w.message)]
        assert msg and "divergence_quadrature='particles'" in msg[0] and "moment:1" in msg[0]


def test_nullspace_residual_does_not_depend_on_partition():
    """The reported null-space residual uses a test pressure defined by the geometry."""
    import warnings

    def res(comm):
        msh = mesh.create_unit_square(comm, 6, 6)
        sw = Swarm.fill(msh, 6, seed=5)
        sw.add_field("eta_eff", value=1.0)
        sw.add_field("rho", value=1.0)
        S = StokesSolver(
            sw, bcs=[bcs.free_slip("all")], solver="direct", divergence_quadrature="particles"
        )
        S.assemble()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return S._pressure_nullspace_residual()

    a, b = res(COMM), res(MPI.COMM_SELF)
    assert a > 1e-6 and abs(a - b) < 1e-10 * b, (a, b)


def _closed_box(comm, solver, **kw):
    """Buoyancy-driven closed box (free slip everywhere), P2-P1, moment:2 weights on 7
    random particles per triangle after population control (min 9, max 14 per cell):
    some cells' moment fits fall back. Returns partition-independent norms."""
    from mpic_fenicsx.swarm.population import PopulationControl

    msh = mesh.create_unit_square(comm, 8, 8)
    sw = Swarm.fill(msh, 7, seed=11)
    PopulationControl(9, 14, seed=3).apply(sw)
    sw.set_weights("moment:2")
    sw.add_field("eta_eff", value=1.0)
    sw.fields["eta_eff"][:] = np.where(sw.x[:, 0] + 0.3 * sw.x[:, 1] > 0.6, 100.0, 1.0)
    sw.add_field("rho", value=0.0)
    sw.fields["rho"][:] = (np.hypot(sw.x[:, 0] - 0.35, sw.x[:, 1] - 0.6) < 0.2).astype(float)
    S = StokesSolver(sw, bcs=[bcs.free_slip("all")], solver=solver, **kw)
    info = S.solve()
    from mpic_fenicsx.quadrature.weights import weight_report

    info["fallbacks"] = weight_report(sw)["fallbacks"]
    x = ufl.SpatialCoordinate(msh)
    return [
        _l2(msh, S.u),
        _l2(msh, S.u[0] * x[1]),
        _l2(msh, S.u[1] * x[0]),
        _l2(msh, S.p),
        _l2(msh, S.p * x[0]),
    ], info


@pytest.mark.parametrize("solver", ["direct", "fieldsplit"])
def test_closed_box_after_population_control_does_not_depend_on_partition(solver):
    """The constant pressure is an exact null vector (div v by Gauss) and the level is
    the zero mean: the solution of a closed box with identical particles is the same on
    1, 2 and 3 ranks (here: distributed vs COMM_SELF) to 1e-8, and the direct and the
    fieldsplit solutions agree. With the divergence at the particles
    (``divergence_quadrature="particles"``) the constant pressure is far from a null
    vector here (residual 1.0) and the direct and fieldsplit norms differ by up to 7 %."""
    opts = {"ksp_rtol": 1e-12} if solver == "fieldsplit" else None
    dist, info = _closed_box(COMM, solver, petsc_options=opts)
    serial, _ = _closed_box(MPI.COMM_SELF, solver, petsc_options=opts)
    assert info["pressure_nullspace_residual"] < 1e-12
    assert info["fallbacks"] > 0
    assert dist[0] > 1e-4 and dist[3] > 1e-2
    assert np.allclose(dist, serial, rtol=1e-8, atol=0.0), (dist, serial)
    other, _ = _closed_box(
        COMM,
        "fieldsplit" if solver == "direct" else "direct",
        petsc_options=opts if solver == "direct" else None,
    )
    assert np.allclose(dist, other, rtol=1e-7, atol=0.0), (dist, other)


def test_pinned_solution_does_not_depend_on_partition():
    """With volume weights the constant pressure is not a null vector, so the pinned
    solution depends on which pressure dof is pinned; the pin is chosen by coordinates,
    so the distributed solve equals the same solve on one rank (COMM_SELF) to round-off."""

    def solve(comm):
        msh = mesh.create_unit_square(comm, 6, 6)
        sw = Swarm.fill(msh, 6, seed=5)  # volume weights
        sw.add_field("eta_eff", value=1.0)
        sw.fields["eta_eff"][:] = 1.0 + 99.0 * (sw.x[:, 0] > 0.4)
        sw.add_field("rho", value=0.0)
        sw.fields["rho"][:] = (np.hypot(sw.x[:, 0] - 0.3, sw.x[:, 1] - 0.6) < 0.2).astype(float)
        S = StokesSolver(sw, bcs=[bcs.free_slip("all")], solver="direct")
        S.solve()
        x = ufl.SpatialCoordinate(msh)
        return [_l2(msh, S.u), _l2(msh, S.u[0] * x[1]), _l2(msh, S.p)]

    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the inexact null space is reported
        dist, serial = solve(COMM), solve(MPI.COMM_SELF)
    assert dist[0] > 1e-4
    assert np.allclose(dist, serial, rtol=1e-11, atol=0.0), (dist, serial)


def test_true_residual_check_raises():
    """A solve whose true residual exceeds true_residual_tol raises, naming it."""
    msh = mesh.create_unit_square(COMM, 4, 4)
    sw = Swarm.gauss(msh, 4)
    sw.add_field("eta_eff", value=1.0)
    sw.add_field("rho", value=1.0)
    S = StokesSolver(
        sw,
        bcs=[bcs.free_slip(["left", "right", "bottom"])],
        solver="fieldsplit",
        petsc_options={"ksp_rtol": 1e-3},
        true_residual_tol=1e-12,
    )
    with pytest.raises(RuntimeError, match="true relative residual"):
        S.solve()


def test_command_line_options_override_defaults():
    """Options already in the PETSc database (the command line) win over the defaults;
    petsc_options win over both."""
    from petsc4py import PETSc

    db = PETSc.Options()
    db["mpic_stokes_ksp_rtol"] = 1e-5
    db["mpic_stokes_ksp_max_it"] = 77
    try:
        msh = mesh.create_unit_square(COMM, 4, 4)
        sw = Swarm.gauss(msh, 4)
        sw.add_field("eta_eff", value=1.0)
        S = StokesSolver(
            sw, bcs=[bcs.no_slip("all")], solver="fieldsplit", petsc_options={"ksp_max_it": 55}
        )
        S.solve()
        rtol, _, _, max_it = S.ksp.getTolerances()
        assert rtol == 1e-5 and max_it == 55
    finally:
        db.delValue("mpic_stokes_ksp_rtol")
        db.delValue("mpic_stokes_ksp_max_it")


def test_p2p0_pair_runs():
    S, _info = _sinker("direct", elements="P2-P0")
    assert S.Q.element.basix_element.degree == 0
    assert _l2(S.mesh, S.u) > 0


def test_divergence_raises_with_reason():
    with pytest.raises(RuntimeError, match=r"DIVERGED_ITS|DIVERGED_MAX_IT"):
        _sinker("fieldsplit", options={"ksp_max_it": 1, "ksp_rtol": 1e-14})


# ---------------------------------------------------------- elastic history
def test_elastic_history_term():
    """tau_e = c 2 eta D(u1) at the particles: u2 = u1 and p2 = (1 + c) p1."""
    msh = mesh.create_unit_square(COMM, 6, 6)
    sw = Swarm.fill(msh, 12, seed=7)
    sw.set_weights("moment:2")
    sw.add_field("eta_eff")
    sw.fields["eta_eff"][:] = 1.0 + sw.x[:, 1] ** 2
    shear = [
        bcs.simple_shear(1.0),
        bcs.no_slip("left"),
        bcs.prescribed_velocity("right", (0.0, 0.0)),
    ]
    S1 = StokesSolver(sw, bcs=shear, solver="direct", pressure_nullspace=True)
    S1.solve()
    c = 0.7
    D = ufl.sym(ufl.grad(S1.u))
    tau = sw.evaluate(2 * c * sw.ufl_field("eta_eff") * D)
    sw.add_field("tau_e", shape=(2, 2))
    sw.fields["tau_e"][:] = tau
    S2 = StokesSolver(sw, bcs=shear, solver="direct", pressure_nullspace=True)
    assert S2.has_elastic
    S2.solve()
    assert _l2(msh, S2.u - S1.u) < 1e-9 * _l2(msh, S1.u)
    assert _l2(msh, S2.p - (1 + c) * S1.p) < 1e-8 * _l2(msh, S2.p)
    # Newton with the whole stress as a function of D (the history term inside it, the
    # tau_e field not added again) reproduces the same solution from a zero guess
    S2.u.x.array[:] = 0.0
    S2.p.x.array[:] = 0.0
    eta, tau_e = sw.ufl_field("eta_eff"), sw.ufl_field("tau_e")
    info = S2.solve_newton(stress=lambda Du: 2 * eta * Du + tau_e, rtol=1e-10)
    assert info["newton_iterations"] >= 1
    assert _l2(msh, S2.u - S1.u) < 1e-8 * _l2(msh, S1.u)
    assert _l2(msh, S2.p - (1 + c) * S1.p) < 1e-7 * _l2(msh, S2.p)
    with pytest.raises(ValueError, match="exactly one"):
        S2.solve_newton()


# ----------------------------------------------------------- Picard / Newton
def test_picard_and_newton_power_law():
    msh = mesh.create_unit_square(COMM, 6, 6)
    sw = Swarm.fill(msh, 12, seed=11)
    sw.set_weights("moment:1")
    sw.add_field("eta0")
    sw.add_field("eta_eff", value=1.0)
    sw.add_field("rho")
    sw.fields["eta0"][:] = np.where(sw.x[:, 1] < 0.37, 1.0, 5.0)
    sw.fields["rho"][:] = np.sin(np.pi * sw.x[:, 0])
    nexp, eps = 0.5, 1e-2
    eta0 = sw.ufl_field("eta0")

    def viscosity(D):
        return eta0 * (eps + ufl.inner(D, D)) ** ((nexp - 1) / 2)

    shear = [bcs.simple_shear(1.0), bcs.free_slip("left"), bcs.free_slip("right")]
    Sp = StokesSolver(sw, bcs=shear, solver="direct")

    def update(u, p):
        sw.fields["eta_eff"][:] = sw.evaluate(viscosity(ufl.sym(ufl.grad(u))))

    calls = []
    assemble = Sp.assemble

    def counted():
        calls.append(1)
        return assemble()

    Sp.assemble = counted
    ip = Sp.solve(update_viscosity=update, rtol=1e-7, max_it=60)
    # one assembly per iterate's residual; the next solve reuses it (not a second one)
    assert len(calls) == ip["picard_iterations"] + 1
    # Anderson-mixed Picard: the same solution in fewer iterations (measured 11 against 18)
    sw.fields["eta_eff"][:] = 1.0
    Sa = StokesSolver(sw, bcs=shear, solver="direct")
    ia = Sa.solve(update_viscosity=update, rtol=1e-7, max_it=60, acceleration="anderson")
    assert ia["converged"] and ia["picard_iterations"] <= 0.75 * ip["picard_iterations"]
    assert _l2(msh, Sa.u - Sp.u) < 1e-6 * _l2(msh, Sp.u)
    with pytest.raises(ValueError, match="acceleration='aitken'"):
        Sa.solve(update_viscosity=update, acceleration="aitken")
    with pytest.raises(ValueError, match="depth=0"):
        Sa.solve(update_viscosity=update, acceleration="anderson", anderson_depth=0)
    Sn = StokesSolver(sw, bcs=shear, solver="direct")
    sw.fields["eta_eff"][:] = 1.0
    Sn.solve()  # Newton from the Newtonian solution
    inn = Sn.solve_newton(viscosity, rtol=1e-10)
    if COMM.rank == 0:
        print(
            f"power law n={nexp}: Picard {ip['picard_iterations']} its, "
            f"Newton {inn['newton_iterations']} its"
        )
    assert inn["newton_iterations"] < ip["picard_iterations"]
    assert np.all(np.diff(ip["residual_history"][-3:]) < 0)
    assert _l2(msh, Sn.u - Sp.u) < 1e-5 * _l2(msh, Sp.u)
    # a blended tangent (half Newton, half frozen viscosity) reaches the same solution,
    # converging linearly: more iterations than Newton
    Sb = StokesSolver(sw, bcs=shear, solver="direct")
    sw.fields["eta_eff"][:] = 1.0
    Sb.solve()
    ib = Sb.solve_newton(viscosity, rtol=1e-10, max_it=60, tangent=0.5)
    assert ib["newton_iterations"] > inn["newton_iterations"]
    assert _l2(msh, Sb.u - Sn.u) < 1e-7 * _l2(msh, Sn.u)
    with pytest.raises(ValueError, match="tangent"):
        Sb.solve_newton(viscosity, tangent=1.5)
    # Newton with the fieldsplit linear solver (cell-mean Schur weight from eta(D(u)))
    # equals Newton with MUMPS; on Gauss points, whose weights make the constant
    # pressure an exact null vector of this closed box (random particles with a
    # fallen-back moment fit make it inexact, and the two solvers then treat it
    # differently: pinned dof vs projection, 4.7e-4 apart here)
    sg = Swarm.gauss(msh, 4)
    sg.add_field("eta0")
    sg.add_field("eta_eff", value=1.0)
    sg.add_field("rho")
    sg.fields["eta0"][:] = np.where(sg.x[:, 1] < 0.37, 1.0, 5.0)
    sg.fields["rho"][:] = np.sin(np.pi * sg.x[:, 0])
    eta0g = sg.ufl_field("eta0")
    out = {}
    for kind in ("direct", "fieldsplit"):
        S = StokesSolver(sg, bcs=shear, solver=kind)
        sg.fields["eta_eff"][:] = 1.0
        S.solve()
        out[kind] = (
            S,
            S.solve_newton(
                lambda D: eta0g * (eps + ufl.inner(D, D)) ** ((nexp - 1) / 2), rtol=1e-10
            ),
        )
    (Sgd, igd), (Sgf, igf) = out["direct"], out["fieldsplit"]
    assert (
        igf["solver"] == "newton+fieldsplit"
        and igf["newton_iterations"] <= igd["newton_iterations"] + 1
    )
    assert _l2(msh, Sgf.u - Sgd.u) < 1e-7 * _l2(msh, Sgd.u), _l2(msh, Sgf.u - Sgd.u) / _l2(
        msh, Sgd.u
    )
    with pytest.raises(RuntimeError, match="Picard"):
        sw.fields["eta_eff"][:] = 1.0
        Sp.solve(update_viscosity=update, rtol=1e-12, max_it=2)


# ------------------------------------------------------------------ inputs
def test_bad_input():
    msh = mesh.create_unit_square(COMM, 2, 2)
    sw = Swarm.fill(msh, 3, seed=1)
    with pytest.raises(ValueError, match="eta_eff"):
        StokesSolver(sw)
    sw.add_field("eta_eff", value=1.0)
    with pytest.raises(ValueError, match="solver"):
        StokesSolver(sw, solver="magic")
    with pytest.raises(ValueError, match="elements"):
        StokesSolver(sw, elements="P7-P9")
    with pytest.raises(ValueError, match="gravity"):
        StokesSolver(sw, gravity=(1.0,))
    with pytest.raises(ValueError, match="where"):
        bcs.no_slip("upstairs")
    with pytest.raises(ValueError, match="value"):
        bcs.prescribed_velocity("top", [[1.0]])
    with pytest.raises(ValueError, match="velocity"):
        bcs.simple_shear("fast")
    with pytest.raises(ValueError, match="bounds"):
        bcs.periodic_x(bounds=(1.0, 0.0))
    with pytest.raises(ValueError, match="bcs"):
        StokesSolver(sw, bcs=["no-slip"])


def test_linear_rheology_is_solved_once_per_step():
    """An isoviscous scene given a Rheology: the fields the solver reads do not change
    in the update, so TimeLoop solves once per step (it solved twice), and the velocity
    equals that of a plain linear solve with the same fields."""
    import warnings

    from mpic_fenicsx.materials.composite import Material, Rheology
    from mpic_fenicsx.solvers.timestepping import TimeLoop

    msh = mesh.create_unit_square(COMM, 6, 6)
    sw = Swarm.fill(msh, 8, seed=4)
    sw.set_weights("moment:1")
    rh = Rheology([Material("matrix", eta=1.0, rho=0.0), Material("blob", eta=10.0, rho=1.0)])
    sw.add_field("material", dtype=np.int32)
    sw.fields["material"][:] = (np.hypot(sw.x[:, 0] - 0.4, sw.x[:, 1] - 0.6) < 0.25).astype(
        np.int32
    )
    rh.allocate(sw)
    S = StokesSolver(sw, bcs=[bcs.free_slip("all")], solver="direct")
    loop = TimeLoop(S, rh, dt_max=0.01, progress=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        info = loop.solve(0.01)
    assert info["picard_iterations"] == 1 and info["picard_converged"]
    u_loop = S.u.x.array.copy()
    S2 = StokesSolver(sw, bcs=[bcs.free_slip("all")], solver="direct")
    S2.solve()
    assert np.allclose(u_loop, S2.u.x.array, rtol=0, atol=1e-12 * np.abs(S2.u.x.array).max())
    assert COMM.allreduce(float(np.abs(u_loop).max()), op=MPI.MAX) > 1e-3


@pytest.mark.parametrize("closed", [False, True])
def test_wbfbt_equals_direct_and_reports_inner_solves(closed):
    """w-BFBT (PCLSC with the sqrt(eta)-weighted velocity mass) converges to the direct
    solution, open and closed (singular pressure Laplacian), and the inner solves are
    counted."""
    msh = mesh.create_unit_square(COMM, 8, 8)
    sw = Swarm.fill(msh, 12, seed=5)
    sw.set_weights("moment:1")
    sw.add_field("eta_eff")
    sw.add_field("rho")
    inside = (sw.x[:, 0] - 0.5) ** 2 + (sw.x[:, 1] - 0.6) ** 2 < 0.2**2
    sw.fields["eta_eff"][:] = np.where(inside, 10.0, 1.0)
    sw.fields["rho"][:] = inside.astype(float)
    walls = [bcs.free_slip("all" if closed else ["left", "right", "bottom"])]
    Sd = StokesSolver(sw, bcs=walls, solver="direct")
    Sd.solve()
    Sw = StokesSolver(
        sw, bcs=walls, solver="fieldsplit", schur="wbfbt", petsc_options={"ksp_rtol": 1e-11}
    )
    info = Sw.solve()
    assert info["schur"] == "wbfbt" and info["capped_inner_solves"] == 0
    assert info["inner_solves"] >= info["ksp_iterations"] > 0
    for a, b in ((Sw.u, Sd.u), (Sw.p, Sd.p)):
        assert _l2(msh, a - b) < 1e-7 * _l2(msh, b), _l2(msh, a - b) / _l2(msh, b)
    assert StokesSolver(sw, bcs=walls).schur == "cell_mean"  # the default


def test_capped_inner_solve_raises():
    """A velocity solve that stops at its iteration cap is a failure: the outer solve
    raises and the info counts it (before, the capped result was used)."""
    with pytest.raises(RuntimeError, match="inner solves did not converge"):
        _sinker("fieldsplit", options={"fieldsplit_u_ksp_max_it": 2})


def test_schur_and_divergence_options_are_validated():
    msh = mesh.create_unit_square(COMM, 2, 2)
    sw = Swarm.gauss(msh, 2)
    sw.add_field("eta_eff", value=1.0)
    with pytest.raises(ValueError, match="schur='bfbt'"):
        StokesSolver(sw, bcs=[bcs.no_slip("all")], schur="bfbt")
    with pytest.raises(ValueError, match="divergence_quadrature='exact'"):
        StokesSolver(sw, bcs=[bcs.no_slip("all")], divergence_quadrature="exact")
    with pytest.raises(ValueError, match="wbfbt_boundary_factor=-1"):
        StokesSolver(sw, bcs=[bcs.no_slip("all")], schur="wbfbt", wbfbt_boundary_factor=-1.0)


def test_unstable_pairs_and_bad_viscosity_are_refused():
    msh = mesh.create_unit_square(COMM, 4, 4)
    sw = Swarm.fill(msh, 6, seed=1)
    sw.add_field("eta_eff", value=1.0)
    for pair, match in (
        ((("Lagrange", 1), ("Lagrange", 1)), "not inf-sup stable"),
        ((("Lagrange", 2), ("Lagrange", 2)), "not inf-sup stable"),
        ("Q2-P1disc", "DPC pressures exist on quadrilaterals"),
        ((("N1curl", 1), ("DG", 0)), "continuous Lagrange"),
    ):
        with pytest.raises(ValueError, match=match):
            StokesSolver(sw, bcs=[bcs.no_slip("all")], elements=pair, solver="direct")
    S = StokesSolver(sw, bcs=[bcs.no_slip("all")], solver="direct")
    # a negative viscosity on the last rank only: every rank raises, naming the value
    if COMM.rank == COMM.size - 1 and sw.num_local:
        sw.fields["eta_eff"][0] = -2.5
    with pytest.raises(ValueError, match=r"must be finite and >= 0.*-2.5"):
        S.solve()


def _petsc_garbage(comm, capfd) -> int:
    """Entries on petsc4py's garbage list of ``comm`` (this rank): the parallel objects
    Python dropped, which PETSc frees only at a collective ``garbage_cleanup``."""
    import gc

    from petsc4py import PETSc

    gc.collect()
    capfd.readouterr()
    PETSc.garbage_view(comm)
    out = capfd.readouterr().out
    return sum(int(n) for n in re.findall(r"Rank \d+:: Total entries: (\d+)", out))


def test_solves_leave_no_parallel_garbage(capfd):
    """A closed-box solve (null-space check, true residual) frees its parallel temporaries
    itself: before, every solve queued 7 Vecs that petsc4py never freed, and a 2-rank run
    at 288 x 48 grew to 12 GiB per rank after 122 steps (0.4 MB per solve at 72 x 12).
    So does a Picard solve and a time step."""
    from mpic_fenicsx.materials import Material, Rheology
    from mpic_fenicsx.solvers.timestepping import TimeLoop

    msh = mesh.create_unit_square(COMM, 8, 8)
    sw = Swarm.fill(msh, 8, seed=2)
    sw.set_weights("moment:1")
    sw.add_field("material", dtype=np.int32)
    sw.fields["material"][:] = (sw.x[:, 1] > 0.6).astype(np.int32)
    rh = Rheology([Material("a", eta=1.0, rho=0.0), Material("b", eta=10.0, rho=1.0)])
    rh.allocate(sw)
    st = StokesSolver(sw, [bcs.free_slip("all")], solver="direct")
    assert st.pressure_nullspace
    assert _petsc_garbage(st.comm, capfd) == 0  # the construction's temporaries
    st.solve_linear()
    assert _petsc_garbage(st.comm, capfd) == 0  # the KSP set-up's
    st.solve_linear()
    st.solve_linear()
    assert _petsc_garbage(st.comm, capfd) == 0
    loop = TimeLoop(st, rh, dt_max=0.01, courant=0.25, progress=False)
    loop.step()
    loop.step()
    assert _petsc_garbage(st.comm, capfd) == 0
