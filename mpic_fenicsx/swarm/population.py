"""Population control: keep the particle count of every cell within [min, max].

One :meth:`PopulationControl.apply` does, in this order (all vectorised):

1. **delete** in crowded cells (count > max): each particle draws a hashed random key
   from (seed, call number, particle id); in each cell the particles with the
   ``count - max`` largest keys are removed. Deletion (not merging) keeps every
   surviving particle's history untouched.
2. **split** in sparse cells (0 < count < min): ``min - count`` new particles, the j-th
   a child of the cell's particle number ``j mod count`` (in id order). A child sits at
   the parent's reference point plus a hashed random jitter of at most ``jitter`` in
   each reference coordinate, kept inside the reference cell, and copies all of the
   parent's fields.
3. **inject** into empty cells: ``min`` particles at hashed random reference points
   (keyed by the original cell index). Each copies the fields of the nearest particle in
   the cells sharing a *facet* with the empty cell. Neighbour cells that are ghosts here
   are asked for their particles from the owning rank (neighbourhood exchange), so the
   donor is the same whatever the partition. (Facet rather than vertex neighbours:
   DOLFINx's ``GhostMode.shared_facet`` ghosts every facet neighbour but not the
   vertex-only neighbours across a partition boundary, so only the facet neighbourhood
   is partition-independent.) Empty cells whose whole neighbourhood is empty are filled
   in a later round (up to ``rounds``), from the particles injected before; what is
   left after that takes the field defaults.
4. **complete** (with ``complete_moments`` and a ``moment:k`` weight scheme): every
   cell whose moment fit has no non-negative solution gets particles at the points of
   the rule of its moments (or has its nearest particles moved there), which makes the
   fit feasible
   (:mod:`~mpic_fenicsx.swarm.moment_completion`).

The new particles get ids ``next_id, next_id + 1, ...`` in the global order of
(kind, parent id or original cell, child number), so that positions, fields and ids
after ``apply`` depend on the seed and the particles only, not on the number of ranks.

``apply`` is collective and all or nothing: its local phases are closed by agreements
(:func:`mpic_fenicsx.parallel.agree`) before each communication, so a failure on one
rank is raised on every rank, and the swarm (and this control's counters) are then
left exactly as they were before the call.
"""

from __future__ import annotations

from mpi4py import MPI

import numpy as np

from mpic_fenicsx.parallel import agreed
from mpic_fenicsx.swarm import seeding
from mpic_fenicsx.swarm.geometry import clamp_to_reference_cell
from mpic_fenicsx.swarm.locate import expand_csr, pack_rows, unpack_rows
from mpic_fenicsx.swarm.moment_completion import complete_moments

__all__ = ["PopulationControl"]

_SIMPLEX_CENTROID = {1: 0.5, 2: 1.0 / 3.0, 3: 0.25}
#: Pull factor towards the cell centroid that keeps new particles strictly inside.
_SHRINK = 1.0 - 1e-9


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


