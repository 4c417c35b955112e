"""Linear constraints u = P u_r + g imposed by reduction (P^T A P).

One mechanism serves Dirichlet values, periodicity and the kinematic links of an RVE
(``u_right = u_left - u_2 + u_1`` with prescribed corners, DESIGN.md "Constraints and
homogenization"):

* every constrained ("slave") dof s obeys ``u_s = sum_m c_sm u_m + g_s``; a prescribed
  dof is a slave with no masters;
* masters that are themselves slaves are substituted when P is built (chains and
  corners are resolved, cycles are an error);
* the remaining ("free") dofs are the reduced unknowns u_r; a free dof keeps its
  owning rank, so P has an identity row for it.

Layout. The full dofs are numbered as DOLFINx numbers a (blocked) PETSc vector of a
list of spaces ``[V_0, V_1, ...]`` (``dolfinx.fem.petsc.create_vector(spaces)``): on each
rank the owned dofs of ``V_0`` then of ``V_1`` ...; a single space (also a mixed space)
is the one-block case. Rows of P follow that layout, columns are the reduced dofs with
their own contiguous parallel layout (each rank owns its free dofs).

Parallel construction. The constraint rows are gathered on all ranks (``allgather``)
before chain resolution. That is cheap for boundary-sized constraint sets (periodic
faces, Dirichlet walls, RVE boundaries) and is the documented limit: a constraint set
the size of the whole mesh would be replicated on every rank.

Priorities. Prescribed values (:meth:`LinearConstraint.add_dirichlet`, priority 1) win
over affine/periodic relations (priority 0) on the same dof; among equal priorities
the first added wins (lower rank first), so a corner dof that is a slave of two
periodic directions keeps one relation and reaches the master corner through the
other by chain resolution.
"""

from __future__ import annotations

from collections.abc import Sequence

from mpi4py import MPI
from petsc4py import PETSc

import dolfinx
import dolfinx.fem
import numpy as np
import numpy.typing as npt

__all__ = ["DofLayout", "LinearConstraint", "periodic_constraint"]


# ------------------------------------------------------------------ layout
class DofLayout:
    """Global numbering of the DOLFINx block layout of one or several spaces.

    Collective (the owned ranges are agreed over the spaces' communicator); its queries are
    local.
    """

    def __init__(self, spaces):
        """Number the owned dofs of ``spaces`` (one space or a list) consecutively.

        Collective.
        """
        if isinstance(spaces, dolfinx.fem.FunctionSpace):
            spaces = [spaces]
        spaces = list(spaces)
        if not spaces:
            raise ValueError("spaces must be a FunctionSpace or a non-empty list of them, got []")
        self.spaces = spaces
        self.comm = spaces[0].mesh.comm
        self.bs = [int(V.dofmap.index_map_bs) for V in spaces]
        self.maps = [V.dofmap.index_map for V in spaces]
        own = np.array([im.size_local * bs for im, bs in zip(self.maps, self.bs)], dtype=np.int64)
        self.block_offsets = np.concatenate([[0], np.cumsum(own)])  # local owned offsets
        self.n_owned = int(self.block_offsets[-1])
        self.rank_offset = int(self.comm.exscan(self.n_owned) or 0)
        self.n_global = int(self.comm.allreduce(self.n_owned))
        # per-rank data needed to number ghosts
        info = np.array(
            [self.rank_offset, *self.block_offsets[:-1], *[im.local_range[0] for im in self.maps]],
            dtype=np.int64,
        )
        allinfo = np.array(self.comm.allgather(info))
        nb = len(spaces)
        self._all_rank_offset = allinfo[:, 0]
        self._all_block_offset = allinfo[:, 1 : 1 + nb]
        self._all_range0 = allinfo[:, 1 + nb : 1 + 2 * nb]

    @property
    def num_blocks(self) -> int:
        """Number of spaces (blocks) in the layout.

        Not collective.
        """
        return len(self.spaces)

    def owned_range(self) -> tuple[int, int]:
        """Global [start, end) of the full dofs owned by this rank.

        Not collective.
        """
        return self.rank_offset, self.rank_offset + self.n_owned

    def global_indices(self, block: int, dofs: npt.ArrayLike) -> np.ndarray:
        """Global full indices of local (unrolled, owned or ghost) dofs of a block.

        Not collective.
        """
        if not 0 <= block < self.num_blocks:
            raise ValueError(f"block={block} out of range for {self.num_blocks} block(s)")
        d = np.asarray(dofs, dtype=np.int64).reshape(-1)
        im, bs = self.maps[block], self.bs[block]
        nloc = im.size_local
        node, comp = d // bs, d % bs
        out = np.empty(len(d), dtype=np.int64)
        own = node < nloc
        out[own] = self.rank_offset + self.block_offsets[block] + d[own]
        gh = ~own
        if np.any(gh):
            k = node[gh] - nloc
            if np.any(k >= im.num_ghosts):
                raise ValueError(f"dof index out of range for block {block}")
            gnode = np.asarray(im.ghosts, dtype=np.int64)[k]
            owner = np.asarray(im.owners, dtype=np.int64)[k]
            out[gh] = (
                self._all_rank_offset[owner]
                + self._all_block_offset[owner, block]
                + (gnode - self._all_range0[owner, block]) * bs
                + comp[gh]
            )
        return out

    def owned_local(self, block: int, dofs: npt.ArrayLike) -> np.ndarray:
        """Mask of the local (unrolled) dofs of a block that this rank owns.

        Not collective.
        """
        d = np.asarray(dofs, dtype=np.int64).reshape(-1)
        return d < self.maps[block].size_local * self.bs[block]

    def create_vector(self) -> PETSc.Vec:
        """A plain (unghosted) PETSc vector with this layout.

        Collective.
        """
        v = PETSc.Vec().createMPI((self.n_owned, self.n_global), comm=self.comm)
        v.set(0.0)
        return v


