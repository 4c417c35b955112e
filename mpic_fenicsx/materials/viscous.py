"""Linear viscous (Newtonian) rheology on particle arrays.

``tau = 2 eta D`` (seed eq. 14, viscous part) with ``eta`` [Pa s] constant per material.

Nothing here communicates: every function works on the particle arrays it is given.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

__all__ = ["lookup", "viscosity", "viscous_stress"]


def lookup(material: npt.ArrayLike, table: npt.ArrayLike, name: str = "parameter") -> np.ndarray:
    """Per-particle value ``table[material]`` (vectorised dispatch by material index).

    Args:
        material: (n,) integer material index per particle.
        table: (n_materials, ...) per-material values.
        name: What the table holds (for the error message).

    Returns:
        (n, ...) array.

    Raises:
        ValueError: an index is outside ``[0, n_materials)``.
    """
    m = np.asarray(material)
    if m.size and not np.issubdtype(m.dtype, np.integer):
        mi = np.rint(m).astype(np.int64)
        if np.any(mi != m):
            raise ValueError(f"material indices must be integers, got {m[mi != m][:5]}")
        m = mi
    table = np.asarray(table)
    if m.size and (m.min() < 0 or m.max() >= len(table)):
        bad = m[(m < 0) | (m >= len(table))]
        raise ValueError(
            f"material index out of range for {name}: got {np.unique(bad)[:10]}, "
            f"valid indices are 0..{len(table) - 1}"
        )
    return table[m]


def viscosity(material: npt.ArrayLike, eta: npt.ArrayLike) -> np.ndarray:
    """Shear viscosity ``eta`` [Pa s] per particle from the per-material values."""
    return np.asarray(lookup(material, np.asarray(eta, dtype=np.float64), "eta"), dtype=np.float64)


def viscous_stress(eta: npt.ArrayLike, D: npt.ArrayLike) -> np.ndarray:
    """Deviatoric viscous stress ``2 eta D`` [Pa], (n, d, d); ``D`` [1/s] (n, d, d)."""
    return 2.0 * np.asarray(eta, dtype=np.float64)[:, None, None] * np.asarray(D, dtype=np.float64)
