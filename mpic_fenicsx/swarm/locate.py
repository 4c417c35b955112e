"""Incremental point location and MPI migration of particles.

Location is tried in order of cost: the particle's current cell, then the cells across
the facets it crossed, then the cells sharing a vertex with it, then a bounding-box
search of the rank's local cells, and only for the rest a collective global search
(:meth:`Locator.locate_global`: the ranks whose padded box holds a point test their
owned cells and reply with the cell and reference coordinates). Every one of these
applies the same test, :data:`INSIDE_TOL` in reference coordinates, so a point is
either in some cell or outside the domain, never lost between. Particles found in
ghost cells travel to the owning rank by neighbourhood communication; only particles
found by the global search use a general all-to-all.
"""

from __future__ import annotations

from dataclasses import dataclass

from mpi4py import MPI

import basix
import dolfinx
import numpy as np
import numpy.typing as npt

from mpic_fenicsx.parallel import agree
from mpic_fenicsx.swarm.geometry import CellGeometry, inside_reference_cell

__all__ = [
    "BOX_PAD",
    "INSIDE_TOL",
    "GlobalHits",
    "Locator",
    "expand_csr",
    "pack_rows",
    "unpack_rows",
]

#: Tolerance on reference coordinates for a point to count as inside a cell. This is
#: the one rule of the package: a point is *in the domain* if and only if some cell
#: contains it to this tolerance; otherwise it is *outside*. Every search (the walk,
#: the local tree, the global search) applies exactly this test.
INSIDE_TOL = 1e-10
#: Padding of bounding boxes (cell boxes, trees, rank boxes), relative to the largest
#: cell size h. It only selects candidates for the test above, so it must exceed the
#: physical width of the reference tolerance (about INSIDE_TOL * h): it is 100 times
#: that. (For curved cells the boxes are padded by a fraction of the cell size too.)
BOX_PAD = 1e-8


def expand_csr(
    offsets: npt.NDArray, data: npt.NDArray, rows: npt.NDArray
) -> tuple[npt.NDArray[np.int64], npt.NDArray]:
    """All (i, data[j]) pairs for j in the CSR row rows[i], vectorised.

    Not collective.

    Returns:
        (position in rows, entry) arrays, grouped by position in rows.
    """
    starts = offsets[rows]
    counts = offsets[rows + 1] - starts
    pos = np.repeat(np.arange(len(rows), dtype=np.int64), counts)
    first = np.cumsum(counts) - counts
    idx = (
        np.arange(int(counts.sum()), dtype=np.int64)
        - np.repeat(first, counts)
        + np.repeat(starts, counts)
    )
    return pos, data[idx]


def pack_rows(arrays: list[np.ndarray]) -> np.ndarray:
    """Pack per-particle arrays (same leading length) into one (n, nbytes) uint8 array.

    Not collective.
    """
    n = len(arrays[0])
    cols = []
    for a in arrays:
        a = np.ascontiguousarray(a)
        width = a.dtype.itemsize * int(np.prod(a.shape[1:], dtype=np.int64))
        cols.append(a.reshape(n, -1).view(np.uint8) if n else np.zeros((0, width), np.uint8))
    return np.concatenate(cols, axis=1)


def unpack_rows(buf: np.ndarray, templates: list[np.ndarray]) -> list[np.ndarray]:
    """Inverse of :func:`pack_rows`, given arrays with the wanted dtypes/row shapes.

    Not collective.
    """
    n = len(buf)
    out, col = [], 0
    for t in templates:
        rowshape = t.shape[1:]
        nb = t.dtype.itemsize * int(np.prod(rowshape, dtype=np.int64))
        chunk = np.ascontiguousarray(buf[:, col : col + nb])
        out.append(chunk.view(t.dtype).reshape((n, *rowshape)))
        col += nb
    return out


_SIMPLICES = (basix.CellType.interval, basix.CellType.triangle, basix.CellType.tetrahedron)


def _inside(
    cell_type: basix.CellType, X: npt.NDArray[np.float64], tol: float = INSIDE_TOL
) -> npt.NDArray[np.bool_]:
    """:func:`inside_reference_cell`, column by column (faster for few columns); local."""
    n, tdim = X.shape
    if tdim == 0 or n == 0:
        return inside_reference_cell(cell_type, X, tol)
    c = X[:, 0]
    ok = c >= -tol
    if cell_type in _SIMPLICES:
        s = c.copy()
        for j in range(1, tdim):
            c = X[:, j]
            ok &= c >= -tol
            s += c
        ok &= s <= 1.0 + tol
        return ok
    ok &= c <= 1.0 + tol
    for j in range(1, tdim):
        c = X[:, j]
        ok &= (c >= -tol) & (c <= 1.0 + tol)
    return ok


