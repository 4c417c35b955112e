"""Reference-cell layouts for filling a mesh with particles.

Random draws come from a counter-based hash of (seed, original cell index, particle
number), so a filled swarm is the same whatever the number of MPI ranks.
"""

from __future__ import annotations

import basix
import numpy as np
import numpy.typing as npt

__all__ = [
    "LAYOUTS",
    "check_seed",
    "hashed_uniform",
    "random_reference_points",
    "regular_reference_points",
]

LAYOUTS = ("random", "regular")

_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_GOLD = np.uint64(0x9E3779B97F4A7C15)


def _splitmix64(z: npt.NDArray[np.uint64]) -> npt.NDArray[np.uint64]:
    with np.errstate(over="ignore"):
        return _splitmix64_inplace(z + _GOLD)


def _splitmix64_inplace(z: npt.NDArray[np.uint64]) -> npt.NDArray[np.uint64]:
    """The splitmix64 finaliser of ``z`` (already offset by the golden ratio), in place."""
    with np.errstate(over="ignore"):
        if np.ndim(z) == 0:
            z = (z ^ (z >> np.uint64(30))) * _M1
            z = (z ^ (z >> np.uint64(27))) * _M2
            return z ^ (z >> np.uint64(31))
        t = z >> np.uint64(30)
        z ^= t
        z *= _M1
        np.right_shift(z, np.uint64(27), out=t)
        z ^= t
        z *= _M2
        np.right_shift(z, np.uint64(31), out=t)
        z ^= t
        return z


def check_seed(seed, name: str = "seed") -> int:
    """A random seed as a Python int in ``[0, 2**64)`` (the hash works on 64-bit words).

    Not collective.

    Raises:
        TypeError: not an integer (floats, strings and bools are refused rather than
            truncated or parsed).
        ValueError: negative, or 2**64 or more.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise TypeError(
            f"{name} must be an int in [0, 2**64), got {name}={seed!r} ({type(seed).__name__})"
        )
    seed = int(seed)
    if not 0 <= seed < 2**64:
        raise ValueError(f"{name} must be an int in [0, 2**64), got {name}={seed}")
    return seed


def hashed_uniform(
    seed: int, keys: npt.NDArray[np.integer], ncols: int, stream: int = 0
) -> np.ndarray:
    """Uniform numbers in [0, 1) that depend only on (seed, stream, key, column).

    Not collective.

    Args:
        seed: User seed, an int in ``[0, 2**64)``.
        keys: Integer key per row (e.g. global particle slot), shape (n,).
        ncols: Numbers per row.
        stream: Independent stream number (different uses of the same seed).

    Returns:
        Array of shape (n, ncols).

    Raises:
        TypeError, ValueError: see :func:`check_seed`.
    """
    seed = check_seed(seed)
    stream = check_seed(stream, "stream")
    keys = np.asarray(keys)
    with np.errstate(over="ignore"):
        base = _splitmix64(np.uint64(seed) * _M1 + np.uint64(stream) * _M2)
        z = np.empty((len(keys), ncols), dtype=np.uint64)
        np.add(
            (keys.astype(np.uint64) * np.uint64(ncols))[:, None],
            np.arange(ncols, dtype=np.uint64),
            out=z,
        )
        z ^= base
        z += _GOLD
        _splitmix64_inplace(z)  # one (n, ncols) array throughout
        z >>= np.uint64(11)
    u = z.astype(np.float64)
    u *= 1.0 / 9007199254740992.0
    return u


def _simplex_from_cube(cell: basix.CellType, U: np.ndarray) -> np.ndarray:
    """Map uniform points of the unit cube uniformly onto the reference simplex."""
    if cell == basix.CellType.triangle:
        X = U.copy()
        flip = X.sum(axis=1) > 1.0
        X[flip] = 1.0 - X[flip]
        return X
    if cell == basix.CellType.tetrahedron:
        # The sorted coordinates s0 <= s1 <= s2 by a three-element sorting network
        # (the same values as np.sort along rows, without its per-row overhead).
        a, b, c = U[:, 0], U[:, 1], U[:, 2]
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        s0, t = np.minimum(lo, c), np.maximum(lo, c)
        s1, s2 = np.minimum(t, hi), np.maximum(t, hi)
        X = np.empty_like(U)
        X[:, 0] = s0
        np.subtract(s1, s0, out=X[:, 1])
        np.subtract(s2, s1, out=X[:, 2])
        return X
    return U


def random_reference_points(
    cell: basix.CellType, tdim: int, seed: int, keys: np.ndarray
) -> np.ndarray:
    """One uniformly random reference point per key (rank-independent).

    Not collective.
    """
    return _simplex_from_cube(cell, hashed_uniform(seed, keys, tdim))


def _kuhn_centroids(tdim: int, k: int) -> np.ndarray:
    """Centroids of the k**tdim equal-volume simplices of the reference simplex.

    The reference simplex is the affine image X = (y1 - y2, ..., y_{d-1} - y_d, y_d) of
    the Kuhn simplex 1 >= y1 >= ... >= yd >= 0, which Freudenthal's triangulation of the
    k-refined unit cube splits into k**d congruent-volume simplices.
    """
    import itertools

    corners = np.stack(np.meshgrid(*([np.arange(k)] * tdim), indexing="ij"), axis=-1).reshape(
        -1, tdim
    )
    pts = []
    for perm in itertools.permutations(range(tdim)):
        # vertices corner + e_{p1}, corner + e_{p1} + e_{p2}, ...: centroid offset
        off = np.zeros(tdim)
        for j, axis in enumerate(perm):
            off[axis] = (tdim - j) / (tdim + 1)
        c = (corners + off) / k
        keep = np.all(np.diff(c, axis=1) < 0, axis=1)  # strictly inside y1 > y2 > ...
        pts.append(c[keep])
    y = np.concatenate(pts)
    X = np.empty_like(y)
    X[:, :-1] = y[:, :-1] - y[:, 1:]
    X[:, -1] = y[:, -1]
    order = np.lexsort(X.T[::-1])
    return X[order]


def regular_reference_points(cell: basix.CellType, tdim: int, per_cell: int) -> np.ndarray:
    """A regular layout of per_cell = k**tdim points in the reference cell.

    Not collective.

    Quadrilaterals and hexahedra get the k**tdim cell-centred grid points; simplices
    get the centroids of the k**tdim equal-volume sub-simplices of Freudenthal's
    subdivision. In both cases every point stands for the same reference volume, so
    volume weights are the natural weights of a regular layout.

    Raises:
        ValueError: if per_cell is not a perfect tdim-th power.
    """
    k = round(per_cell ** (1.0 / tdim))
    if k**tdim != per_cell:
        lo = max(int(np.floor(per_cell ** (1.0 / tdim))), 1)
        raise ValueError(
            f"layout='regular' needs per_cell to be a perfect power k**{tdim}, got "
            f"per_cell={per_cell}; "
            f"use e.g. {lo**tdim} or {(lo + 1) ** tdim}, or layout='random'"
        )
    if cell in (basix.CellType.triangle, basix.CellType.tetrahedron):
        return _kuhn_centroids(tdim, k)
    g = (np.arange(k) + 0.5) / k
    return np.stack(np.meshgrid(*([g] * tdim), indexing="ij"), axis=-1).reshape(-1, tdim)
