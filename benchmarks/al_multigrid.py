"""Geometric multigrid for the augmented-Lagrangian velocity block (P2-P0, 2D).

The augmented velocity block ``A_gamma = A + gamma B^T W^{-1} B`` of ``schur="al"``
(``W = M_p[1/eta_K]``, so the penalty is ``gamma eta_K/|K| (int_K div u)(int_K div v)``)
has a near-kernel, the discretely divergence-free fields, that is ``gamma`` times softer
than the rest. PETSc's GAMG does not represent it (``DIVERGED_INDEFINITE_PC`` from
contrast 1e8, ``docs/theory_stokes.md``), so the solver factorises the block. This
benchmark measures what a geometric multigrid with the two ingredients of Schöberl's
robust multigrid (Schöberl 1999; Farrell, Mitchell & Wechsung 2019 for the AL) does:

* **vertex-star smoothing**: additive Schwarz over the patches of the velocity dofs
  whose support lies in a vertex star (the vertex and the edges at it: every
  divergence-free field of P2-P0 is locally such a sum), damped by 1/2 (an edge dof
  lies in two stars), ``nu`` steps before and after the coarse correction;
* **robust prolongation**: the P2 interpolation from the coarse to the refined mesh,
  corrected on the fine dofs inside each coarse cell by the local solve
  ``P~ = P - S^T A_II^{-1} S A P`` (``S`` selects the 6 dofs of the 3 fine edges inside
  a coarse cell), so that coarse fields that are nearly divergence-free stay so;

with Galerkin coarse operators ``P~^T A P~``, an LU on the coarsest mesh and CG with one
V-cycle as the preconditioner, to 1e-8. No slip on the unit square, 8 discs of radius
0.1 of viscosity ``contrast`` (Gauss quadrature of degree 6 with the viscosity
evaluated pointwise), meshes of crossed squares refined uniformly (DOLFINx
``refine``).

Serial (scipy): every rank runs the same problem on ``MPI.COMM_SELF`` and rank 0
prints; this measures the method, not a parallel implementation.

Run: ``python benchmarks/al_multigrid.py [--quick]``. The last line of stdout is one
JSON object: ``iterations`` (prolongation -> contrast -> gamma -> CG iterations, None
where CG did not reach 1e-8 in 300), ``levels_table`` (CG iterations against the
number of levels at a fixed fine mesh), ``gamma_growth_contrast_1`` (iterations at the
largest gamma over those at gamma 1, robust prolongation, contrast 1) and
``contrast_growth`` (contrast 1e4 over contrast 1 at the largest gamma).
"""

from __future__ import annotations

import argparse
import json
import time

from mpi4py import MPI

import basix
import dolfinx.fem.petsc
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import ufl
from dolfinx import fem, mesh

COMM = MPI.COMM_SELF
RADIUS = 0.1


def _to_scipy(A) -> sp.csr_matrix:
    ai, aj, av = A.getValuesCSR()
    return sp.csr_matrix((av, aj, ai), shape=A.getSize())


def _dense_blocks(A: sp.csr_matrix, idx: np.ndarray) -> np.ndarray:
    """``A[idx[k]][:, idx[k]]`` for every row k of ``idx`` (vectorised element reads)."""
    p, m = idx.shape
    rows = np.repeat(idx, m, axis=1).ravel()
    cols = np.tile(idx, (1, m)).ravel()
    return np.asarray(A[rows, cols]).ravel().reshape(p, m, m)


def hierarchy(n0: int, levels: int) -> tuple[list, list]:
    """Meshes refined uniformly from n0 x n0 crossed squares, and the parent cells.

    ``parents[l]`` is the coarse parent of every cell of level ``l`` (in that mesh's cell
    numbering).
    """
    meshes = [mesh.create_unit_square(COMM, n0, n0, diagonal=mesh.DiagonalType.crossed)]
    parents: list = [None]
    for _ in range(levels):
        meshes[-1].topology.create_entities(1)
        fine, parent, _ = mesh.refine(meshes[-1], partitioner=None)
        # refine's parent map is indexed by the fine cells' original (input) index
        parents.append(np.asarray(parent)[np.asarray(fine.topology.original_cell_index)])
        meshes.append(fine)
    return meshes, parents


