"""Moment completion: particles that make every cell's ``moment:k`` fit feasible.

A cell's ``moment:k`` fit (non-negative weights that integrate ``P_k`` exactly) has no
solution when its particles do not surround the cell's moments well enough (too few
particles, or all of them on one side). The swarm then falls back to Voronoi weights
there, which integrate only constants exactly.

Completion adds, to each such cell, one particle at every point of a positive Gauss
rule exact for the cell's moments and for the products of its basis (degree 2k,
:func:`completion_rule`). Those particles alone carry a non-negative exact solution
(the rule's own weights, the old particles at 0), so the fit of the completed cell is
feasible by construction; since the points are unisolvent for P_k, the feasible set is
not just that one vertex (a minimal rule of degree k gave cells that the fit's solver,
in floating point, could not tell from infeasible). The moment fit then chooses the
weights closest to uniform among all the cell's particles. No particle is moved; the new
ones are material particles like the others from then on (advected, deleted by population
control where crowded).

The alternative, ``mode="move"``, adds particles only where a cell has fewer particles
than the rule has points: the cell's particle nearest to each rule point (distinct
particles, rule points in order) is moved onto it. The fit is then
feasible just the same, but each moved particle's history is carried up to a cell size
away from where the flow put it (``benchmarks/completion.py`` measures both).

A new particle copies every field of the nearest particle of its cell (physical
distance, ties to the smallest id), the rule population control's splits follow: a
material index is copied exactly and a history variable (stress, plastic strain) keeps
the value of an actual particle. Its id follows the ids of the run in the global order
of (parent id, rule point), so the result does not depend on the partition.

Collective (:func:`complete_moments`).
"""

from __future__ import annotations

from mpi4py import MPI

import numpy as np

from mpic_fenicsx.parallel import agreed
from mpic_fenicsx.quadrature import weights as qweights
from mpic_fenicsx.swarm.locate import expand_csr

__all__ = ["complete_moments", "completion_rule"]


