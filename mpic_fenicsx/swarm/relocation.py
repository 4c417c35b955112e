"""Relocation of a swarm's particles: locate, route to the owners, store sorted.

The machinery behind :meth:`Swarm.relocate <mpic_fenicsx.swarm.swarm.Swarm.relocate>`,
:meth:`~mpic_fenicsx.swarm.swarm.Swarm.advect`, ``add_particles`` and population
control, as a base class of :class:`~mpic_fenicsx.swarm.swarm.Swarm` (its private
methods; the public ones are documented on the swarm):

* :meth:`SwarmRelocation._place` locates points from a guess cell (compiled walk),
  routes the particles that left to the owners of their cells (neighbour exchange,
  then a global search for the rest) and stores them;
* :meth:`SwarmRelocation._set_state` keeps the particles sorted by (cell, id) with a
  compiled counting sort that also gives the cell offsets; ``_append_located`` and
  ``_edit_located`` add and remove particles already known to lie in owned cells with
  an order-keeping merge;
* :meth:`SwarmRelocation._transaction` makes a relocation all or nothing: an exception
  on any rank puts the particle arrays, fields, ids and counters back as they were.

Collective where the docstrings say so (``_place``, ``_relocate``, ``_agree_layout``);
the storing methods never communicate.
"""

from __future__ import annotations

import contextlib
import zlib
from collections.abc import Iterator
from dataclasses import asdict, dataclass

from mpi4py import MPI

import numpy as np
import numpy.typing as npt

from mpic_fenicsx.parallel import agreed
from mpic_fenicsx.swarm import kernels
from mpic_fenicsx.swarm.locate import pack_rows, unpack_rows

__all__ = ["POLICIES", "RelocationCounts", "SwarmRelocation"]

#: What a relocation does with particles that left the domain.
POLICIES = ("remove", "error", "clamp")


@dataclass(frozen=True)
class RelocationCounts:
    """Global counts of one relocation (summed over all ranks).

    Plain data, the same on every rank: reading it never communicates.

    Attributes:
        moved: Particles whose owning cell changed (including migrated ones).
        migrated: Particles that changed rank.
        removed: Particles that left the domain and were removed.
        clamped: Particles that left the domain and were clamped onto its boundary.
    """

    moved: int = 0
    migrated: int = 0
    removed: int = 0
    clamped: int = 0

    def as_dict(self) -> dict[str, int]:
        """The counts as a plain dict.

        Not collective.
        """
        return asdict(self)


def _check_policy(policy: str) -> None:
    if policy not in POLICIES:
        raise ValueError(f"unknown policy={policy!r}; expected one of {POLICIES}")


