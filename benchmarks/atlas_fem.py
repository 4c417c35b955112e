"""Atlas studies with exact references.

The studies: manufactured Poisson/elasticity, the circular inclusion (Stokes,
particle-carried viscosity jump), the stratified box at rest, and flow-transport
coupling in time. Used by ``benchmarks/atlas.py``.

Weights are named ``volume``, ``voronoi``, ``moment:k`` and ``moment:k+c`` (``moment:k``
with moment completion, ``PopulationControl(..., complete_moments=True)``: no cell falls
back). The layout ``gauss`` is ``Swarm.gauss(mesh, degree)``, its own weights.
"""

from __future__ import annotations

import math

from mpi4py import MPI

import dolfinx
import numpy as np
import ufl
from atlas_common import comm, load_module, point, quiet, study, timed

import mpic_fenicsx as mpic

LU = {"ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": "mumps"}
_counter = [0]


def make_swarm(
    msh,
    ppc: int,
    layout: str,
    weights: str,
    seed: int = 1,
    gauss_degree: int | None = None,
    cluster: float | None = None,
):
    """Fill, set weights, complete if asked.

    Returns (swarm, fallback cells, added particles). ``cluster``: the particles of each
    cell are pulled towards its first vertex into that fraction of its volume.
    """
    if layout == "gauss":
        sw = mpic.Swarm.gauss(msh, gauss_degree)
        return sw, 0, 0
    sw = mpic.Swarm.fill(msh, ppc, layout=layout, seed=seed)
    if cluster is not None:
        v0 = msh.geometry.x[msh.geometry.dofmaps[0][sw.cells, 0], : sw.x.shape[1]]
        sw.x = v0 + cluster ** (1.0 / msh.topology.dim) * (sw.x - v0)
        sw.relocate()
    complete = {"+c": "add", "+m": "move"}.get(weights[-2:])
    scheme = weights[:-2] if complete else weights
    sw.set_weights(scheme)
    added = 0
    if complete:
        added = mpic.PopulationControl(1, 10**5, seed=3, complete_moments=complete).apply(sw)[
            "completed"
        ]
    fb = int(sw.weight_report()["fallbacks"]) if scheme.startswith("moment") else 0
    return sw, fb, int(added)


def gauss_points(cell: str, degree: int) -> int:
    """Number of points of basix's default quadrature of ``degree`` on ``cell``."""
    import basix

    return len(basix.make_quadrature(basix.CellType[cell], degree)[1])


def warm_up(fn) -> None:
    """One untimed run of ``fn``, so that no setting pays the JIT compilation.

    The compilation of a form signature is paid once per process, otherwise by the first
    setting that uses it.
    """
    with quiet():
        fn()


# ------------------------------------------------------------- manufactured solution
def _exact(x, dim: int, lib):
    s = lib.sin
    u = s(math.pi * x[0]) * s(math.pi * x[1]) * (s(math.pi * x[2]) if dim == 3 else 1.0)
    return u


_GAUSS_FE: dict = {}


def gauss_fe(msh, problem: str, V, f_ex, k_ex, sig):
    """The same problem with standard DOLFINx quadrature of degree 8 (cached).

    Same mesh and space: the particle solution's distance to it is the quadrature error.
    """
    key = (id(msh), problem, V.element.basix_element.degree)
    if key in _GAUSS_FE:
        return _GAUSS_FE[key]
    dim = msh.topology.dim
    dxq = ufl.dx(domain=msh, metadata={"quadrature_degree": 8})
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    if problem == "poisson":
        a = k_ex * ufl.inner(ufl.grad(u), ufl.grad(v)) * dxq
    else:
        a = ufl.inner(sig(u), ufl.sym(ufl.grad(v))) * dxq
    L = ufl.inner(f_ex, v) * dxq
    msh.topology.create_connectivity(dim - 1, dim)
    dofs = dolfinx.fem.locate_dofs_topological(
        V, dim - 1, dolfinx.mesh.exterior_facet_indices(msh.topology)
    )
    zero = 0.0 if problem == "poisson" else dolfinx.fem.Constant(msh, np.zeros(dim))
    bc = dolfinx.fem.dirichletbc(zero, dofs, V)
    _counter[0] += 1
    from dolfinx.fem.petsc import LinearProblem as FEMProblem

    uh = FEMProblem(
        a, L, bcs=[bc], petsc_options=LU, petsc_options_prefix=f"atlas_gfe{_counter[0]}_"
    ).solve()
    _GAUSS_FE[key] = uh
    return uh