def scalar_components(V) -> list[tuple[np.ndarray, np.ndarray]]:
    """(coordinates (n, 3), local unrolled dofs of V) per scalar component of V.

    V may be blocked or mixed; every local (owned and ghost) node of the component is
    listed.
    """
    nsub = V.num_sub_spaces
    bs = int(V.dofmap.index_map_bs)
    if nsub > 0 and bs == 1:  # mixed space: recurse through collapsed sub-spaces
        out = []
        for i in range(nsub):
            Vi, mi = V.sub(i).collapse()
            mi = np.asarray(mi, dtype=np.int64).reshape(-1)
            for x, d in scalar_components(Vi):
                out.append((x, mi[d]))
        return out
    x = V.tabulate_dof_coordinates()
    nodes = np.arange(x.shape[0], dtype=np.int64)
    return [(x, nodes * bs + c) for c in range(bs)]


# -------------------------------------------------------------- constraint
class LinearConstraint:
    """u = P u_r + g on a :class:`DofLayout` (or the spaces that make one).

    Collective when built on spaces (it numbers their dofs); adding rows is local,
    :meth:`finalize` is collective.

    Add constraints with :meth:`add_dirichlet`, :meth:`add_affine`,
    :func:`periodic_constraint`; then :meth:`finalize` (called by the first use of
    ``P``/``g``/``reduce``) builds P and g.

    Attributes after finalize:
        P: PETSc AIJ matrix (full x reduced).
        g: PETSc vector (full layout).
    """

    def __init__(self, spaces_or_layout):
        """Empty constraint on a :class:`DofLayout`, or on spaces (then collective)."""
        self.layout = (
            spaces_or_layout
            if isinstance(spaces_or_layout, DofLayout)
            else DofLayout(spaces_or_layout)
        )
        self.comm = self.layout.comm
        self._rows: list[tuple] = []  # (slaves, offsets, masters, coeffs, g, priority)
        self._P = None
        self._g = None
        self._Ar = None
        self._Ar_src = None

    # ---------------------------------------------------------- adding rows
    def _invalidate(self):
        self._P = self._g = None
        self._Ar = self._Ar_src = None

    def add_affine(
        self,
        slaves: npt.ArrayLike,
        offsets: npt.ArrayLike,
        masters: npt.ArrayLike,
        coeffs: npt.ArrayLike,
        g: npt.ArrayLike | float = 0.0,
        priority: int = 0,
    ) -> None:
        """Constraints u_s = sum_m c_sm u_m + g_s in GLOBAL full indices (CSR).

        Not collective.

        Args:
            slaves: (n,) global indices of the constrained dofs (any rank may add any).
            offsets: (n+1,) CSR offsets into masters/coeffs.
            masters: global indices of the masters.
            coeffs: coefficients c_sm.
            g: (n,) or scalar inhomogeneity.
            priority: a higher priority replaces lower ones on the same slave.
        """
        s = np.asarray(slaves, dtype=np.int64).reshape(-1)
        o = np.asarray(offsets, dtype=np.int64).reshape(-1)
        m = np.asarray(masters, dtype=np.int64).reshape(-1)
        c = np.asarray(coeffs, dtype=np.float64).reshape(-1)
        gv = np.broadcast_to(np.asarray(g, dtype=np.float64), s.shape).copy()
        if len(o) != len(s) + 1 or o[0] != 0 or np.any(np.diff(o) < 0) or o[-1] != len(m):
            raise ValueError(
                f"offsets must be CSR offsets of length {len(s) + 1} ending at {len(m)}, got {o!r}"
            )
        if len(c) != len(m):
            raise ValueError(f"coeffs has length {len(c)}, masters {len(m)}: they must match")
        N = self.layout.n_global
        for name, a in (("slaves", s), ("masters", m)):
            if a.size and (a.min() < 0 or a.max() >= N):
                raise ValueError(
                    f"{name} contain indices outside [0, {N}): min {a.min()}, max {a.max()}"
                )
        self._rows.append((s, o, m, c, gv, int(priority)))
        self._invalidate()

    def add_dirichlet(self, block: int, dofs: npt.ArrayLike, values: npt.ArrayLike | float) -> None:
        """Prescribe local (unrolled) dofs of a block: u_s = value (priority 1).

        Not collective.
        """
        d = np.asarray(dofs, dtype=np.int64).reshape(-1)
        vals = np.broadcast_to(np.asarray(values, dtype=np.float64), d.shape)
        own = self.layout.owned_local(block, d)
        s = self.layout.global_indices(block, d[own])
        self.add_affine(s, np.zeros(len(s) + 1, dtype=np.int64), [], [], vals[own], priority=1)

    def add_dirichlet_function(
        self, block: int, dofs: npt.ArrayLike, fn: dolfinx.fem.Function
    ) -> None:
        """Prescribe dofs of a block to the values of a Function on that block's space.

        Not collective.
        """
        d = np.asarray(dofs, dtype=np.int64).reshape(-1)
        self.add_dirichlet(block, d, fn.x.array[d])

    # ---------------------------------------------------------------- build
    def finalize(self) -> None:
        """Resolve chains and priorities and build P and g (once; later calls return).

        Collective.
        """
        if self._P is not None:
            return
        lay = self.layout
        comm = self.comm
        local = self._rows
        if local:
            S = np.concatenate([r[0] for r in local])
            counts = np.concatenate([np.diff(r[1]) for r in local])
            M = np.concatenate([r[2] for r in local])
            C = np.concatenate([r[3] for r in local])
            G = np.concatenate([r[4] for r in local])
            PR = np.concatenate([np.full(len(r[0]), r[5]) for r in local])
        else:
            S = counts = M = PR = np.zeros(0, dtype=np.int64)
            C = G = np.zeros(0)
        gathered = comm.allgather((S, counts, M, C, G, PR))
        # global list in (rank, add order); choose one row per slave
        S = np.concatenate([x[0] for x in gathered]).astype(np.int64)
        counts = np.concatenate([x[1] for x in gathered]).astype(np.int64)
        M = np.concatenate([x[2] for x in gathered]).astype(np.int64)
        C = np.concatenate([x[3] for x in gathered]).astype(np.float64)
        G = np.concatenate([x[4] for x in gathered]).astype(np.float64)
        PR = np.concatenate([x[5] for x in gathered]).astype(np.int64)
        offs = np.concatenate([[0], np.cumsum(counts)])
        order = np.lexsort((np.arange(len(S)), -PR, S))  # by slave, priority desc, first
        first = np.ones(len(order), dtype=bool)
        first[1:] = S[order][1:] != S[order][:-1]
        keep = order[first]
        rows = {}
        for k in keep:
            rows[int(S[k])] = (M[offs[k] : offs[k + 1]], C[offs[k] : offs[k + 1]], float(G[k]))
        resolved = _resolve(rows)
        slaves = np.array(sorted(resolved), dtype=np.int64)

        # reduced numbering of the owned free dofs
        r0, r1 = lay.owned_range()
        is_slave = np.zeros(lay.n_owned, dtype=bool)
        own_sl = slaves[(slaves >= r0) & (slaves < r1)]
        is_slave[own_sl - r0] = True
        free_local = np.flatnonzero(~is_slave)
        n_free = len(free_local)
        roff = int(comm.exscan(n_free) or 0)
        n_red = int(comm.allreduce(n_free))
        red_of_owned = np.full(lay.n_owned, -1, dtype=np.int64)
        red_of_owned[free_local] = roff + np.arange(n_free)
        # reduced index of every master (all ranks know all masters)
        allm = [resolved[s][0] for s in slaves]
        umast = np.unique(np.concatenate(allm)) if allm else np.zeros(0, dtype=np.int64)
        rm = np.full(len(umast), -1, dtype=np.int64)
        mine = (umast >= r0) & (umast < r1)
        rm[mine] = red_of_owned[umast[mine] - r0]
        if len(umast):
            comm.Allreduce(MPI.IN_PLACE, rm, op=MPI.MAX)
        if np.any(rm < 0):  # pragma: no cover - _resolve guarantees free masters
            raise RuntimeError("internal error: a master of a constraint is not a free dof")

        # CSR rows of P for the owned full dofs
        indptr = np.zeros(lay.n_owned + 1, dtype=np.int64)
        cols_list, vals_list = [], []
        gloc = np.zeros(lay.n_owned)
        nnz = np.ones(lay.n_owned, dtype=np.int64)
        own_rows = {int(s) - r0: resolved[int(s)] for s in own_sl}
        for i, (m, c, gv) in own_rows.items():
            nnz[i] = len(m)
            gloc[i] = gv
        indptr[1:] = np.cumsum(nnz)
        cols = np.empty(indptr[-1], dtype=np.int64)
        vals = np.empty(indptr[-1])
        cols[indptr[free_local]] = red_of_owned[free_local]
        vals[indptr[free_local]] = 1.0
        for i, (m, c, gv) in own_rows.items():
            a, b = indptr[i], indptr[i + 1]
            cols[a:b] = rm[np.searchsorted(umast, m)]
            vals[a:b] = c
        del cols_list, vals_list
        P = PETSc.Mat().createAIJ(
            size=((lay.n_owned, lay.n_global), (n_free, n_red)),
            csr=(indptr.astype(PETSc.IntType), cols.astype(PETSc.IntType), vals),
            comm=comm,
        )
        P.assemble()
        g = lay.create_vector()
        g.array[:] = gloc
        self._P, self._g = P, g
        self._free_local = free_local
        self._n_free, self._n_red, self._roff = n_free, n_red, roff
        self._slaves = slaves
        self._resolved = resolved

    # ------------------------------------------------------------ accessors
    @property
    def P(self) -> PETSc.Mat:
        """Prolongation matrix (full x reduced); collective on first use (finalize)."""
        self.finalize()
        return self._P

    @property
    def g(self) -> PETSc.Vec:
        """Inhomogeneous part (full layout); collective on first use (finalize)."""
        self.finalize()
        return self._g

    @property
    def num_reduced(self) -> int:
        """Global number of reduced (free) dofs; collective on first use (finalize)."""
        self.finalize()
        return self._n_red

    @property
    def slaves(self) -> np.ndarray:
        """Global indices of all constrained dofs (sorted; same on all ranks).

        Collective on first use (finalize), then local.
        """
        self.finalize()
        return self._slaves

    def create_reduced_vector(self) -> PETSc.Vec:
        """New vector in the reduced layout. Collective."""
        self.finalize()
        return self._P.createVecRight()

    def reduced_is(self, block: int) -> PETSc.IS:
        """IS of the reduced dofs that are free dofs of one block (for fieldsplit).

        Collective.
        """
        self.finalize()
        lay = self.layout
        fl = self._free_local
        sel = (fl >= lay.block_offsets[block]) & (fl < lay.block_offsets[block + 1])
        idx = self._roff + np.flatnonzero(sel)
        return PETSc.IS().createGeneral(idx.astype(PETSc.IntType), comm=self.comm)

    def reduced_block_sizes(self) -> list[int]:
        """Per block, how many of this rank's reduced entries belong to it.

        The reduced entries of a rank are ordered by block, so block ``b`` is the slice
        ``sum(sizes[:b]) : sum(sizes[:b + 1])`` of a reduced vector's local array.
        Collective on first use (finalize), then local.
        """
        self.finalize()
        offs = self.layout.block_offsets
        return np.diff(np.searchsorted(self._free_local, offs)).astype(int).tolist()

    def restrict(self, x: PETSc.Vec, out: PETSc.Vec | None = None) -> PETSc.Vec:
        """Injection full -> reduced (the free entries of x; owned data only).

        Collective.
        """
        self.finalize()
        out = self.create_reduced_vector() if out is None else out
        out.array[:] = _owned(x, self.layout.n_owned)[self._free_local]
        return out

    # ------------------------------------------------------------- solving
    def reduce_matrix(self, A: PETSc.Mat, reuse: bool = True) -> PETSc.Mat:
        """A_r = P^T A P (MatPtAP).

        Collective.

        The symbolic product is reused when ``reuse`` and the same A object with an
        unchanged pattern is passed again.
        """
        self.finalize()
        if reuse and self._Ar is not None and self._Ar_src is A:
            A.PtAP(self._P, result=self._Ar)
            return self._Ar
        Ar = A.PtAP(self._P)
        if reuse:
            self._Ar, self._Ar_src = Ar, A
        return Ar

    def reduce_vector(self, A: PETSc.Mat, b: PETSc.Vec, out: PETSc.Vec | None = None) -> PETSc.Vec:
        """b_r = P^T (b - A g); b is a (possibly ghosted) full vector, ghosts ignored.

        Collective.
        """
        self.finalize()
        t = A.createVecLeft()
        A.mult(self._g, t)
        t.array[:] = _owned(b, self.layout.n_owned) - t.array
        out = self.create_reduced_vector() if out is None else out
        self._P.multTranspose(t, out)
        t.destroy()
        return out

    def reduce(self, A: PETSc.Mat, b: PETSc.Vec, reuse: bool = True) -> tuple[PETSc.Mat, PETSc.Vec]:
        """(P^T A P, P^T (b - A g)).

        Collective.
        """
        return self.reduce_matrix(A, reuse=reuse), self.reduce_vector(A, b)

    def expand(self, u_r: PETSc.Vec, out: PETSc.Vec | None = None) -> PETSc.Vec:
        """U = P u_r + g (a plain full vector, or ``out``'s owned part if given).

        Collective.
        """
        self.finalize()
        t = self.layout.create_vector()
        self._P.multAdd(u_r, self._g, t)
        if out is None:
            return t
        out.array[: self.layout.n_owned] = t.array
        t.destroy()
        if _is_ghosted(out):
            out.ghostUpdate(addv=PETSc.InsertMode.INSERT, mode=PETSc.ScatterMode.FORWARD)
        return out

    def expand_to_functions(self, u_r: PETSc.Vec, functions) -> None:
        """Expand and write into Functions (one per block), ghosts updated.

        Collective.
        """
        t = self.expand(u_r)
        lay = self.layout
        fs = [functions] if isinstance(functions, dolfinx.fem.Function) else list(functions)
        for i, f in enumerate(fs):
            a, b = lay.block_offsets[i], lay.block_offsets[i + 1]
            f.x.array[: b - a] = t.array[a:b]
            f.x.scatter_forward()
        t.destroy()