def augmented_block(V, contrast: float, gamma: float, centres: np.ndarray) -> sp.csr_matrix:
    """``A + gamma B^T W^{-1} B`` on V (P2 vector) with the sinkers' viscosity."""
    msh = V.mesh
    x = ufl.SpatialCoordinate(msh)
    eta = 1.0
    for c in centres:
        eta = ufl.conditional(
            ufl.lt((x[0] - c[0]) ** 2 + (x[1] - c[1]) ** 2, RADIUS**2), contrast, eta
        )
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    dxq = ufl.dx(metadata={"quadrature_degree": 6})
    A = dolfinx.fem.petsc.assemble_matrix(
        fem.form(2 * eta * ufl.inner(ufl.sym(ufl.grad(u)), ufl.sym(ufl.grad(v))) * dxq)
    )
    A.assemble()
    Q = fem.functionspace(msh, ("DG", 0))
    q = ufl.TestFunction(Q)
    B = dolfinx.fem.petsc.assemble_matrix(fem.form(q * ufl.div(u) * ufl.dx))
    B.assemble()
    vol = dolfinx.fem.petsc.assemble_vector(fem.form(q * ufl.dx)).array.copy()
    eta_k = dolfinx.fem.petsc.assemble_vector(fem.form(eta * q * dxq)).array.copy() / vol
    Bs = _to_scipy(B)
    return (_to_scipy(A) + gamma * (Bs.T @ sp.diags(eta_k / vol) @ Bs)).tocsr()


def free_dofs(V) -> np.ndarray:
    """Velocity dofs (blocked numbering) not on the boundary (no slip)."""
    msh = V.mesh
    tdim = msh.topology.dim
    msh.topology.create_connectivity(tdim - 1, tdim)
    nodes = fem.locate_dofs_topological(V, tdim - 1, mesh.exterior_facet_indices(msh.topology))
    mask = np.ones(2 * V.dofmap.index_map.size_local, bool)
    mask[2 * nodes] = mask[2 * nodes + 1] = False
    return np.flatnonzero(mask)


def interpolation(Vc, Vf, parent: np.ndarray) -> sp.csr_matrix:
    """P2 (vector) interpolation from the coarse to the nested fine mesh."""
    xf = Vf.tabulate_dof_coordinates()[:, :2]
    fd = Vf.dofmap.list
    cell_of = np.empty(len(xf), dtype=np.int64)
    cell_of[fd.reshape(-1)] = np.repeat(parent, fd.shape[1])
    g, gd = Vc.mesh.geometry.x[:, :2], Vc.mesh.geometry.dofmap[cell_of]
    J = np.stack([g[gd[:, 1]] - g[gd[:, 0]], g[gd[:, 2]] - g[gd[:, 0]]], axis=2)
    X = np.linalg.solve(J, (xf - g[gd[:, 0]])[:, :, None])[:, :, 0]
    el = basix.create_element(basix.ElementFamily.P, basix.CellType.triangle, 2)
    phi = el.tabulate(0, X)[0, :, :, 0]
    rows = np.repeat(np.arange(len(xf)), phi.shape[1])
    cols = Vc.dofmap.list[cell_of].reshape(-1)
    keep = np.abs(phi.reshape(-1)) > 1e-14
    nc = Vc.dofmap.index_map.size_local
    P = sp.csr_matrix((phi.reshape(-1)[keep], (rows[keep], cols[keep])), shape=(len(xf), nc))
    return sp.kron(P, sp.identity(2)).tocsr()


def _numbering(free: np.ndarray, n: int) -> np.ndarray:
    inv = np.full(n, -1, dtype=np.int64)
    inv[free] = np.arange(len(free))
    return inv