def mms(
    msh,
    problem: str,
    degree: int,
    ppc: int,
    layout: str,
    weights: str,
    gdeg: int | None = None,
    cluster: float | None = None,
):
    """One particle-quadrature solve of the manufactured problem on ``msh``.

    Poisson: ``-div(k grad u) = f``, ``u = prod sin(pi x_i)``, ``k = 1 + x0^2`` (a
    particle field), ``u = 0`` on the boundary. Elasticity: ``-div sigma(u) = f``,
    ``u = (s, -s/2[, s/3])`` with ``s`` that product, lambda = 2, mu = 1 (constant,
    so the P1 stiffness needs only degree-0 exactness and P2 degree 2), clamped.
    ``f`` is a particle field (its exact value at each particle). Errors are relative,
    L2, H1 (seminorm) and energy, against the analytic solution at degree-8 Gauss
    points. Time: swarm, weights (and completion), assembly and solve.
    """
    dim = msh.topology.dim
    x = ufl.SpatialCoordinate(msh)
    s = _exact(x, dim, ufl)
    lam, mu = 2.0, 1.0

    def sig(w):
        e = ufl.sym(ufl.grad(w))
        return 2 * mu * e + lam * ufl.tr(e) * ufl.Identity(dim)

    k_ex = 1.0 + x[0] ** 2
    if problem == "poisson":
        V = dolfinx.fem.functionspace(msh, ("Lagrange", degree))
        u_ex = s
        f_ex = -ufl.div(k_ex * ufl.grad(u_ex))
    else:
        V = dolfinx.fem.functionspace(msh, ("Lagrange", degree, (dim,)))
        u_ex = ufl.as_vector([s, -s / 2] + ([s / 3] if dim == 3 else []))
        f_ex = -ufl.div(sig(u_ex))

    def run():
        sw, fb, added = make_swarm(msh, ppc, layout, weights, gauss_degree=gdeg, cluster=cluster)
        sw.add_field("f", shape=() if problem == "poisson" else (dim,))
        sw.fields["f"][:] = sw.evaluate(f_ex).reshape(sw.fields["f"].shape)
        u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
        if problem == "poisson":
            sw.add_field("k")
            sw.fields["k"][:] = 1.0 + sw.x[:, 0] ** 2
            a = sw.ufl_field("k") * ufl.inner(ufl.grad(u), ufl.grad(v)) * sw.dx
        else:
            a = ufl.inner(sig(u), ufl.sym(ufl.grad(v))) * sw.dx
        L = ufl.inner(sw.ufl_field("f"), v) * sw.dx
        msh.topology.create_connectivity(dim - 1, dim)
        facets = dolfinx.mesh.exterior_facet_indices(msh.topology)
        dofs = dolfinx.fem.locate_dofs_topological(V, dim - 1, facets)
        zero = (
            dolfinx.fem.Constant(msh, 0.0)
            if problem == "poisson"
            else dolfinx.fem.Constant(msh, np.zeros(dim))
        )
        bc = (
            dolfinx.fem.dirichletbc(zero, dofs, V)
            if problem != "poisson"
            else dolfinx.fem.dirichletbc(0.0, dofs, V)
        )
        _counter[0] += 1
        prob = mpic.LinearProblem(
            a, L, bcs=[bc], petsc_options=LU, petsc_options_prefix=f"atlas_mms{_counter[0]}_"
        )
        return prob.solve(), sw, fb, added

    def fn():
        (uh, sw, fb, added), t = timed(run)
        dxq = ufl.dx(domain=msh, metadata={"quadrature_degree": 8})
        e = uh - u_ex
        ug = gauss_fe(msh, problem, V, f_ex, k_ex if problem == "poisson" else None, sig)
        eq = uh - ug

        def norm(form):
            return math.sqrt(
                max(comm.allreduce(dolfinx.fem.assemble_scalar(dolfinx.fem.form(form * dxq))), 0.0)
            )

        if problem == "poisson":
            en_e = norm(k_ex * ufl.inner(ufl.grad(e), ufl.grad(e)))
            en_r = norm(k_ex * ufl.inner(ufl.grad(u_ex), ufl.grad(u_ex)))
        else:
            en_e = norm(ufl.inner(sig(e), ufl.sym(ufl.grad(e))))
            en_r = norm(ufl.inner(sig(u_ex), ufl.sym(ufl.grad(u_ex))))
        if problem == "poisson":
            en_q = norm(k_ex * ufl.inner(ufl.grad(eq), ufl.grad(eq)))
        else:
            en_q = norm(ufl.inner(sig(eq), ufl.sym(ufl.grad(eq))))
        errs = {
            "l2": norm(ufl.inner(e, e)) / norm(ufl.inner(u_ex, u_ex)),
            "energy_quadrature": en_q / en_r,
            "h1": norm(ufl.inner(ufl.grad(e), ufl.grad(e)))
            / norm(ufl.inner(ufl.grad(u_ex), ufl.grad(u_ex))),
            "energy": en_e / en_r,
        }
        return {
            "errors": errs,
            "time_s": t,
            "fallbacks": fb,
            "added": added,
            "particles": int(sw.num_global),
        }

    return fn