def _is_ghosted(v: PETSc.Vec) -> bool:
    with v.localForm() as vl:
        return vl.getLocalSize() > v.getLocalSize()


def _owned(v: PETSc.Vec, n: int) -> np.ndarray:
    """The n owned entries of a plain or ghosted vector (the owned part comes first)."""
    a = v.getArray(readonly=True)
    if len(a) < n:  # pragma: no cover
        raise ValueError(f"vector has {len(a)} local entries, the layout owns {n}")
    return a[:n]


def _resolve(rows: dict) -> dict:
    """Substitute slave masters until every master is free; merge duplicate masters."""
    out: dict = {}
    state: dict = {}

    def visit(s):
        st = state.get(s)
        if st == 2:
            return out[s]
        if st == 1:
            raise ValueError(f"cyclic constraint through global dof {s}")
        state[s] = 1
        m, c, g = rows[s]
        mm, cc = [], []
        for mi, ci in zip(m.tolist(), c.tolist()):
            if mi in rows:
                m2, c2, g2 = visit(mi)
                mm.append(m2)
                cc.append(ci * c2)
                g += ci * g2
            else:
                mm.append(np.array([mi], dtype=np.int64))
                cc.append(np.array([ci]))
        if mm:
            mcat, ccat = np.concatenate(mm), np.concatenate(cc)
            um, inv = np.unique(mcat, return_inverse=True)
            csum = np.zeros(len(um))
            np.add.at(csum, inv, ccat)
            nz = csum != 0.0
            res = (um[nz], csum[nz], g)
        else:
            res = (np.zeros(0, dtype=np.int64), np.zeros(0), g)
        out[s] = res
        state[s] = 2
        return res

    # fast path: rows whose masters are all free
    for s, (m, c, g) in rows.items():
        if s not in state and not any(int(mi) in rows for mi in m):
            if len(m) == 0:
                out[s] = (m, c, g)
                state[s] = 2
    import sys

    old = sys.getrecursionlimit()
    sys.setrecursionlimit(max(old, 10 * len(rows) + 1000))
    try:
        for s in rows:
            visit(s)
    finally:
        sys.setrecursionlimit(old)
    return out


