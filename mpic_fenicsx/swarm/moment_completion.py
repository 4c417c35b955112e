"""Moment completion: particles that make every cell's ``moment:k`` fit feasible.

A cell's ``moment:k`` fit (non-negative weights that integrate ``P_k`` exactly) has no
solution when its particles do not surround the cell's moments well enough (too few
particles, or all of them on one side). The swarm then falls back to Voronoi weights
there, which integrate only constants exactly.

Completion adds, to each such cell, one particle at every point of the positive rule
that defines the cell's moments (:func:`~mpic_fenicsx.quadrature.weights.moment_weights`
integrates ``q_j |det J|`` with it). Those particles alone carry a non-negative exact
solution (the rule's own weights, the old particles at 0), so the fit of the completed
cell is feasible by construction, and the moment fit then chooses the weights closest to
uniform among all the cell's particles. No particle is moved; the new ones are material
particles like the others from then on (advected, deleted by population control where
crowded).

A new particle copies every field of the nearest particle of its cell (physical
distance, ties to the smallest id), the rule population control's splits follow: a
material index is copied exactly and a history variable (stress, plastic strain) keeps
the value of an actual particle. Its id follows the ids of the run in the global order
of (parent id, rule point), so the result does not depend on the partition.

Collective (:func:`complete_moments`).
"""

from __future__ import annotations

import numpy as np
from mpi4py import MPI

from mpic_fenicsx.parallel import agreed
from mpic_fenicsx.quadrature import weights as qweights
from mpic_fenicsx.swarm.locate import expand_csr

__all__ = ["complete_moments", "completion_rule"]


def completion_rule(geom, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The rule whose points complete a cell for ``moment:k`` (the rule of its moments).

    Raises:
        RuntimeError: the rule has a non-positive weight (it then proves nothing).
    """
    pts, wts = qweights._geometry_degree_rule(geom, extra=k)
    if not np.all(np.asarray(wts) > 0.0):  # pragma: no cover - basix's rules are positive
        raise RuntimeError(f"the degree-{k} moment rule on {geom.basix_cell.name} has non-positive weights")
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


def complete_moments(swarm, ordered_ids) -> int:
    """Add particles to every owned cell whose ``moment:k`` fit is infeasible (collective).

    Does nothing (and communicates once) unless the swarm's weight scheme is
    ``moment:k``. Empty cells are left to injection.

    Args:
        swarm: The swarm (inside its transaction: population control's apply).
        ordered_ids: ``ordered_ids(swarm, kind, a, b)`` giving new ids in the global
            order of the keys (collective), as population control's.

    Returns:
        Number of particles added on this rank.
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
        src = _nearest_in_cell(swarm, cells, x) if len(cells) else np.zeros(0, np.int64)
        pid = swarm.ids[src]
    ids = ordered_ids(swarm, np.full(len(cells), 2, np.int64), pid, j)
    with agreed(comm, "population control (moment completion)"):
        fields = {key: v[src] for key, v in swarm.fields.items()}
        swarm._edit_located(None, x, cells, X, ids, fields)
    return len(cells)