def mms_study(problem: str, dim: int, quick: bool) -> tuple[dict, int]:
    """All knobs of the manufactured problem on one mesh.

    Returns (study, fallbacks of the completed settings).
    """
    if dim == 2:
        n = 8 if quick else 16
        msh = dolfinx.mesh.create_unit_square(comm, n, n)
        ppcs = (1, 4, 16, 64)
        regular = {1, 4, 16, 64}
        cell = "triangle"
    else:
        n = 3 if quick else 6
        msh = dolfinx.mesh.create_unit_cube(comm, n, n, n)
        ppcs = (1, 8, 27, 64) if not quick else (1, 8, 27)
        regular = {1, 8, 27, 64}
        cell = "tetrahedron"
    if quick and (problem == "elasticity" or dim == 3):
        weights = ("volume", "voronoi", "moment:1", "moment:2", "moment:2+c")
    else:
        weights = (
            "volume",
            "voronoi",
            "moment:1",
            "moment:2",
            "moment:3",
            "moment:2+c",
            "moment:3+c",
            "moment:2+m",
        )
    if dim == 3:  # completion of tetrahedra is tested for k = 2
        weights = tuple(w for w in weights if w != "moment:3+c")
    layouts = (
        ("random", "regular")
        if not (quick and dim == 3 and problem == "elasticity")
        else ("random",)
    )
    pts = []
    for degree in (1, 2):
        warm_up(mms(msh, problem, degree, 4 if dim == 2 else 8, "random", "volume"))
        for layout in layouts:
            for ppc in ppcs:
                if layout == "regular" and ppc not in regular:
                    continue
                for w in weights:
                    st = {"degree": degree, "layout": layout, "ppc": ppc, "weights": w}
                    pts.append(point(st, mms(msh, problem, degree, ppc, layout, w), "energy"))
        for gdeg in (1, 2, 4, 6) if not quick or dim == 2 else (1, 2, 4):
            st = {
                "degree": degree,
                "layout": "gauss",
                "ppc": gauss_points(cell, gdeg),
                "weights": f"gauss:{gdeg}",
            }
            pts.append(point(st, mms(msh, problem, degree, 0, "gauss", "gauss", gdeg), "energy"))
    fb = sum(p.get("fallbacks", 0) for p in pts if p["settings"]["weights"][-2:] in ("+c", "+m"))
    name = f"{problem}_{dim}d"
    ncell = msh.topology.index_map(dim).size_global
    return study(
        name,
        f"{problem} {dim}D manufactured solution, {ncell} cells: energy-norm error",
        "analytic solution",
        pts,
        ["weights", "degree"],
        secondary=("energy_quadrature", "energy-norm distance to the degree-8 Gauss FE solution"),
    ), fb


# ------------------------------------------------------------------ circular inclusion
def inclusion(
    n: int,
    eta_c: float,
    ppc: int,
    layout: str,
    weights: str,
    elements: str,
    gdeg: int | None = None,
):
    """P2-P1 (or P3-P2) Stokes with the Schmid & Podladchikov inclusion on particles.

    n x n triangles of [-1, 1]^2; the viscosity of the inclusion is carried by the
    particles, the analytic velocity is prescribed on the boundary. Errors: relative L2
    of u and p against the analytic solution.
    """
    cases = load_module("stokes_cases", "benchmarks/stokes_cases.py")
    from mpic_fenicsx.solvers.bcs import prescribed_velocity
    from mpic_fenicsx.solvers.stokes import StokesSolver

    msh = dolfinx.mesh.create_rectangle(
        comm, [[-1, -1], [1, 1]], [n, n], dolfinx.mesh.CellType.triangle
    )

    def run():
        sw, fb, added = make_swarm(msh, ppc, layout, weights, seed=7, gauss_degree=gdeg)
        r2 = np.sum(sw.x[:, :2] ** 2, axis=1)
        sw.add_field("eta_eff")
        sw.fields["eta_eff"][:] = np.where(r2 < cases.RC**2, eta_c, 1.0)

        def bc(x):
            u, v, _ = cases.inclusion_solution(x[0], x[1], eta_c)
            return np.vstack([u, v])

        st = StokesSolver(sw, [prescribed_velocity("all", bc)], solver="direct", elements=elements)
        st.solve()
        return st, sw, fb, added

    def fn():
        (st, sw, fb, added), t = timed(run)
        X = ufl.SpatialCoordinate(msh)
        ue, ve, pe = cases.inclusion_solution(X[0], X[1], eta_c, lib=ufl)
        one = dolfinx.fem.Constant(msh, 1.0)
        pmean = (
            comm.allreduce(
                dolfinx.fem.assemble_scalar(
                    dolfinx.fem.form(
                        pe * one * ufl.dx(domain=msh, metadata={"quadrature_degree": 8})
                    )
                )
            )
            / 4.0
        )
        uvec = ufl.as_vector([ue, ve])
        eu = cases._l2(msh, st.u - uvec) / cases._l2(msh, uvec)
        ep = cases._l2(msh, st.p - (pe - pmean)) / cases._l2(msh, pe - pmean)
        return {
            "errors": {"u_l2": eu, "p_l2": ep},
            "time_s": t,
            "fallbacks": fb,
            "added": added,
            "particles": int(sw.num_global),
        }

    return fn