#: Neighbourhood communicators by (world ranks of the communicator, the whole graph).
#: An MPI library has a few thousand communicator context ids; a program (or a test
#: suite) that builds many swarms, e.g. one RVE swarm on COMM_SELF per macro particle,
#: would use one per swarm and run out. Swarms over the same processes with the same
#: neighbour graph share one instead (they use it one collective operation at a time).
_NEIGHBOURHOODS: dict[tuple, MPI.Comm] = {}


def _neighbourhood_comm(comm: MPI.Comm, nbrs: np.ndarray) -> MPI.Comm:
    """A distributed-graph communicator over ``nbrs`` (in and out), shared (collective).

    The key is the same on every rank of ``comm`` (its processes and every rank's
    neighbours), and every rank's cache sees the same sequence of creations over those
    processes, so all ranks find the same communicator, or all create it together.
    """
    group, world = comm.Get_group(), MPI.COMM_WORLD.Get_group()
    try:
        ranks = tuple(
            int(r) for r in MPI.Group.Translate_ranks(group, list(range(comm.size)), world)
        )
    finally:
        group.Free()
        world.Free()
    mine = tuple(int(r) for r in nbrs)
    graph = tuple(comm.allgather(mine)) if comm.size > 1 else (mine,)
    key = (ranks, graph)
    hit = _NEIGHBOURHOODS.get(key)
    if hit is None:
        hit = comm.Create_dist_graph_adjacent(list(nbrs), list(nbrs), reorder=False)
        _NEIGHBOURHOODS[key] = hit
    return hit


@dataclass
class GlobalHits:
    """Result of :meth:`Locator.locate_global` for the calling rank's points.

    Plain data: reading it never communicates.

    Attributes:
        owner: Rank whose owned cell contains each point (lowest such rank), -1 if none.
        gcell: Global index of that cell (-1 if none).
        X: Reference coordinates in that cell.
        values: Per-point values computed by the owner (None if not asked for).
    """

    owner: npt.NDArray[np.int32]
    gcell: npt.NDArray[np.int64]
    X: npt.NDArray[np.float64]
    values: np.ndarray | None = None


@dataclass
class Found:
    """Result of a location attempt: local cell (-1 if not found) and reference coords."""

    cells: npt.NDArray[np.int32]
    X: npt.NDArray[np.float64]