class SwarmRelocation:
    """Locating, migrating and storing the particles of a :class:`Swarm` (its base class).

    Not collective by itself: the methods say which communicate. It holds no state of
    its own; it works on the swarm's particle arrays, fields, locator and counters.
    """

    def _append_located(self, x, cells, X, ids, fields: dict[str, np.ndarray]) -> None:
        """Append particles already known to lie in owned cells (no communication)."""
        m = len(x)
        if m == 0:
            return
        new_fields = {}
        for k, v in self._fields.items():
            add = (
                fields[k] if k in fields else np.broadcast_to(self._defaults[k], (m, *v.shape[1:]))
            )
            new_fields[k] = np.concatenate([v, add])
        self._set_state(
            np.concatenate([self._x, x]),
            np.concatenate([self._cells, cells.astype(np.int32)]),
            np.concatenate([self._X, X]),
            np.concatenate([self._ids, ids]),
            new_fields,
        )

    def _edit_located(
        self, remove: np.ndarray | None, x, cells, X, ids, fields: dict[str, np.ndarray]
    ) -> None:
        """Remove and add particles in one pass (no communication).

        Removes the particles where ``remove`` is True and adds particles already known to
        lie in owned cells.

        The (cell, id) order is kept by a merge, with no sort of the whole swarm, when
        every new particle's id exceeds the ids kept in its cell (new ids are always
        larger than the existing ones); otherwise the result is sorted.
        """
        m = len(x)
        nrem = 0 if remove is None else int(np.count_nonzero(remove))
        if m == 0 and nrem == 0:
            return
        keep = None if nrem == 0 else ~remove
        pick = (lambda a: a) if keep is None else (lambda a: a[keep])
        kx, kc, kX, kid = pick(self._x), pick(self._cells), pick(self._X), pick(self._ids)
        kf = {k: pick(v) for k, v in self._fields.items()}
        cells = np.asarray(cells, dtype=np.int32)
        ids = np.asarray(ids, dtype=np.int64)
        nf = {}
        for k, v in self._fields.items():
            nf[k] = (
                fields[k] if k in fields else np.broadcast_to(self._defaults[k], (m, *v.shape[1:]))
            )
        ncell = self._loc.num_owned
        o = np.lexsort((ids, cells))
        nc, nid = cells[o], ids[o]
        kcount = np.bincount(kc, minlength=ncell)
        ncount = np.bincount(nc, minlength=ncell)
        koff = np.concatenate([[0], np.cumsum(kcount)])
        last_kept = np.where(
            kcount[nc] > 0, kid[np.maximum(koff[nc + 1] - 1, 0)], np.iinfo(np.int64).min
        )
        if not np.all(nid > last_kept):
            self._set_state(
                np.concatenate([kx, x]),
                np.concatenate([kc, cells]),
                np.concatenate([kX, X]),
                np.concatenate([kid, ids]),
                {k: np.concatenate([kf[k], nf[k]]) for k in kf},
            )
        else:
            off = np.concatenate([[0], np.cumsum(kcount + ncount)]).astype(np.int64)
            noff = np.concatenate([[0], np.cumsum(ncount)])
            dk = np.arange(len(kc), dtype=np.int64) - koff[kc] + off[kc]
            dn = off[nc] + kcount[nc] + (np.arange(m, dtype=np.int64) - noff[nc])

            def merged(old: np.ndarray, add: np.ndarray, dtype) -> np.ndarray:
                out = np.empty((int(off[-1]), *old.shape[1:]), dtype=dtype)
                out[dk] = old
                out[dn] = add[o]
                return out

            self._x = merged(kx, np.asarray(x, dtype=np.float64), np.float64)
            self._cells = merged(kc, cells, np.int32)
            self._X = merged(kX, np.asarray(X, dtype=np.float64), np.float64)
            self._ids = merged(kid, ids, np.int64)
            self._fields = {k: merged(kf[k], np.asarray(nf[k]), kf[k].dtype) for k in kf}
            self._offsets = off
            self._state_changed()
        self._removed_pending += nrem

    def _new_ids(self, n: int) -> np.ndarray:
        """Globally unique ids for n new local particles (collective; changes nothing else)."""
        offset = self.comm.exscan(n) or 0
        total = self.comm.allreduce(n)
        ids = self._next_id + offset + np.arange(n, dtype=np.int64)
        self._next_id += total
        return ids

    def _relocate(
        self, x: np.ndarray, policy: str, what: str, start: np.ndarray | None = None
    ) -> RelocationCounts:
        """Relocate to positions x (the current ones or new ones), then population control.

        Collective; all or nothing (see :meth:`relocate`). ``start``: local cells to
        start the walks from (default the particles' cells; -1: their cell).
        """
        with self._transaction():
            with agreed(self.comm, what):
                _check_policy(policy)
                x = self._check_points(x, "swarm.x")
            counts = self._place(
                x,
                self._cells,
                self._ids,
                dict(self._fields),
                policy,
                keep=False,
                what=what,
                start=start,
            )
            if self.population_control is not None:
                self.population_control.apply(self)
        self._agree_layout()
        return counts

    @contextlib.contextmanager
    def _transaction(self) -> Iterator[None]:
        """All or nothing for the state changes inside the block (not collective itself).

        Changes made inside (through :meth:`_set_state`) advance :attr:`version` once,
        at the end; if the block raises, the particle arrays, fields, ids, counters and
        version are put back as they were and the exception propagates. Nested blocks
        belong to the outermost one. The arrays are never written in place by the
        operations that run inside, so the saved references are the old state.
        """
        if getattr(self, "_txn", None) is not None:
            yield
            return
        saved, version = self._capture(copy=False), self.version
        self._txn = [False]
        try:
            yield
        except BaseException:
            self._put_back(saved)
            self.version = version
            self._txn = None
            raise
        changed = self._txn[0]
        self._txn = None
        if changed:
            self._changed()

    def _field_layout(self) -> list[tuple[str, str, tuple[int, ...]]]:
        return [(k, str(v.dtype), tuple(v.shape[1:])) for k, v in sorted(self._fields.items())]

    def _check_same_fields(self, what: str) -> None:
        """Raise on every rank if the ranks hold different particle fields (collective).

        ``add_field`` and ``remove_field`` are local, so a program can call them on some
        ranks only; migration would then mix rows of different widths.
        """
        if self.comm.size == 1:
            return
        sig = zlib.crc32(repr(self._field_layout()).encode())
        lo_hi = np.empty(2, dtype=np.int64)
        self.comm.Allreduce(np.array([sig, -sig], dtype=np.int64), lo_hi, op=MPI.MAX)
        if int(lo_hi[0]) == -int(lo_hi[1]):
            return
        layouts = self.comm.allgather([k for k, _, _ in self._field_layout()])
        desc = "; ".join(f"rank {r}: {names}" for r, names in enumerate(layouts))
        raise ValueError(
            f"{what} failed: the ranks hold different particle fields ({desc}); "
            "call add_field/remove_field with the same arguments on every rank"
        )

    def _place(
        self,
        x,
        guess,
        ids,
        fields: dict[str, np.ndarray],
        policy: str,
        keep: bool,
        what: str = "relocate",
        start: np.ndarray | None = None,
    ) -> RelocationCounts:
        """Locate particles, route them to their owners and store them (collective).

        Local phases (location, packing, storing) alternate with communication; each
        local phase is closed by one agreement, so a failure on one rank is raised on
        every rank before anything is stored. With keep=True the particles are added
        to the current ones, otherwise they replace them. Fields missing from
        ``fields`` take their defaults.
        """
        loc = self._loc
        comm = self.comm
        n = len(x)
        self._check_same_fields(what)
        names = sorted(self._fields)
        with agreed(comm, what):
            full = {}
            for k in names:
                full[k] = (
                    fields[k]
                    if k in fields
                    else np.broadcast_to(self._defaults[k], (n, *self._fields[k].shape[1:]))
                )
            found = loc.walk(
                x, guess if start is None else np.where(start >= 0, start, guess).astype(np.int32)
            )
            cell_owner = np.where(found.cells >= 0, loc.owner_of(np.maximum(found.cells, 0)), -1)
            stay = cell_owner == loc.rank
            to_nbr = (cell_owner >= 0) & ~stay
            lost = np.nonzero(cell_owner < 0)[0]
            ni = np.nonzero(to_nbr)[0]
            nbr_rows = pack_rows(
                [x[ni], found.X[ni], ids[ni], loc.to_global_cell(found.cells[ni])]
                + [full[k][ni] for k in names]
            )
        any_lost = int(comm.allreduce(len(lost), op=MPI.MAX)) if comm.size > 1 else len(lost)

        # Particles no local cell contains: a global search, then the policy.
        removed = clamped = 0
        g_rows, g_dest = nbr_rows[:0], np.zeros(0, np.int32)
        if any_lost:
            hits = loc.locate_global(x[lost], what=what)
            with agreed(comm, what):
                outside = hits.owner < 0
                if policy == "error" and outside.any():
                    i = lost[np.nonzero(outside)[0][0]]
                    raise ValueError(
                        f"{int(outside.sum())} particle(s) outside the mesh, e.g. at position "
                        f"{x[i].tolist()}; "
                        f"use policy='remove' or policy='clamp' to drop or clamp them"
                    )
                xg = x[lost]
            if policy == "clamp":
                xc, winner, gcell, Xc = loc.closest_boundary_points(xg[outside], what=what)
            with agreed(comm, what):
                if policy == "clamp":
                    xg = xg.copy()
                    xg[outside] = xc
                    hits.owner[outside], hits.gcell[outside], hits.X[outside] = winner, gcell, Xc
                    clamped = int((winner >= 0).sum())
                keepg = hits.owner >= 0
                removed = int((~keepg).sum())
                gi = lost[keepg]
                g_rows = pack_rows(
                    [xg[keepg], hits.X[keepg], ids[gi], hits.gcell[keepg]]
                    + [full[k][gi] for k in names]
                )
                g_dest = hits.owner[keepg]

        # Neighbour route (ghost cells) and global route: the same rows, the cell known.
        recv = loc.exchange_neighbours(nbr_rows, cell_owner[ni])
        grecv = loc.exchange_global(g_rows, g_dest) if any_lost else g_rows
        with agreed(comm, what):
            templates = [x[:0], found.X[:0], ids[:0], np.zeros(0, np.int64)] + [
                full[k][:0] for k in names
            ]
            r = unpack_rows(np.concatenate([recv, grecv]), templates)
            rx, rX, rids, rgc, rf = r[0], r[1], r[2], r[3], r[4:]
            rcells = rgc - loc.cell_range[0]
            if len(rcells) and (rcells.min() < 0 or rcells.max() >= loc.num_owned):
                raise RuntimeError(
                    f"received particles for cells {rgc.min()}..{rgc.max()} not owned by this rank"
                )
            st = np.nonzero(stay)[0]
            if (
                len(st) == n and len(rcells) == 0
            ):  # nothing leaves or arrives: no copies before the sort
                nf, cat_x, cat_c, cat_X, cat_i = full, x, found.cells, found.X, ids
                moved_local = int(np.count_nonzero(found.cells != guess))
            else:
                nf = {k: np.concatenate([full[k][st], rf[i]]) for i, k in enumerate(names)}
                cat_x = np.concatenate([x[st], rx])
                cat_c = np.concatenate([found.cells[st], rcells.astype(np.int32)])
                cat_X = np.concatenate([found.X[st], rX])
                cat_i = np.concatenate([ids[st], rids])
                moved_local = int((found.cells[st] != guess[st]).sum()) + len(ni) + len(g_dest)
            migrated_local = len(ni) + int((g_dest != loc.rank).sum())
            if keep:
                self._append_located(cat_x, cat_c, cat_X, cat_i, nf)
            else:
                self._set_state(cat_x, cat_c, cat_X, cat_i, nf)
        local = np.array(
            [moved_local, migrated_local, removed, clamped, self._removed_pending], dtype=np.int64
        )
        tot = comm.allreduce(local, op=MPI.SUM) if comm.size > 1 else local
        self._removed_agreed += int(tot[2] + tot[4])
        self._removed_pending = 0
        return RelocationCounts(
            moved=int(tot[0]), migrated=int(tot[1]), removed=int(tot[2]), clamped=int(tot[3])
        )

    def _set_state(
        self, x, cells, X, ids, fields: dict[str, np.ndarray], presorted: bool = False
    ) -> None:
        """Store particles sorted by (cell, id) and rebuild the cell offsets (local).

        With ``presorted=True`` the caller guarantees the order (and fresh arrays),
        so nothing is sorted or copied. Inside :meth:`_transaction` the version
        advances once, when the block ends.
        """
        if presorted:
            self._x = np.ascontiguousarray(x, dtype=np.float64)
            self._cells = np.ascontiguousarray(cells, dtype=np.int32)
            self._X = np.ascontiguousarray(X, dtype=np.float64)
            self._ids = np.ascontiguousarray(ids, dtype=np.int64)
            self._fields = {k: np.ascontiguousarray(v) for k, v in fields.items()}
        else:
            # A counting sort by cell, then by id inside each cell (compiled; linear on
            # the nearly sorted data of a relocation). It also gives the offsets.
            sorted_ = kernels.cell_id_order(cells, ids, self._loc.num_owned)
            if sorted_ is None:  # pragma: no cover - callers pass owned cells only
                raise RuntimeError(f"particles in cells outside 0..{self._loc.num_owned - 1}")
            order, offsets = sorted_
            self._x = np.ascontiguousarray(np.take(x, order, axis=0), dtype=np.float64)
            self._cells = np.ascontiguousarray(np.take(cells, order), dtype=np.int32)
            self._X = np.ascontiguousarray(np.take(X, order, axis=0), dtype=np.float64)
            self._ids = np.ascontiguousarray(np.take(ids, order), dtype=np.int64)
            self._fields = {
                k: np.ascontiguousarray(np.take(v, order, axis=0)) for k, v in fields.items()
            }
            self._offsets = offsets
        if presorted:
            counts = np.bincount(self._cells, minlength=self._loc.num_owned)
            self._offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self._state_changed()

    def _state_changed(self) -> None:
        """Record that the particle arrays were replaced.

        Inside :meth:`_transaction` the version advances once, when the block ends;
        outside, now.
        """
        txn = getattr(self, "_txn", None)
        if txn is not None:
            txn[0] = True
        else:
            self._changed()

    def _changed(self) -> None:
        self.version += 1

    def _capture(self, copy: bool) -> tuple:
        """Everything a relocation changes (local).

        With ``copy`` the arrays that can be written in place (positions through the x
        setter, field values) are copied; the others are replaced, never written, by the
        operations.
        """
        x, fields = self._x, dict(self._fields)
        if copy:
            x, fields = x.copy(), {k: v.copy() for k, v in fields.items()}
        return (
            x, self._cells, self._X, self._ids, fields, dict(self._defaults),
            self._offsets, self._next_id, self._removed_agreed, self._removed_pending,
        )  # fmt: skip

    def _put_back(self, saved: tuple) -> None:
        (
            self._x, self._cells, self._X, self._ids, self._fields, self._defaults,
            self._offsets, self._next_id, self._removed_agreed, self._removed_pending,
        ) = saved  # fmt: skip

    def _snapshot(self) -> tuple:
        """Everything a relocation changes, with copies of what can be written in place.

        Local. For a time loop that moves the particles tentatively (a predictor) and then
        starts again from the same state; see :meth:`_restore`.
        """
        return self._capture(copy=True)

    def _restore(self, snap: tuple) -> None:
        """Put back a :meth:`_snapshot` (local; every rank restores its own).

        The snapshot can be restored again.

        The version advances (it is never put back): data cached for the tentative
        state, such as the quadrature state and the weights, is then seen as stale.
        """
        x, cells, X, ids, fields, defaults, *rest = snap
        self._put_back(
            (
                x.copy(),
                cells,
                X,
                ids,
                {k: v.copy() for k, v in fields.items()},
                dict(defaults),
                *rest,
            )
        )
        self._changed()

    def _agree_layout(self) -> None:
        """Agree on the empty cells of the current layout (collective; one allreduce).

        Every rank, or none, then refuses to assemble with them.
        """
        from mpic_fenicsx.quadrature.state import quadrature_state

        quadrature_state(self).agree_empty_cells()

    def _check_points(self, points: npt.ArrayLike, name: str) -> np.ndarray:
        try:
            x = np.asarray(points, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise TypeError(
                f"{name} must be an array of floats, got {type(points).__name__}"
            ) from e
        gdim = self.mesh.geometry.dim
        if x.ndim == 1 and x.size == 0:
            x = x.reshape(0, gdim)
        # One point per row: (n, gdim), or (n, 3) with zero trailing coordinates. A
        # DOLFINx-style array (one coordinate per row, as x in interpolate callbacks)
        # cannot be told from that by its shape when it has 2 or 3 points; with more
        # its shape gives it away, and its rows of coordinates are then named.
        transposed = x.ndim == 2 and x.shape[0] in (gdim, 3) and x.shape[1] not in (gdim, 3)
        if x.ndim != 2 or x.shape[1] not in (gdim, 3):
            hint = (
                f"; it looks like one coordinate per row (DOLFINx's x[i]): pass {name}.T"
                if transposed
                else ""
            )
            raise ValueError(
                f"{name} must have shape (n, {gdim}) or (n, 3), one point per row, got "
                f"{x.shape}{hint}"
            )
        if x.shape[1] == 3 and gdim < 3:
            extra = x[:, gdim:]
            off = np.flatnonzero(np.any(extra != 0.0, axis=1))
            if len(off):
                i = int(off[0])
                hint = (
                    f"; if {name} holds one coordinate per row (DOLFINx's x[i], shape "
                    f"({x.shape[0]}, n)), "
                    f"pass {name}.T"
                    if x.shape[0] in (gdim, 3)
                    else ""
                )
                raise ValueError(
                    f"{name} has {len(off)} point(s) off the {gdim}D mesh's plane (a nonzero "
                    "coordinate "
                    f"beyond {gdim}), e.g. {name}[{i}] = {x[i].tolist()}; pass (n, {gdim}) "
                    f"positions{hint}"
                )
            x = np.ascontiguousarray(x[:, :gdim])
        if np.isfinite(x.sum()):  # a sum is finite only if every term is (one pass, no mask)
            return x
        bad = ~np.isfinite(x).all(axis=1)
        if bad.any():
            i = int(np.nonzero(bad)[0][0])
            raise ValueError(
                f"{name} has {int(bad.sum())} non-finite position(s), e.g. {name}[{i}] = "
                f"{x[i].tolist()}"
            )
        return x