def inclusion_study(quick: bool) -> tuple[dict, int]:
    """The inclusion study: particles per cell, weights and degree. Collective.

    Returns:
        The study entry and the fallbacks of the completed settings.
    """
    n = 16 if quick else 32
    eta_c = 1e3
    pts = []
    ppcs = (4, 16, 64) if quick else (1, 4, 16, 36, 64)
    weights = (
        ("volume", "moment:1", "moment:2", "moment:2+c")
        if quick
        else ("volume", "voronoi", "moment:1", "moment:2", "moment:3", "moment:2+c", "moment:3+c")
    )
    for elements in ("P2-P1",) if quick else ("P2-P1", "P3-P2"):
        warm_up(inclusion(n, eta_c, 4, "random", "volume", elements))
        for layout in ("random", "regular"):
            for ppc in ppcs:
                if layout == "regular" and ppc not in (1, 4, 16, 36, 64):
                    continue
                for w in weights:
                    st = {"elements": elements, "layout": layout, "ppc": ppc, "weights": w}
                    pts.append(point(st, inclusion(n, eta_c, ppc, layout, w, elements), "u_l2"))
        for gdeg in (2, 4) if quick else (2, 4, 6):
            st = {
                "elements": elements,
                "layout": "gauss",
                "ppc": gauss_points("triangle", gdeg),
                "weights": f"gauss:{gdeg}",
            }
            pts.append(point(st, inclusion(n, eta_c, 0, "gauss", "gauss", elements, gdeg), "u_l2"))
    fb = sum(p.get("fallbacks", 0) for p in pts if p["settings"]["weights"][-2:] in ("+c", "+m"))
    return study(
        "stokes_inclusion",
        f"Stokes circular inclusion, eta_c/eta_m = {eta_c:g}, {n}x{n}x2 triangles: "
        "velocity L2 error",
        "analytic (Schmid & Podladchikov 2003)",
        pts,
        ["weights", "layout"],
    ), fb


# --------------------------------------------------------------- stratified box at rest
def rest_study(quick: bool) -> tuple[dict, int]:
    """Spurious v_rms of the stratified box at rest (benchmarks/completion.py): exact 0."""
    comp = load_module("completion_bench", "benchmarks/completion.py")
    n = 8 if quick else 16
    ppcs = (6, 12, 24) if quick else (4, 6, 8, 12, 16, 24, 36)
    pts = []
    for ppc in ppcs:
        for w in ("volume", "voronoi", "moment:1", "moment:2", "moment:2+c", "moment:2+m"):
            complete = {"+c": "add", "+m": "move"}.get(w[-2:])
            scheme = w[:-2] if complete else w

            def fn(ppc=ppc, scheme=scheme, complete=complete):
                r, t = timed(comp.rest, comm, n, ppc, scheme, complete)
                return {
                    "errors": {"vrms": r["vrms"]},
                    "time_s": t,
                    "fallbacks": r["fallbacks"],
                    "added": r["completed"],
                    "moved": r.get("moved", 0),
                    "particles": r["particles"],
                }

            pts.append(point({"ppc": ppc, "weights": w}, fn, "vrms"))
    fb = sum(p.get("fallbacks", 0) for p in pts if p["settings"]["weights"][-2:] in ("+c", "+m"))
    # v_rms of exactly 0 has no place on a log axis: floor it at 1e-18 for the plot only
    for p in pts:
        if p["status"] == "ok" and p["error"] == 0.0:
            p["error"] = 1e-18
            p["error_floored"] = True
    return study(
        "stratified_rest",
        f"stratified box at rest (P2-P1, {n}x{n}x2): spurious v_rms",
        "exact: no flow",
        pts,
        ["weights", "ppc"],
    ), fb