class Locator:
    """Point location and migration for one mesh.

    Construction is collective (it creates the neighbourhood communicator of the ranks
    that share ghost cells); each method says whether it is.

    Args:
        mesh: The DOLFINx mesh (any cell type, any geometry degree).
    """

    def __init__(self, mesh: dolfinx.mesh.Mesh):
        """A locator for ``mesh`` (collective: builds the neighbour graph)."""
        self.mesh = mesh
        self.comm: MPI.Intracomm = mesh.comm
        self.rank = self.comm.rank
        self.geom = CellGeometry(mesh)
        tdim = mesh.topology.dim
        imap = mesh.topology.index_map(tdim)
        self.num_owned = imap.size_local
        self.num_local = imap.size_local + imap.num_ghosts
        self.cell_range = imap.local_range
        self.ghost_owners = np.asarray(imap.owners, dtype=np.int32)
        self.ghost_global = np.asarray(imap.ghosts, dtype=np.int64)
        self.num_cells_global = imap.size_global
        self._nbr_csr: tuple[npt.NDArray[np.int64], npt.NDArray[np.int32]] | None = None
        self._build_facet_neighbours()
        self._build_graph_comm()
        self._trees: dict[str, object] = {}

    # ------------------------------------------------------------------ set-up
    @property
    def nbr_offsets(self) -> npt.NDArray[np.int64]:
        """CSR offsets of :attr:`nbr`, shape (num_local + 1,); built on first use (local).

        Not collective.
        """
        if self._nbr_csr is None:
            self._build_neighbours()
        return self._nbr_csr[0]

    @property
    def nbr(self) -> npt.NDArray[np.int32]:
        """Local cells sharing a vertex with each local cell, itself first, then ascending.

        Not collective.

        Built on first use, from the local cell-vertex connectivity only (no
        communication), so any rank may trigger it alone.
        """
        if self._nbr_csr is None:
            self._build_neighbours()
        return self._nbr_csr[1]

    def _build_neighbours(self) -> None:
        """CSR of the local cells that share a vertex with each local cell (itself first).

        The cell-cell graph is the sparsity of ``C C^T`` for the cell-vertex incidence
        matrix ``C`` (one sparse product, rows sorted); each row is then rotated so that
        the cell itself comes first, the others ascending. Local; no communication.
        """
        import scipy.sparse

        top = self.mesh.topology
        tdim = top.dim
        top.create_connectivity(tdim, 0)
        c2v = top.connectivity(tdim, 0)
        nc = self.num_local
        cv_off = np.asarray(c2v.offsets, dtype=np.int64)[: nc + 1]
        cv = np.asarray(c2v.array)[: int(cv_off[-1])]
        nv = int(cv.max()) + 1 if len(cv) else 0
        C = scipy.sparse.csr_matrix((np.ones(len(cv), np.int32), cv, cv_off), shape=(nc, nv))
        A = (C @ C.T).tocsr()
        A.sort_indices()
        off = A.indptr.astype(np.int64)
        col = A.indices.astype(np.int64)
        row = np.repeat(np.arange(nc, dtype=np.int64), np.diff(off))
        # Entries left of the diagonal shift right by one; the diagonal moves to the front.
        newpos = np.arange(len(col), dtype=np.int64)
        newpos[col < row] += 1
        diag = col == row
        newpos[diag] = off[:-1][row[diag]]
        nbr = np.empty(len(col), dtype=np.int32)
        nbr[newpos] = col
        self._nbr_csr = (off, nbr)

    def _build_facet_neighbours(self) -> None:
        """Cell across each local facet (-1 on the boundary or off-rank), and facet planes.

        The planes a_f . X <= b_f of the reference cell let a walk pick the facet through
        which a point left its cell: the one it violates most.
        """
        top = self.mesh.topology
        tdim = top.dim
        top.create_connectivity(tdim, tdim - 1)
        top.create_connectivity(tdim - 1, tdim)
        c2f = top.connectivity(tdim, tdim - 1)
        f2c = top.connectivity(tdim - 1, tdim)
        nc = self.num_local
        nf = len(basix.topology(self.geom.basix_cell)[tdim - 1])
        c2f_arr = np.asarray(c2f.array).reshape(nc, nf)
        f_off, f_cells = np.asarray(f2c.offsets), np.asarray(f2c.array)
        f = c2f_arr.reshape(-1)
        first = f_cells[f_off[f]]
        last = f_cells[f_off[f + 1] - 1]
        me = np.repeat(np.arange(nc), nf)
        other = np.where(first == me, last, first)
        self.facet_nbr = np.where(other == me, -1, other).astype(np.int32).reshape(nc, nf)
        cell = self.geom.basix_cell
        normals = np.asarray(basix.cell.facet_outward_normals(cell))
        verts = np.asarray(basix.geometry(cell))
        facet_v0 = np.array([fv[0] for fv in basix.topology(cell)[tdim - 1]])
        self.facet_a = normals
        self.facet_b = np.einsum("fi,fi->f", normals, verts[facet_v0])

    def _build_graph_comm(self) -> None:
        """Neighbourhood communicator between ranks that share ghost cells."""
        size = self.comm.size
        dest = np.unique(self.ghost_owners)
        flags = np.zeros(size, dtype=np.int32)
        flags[dest] = 1
        incoming = np.asarray(self.comm.alltoall(list(flags)), dtype=np.int32)
        nbrs = np.union1d(dest, np.nonzero(incoming)[0]).astype(np.int32)
        self.nbr_ranks = nbrs
        self.graph = _neighbourhood_comm(self.comm, nbrs)

    @property
    def box_padding(self) -> float:
        """Physical padding of every bounding box used to select candidate cells.

        Not collective.
        """
        return max(float(self.geom.bbox_padding), BOX_PAD * self.geom.h)

    def _tree(self, kind: str):
        if kind not in self._trees:
            tdim = self.mesh.topology.dim
            n = self.num_local if kind == "local" else self.num_owned
            cells = np.arange(n, dtype=np.int32)
            self._trees[kind] = dolfinx.geometry.bb_tree(
                self.mesh, tdim, entities=cells, padding=self.box_padding
            )
        return self._trees[kind]

    def geometry_changed(self) -> None:
        """Refresh cached geometry after the mesh nodes moved.

        Not collective (every rank whose mesh moved must call it before the next
        collective operation).
        """
        self.geom.update()
        self._trees.clear()

    # ---------------------------------------------------------------- location
    def test_pairs(
        self,
        x: npt.NDArray[np.float64],
        cells: npt.NDArray[np.int32],
        tol: float = INSIDE_TOL,
        prefilter: bool = True,
    ) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.float64]]:
        """Whether each point x[i] lies in cells[i], and its reference coordinates.

        Not collective.

        With prefilter (default) a bounding-box test skips the pull-back of pairs that
        cannot match (cheaper when most pairs fail); without it, affine cells are
        pulled back directly (cheaper when most pairs match, as for a guess cell).
        """
        X = np.zeros((len(cells), self.geom.tdim))
        ok = np.zeros(len(cells), dtype=bool)
        if len(cells) == 0:
            return ok, X
        if self.geom.affine and not prefilter:
            X = self.geom.pull_back(cells, x)
            return inside_reference_cell(self.geom.basix_cell, X, tol), X
        bb = self.geom.bbox[cells]
        pad = BOX_PAD * self.geom.h
        cand = np.all((x >= bb[:, 0] - pad) & (x <= bb[:, 1] + pad), axis=1)
        idx = np.nonzero(cand)[0]
        if len(idx):
            Xi = self.geom.pull_back(cells[idx], x[idx])
            X[idx] = Xi
            ok[idx] = inside_reference_cell(self.geom.basix_cell, Xi, tol)
        return ok, X

    def _first_hit(self, x, pos, cand, n, tol=INSIDE_TOL) -> Found:
        """For candidate pairs (pos -> cell), the first cell that contains each point."""
        cells = np.full(n, -1, dtype=np.int32)
        X = np.zeros((n, self.geom.tdim))
        if len(pos) == 0:
            return Found(cells, X)
        ok, Xp = self.test_pairs(x[pos], cand.astype(np.int32), tol)
        hit = np.nonzero(ok)[0]
        first_pos, first = np.unique(pos[hit], return_index=True)
        cells[first_pos] = cand[hit[first]]
        X[first_pos] = Xp[hit[first]]
        return Found(cells, X)

    def walk(self, x: npt.NDArray[np.float64], guess: npt.NDArray[np.int32]) -> Found:
        """Locate points among local cells, starting from a guess cell per point.

        Not collective (owned and ghost cells of this rank only).

        Tries the guess cell, then its vertex neighbours, then a bounding-box search of
        all local (owned and ghost) cells. Points with guess -1 go straight to the search.

        Returns:
            Local cell (owned or ghost; -1 if not on this rank) and reference coordinates.
        """
        n = len(x)
        guess = np.asarray(guess, dtype=np.int32)
        if n and self.geom.affine and self.geom.basix_cell in _SIMPLICES and int(guess.min()) >= 0:
            # The usual case on simplices: pull-back, inside test and facet walk per
            # point in one compiled loop (the same rule as below).
            from mpic_fenicsx.swarm.kernels import affine_walk

            cells, X = affine_walk(
                x,
                guess,
                self.geom.K,
                self.geom.x0,
                self.facet_a,
                self.facet_b,
                self.facet_nbr,
                INSIDE_TOL,
            )
            res = Found(cells, X)
            rest = np.nonzero(cells < 0)[0]
            res.X[rest] = 0.0
            return self._fallbacks(x, guess, rest, res)
        if n and int(guess.min()) >= 0:
            # The usual case (every point has a guess): no gathers of the guesses.
            X = self.geom.pull_back(guess, x)
            ok = _inside(self.geom.basix_cell, X)
            res = Found(np.where(ok, guess, np.int32(-1)).astype(np.int32, copy=False), X)
            has = rest = np.nonzero(~ok)[0]
            Xrest = X[rest]
            res.X[rest] = 0.0
        else:
            res = Found(np.full(n, -1, dtype=np.int32), np.zeros((n, self.geom.tdim)))
            has = np.nonzero(guess >= 0)[0]
            X = self.geom.pull_back(guess[has], x[has])
            ok = _inside(self.geom.basix_cell, X)
            res.cells[has[ok]] = guess[has[ok]]
            res.X[has[ok]] = X[ok]
            rest, Xrest = has[~ok], X[~ok]
        if len(has) and len(rest):
            rest = self._facet_walk(x, guess[rest], Xrest, rest, res)
        else:
            rest = rest[:0]
        return self._fallbacks(x, guess, rest, res)

    def _fallbacks(self, x, guess, rest, res: Found) -> Found:
        """After the walk, search the points ``rest`` the walk gave up on.

        First the vertex neighbours of the guess, then a tree search for any point still
        not found.
        """
        if len(rest):
            pos, cand = expand_csr(self.nbr_offsets, self.nbr, guess[rest].astype(np.int64))
            f = self._first_hit(x[rest], pos, cand, len(rest))
            res.cells[rest] = f.cells
            res.X[rest] = f.X
        todo = np.nonzero(res.cells < 0)[0]
        if len(todo):
            f = self.search(x[todo], "local")
            res.cells[todo] = f.cells
            res.X[todo] = f.X
        return res

    def _facet_walk(self, x, cur, X, idx, res: Found, max_hops: int = 8) -> np.ndarray:
        """Step from cell to cell across the facet each point violates most.

        Fills ``res`` for the points found; returns the indices (into x) of the points
        the walk could not place (it reached the boundary, left the rank, or cycled).
        """
        stuck = []
        for _ in range(max_hops):
            if len(idx) == 0:
                break
            # a_f . X - b_f, column by column: a BLAS product with an inner dimension
            # of 2 or 3 is many times slower (and contends for threads).
            viol = X[:, 0:1] * self.facet_a[:, 0] - self.facet_b
            for j in range(1, X.shape[1]):
                viol += X[:, j : j + 1] * self.facet_a[:, j]
            nxt = self.facet_nbr[cur, np.argmax(viol, axis=1)]
            go = nxt >= 0
            stuck.append(idx[~go])
            idx, cur = idx[go], nxt[go]
            X = self.geom.pull_back(cur, x[idx])
            ok = _inside(self.geom.basix_cell, X)
            res.cells[idx[ok]] = cur[ok]
            res.X[idx[ok]] = X[ok]
            idx, cur, X = idx[~ok], cur[~ok], X[~ok]
        return np.sort(np.concatenate([*stuck, idx]))

    def search(
        self, x: npt.NDArray[np.float64], kind: str = "local", tol: float = INSIDE_TOL
    ) -> Found:
        """Bounding-box tree search among this rank's local ('local') or owned cells.

        Not collective.
        """
        n = len(x)
        if n == 0:
            return Found(np.zeros(0, np.int32), np.zeros((0, self.geom.tdim)))
        coll = dolfinx.geometry.compute_collisions_points(self._tree(kind), self._pad3(x))
        off = np.asarray(coll.offsets, dtype=np.int64)
        pos, cand = expand_csr(off, np.asarray(coll.array), np.arange(n))
        return self._first_hit(x, pos, cand, n, tol)

    def _pad3(self, x: np.ndarray) -> np.ndarray:
        out = np.zeros((len(x), 3))
        out[:, : x.shape[1]] = x
        return out

    def rank_boxes(self) -> npt.NDArray[np.float64]:
        """Padded bounding box of the owned cells of every rank, shape (size, 2, gdim).

        Collective (one small allgather). A rank without cells has an empty box
        (lower corner +inf, upper corner -inf).
        """
        if "own_box" not in self._trees:
            gd = self.geom.gdim
            if self.num_owned:
                bb = self.geom.bbox[: self.num_owned]
                pad = self.box_padding
                box = np.stack([bb[:, 0].min(axis=0) - pad, bb[:, 1].max(axis=0) + pad])
            else:
                box = np.stack([np.full(gd, np.inf), np.full(gd, -np.inf)])
            self._trees["own_box"] = np.ascontiguousarray(box, dtype=np.float64)
        box = self._trees["own_box"]
        out = np.empty((self.comm.size, *box.shape), dtype=np.float64)
        self.comm.Allgather(box, out)
        return out

    def locate_global(
        self,
        x: npt.NDArray[np.float64],
        evaluate=None,
        value_template: np.ndarray | None = None,
        what: str = "global point location",
    ) -> GlobalHits:
        """Find, on any rank, the owned cell that contains each point (collective).

        Collective.

        Meant for the few points no local cell (owned or ghost) contains: each point
        is sent to the other ranks whose padded box (:meth:`rank_boxes`) contains it;
        those test their owned cells with the same rule as every other search
        (:data:`INSIDE_TOL` in reference coordinates) and reply with the cell and
        reference coordinates; the lowest rank that contains a point owns it. A point
        no rank contains is outside the domain. On one rank nothing is sent: the local
        search the caller already did was complete.

        Args:
            x: This rank's points, shape (n, gdim).
            evaluate: Optional ``f(cells, X) -> (m, *shape)`` run by the owner on its
                local cells and reference coordinates; the values come back with the
                hits (e.g. a velocity).
            value_template: An empty array with the dtype and row shape of
                ``evaluate``'s values (required with ``evaluate``).
            what: Name of the operation, for the message of an agreed error.

        Returns:
            :class:`GlobalHits` for this rank's points.

        Raises:
            Exception: any error of a rank's local search or of ``evaluate``, on every
                rank (:func:`mpic_fenicsx.parallel.agree`).
        """
        n = len(x)
        tdim, size = self.geom.tdim, self.comm.size
        hits = GlobalHits(
            np.full(n, -1, np.int32),
            np.full(n, -1, np.int64),
            np.zeros((n, tdim)),
            None
            if evaluate is None
            else np.zeros((n, *value_template.shape[1:]), value_template.dtype),
        )
        if size == 1:
            return hits
        boxes = self.rank_boxes()
        err = None
        try:
            if n:
                inbox = np.all(
                    (x[:, None, :] >= boxes[None, :, 0, :])
                    & (x[:, None, :] <= boxes[None, :, 1, :]),
                    axis=2,
                )
                inbox[:, self.rank] = False  # the caller's own cells were searched already
            else:
                inbox = np.zeros((0, size), dtype=bool)
            pi, ri = np.nonzero(inbox)
            rows = pack_rows([x[pi], pi.astype(np.int64), np.full(len(pi), self.rank, np.int32)])
        except Exception as e:
            err, rows, ri = e, np.zeros((0, 0), np.uint8), np.zeros(0, np.int64)
        agree(self.comm, err, what)
        recv = self.exchange_global(rows, ri.astype(np.int32))
        try:
            rx, ridx, rsrc = unpack_rows(
                recv, [x[:0], np.zeros(0, np.int64), np.zeros(0, np.int32)]
            )
            f = self.search(rx, "owned")
            ok = np.nonzero(f.cells >= 0)[0]
            cols = [
                ridx[ok],
                np.full(len(ok), self.rank, np.int32),
                self.to_global_cell(f.cells[ok]),
                f.X[ok],
            ]
            if evaluate is not None:
                vals = np.asarray(evaluate(f.cells[ok], f.X[ok]), dtype=value_template.dtype)
                cols.append(vals.reshape((len(ok), *value_template.shape[1:])))
            reply, rdest = pack_rows(cols), rsrc[ok]
        except Exception as e:
            err, reply, rdest = e, np.zeros((0, 0), np.uint8), np.zeros(0, np.int32)
        agree(self.comm, err, what)
        back = self.exchange_global(reply, rdest)
        tmpl = [
            np.zeros(0, np.int64),
            np.zeros(0, np.int32),
            np.zeros(0, np.int64),
            np.zeros((0, tdim)),
        ]
        if evaluate is not None:
            tmpl.append(value_template[:0])
        b = unpack_rows(back, tmpl)
        if len(b[0]):
            order = np.lexsort((b[1], b[0]))  # by point, then by rank: first = lowest rank
            pts, first = np.unique(b[0][order], return_index=True)
            pick = order[first]
            hits.owner[pts] = b[1][pick]
            hits.gcell[pts] = b[2][pick]
            hits.X[pts] = b[3][pick]
            if evaluate is not None:
                hits.values[pts] = b[4][pick]
        return hits

    def global_owners(self, x: npt.NDArray[np.float64]) -> npt.NDArray[np.int32]:
        """The rank owning each point (-1 if no rank does); see :meth:`locate_global`.

        Collective.
        """
        return self.locate_global(x).owner

    def _boundary_cells(self) -> npt.NDArray[np.int32]:
        """Owned cells with an exterior facet; also caches their trees and facets."""
        tdim = self.mesh.topology.dim
        if "bcells" not in self._trees:
            top = self.mesh.topology
            top.create_connectivity(tdim - 1, tdim)
            top.create_connectivity(tdim, tdim - 1)
            facets = dolfinx.mesh.exterior_facet_indices(top).astype(np.int64)
            f2c, c2f = top.connectivity(tdim - 1, tdim), top.connectivity(tdim, tdim - 1)
            fcell = np.asarray(f2c.array)[np.asarray(f2c.offsets)[facets]]
            own = fcell < self.num_owned
            facets, fcell = facets[own], fcell[own].astype(np.int32)
            nf = len(basix.topology(self.geom.basix_cell)[tdim - 1])
            c2f_arr = np.asarray(c2f.array).reshape(-1, nf)
            local = np.argmax(c2f_arr[fcell] == facets[:, None], axis=1).astype(np.int32)
            order = np.argsort(fcell, kind="stable")
            fcell, local = fcell[order], local[order]
            # CSR: local cell -> its exterior facets (local facet numbers).
            off = np.zeros(self.num_local + 1, dtype=np.int64)
            np.add.at(off, fcell.astype(np.int64) + 1, 1)
            self._trees["bfacets"] = (np.cumsum(off), local)
            bcells = np.unique(fcell).astype(np.int32)
            self._trees["bcells"] = bcells
            if len(bcells):
                self._trees["btree"] = dolfinx.geometry.bb_tree(self.mesh, tdim, entities=bcells)
                self._trees["bmid"] = dolfinx.geometry.create_midpoint_tree(self.mesh, tdim, bcells)
        return self._trees["bcells"]

    def _gauss_newton_on(self, p, cells, V0, M, s, clamp, iterations: int = 6) -> np.ndarray:
        """Minimise |x(V0 + M s) - p| over parameters s; returns s. Local.

        ``clamp`` projects s after each step (None: unconstrained).
        """
        for _ in range(iterations):
            X = V0 + np.einsum("pij,pj->pi", M, s)
            r = p - self.geom.push_forward(cells, X)
            Js = np.einsum("pgt,pts->pgs", self.geom.jacobian(cells, X), M)
            A = np.einsum("pgs,pgu->psu", Js, Js)
            b = np.einsum("pgs,pg->ps", Js, r)
            ok = np.abs(np.linalg.det(A)) > 0
            ds = np.zeros_like(s)
            ds[ok] = np.linalg.solve(A[ok], b[ok][..., None])[..., 0]
            s = s + ds
            if clamp is not None:
                s = clamp(s)
        return s

    def _closest_on_facets(
        self, p: np.ndarray, cells: np.ndarray, local: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Closest point to p[i] on facet local[i] of cells[i] (reference coords, distance).

        Gauss-Newton in the facet's own parameters s (the facet is X = V0 + M s of the
        reference cell). On an edge (2D) the parameter is clamped to [0, 1] after each
        step; on a face (3D) the minimiser is taken unconstrained and, where it falls
        outside the face, the closest point of the face's edges is taken instead. This
        is exact for straight (affine) facets and close for curved ones; the result is
        always a point of the facet, so of the domain boundary.
        """
        cell_type = self.geom.basix_cell
        tdim = self.geom.tdim
        verts = np.asarray(basix.geometry(cell_type))
        fv = [list(v) for v in basix.topology(cell_type)[tdim - 1]]
        V0 = np.array([verts[v[0]] for v in fv])  # (nf, tdim)
        M = np.array(
            [[verts[v[j]] - verts[v[0]] for j in range(1, tdim)] for v in fv]
        )  # (nf, tdim-1, tdim)
        M = np.swapaxes(M, 1, 2)  # (nf, tdim, tdim-1)
        Mi, V0i = M[local], V0[local]
        n = len(p)

        def clip01(t):
            return np.clip(t, 0.0, 1.0)

        if tdim - 1 == 1:
            sp = self._gauss_newton_on(p, cells, V0i, Mi, np.full((n, 1), 0.5), clip01)
            X = V0i + np.einsum("pij,pj->pi", Mi, sp)
            return X, np.linalg.norm(p - self.geom.push_forward(cells, X), axis=1)
        tri = len(fv[0]) == 3
        facet_type = basix.CellType.triangle if tri else basix.CellType.quadrilateral
        sp = self._gauss_newton_on(
            p, cells, V0i, Mi, np.full((n, 2), 1.0 / 3.0 if tri else 0.5), None
        )
        X = V0i + np.einsum("pij,pj->pi", Mi, sp)
        inside = inside_reference_cell(facet_type, sp, 0.0)
        dist = np.where(
            inside, np.linalg.norm(p - self.geom.push_forward(cells, X), axis=1), np.inf
        )
        X = np.where(inside[:, None], X, 0.0)
        out = np.nonzero(~inside)[0]
        if len(out):
            corners = (
                [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0)]
                if tri
                else [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)]
            )
            po, co, Mo, Vo = p[out], cells[out], Mi[out], V0i[out]
            for a, b in zip(corners, corners[1:] + corners[:1]):
                e0, de = np.array(a), np.array(b) - np.array(a)
                Ve = Vo + Mo @ e0  # (m, tdim): the edge starts at V0 + M e0 ...
                Me = (Mo @ de)[:, :, None]  # ... and runs along M (e1 - e0)
                t = self._gauss_newton_on(po, co, Ve, Me, np.full((len(out), 1), 0.5), clip01)
                Xe = Ve + Me[:, :, 0] * t
                de_ = np.linalg.norm(po - self.geom.push_forward(co, Xe), axis=1)
                better = de_ < dist[out]
                dist[out[better]] = de_[better]
                X[out[better]] = Xe[better]
        return X, dist

    def _clamp_local(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Closest point of this rank's exterior facets to each point (local).

        Candidates: the exterior facets of the boundary cell nearest to the node hull
        (DOLFINx's closest-entity search) and of its vertex neighbours among the
        boundary cells (the hull is not the cell for curved geometry); on each the
        closest point is found by :meth:`_closest_on_facets` and the nearest wins.

        Returns:
            (distance, clamped point, local cell, reference coordinates in that cell).
        """
        n = len(x)
        dist = np.full(n, np.inf)
        xc = np.zeros_like(x)
        cell = np.full(n, -1, np.int32)
        Xc = np.zeros((n, self.geom.tdim))
        bcells = self._boundary_cells()
        if not len(bcells) or not n:
            return dist, xc, cell, Xc
        near = dolfinx.geometry.compute_closest_entity(
            self._trees["btree"], self._trees["bmid"], self.mesh, self._pad3(x)
        ).astype(np.int64)
        boff, blocal = self._trees["bfacets"]
        pos, cand = expand_csr(self.nbr_offsets, self.nbr, near)
        cand = cand.astype(np.int64)
        pos2, lf = expand_csr(boff, blocal, cand)  # candidate cell -> its exterior facets
        pos, cand = pos[pos2], cand[pos2].astype(np.int32)
        Xp, d = self._closest_on_facets(x[pos], cand, lf)
        d[~np.isfinite(d)] = np.inf
        order = np.lexsort((lf, cand, d, pos))  # per point: smallest distance, then lowest cell
        pts, first = np.unique(pos[order], return_index=True)
        pick = order[first]
        dist[pts], cell[pts], Xc[pts] = d[pick], cand[pick], Xp[pick]
        xc[pts] = self.geom.push_forward(cell[pts], Xc[pts])
        return dist, xc, cell, Xc

    def closest_boundary_points(
        self, x: npt.NDArray[np.float64], what: str = "clamp to the boundary"
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Clamp points onto the closest owned boundary cell of any rank (collective).

        Collective.

        Every rank receives all the points (they are few: particles that left the
        domain), projects each onto its closest owned boundary cell, and the rank with
        the smallest distance (lowest rank on ties) wins. The clamped point lies in
        the winner's cell by construction (its reference coordinates are clamped into
        the reference cell), so it is inside the domain with no second search.

        Returns:
            (clamped points, winning rank, global cell on the winner, reference
            coordinates in it) for the calling rank's points; rank -1 and cell -1
            where no rank has a boundary cell.
        """
        counts = self.comm.allgather(len(x))
        gd, tdim = self.geom.gdim, self.geom.tdim
        if sum(counts) == 0:
            return (
                np.zeros((0, gd)),
                np.zeros(0, np.int32),
                np.zeros(0, np.int64),
                np.zeros((0, tdim)),
            )
        allx = np.concatenate(
            self.comm.allgather(np.ascontiguousarray(x, dtype=np.float64).reshape(-1, gd))
        )
        err = None
        try:
            dist, clamped, cell, Xc = self._clamp_local(allx)
            gcell = np.where(cell >= 0, self.to_global_cell(np.maximum(cell, 0)), -1)
        except Exception as e:
            err = e
        agree(self.comm, err, what)
        # Min-location over ranks with deterministic tie-breaking (lowest rank).
        best = np.empty_like(dist)
        self.comm.Allreduce(dist, best, op=MPI.MIN)
        mine = np.where((dist == best) & np.isfinite(dist), self.rank, self.comm.size).astype(
            np.int32
        )
        winner = np.empty_like(mine)
        self.comm.Allreduce(mine, winner, op=MPI.MIN)
        # The winner's clamped point, cell and reference point travel back to the asker.
        won = (winner == self.rank)[:, None]
        contrib = np.concatenate([clamped, Xc, gcell[:, None].astype(np.float64)], axis=1)
        contrib = np.where(won, contrib, 0.0)
        total = np.empty_like(contrib)
        self.comm.Allreduce(contrib, total, op=MPI.SUM)
        start = int(np.sum(counts[: self.rank]))
        sl = slice(start, start + len(x))
        tot = total[sl]
        w = winner[sl]
        lost = w == self.comm.size
        w = np.where(lost, -1, w).astype(np.int32)
        g = np.where(lost, -1, np.rint(tot[:, gd + tdim])).astype(np.int64)
        return tot[:, :gd], w, g, tot[:, gd : gd + tdim]

    # --------------------------------------------------------------- migration
    def to_global_cell(self, cells: npt.NDArray[np.int32]) -> npt.NDArray[np.int64]:
        """Global index of local cells (owned or ghost).

        Not collective.
        """
        out = cells.astype(np.int64) + self.cell_range[0]
        g = cells >= self.num_owned
        out[g] = self.ghost_global[cells[g] - self.num_owned]
        return out

    def owner_of(self, cells: npt.NDArray[np.int32]) -> npt.NDArray[np.int32]:
        """Owning rank of local cells.

        Not collective.
        """
        out = np.full(len(cells), self.rank, dtype=np.int32)
        g = cells >= self.num_owned
        out[g] = self.ghost_owners[cells[g] - self.num_owned]
        return out

    def exchange_neighbours(self, rows: np.ndarray, dest: npt.NDArray[np.int32]) -> np.ndarray:
        """Send packed rows to neighbour ranks (dest must be neighbours); collective.

        Collective (every rank calls it, with its own rows; data go to
        neighbour ranks only).
        """
        nn = len(self.nbr_ranks)
        if nn == 0:
            return rows[:0]
        lut = np.full(self.comm.size, -1, dtype=np.int64)
        lut[self.nbr_ranks] = np.arange(nn)
        d = lut[dest]
        order = np.argsort(d, kind="stable")
        send = np.ascontiguousarray(rows[order])
        width = rows.shape[1]
        scount = np.bincount(d, minlength=nn).astype(np.int64)
        rcount = np.zeros(nn, dtype=np.int64)
        self.graph.Neighbor_alltoall(scount, rcount)
        recv = np.empty((int(rcount.sum()), width), dtype=np.uint8)
        sdispl = (np.cumsum(scount) - scount) * width
        rdispl = (np.cumsum(rcount) - rcount) * width
        self.graph.Neighbor_alltoallv(
            [send, (scount * width, sdispl), MPI.BYTE], [recv, (rcount * width, rdispl), MPI.BYTE]
        )
        return recv

    def exchange_global(self, rows: np.ndarray, dest: npt.NDArray[np.int32]) -> np.ndarray:
        """Send packed rows to arbitrary ranks; collective over the mesh communicator.

        Collective.
        """
        size = self.comm.size
        order = np.argsort(dest, kind="stable")
        send = np.ascontiguousarray(rows[order])
        width = rows.shape[1]
        scount = np.bincount(dest, minlength=size).astype(np.int64)
        rcount = np.zeros(size, dtype=np.int64)
        self.comm.Alltoall(scount, rcount)
        recv = np.empty((int(rcount.sum()), width), dtype=np.uint8)
        sdispl = (np.cumsum(scount) - scount) * width
        rdispl = (np.cumsum(rcount) - rcount) * width
        self.comm.Alltoallv(
            [send, (scount * width, sdispl), MPI.BYTE], [recv, (rcount * width, rdispl), MPI.BYTE]
        )
        return recv