def completion_rule(geom, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The rule whose points complete a cell for ``moment:k``. Not collective.

    A positive rule exact for ``|det J|`` times polynomials of degree ``2k``: it
    integrates the cell's moments exactly (so its weights are a solution), and its
    points are unisolvent for ``P_k`` (the Gram matrix of the basis under the rule is
    the exact one, positive definite), so any small change of the other particles'
    weights can be absorbed by these: the feasible set has an interior, and the fit
    finds a solution numerically, not only in exact arithmetic.

    Raises:
        RuntimeError: the rule has a non-positive weight (it then proves nothing).
    """
    pts, wts = qweights._geometry_degree_rule(geom, extra=2 * int(k))
    if not np.all(np.asarray(wts) > 0.0):  # pragma: no cover - basix's rules are positive
        raise RuntimeError(
            f"the degree-{k} moment rule on {geom.basix_cell.name} has non-positive weights"
        )
    return np.asarray(pts, dtype=np.float64), np.asarray(wts, dtype=np.float64)


def _nearest_in_cell(swarm, cells: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Index of the nearest particle of ``cells[i]`` to ``x[i]`` (ties: smallest id)."""
    off = swarm.cell_offsets
    pos, p = expand_csr(off, np.arange(swarm.num_local, dtype=np.int64), cells.astype(np.int64))
    dist = np.sum((x[pos] - swarm.x[p]) ** 2, axis=1)
    o = np.lexsort((swarm.ids[p], dist, pos))
    first_pos, first = np.unique(pos[o], return_index=True)
    src = np.empty(len(cells), dtype=np.int64)
    src[first_pos] = p[o[first]]
    return src


def _assign_in_cell(swarm, failed: np.ndarray, x: np.ndarray, nq: int) -> np.ndarray:
    """For each failed cell, distinct particles for its rule points, greedily.

    Rule point j of every cell (in order j = 0..nq-1, all cells at once) takes the
    nearest particle of its cell not taken by an earlier point (ties: smallest id);
    -1 where the cell has run out of particles.

    Args:
        swarm: The swarm (its cell offsets and positions).
        failed: The cells, shape (nc,).
        x: Physical rule points, shape (nc * nq, gdim), cell-major.
        nq: Rule points per cell.
    """
    off = swarm.cell_offsets
    nc = len(failed)
    taken = np.zeros(swarm.num_local, dtype=bool)
    out = np.full(nc * nq, -1, dtype=np.int64)
    pos, p = expand_csr(off, np.arange(swarm.num_local, dtype=np.int64), failed.astype(np.int64))
    for j in range(nq):
        free = ~taken[p]
        q, pp = pos[free], p[free]
        if len(q) == 0:
            break
        dist = np.sum((x[q * nq + j] - swarm.x[pp]) ** 2, axis=1)
        o = np.lexsort((swarm.ids[pp], dist, q))
        first_q, first = np.unique(q[o], return_index=True)
        out[first_q * nq + j] = pp[o[first]]
        taken[pp[o[first]]] = True
    return out


def complete_moments(swarm, ordered_ids, mode: str = "add") -> int:
    """Make every owned cell's ``moment:k`` fit feasible (collective).

    ``mode="add"`` adds a particle at every point of the rule of the cell's moments;
    ``mode="move"`` moves the cell's particles nearest to the rule points onto them
    (no new particle; one is added only where the cell has fewer particles than the
    rule has points). Does nothing (and communicates once) unless the swarm's weight
    scheme is ``moment:k``. Empty cells are left to injection.

    Args:
        swarm: The swarm (inside its transaction: population control's apply).
        ordered_ids: ``ordered_ids(swarm, kind, a, b)`` giving new ids in the global
            order of the keys (collective), as population control's.
        mode: ``"add"`` or ``"move"``.

    Returns:
        Number of particles added (``"add"``) or moved (``"move"``) on this rank.
    """
    comm = swarm.comm
    with agreed(comm, "population control (moment completion)"):
        name, k = qweights._parse(qweights.weight_scheme(swarm))
        failed = np.zeros(0, np.int32)
        if name == "moment":
            _, failed = qweights.moment_weights(swarm, int(k), return_cells=True)
            failed = failed[swarm.particles_per_cell[failed] > 0]
    if not comm.allreduce(len(failed) > 0, op=MPI.LOR):
        return 0
    with agreed(comm, "population control (moment completion)"):
        geom = swarm.locator.geom
        pts, _ = completion_rule(geom, int(k))
        nq = len(pts)
        cells = np.repeat(failed, nq).astype(np.int32)
        j = np.tile(np.arange(nq, dtype=np.int64), len(failed))
        X = np.tile(pts, (len(failed), 1))
        x = geom.push_forward(cells, X) if len(cells) else np.zeros((0, geom.gdim))
        moved = 0
        if mode == "move":
            who = _assign_in_cell(swarm, failed, x, nq)
            hit = who >= 0
            xs, Xs = swarm._x.copy(), swarm._X.copy()  # replaced, never written in place
            xs[who[hit]], Xs[who[hit]] = x[hit], X[hit]
            swarm._set_state(xs, swarm._cells, Xs, swarm._ids, dict(swarm._fields), presorted=True)
            moved = int(hit.sum())
            cells, j, X, x = cells[~hit], j[~hit], X[~hit], x[~hit]
        src = _nearest_in_cell(swarm, cells, x) if len(cells) else np.zeros(0, np.int64)
        pid = swarm.ids[src]
    ids = ordered_ids(swarm, np.full(len(cells), 2, np.int64), pid, j)
    with agreed(comm, "population control (moment completion)"):
        fields = {key: v[src] for key, v in swarm.fields.items()}
        swarm._edit_located(None, x, cells, X, ids, fields)
    return moved if mode == "move" else len(cells)
