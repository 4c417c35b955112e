"""Weights that reproduce each phase's volume in every cell.

Random particles realise the phase fractions of a cell only on average: a cell cut by an
inclusion boundary may hold 5 of 9 particles in the inclusion while 40 % of its volume
is inclusion, and a stiff phase that is over-represented by a few per cent makes a whole
RVE measurably stiffer. When the exact phase fraction of every cell is known (from the
phase geometry, :func:`mpic_fenicsx.multiscale.cells.cell_phase_fractions`), the weights
of the swarm's scheme are corrected per cell and phase:

``w_p <- w_p * phi_{K,i} W_K / S_{K,i}`` for particle p of phase i in cell K, with
``W_K`` the cell's total weight and ``S_{K,i}`` the weight of its phase-i particles.

Each phase then carries exactly ``phi_{K,i} W_K`` (its volume when the scheme sums to
the cell volume, as every scheme does), the cell's total is unchanged, and weights stay
non-negative. In cells of one phase nothing changes; in cut cells polynomial exactness
beyond constants is traded for the phase volumes. A phase whose particles in a cell all
carry weight 0 (a ``moment:k`` fit may set a particle's weight to 0) gets its volume in
equal shares among them. A phase with volume in a cell but no particle there cannot be
represented: its volume goes to the cell's other phases in proportion (the total stays
exact) and the cell is counted as a miss.

The fractions belong to the particle layout they were set for (the cell of each
particle): a swarm whose particles move with the mesh (``geometry_changed(follow=True)``,
the RVE's ``mode="follow"``) keeps them; a relocation to other cells drops them (their
materials moved), with a ``RuntimeWarning``.

Nothing here communicates.
"""

from __future__ import annotations

import warnings

import numpy as np
import numpy.typing as npt

__all__ = ["apply_phase_fractions", "clear_phase_fractions", "set_phase_fractions"]

_KEY = "phase_fractions"


def set_phase_fractions(swarm, field: str, fractions: npt.ArrayLike) -> None:
    """Make the swarm's weights reproduce the given phase fraction of every owned cell.

    Not collective.

    Args:
        swarm: The swarm.
        field: Name of its int32 field of phase indices (0..nphases-1).
        fractions: Shape (num_owned_cells, nphases): the volume fraction of each phase
            in each owned cell (rows sum to 1).

    Raises:
        ValueError: no such int32 field, a wrong shape, negative or non-finite
            fractions, rows that do not sum to 1, or a particle phase index outside
            0..nphases-1.
    """
    if (
        field not in swarm.fields
        or swarm.fields[field].dtype != np.int32
        or swarm.fields[field].ndim != 1
    ):
        raise ValueError(
            f"phase field {field!r} must be a scalar int32 particle field of the swarm"
        )
    phi = np.asarray(fractions, dtype=np.float64)
    nown = swarm.locator.num_owned
    if phi.ndim != 2 or phi.shape[0] != nown or phi.shape[1] < 1:
        raise ValueError(
            f"fractions must have shape ({nown}, nphases) (one row per owned cell), got {phi.shape}"
        )
    if not np.all(np.isfinite(phi)) or phi.min() < 0.0:
        raise ValueError("fractions must be finite and non-negative")
    rows = phi.sum(axis=1)
    bad = np.flatnonzero(np.abs(rows - 1.0) > 1e-9)
    if len(bad):
        raise ValueError(
            f"the fractions of owned cell {int(bad[0])} sum to {rows[bad[0]]!r}, not 1"
        )
    ph = swarm.fields[field]
    if len(ph) and (ph.min() < 0 or ph.max() >= phi.shape[1]):
        raise ValueError(
            f"particle phase index {int(ph.max()) if ph.max() >= phi.shape[1] else int(ph.min())} "
            f"is outside 0..{phi.shape[1] - 1}"
        )
    swarm._attached[_KEY] = (field, phi, swarm.cell_offsets)
    swarm._changed()


def clear_phase_fractions(swarm) -> None:
    """Stop correcting the weights for phase fractions (not collective)."""
    if swarm._attached.pop(_KEY, None) is not None:
        swarm._changed()


def apply_phase_fractions(swarm, w: np.ndarray) -> tuple[np.ndarray, int]:
    """The weights corrected for the phase fractions set on the swarm.

    Not collective.

    Returns:
        (weights, number of local cells with a phase that has volume but no particle).
        The weights are returned unchanged when no fractions are set.
    """
    spec = swarm._attached.get(_KEY)
    if spec is None:
        return w, 0
    field, phi, offsets = spec
    if offsets is not swarm.cell_offsets:
        del swarm._attached[_KEY]
        warnings.warn(
            "the phase fractions set on this swarm belong to an earlier particle layout (particles "
            "changed cells); the weights are no longer corrected for them: set them again "
            "(mpic_fenicsx.quadrature.phase_volumes.set_phase_fractions)",
            RuntimeWarning,
            stacklevel=3,
        )
        return w, 0
    nown, nph = phi.shape
    n = int(offsets[nown])
    cells = swarm.cells[:n]
    ph = swarm.fields[field][:n].astype(np.int64)
    key = cells.astype(np.int64) * nph + ph
    S = np.bincount(key, weights=w[:n], minlength=nown * nph).reshape(nown, nph)
    W = S.sum(axis=1)
    # a phase whose particles in a cell all carry weight 0 (a moment fit may put a
    # particle at 0) shares its volume among them equally
    count = np.bincount(key, minlength=nown * nph).reshape(nown, nph)
    zero = (S <= 0.0) & (count > 0) & (phi > 0.0) & (W > 0.0)[:, None]
    base = np.array(w[:n], dtype=np.float64, copy=True)
    if zero.any():
        base = np.where(zero.reshape(-1)[key], 1.0, base)
        S = np.bincount(key, weights=base, minlength=nown * nph).reshape(nown, nph)
    has = S > 0.0
    # volume of phases without a weighted particle goes to the present ones, in proportion
    present = np.where(has, phi, 0.0)
    tot = present.sum(axis=1)
    miss = (phi > 0.0) & ~has
    misses = int(np.count_nonzero(miss.any(axis=1) & (tot > 0.0)))
    scale = np.divide(1.0, tot, out=np.zeros_like(tot), where=tot > 0.0)
    target = present * (scale * W)[:, None]
    factor = np.divide(target, S, out=np.ones_like(S), where=has)
    out = np.array(w, dtype=np.float64, copy=True)
    out[:n] = base * factor.reshape(-1)[key]
    return out, misses