class PopulationControl:
    """Keep between min_per_cell and max_per_cell particles in every cell.

    Not collective (construction); :meth:`apply` is collective.

    Args:
        min_per_cell: Minimum particles per cell (>= 1).
        max_per_cell: Maximum particles per cell (>= min_per_cell).
        seed: Seed of all random draws (hashed; rank-independent).
        jitter: Largest offset of a split child from its parent, in reference
            coordinates (0 < jitter <= 1).
        rounds: Injection rounds for empty cells with empty neighbourhoods.
        complete_moments: With a ``moment:k`` weight scheme, make every cell's moment
            fit feasible, so that no cell falls back to Voronoi weights
            (:mod:`~mpic_fenicsx.swarm.moment_completion`): ``"add"`` (or True) adds
            particles at the points of the rule of the cell's moments, ``"move"`` moves
            the nearest particles onto them. Costs one more moment fit per call.
            Default False (off).

    Attributes:
        totals: Running global counts over all calls.
        calls: Number of :meth:`apply` calls so far (part of every random key).
    """

    def __init__(
        self,
        min_per_cell: int,
        max_per_cell: int,
        seed: int = 0,
        jitter: float = 0.1,
        rounds: int = 3,
        complete_moments: bool | str = False,
    ):
        if not _is_int(min_per_cell) or not _is_int(max_per_cell):
            raise ValueError(
                f"min_per_cell and max_per_cell must be ints, got min_per_cell={min_per_cell!r}, "
                f"max_per_cell={max_per_cell!r}"
            )
        if not 1 <= min_per_cell <= max_per_cell:
            raise ValueError(
                f"need 1 <= min_per_cell <= max_per_cell, got min_per_cell={min_per_cell}, "
                f"max_per_cell={max_per_cell}"
            )
        if not _is_int(seed) or not 0 <= seed < 2**64:
            raise ValueError(f"seed must be an int in [0, 2**64), got seed={seed!r}")
        if not 0.0 < float(jitter) <= 1.0:
            raise ValueError(f"jitter must be in (0, 1], got jitter={jitter!r}")
        if not _is_int(rounds) or rounds < 1:
            raise ValueError(f"rounds must be a positive int, got rounds={rounds!r}")
        self.min_per_cell = int(min_per_cell)
        self.max_per_cell = int(max_per_cell)
        self.seed = int(seed)
        self.jitter = float(jitter)
        if complete_moments is True:
            complete_moments = "add"
        if complete_moments is False or complete_moments is None:
            complete_moments = None
        elif complete_moments not in ("add", "move"):
            raise ValueError(
                "complete_moments must be False, True (= 'add'), 'add' or 'move', got "
                f"complete_moments={complete_moments!r}"
            )
        self.rounds = int(rounds)
        self.complete_moments = complete_moments
        self.calls = 0
        self.totals = {"split": 0, "deleted": 0, "injected": 0, "completed": 0}

    def __repr__(self) -> str:
        """Not collective."""
        extra = f", complete_moments={self.complete_moments!r}" if self.complete_moments else ""
        return (
            f"PopulationControl(min_per_cell={self.min_per_cell}, "
            f"max_per_cell={self.max_per_cell}, "
            f"seed={self.seed}{extra})"
        )

    def attach(self, swarm) -> PopulationControl:
        """Run this control after every relocation of swarm (and return self).

        Not collective (every rank must attach it, since relocation then runs it).
        """
        swarm.population_control = self
        return self

    # ------------------------------------------------------------------ apply
    def apply(self, swarm) -> dict[str, int]:
        """Delete, split and inject so every owned cell holds min..max particles.

        Collective. All or nothing: a failure on any rank is raised on every rank and
        leaves the swarm, :attr:`calls` and :attr:`totals` as they were.

        Returns:
            Global counts ``{"split": ..., "deleted": ..., "injected": ..., "completed": ...}``
            of this call ("completed": particles added, or with ``complete_moments="move"``
            moved, by moment completion).
        """
        comm = swarm.comm
        saved = (self.calls, dict(self.totals))
        try:
            with swarm._transaction():
                swarm._check_same_fields("population control")
                stream = 4 * self.calls
                self.calls += 1
                # Crowded cells (> max) and sparse ones (< min) are disjoint, so the
                # deletions and the splits are both found in the state as it is, and
                # applied together in one pass over the particles.
                remove = self._delete(swarm, stream)
                deleted = int(np.count_nonzero(remove)) if remove is not None else 0
                split, new = self._split(swarm, stream + 1)
                with agreed(comm, "population control"):
                    swarm._edit_located(remove, *new)
                injected = self._inject(swarm, stream + 2)
                completed = (
                    complete_moments(swarm, _ordered_ids, self.complete_moments)
                    if self.complete_moments
                    else 0
                )
                local = np.array(
                    [split, deleted, injected, completed, swarm._removed_pending], dtype=np.int64
                )
                tot = comm.allreduce(local, op=MPI.SUM) if comm.size > 1 else local
                swarm._removed_agreed += int(tot[4])
                swarm._removed_pending = 0
        except BaseException:
            self.calls, self.totals = saved
            raise
        out = {
            "split": int(tot[0]),
            "deleted": int(tot[1]),
            "injected": int(tot[2]),
            "completed": int(tot[3]),
        }
        for k, v in out.items():
            self.totals[k] += v
        return out

    # ----------------------------------------------------------------- delete
    def _delete(self, swarm, stream: int) -> np.ndarray | None:
        """The particles to delete (a mask), None if no rank has a crowded cell (collective)."""
        counts = swarm.particles_per_cell
        crowded = counts > self.max_per_cell
        if not swarm.comm.allreduce(bool(crowded.any()), op=MPI.LOR):
            return None
        with agreed(swarm.comm, "population control (delete)"):
            # Only the particles of crowded cells draw keys (grouped by cell already).
            _, idx = expand_csr(
                swarm.cell_offsets,
                np.arange(swarm.num_local, dtype=np.int64),
                np.nonzero(crowded)[0].astype(np.int64),
            )
            ids = swarm.ids[idx]
            key = seeding.hashed_uniform(self.seed, ids, 1, stream)[:, 0]
            cells = swarm.cells[idx]
            # Rank of each particle's key inside its cell (ties broken by id).
            order = np.lexsort((ids, key, cells))
            rank_in_cell = np.empty(len(order), dtype=np.int64)
            first = np.searchsorted(cells[order], cells[order], side="left")
            rank_in_cell[order] = np.arange(len(order)) - first
            mask = np.zeros(swarm.num_local, dtype=bool)
            mask[idx[rank_in_cell >= self.max_per_cell]] = True
            return mask

    # ------------------------------------------------------------------ split
    def _split(self, swarm, stream: int) -> tuple[int, tuple]:
        """New particles for the sparse cells: (count, (x, cells, X, ids, fields)) (collective)."""
        with agreed(swarm.comm, "population control (split)"):
            counts = swarm.particles_per_cell
            sparse = np.nonzero((counts > 0) & (counts < self.min_per_cell))[0]
            need = self.min_per_cell - counts[sparse]
            cells = np.repeat(sparse, need).astype(np.int32)
            j = np.arange(len(cells)) - np.repeat(np.cumsum(need) - need, need)
            parent = swarm.cell_offsets[cells] + j % counts[cells]
            pid = swarm.ids[parent]
            keys = pid * np.int64(self.min_per_cell) + j
            U = seeding.hashed_uniform(self.seed, keys, swarm.mesh.topology.dim, stream)
            X = self._inside(swarm, swarm.X[parent] + self.jitter * (2.0 * U - 1.0))
        ids = _ordered_ids(swarm, np.zeros(len(cells), np.int64), pid, j)
        with agreed(swarm.comm, "population control (split)"):
            fields = {k: v[parent] for k, v in swarm.fields.items()}
            x = swarm.locator.geom.push_forward(cells, X)
        return len(cells), (x, cells, X, ids, fields)

    # ----------------------------------------------------------------- inject
    def _inject(self, swarm, stream: int) -> int:
        loc = swarm.locator
        comm = swarm.comm
        tdim = swarm.mesh.topology.dim
        orig_all = np.asarray(swarm.mesh.topology.original_cell_index, dtype=np.int64)
        m = self.min_per_cell
        total = 0
        for rnd in range(self.rounds + 1):
            empty = np.nonzero(swarm.particles_per_cell == 0)[0].astype(np.int32)
            if not comm.allreduce(len(empty) > 0, op=MPI.LOR):
                break
            last = rnd == self.rounds
            with agreed(comm, "population control (inject)"):
                epos, enb = _facet_neighbours(swarm, empty)
            donor_x, donor_f, donor_id, donor_cell = _neighbourhood_particles(swarm, enb)
            with agreed(comm, "population control (inject)"):
                cells = np.repeat(empty, m)
                j = np.tile(np.arange(m, dtype=np.int64), len(empty))
                keys = orig_all[cells] * np.int64(m) + j
                U = seeding.hashed_uniform(self.seed, keys, tdim, stream)
                X = self._inside(swarm, seeding._simplex_from_cube(loc.geom.basix_cell, U))
                x = loc.geom.push_forward(cells, X)
                # Candidate cells of injected particle i = facet neighbours of its cell.
                pp, pc = expand_csr(
                    np.concatenate(
                        [[0], np.cumsum(np.bincount(epos, minlength=len(empty)))]
                    ).astype(np.int64),
                    enb,
                    np.repeat(np.arange(len(empty), dtype=np.int64), m),
                )
                src = _nearest(loc, len(cells), pp, pc, x, donor_x, donor_id, donor_cell)
                has = src >= 0
                # Cells whose neighbourhood is empty wait for a later round (unless last).
                cell_has = np.zeros(loc.num_owned, dtype=bool)
                cell_has[cells[has]] = True
                take = cell_has[cells] if not last else np.ones(len(cells), dtype=bool)
                cells, j, X, x, src = cells[take], j[take], X[take], x[take], src[take]
                has = src >= 0
                fields = {}
                for k, v in swarm.fields.items():
                    arr = np.broadcast_to(swarm._defaults[k], (len(cells), *v.shape[1:])).copy()
                    arr[has] = donor_f[k][src[has]]
                    fields[k] = arr
            ids = _ordered_ids(swarm, np.ones(len(cells), np.int64), orig_all[cells], j)
            with agreed(comm, "population control (inject)"):
                swarm._append_located(x, cells, X, ids, fields)
            total += len(cells)
        return total

    # ---------------------------------------------------------------- helpers
    def _inside(self, swarm, X: np.ndarray) -> np.ndarray:
        """Clamp reference points into the reference cell, a hair inside it."""
        geom = swarm.locator.geom
        Xc = clamp_to_reference_cell(geom.basix_cell, X)
        if geom.basix_cell.name in ("interval", "triangle", "tetrahedron"):
            c = _SIMPLEX_CENTROID[geom.tdim]
        else:
            c = 0.5
        return c + _SHRINK * (Xc - c)