def star_patches(V, free: np.ndarray) -> list[np.ndarray]:
    """Per vertex, the free dofs of the vertex and of the edges at it.

    Returns the patches grouped by size: a list of (patches, size) index arrays in the
    free numbering.
    """
    cd = V.dofmap.list  # P2 triangle: dofs 0-2 at the vertices, 3 + j on the edge opposite j
    edges_at = np.stack([cd[:, [4, 5]], cd[:, [3, 5]], cd[:, [3, 4]]], axis=1)
    vert = np.repeat(cd[:, :3].reshape(-1), 3)
    node = np.concatenate([cd[:, :3, None], edges_at], axis=2).reshape(-1)
    pairs = np.unique(np.stack([vert, node], axis=1), axis=0)
    inv = _numbering(free, 2 * V.dofmap.index_map.size_local)
    dofs = np.stack([inv[2 * pairs[:, 1]], inv[2 * pairs[:, 1] + 1]], axis=1)
    starts = np.flatnonzero(np.r_[True, pairs[1:, 0] != pairs[:-1, 0]])
    sizes = np.diff(np.r_[starts, len(pairs)])
    groups = []
    for m in np.unique(sizes):
        first = starts[sizes == m]
        idx = dofs[first[:, None] + np.arange(m)].reshape(len(first), 2 * m)
        ok = idx >= 0  # constrained dofs drop out: regroup by the remaining count
        for k in np.unique(ok.sum(axis=1)):
            sel = ok.sum(axis=1) == k
            if k:
                groups.append(idx[sel][ok[sel]].reshape(-1, k))
    return groups


def robust_interpolation(A, P, Vf, parent, free) -> sp.csr_matrix:
    """``P - S^T A_II^{-1} S A P`` with S the fine dofs inside each coarse cell."""
    cd = Vf.dofmap.list
    nn = Vf.dofmap.index_map.size_local
    node, par = cd.reshape(-1), np.repeat(parent, cd.shape[1])
    lo = np.full(nn, np.iinfo(np.int64).max)
    hi = np.full(nn, -1)
    np.minimum.at(lo, node, par)
    np.maximum.at(hi, node, par)
    on_edge = np.zeros(nn, bool)
    on_edge[cd[:, 3:].reshape(-1)] = True
    # an edge node of two fine cells of one coarse cell lies on a fine edge inside it
    inside = (lo == hi) & on_edge & (np.bincount(node, minlength=nn) >= 2)
    nodes = np.flatnonzero(inside)
    nodes = nodes[np.argsort(lo[nodes], kind="stable")].reshape(-1, 3)
    inv = _numbering(free, 2 * nn)
    G = np.stack([inv[2 * nodes], inv[2 * nodes + 1]], axis=2).reshape(-1, 6)
    Dinv = np.linalg.inv(_dense_blocks(A, G))
    D = sp.csr_matrix(
        (Dinv.reshape(-1), (np.repeat(G, 6, axis=1).reshape(-1), np.tile(G, (1, 6)).reshape(-1))),
        shape=A.shape,
    )
    return (P - D @ (A @ P)).tocsr()


class StarSmoother:
    """Damped additive Schwarz over vertex stars (dense inverses of the patch blocks)."""

    def __init__(self, A: sp.csr_matrix, groups: list[np.ndarray], omega: float = 0.5):
        """Invert the patch blocks of ``A`` for every patch group."""
        self.omega = omega
        self.groups = [(g, np.linalg.inv(_dense_blocks(A, g))) for g in groups]

    def apply(self, r: np.ndarray) -> np.ndarray:
        """``omega sum_i R_i^T A_i^{-1} R_i r``."""
        z = np.zeros_like(r)
        for g, inv in self.groups:
            np.add.at(z, g, np.einsum("pij,pj->pi", inv, r[g]))
        return self.omega * z


class VCycle:
    """One V-cycle: ``nu`` smoothing steps before and after, LU on the coarsest level."""

    def __init__(self, As, Ps, smoothers, nu: int):
        """Levels from coarse (0) to fine."""
        self.As, self.Ps, self.S, self.nu = As, Ps, smoothers, nu
        self.lu = spla.splu(As[0].tocsc())

    def __call__(self, b: np.ndarray, level: int | None = None) -> np.ndarray:
        """Approximate ``A^{-1} b`` on ``level`` (default: the finest)."""
        lv = len(self.As) - 1 if level is None else level
        if lv == 0:
            return self.lu.solve(b)
        A, S = self.As[lv], self.S[lv]
        x = np.zeros_like(b)
        for _ in range(self.nu):
            x += S.apply(b - A @ x)
        x += self.Ps[lv] @ self(self.Ps[lv].T @ (b - A @ x), lv - 1)
        for _ in range(self.nu):
            x += S.apply(b - A @ x)
        return x