# ------------------------------------------------------------ flow-transport coupling
def coupling_study(quick: bool, factors=(4, 2, 1, 0.5, 0.25)) -> dict:
    """Sinking blob (benchmarks/timestep.py): particle positions at T per coupling and dt.

    The reference is a run of predictor-corrector steps at 1/16 the Courant step; dt
    from 4x to 1/4x the Courant step h / max|u| of the initial flow.
    """
    n = 12 if quick else 24
    h = 1.0 / n
    run, ref = _coupling_setup(quick)
    pts = []
    for coupling in ("explicit", "predictor_corrector"):
        for f in factors:

            def fn(f=f, coupling=coupling):
                x, t, k = run(f, coupling)
                return {
                    "errors": {
                        "rms_path_over_h": float(
                            np.sqrt((np.linalg.norm(x - ref, axis=1) ** 2).mean())
                        )
                        / h
                    },
                    "time_s": t,
                    "steps": k,
                }

            pts.append(point({"coupling": coupling, "dt_over_courant": f}, fn, "rms_path_over_h"))
    return study(
        "coupling",
        f"sinking blob {n}x{n}x2, T = 8 h/|u|max: particle-path rms error / h",
        "predictor-corrector at dt = Courant/16",
        pts,
        ["coupling", "dt_over_courant"],
    )


_COUPLING: dict = {}


def _coupling_setup(quick: bool):
    """(run(factor, coupling) -> (positions by id, seconds, steps), reference positions)."""
    if quick in _COUPLING:
        return _COUPLING[quick]
    from mpic_fenicsx.solvers import StokesSolver, bcs
    from mpic_fenicsx.solvers.timestepping import TimeLoop

    n, ppc = (12, 12) if quick else (24, 16)
    h = 1.0 / n

    def build():
        msh = dolfinx.mesh.create_unit_square(comm, n, n)
        sw = mpic.Swarm.fill(msh, ppc, layout="random", seed=1)
        sw.add_field("eta_eff", value=1.0)
        sw.add_field("rho", value=0.0)
        sw.fields["rho"][:] = np.exp(-((sw.x[:, 0] - 0.5) ** 2 + (sw.x[:, 1] - 0.7) ** 2) / 0.02)
        sw.set_weights("moment:1")
        return sw, StokesSolver(sw, bcs=[bcs.free_slip("all")], solver="direct")

    _sw, S = build()
    S.solve()
    umax = comm.allreduce(float(np.abs(S.u.x.array).max()), op=MPI.MAX)
    dt_c = h / umax
    T = 8 * dt_c  # the blob moves about 8 cells

    def run(factor, coupling, t_total=T):
        sw, S = build()
        nsteps = max(1, round(t_total / (factor * dt_c)))
        loop = TimeLoop(
            S, None, courant=1e9, dt_max=t_total / nsteps, coupling=coupling, progress=False
        )
        _, t = timed(loop.run, steps=nsteps)
        ids = np.concatenate(comm.allgather(sw.ids))
        x = np.concatenate(comm.allgather(sw.x))
        lost = int(sum(r.get("relocation", {}).get("removed", 0) for r in loop.records))
        if lost:
            raise RuntimeError(
                f"{lost} of {len(ids) + lost} particles left the box and were removed"
            )
        return x[np.argsort(ids)], t, nsteps

    with quiet():
        ref, _, _ = run(1 / 16, "predictor_corrector")
    run.courant_dt = dt_c
    _COUPLING[quick] = (run, ref)
    return run, ref


def courant_20(quick: bool) -> list[dict]:
    """Extremes: one step of 20x the Courant step, both couplings.

    The reference is 80 predictor-corrector steps over the same time.
    """
    run, _ = _coupling_setup(quick)
    n = 12 if quick else 24
    T20 = 20 * run.courant_dt
    with quiet():
        ref, _, _ = run(0.25, "predictor_corrector", T20)
    rows = []
    for coupling in ("explicit", "predictor_corrector"):

        def fn(coupling=coupling):
            x, t, k = run(20, coupling, T20)
            return {
                "errors": {
                    "rms_path_over_h": float(np.sqrt((np.linalg.norm(x - ref, axis=1) ** 2).mean()))
                    * n
                },
                "time_s": t,
                "steps": k,
            }

        rows.append(
            point({"case": "time step 20x Courant", "coupling": coupling}, fn, "rms_path_over_h")
        )
    return rows