def _ordered_ids(swarm, kind: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """New globally unique ids in the global order of (kind, a, b) (collective).

    The keys must be globally unique; the ids then do not depend on the partition.
    """
    comm = swarm.comm
    keys = np.stack([kind, a, b], axis=1).astype(np.int64)
    allkeys = comm.allgather(keys)
    counts = [len(k) for k in allkeys]
    start = int(np.sum(counts[: comm.rank]))
    total = int(np.sum(counts))
    ids = np.zeros(0, np.int64)
    if total:
        K = np.concatenate(allkeys)
        order = np.lexsort((K[:, 2], K[:, 1], K[:, 0]))
        pos = np.empty(total, dtype=np.int64)
        pos[order] = np.arange(total)
        ids = swarm._next_id + pos[start : start + len(keys)]
    swarm._next_id += total
    return ids


def _facet_neighbours(swarm, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position in cells, neighbour local cell) pairs of the cells sharing a facet.

    With DOLFINx's default ``GhostMode.shared_facet`` every facet neighbour of an owned
    cell is present on its rank (owned or ghost), so this neighbourhood is the same
    for every partition (unlike the vertex neighbourhood, whose vertex-only neighbours
    across a partition boundary are not ghosted).
    """
    top = swarm.mesh.topology
    tdim = top.dim
    if "facet_csr" not in swarm._attached:
        top.create_connectivity(tdim, tdim - 1)
        top.create_connectivity(tdim - 1, tdim)
        c2f, f2c = top.connectivity(tdim, tdim - 1), top.connectivity(tdim - 1, tdim)
        swarm._attached["facet_csr"] = (
            np.asarray(c2f.offsets, dtype=np.int64),
            np.asarray(c2f.array, dtype=np.int64),
            np.asarray(f2c.offsets, dtype=np.int64),
            np.asarray(f2c.array, dtype=np.int32),
        )
    cfo, cfa, fco, fca = swarm._attached["facet_csr"]
    pos, facets = expand_csr(cfo, cfa, cells.astype(np.int64))
    p2, nb = expand_csr(fco, fca, facets)
    q = pos[p2]
    keep = nb != cells[q]
    return q[keep], nb[keep]


def _neighbourhood_particles(swarm, nb: np.ndarray):
    """Particles in the given local cells (owned or ghost) (collective).

    Particles of owned cells are read locally; those of ghost cells are requested from
    their owners with a neighbourhood exchange.

    Returns:
        (positions, fields dict, ids, local cell index (owned or ghost)) of the donors.
    """
    loc = swarm.locator
    names = list(swarm.fields)
    nb = np.unique(nb)
    own_nb = nb[nb < loc.num_owned]
    ghost_nb = nb[nb >= loc.num_owned]
    # Local donors.
    with agreed(swarm.comm, "population control (donors)"):
        _, pidx = expand_csr(
            swarm.cell_offsets, np.arange(swarm.num_local, dtype=np.int64), own_nb.astype(np.int64)
        )
        dx = [swarm.x[pidx]]
        dfl = {k: [swarm.fields[k][pidx]] for k in names}
        did = [swarm.ids[pidx]]
        dcell = [swarm.cells[pidx].astype(np.int32)]
        req = pack_rows([loc.to_global_cell(ghost_nb), np.full(len(ghost_nb), loc.rank, np.int32)])
    # Remote donors: ask the owners of ghost neighbours for their particles.
    # (The branch depends on the communicator only: every rank takes it or none does.)
    if swarm.comm.size > 1:
        got = loc.exchange_neighbours(req, loc.owner_of(ghost_nb))
        with agreed(swarm.comm, "population control (donors)"):
            gcell, gsrc = unpack_rows(got, [np.zeros(0, np.int64), np.zeros(0, np.int32)])
            lcell = (gcell - loc.cell_range[0]).astype(np.int64)
            rpos, ridx = expand_csr(
                swarm.cell_offsets, np.arange(swarm.num_local, dtype=np.int64), lcell
            )
            reply = pack_rows(
                [swarm.x[ridx], swarm.ids[ridx], gcell[rpos]]
                + [swarm.fields[k][ridx] for k in names]
            )
        back = loc.exchange_neighbours(reply, gsrc[rpos])
        tmpl = [swarm.x[:0], swarm.ids[:0], np.zeros(0, np.int64)] + [
            swarm.fields[k][:0] for k in names
        ]
        r = unpack_rows(back, tmpl)
        # Global cell -> local ghost index.
        order = np.argsort(loc.ghost_global)
        at = np.searchsorted(loc.ghost_global, r[2], sorter=order)
        ghost_local = (
            (order[at] + loc.num_owned).astype(np.int32) if len(r[2]) else np.zeros(0, np.int32)
        )
        dx.append(r[0])
        did.append(r[1])
        dcell.append(ghost_local)
        for i, k in enumerate(names):
            dfl[k].append(r[3 + i])
    return (
        np.concatenate(dx),
        {k: np.concatenate(v) for k, v in dfl.items()},
        np.concatenate(did),
        np.concatenate(dcell),
    )


def _nearest(loc, npts, ppos, pcell, x, dx, did, dcell) -> np.ndarray:
    """Index of the nearest donor to each point, among the donors in its candidate cells.

    Args:
        loc: The swarm's locator.
        npts: Number of points.
        ppos: Point index of each (point, candidate cell) pair.
        pcell: Candidate local cell of each pair.
        x: Points, (npts, gdim).
        dx: Donor positions.
        did: Donor ids.
        dcell: Donor local cells.

    Returns:
        Donor index per point, -1 where no candidate cell holds a donor. Ties go to the
        smallest id.
    """
    src = np.full(npts, -1, dtype=np.int64)
    if npts == 0 or len(dx) == 0 or len(ppos) == 0:
        return src
    order = np.argsort(dcell, kind="stable")
    off = np.zeros(loc.num_local + 1, dtype=np.int64)
    np.add.at(off, dcell + 1, 1)
    off = np.cumsum(off)
    p2, d = expand_csr(off, order.astype(np.int64), pcell.astype(np.int64))
    q = ppos[p2]
    if len(q) == 0:
        return src
    dist = np.sum((x[q] - dx[d]) ** 2, axis=1)
    o = np.lexsort((did[d], dist, q))
    first_q, first = np.unique(q[o], return_index=True)
    src[first_q] = d[o[first]]
    return src