def solve(n0: int, levels: int, gamma: float, contrast: float, robust: bool, nu: int = 2):
    """CG + V-cycle on the augmented block.

    Returns the iterations (None: no convergence in 300), the true residual, the
    unknowns and the set-up and solve times.
    """
    centres = np.random.default_rng(1).uniform(0.15, 0.85, (8, 2))
    meshes, parents = hierarchy(n0, levels)
    Vs = [fem.functionspace(m, ("Lagrange", 2, (2,))) for m in meshes]
    frees = [free_dofs(V) for V in Vs]
    t0 = time.perf_counter()
    Af = augmented_block(Vs[-1], contrast, gamma, centres)
    As: list = [None] * len(Vs)
    Ps: list = [None] * len(Vs)
    As[-1] = Af[frees[-1]][:, frees[-1]].tocsr()
    for lv in range(len(Vs) - 1, 0, -1):
        P = interpolation(Vs[lv - 1], Vs[lv], parents[lv])[frees[lv]][:, frees[lv - 1]].tocsr()
        if robust:
            P = robust_interpolation(As[lv], P, Vs[lv], parents[lv], frees[lv])
        Ps[lv] = P
        As[lv - 1] = (P.T @ As[lv] @ P).tocsr()
    smoothers = [None] + [
        StarSmoother(As[lv], star_patches(Vs[lv], frees[lv])) for lv in range(1, len(Vs))
    ]
    mg = VCycle(As, Ps, smoothers, nu)
    t_setup = time.perf_counter() - t0
    A = As[-1]
    b = np.random.default_rng(0).standard_normal(A.shape[0])
    its = [0]

    def count(_):
        its[0] += 1

    t0 = time.perf_counter()
    M = spla.LinearOperator(A.shape, matvec=mg)
    x, info = spla.cg(A, b, M=M, rtol=1e-8, maxiter=300, callback=count)
    t_solve = time.perf_counter() - t0
    res = float(np.linalg.norm(b - A @ x) / np.linalg.norm(b))
    return {
        "iterations": its[0] if info == 0 else None,
        "true_residual": res,
        "unknowns": int(A.shape[0]),
        "setup_s": t_setup,
        "solve_s": t_solve,
    }


def main(argv=None) -> dict:
    """Run the tables; print them and (rank 0) the JSON line.

    Every rank runs the same serial problems.
    """
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    say = print if MPI.COMM_WORLD.rank == 0 else (lambda *a, **k: None)
    n0, levels = (4, 2) if args.quick else (4, 3)
    gammas = (1.0, 1e2, 1e4)
    contrasts = (1.0, 1e4)
    table: dict = {}
    say(f"AL velocity block, P2-P0, {n0} x {n0} crossed squares refined {levels} times")
    for robust in (False, True):
        key = "robust" if robust else "standard"
        table[key] = {}
        for c in contrasts:
            table[key][f"{c:.0e}"] = {}
            for g in gammas:
                r = solve(n0, levels, g, c, robust)
                table[key][f"{c:.0e}"][f"{g:.0e}"] = r["iterations"]
                say(
                    f"  {key:8s} contrast {c:7.0e} gamma {g:7.0e}: CG {r['iterations']!s:>5} "
                    f"its (true residual {r['true_residual']:.1e}), {r['unknowns']} unknowns, "
                    f"set-up {r['setup_s']:.2f} s, solve {r['solve_s']:.2f} s"
                )
    # the same fine mesh from coarser and coarser coarsest meshes
    fine = n0 * 2**levels
    lv_table = {}
    for lv in range(1, levels + 2):
        if fine % 2**lv:
            continue
        r = solve(fine // 2**lv, lv, gammas[-1], contrasts[-1], True)
        lv_table[str(lv)] = r["iterations"]
        say(
            f"  robust, contrast 1e4, gamma 1e4, {lv} level(s) below {fine} x {fine}: "
            f"{r['iterations']} its"
        )
    rob = table["robust"]
    c1, cmax = rob[f"{contrasts[0]:.0e}"], rob[f"{contrasts[-1]:.0e}"]
    gmax = f"{gammas[-1]:.0e}"
    out = {
        "benchmark": "al_multigrid",
        "quick": bool(args.quick),
        "coarse_mesh": n0,
        "levels": levels,
        "iterations": table,
        "levels_table": lv_table,
        "gamma_growth_contrast_1": c1[gmax] / c1["1e+00"] if c1[gmax] and c1["1e+00"] else None,
        "contrast_growth": cmax[gmax] / c1[gmax] if cmax[gmax] and c1[gmax] else None,
    }
    say(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