# ----------------------------------------------------------- periodicity
def periodic_constraint(
    constraint: LinearConstraint,
    axis: int = 0,
    bounds: tuple[float, float] | None = None,
    blocks: Sequence[int] | None = None,
    tol: float = 1e-8,
) -> int:
    """Add periodicity along ``axis`` for every scalar component of the given blocks.

    Collective.

    Dofs at x_axis = hi are slaves of their images at x_axis = lo (same component).

    Masters are found by matching the other coordinates globally (the owned master
    candidates of all ranks are gathered: a boundary-sized set). Corner dofs are
    included; combined with Dirichlet values or another periodic direction they are
    resolved by :meth:`LinearConstraint.finalize`.

    Returns:
        The number of slave dofs added on this rank.
    """
    lay = constraint.layout
    comm = lay.comm
    msh = lay.spaces[0].mesh
    gdim = msh.geometry.dim
    if not (isinstance(axis, (int, np.integer)) and 0 <= axis < gdim):
        raise ValueError(f"axis={axis!r} must be an int in [0, {gdim})")
    if bounds is None:
        x = msh.geometry.x[:, axis]
        lo = comm.allreduce(float(x.min()) if len(x) else np.inf, op=MPI.MIN)
        hi = comm.allreduce(float(x.max()) if len(x) else -np.inf, op=MPI.MAX)
    else:
        lo, hi = map(float, bounds)
    if not hi > lo:
        raise ValueError(f"bounds=({lo}, {hi}) must satisfy lo < hi")
    scale = max(1.0, hi - lo)
    atol = tol * scale
    blocks = range(lay.num_blocks) if blocks is None else blocks
    other = [k for k in range(gdim) if k != axis]
    nadded = 0
    from scipy.spatial import cKDTree

    for b in blocks:
        V = lay.spaces[b]
        nown = lay.maps[b].size_local * lay.bs[b]
        for x, dofs in scalar_components(V):
            xd = x[:, :gdim]
            own = dofs < nown
            on_lo = own & (np.abs(xd[:, axis] - lo) < atol)
            on_hi = own & (np.abs(xd[:, axis] - hi) < atol)
            mk = xd[on_lo][:, other]
            mg = lay.global_indices(b, dofs[on_lo])
            allk = comm.allgather(mk)
            allg = comm.allgather(mg)
            mk = np.concatenate(allk) if allk else np.zeros((0, len(other)))
            mg = np.concatenate(allg).astype(np.int64)
            sk = xd[on_hi][:, other]
            sg = lay.global_indices(b, dofs[on_hi])
            if len(sg) == 0:
                continue
            if len(mg) == 0:
                raise ValueError(
                    f"periodic axis={axis}: no dofs on the face x={lo}; is the mesh [lo, hi]?"
                )
            if len(other) == 0:
                dist = np.zeros(len(sg))
                idx = np.zeros(len(sg), dtype=np.int64)
            else:
                dist, idx = cKDTree(mk).query(sk)
            if np.any(dist > atol):
                bad = sk[np.argmax(dist)]
                raise ValueError(
                    f"periodic axis={axis}: dof at {bad} on x={hi} has no image on x={lo} "
                    f"(distance {dist.max():.3g} > tol); the mesh is not periodic along this axis"
                )
            n = len(sg)
            constraint.add_affine(sg, np.arange(n + 1), mg[idx], np.ones(n), 0.0, priority=0)
            nadded += n
    return nadded
