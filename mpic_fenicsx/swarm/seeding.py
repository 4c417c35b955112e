"""Reference-cell layouts for filling a mesh with particles.

Random draws come from a counter-based hash of (seed, original cell index, particle
number), so a filled swarm is the same whatever the number of MPI ranks.
"""

from __future__ import annotations

import basix
import numpy as np
import numpy.typing as npt

__all__ = ["LAYOUTS", "hashed_uniform", "random_reference_points", "regular_reference_points"]

LAYOUTS = ("random", "regular")

_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_GOLD = np.uint64(0x9E3779B97F4A7C15)


def _splitmix64(z: npt.NDArray[np.uint64]) -> npt.NDArray[np.uint64]:
    with np.errstate(over="ignore"):
        z = z + _GOLD
        z = (z ^ (z >> np.uint64(30))) * _M1
        z = (z ^ (z >> np.uint64(27))) * _M2
        return z ^ (z >> np.uint64(31))


def hashed_uniform(seed: int, keys: npt.NDArray[np.integer], ncols: int, stream: int = 0) -> np.ndarray:
    """Uniform numbers in [0, 1) that depend only on (seed, stream, key, column).

    Args:
        seed: User seed.
        keys: Integer key per row (e.g. global particle slot), shape (n,).
        ncols: Numbers per row.
        stream: Independent stream number (different uses of the same seed).

    Returns:
        Array of shape (n, ncols).
    """
    k = np.asarray(keys, dtype=np.uint64)[:, None] * np.uint64(ncols) + np.arange(ncols, dtype=np.uint64)
    with np.errstate(over="ignore"):
        base = _splitmix64(np.uint64(seed) * _M1 + np.uint64(stream) * _M2)
        z = _splitmix64(k ^ base)
    return (z >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)


def _simplex_from_cube(cell: basix.CellType, U: np.ndarray) -> np.ndarray:
    """Map uniform points of the unit cube uniformly onto the reference simplex."""
    if cell == basix.CellType.triangle:
        X = U.copy()
        flip = X.sum(axis=1) > 1.0
        X[flip] = 1.0 - X[flip]
        return X
    if cell == basix.CellType.tetrahedron:
        s = np.sort(U, axis=1)
        return np.stack([s[:, 0], s[:, 1] - s[:, 0], s[:, 2] - s[:, 1]], axis=1)
    return U


def random_reference_points(cell: basix.CellType, tdim: int, seed: int, keys: np.ndarray) -> np.ndarray:
    """One uniformly random reference point per key (rank-independent)."""
    return _simplex_from_cube(cell, hashed_uniform(seed, keys, tdim))


def regular_reference_points(cell: basix.CellType, tdim: int, per_cell: int) -> np.ndarray:
    """A regular sub-grid of per_cell = k**tdim points in the reference cell.

    Quadrilaterals and hexahedra get the k**tdim cell-centred grid points; simplices
    get the same grid mapped by the collapsed (Duffy) coordinate map.

    Raises:
        ValueError: if per_cell is not a perfect tdim-th power.
    """
    k = int(round(per_cell ** (1.0 / tdim)))
    if k**tdim != per_cell:
        lo = max(int(np.floor(per_cell ** (1.0 / tdim))), 1)
        raise ValueError(
            f"layout='regular' needs per_cell to be a perfect power k**{tdim}, got per_cell={per_cell}; "
            f"use e.g. {lo**tdim} or {(lo + 1) ** tdim}, or layout='random'"
        )
    g = (np.arange(k) + 0.5) / k
    U = np.stack(np.meshgrid(*([g] * tdim), indexing="ij"), axis=-1).reshape(-1, tdim)
    if cell == basix.CellType.triangle:
        u, v = U[:, 0], U[:, 1]
        return np.stack([u * (1 - v), v], axis=1)
    if cell == basix.CellType.tetrahedron:
        u, v, w = U[:, 0], U[:, 1], U[:, 2]
        return np.stack([u * (1 - v) * (1 - w), v * (1 - w), w], axis=1)
    return U
