"""Velocity/pressure element pairs of the Stokes solver and the refusal of unstable ones.

The solver is :class:`~mpic_fenicsx.solvers.stokes.StokesSolver`; a pair that is not
inf-sup stable raises ``ValueError``.

Stable pairs (Boffi, Brezzi & Fortin 2013): Taylor-Hood ``P_k-P_{k-1}`` (k >= 2),
``P_k-P_{k-2}disc`` (P2-P0, P3-P1disc) on simplices, ``Q_k-P_{k-1}disc`` (Q2-P1disc)
on quadrilaterals and hexahedra. Refused: equal-order continuous pairs, P1-P0, Q1-P0,
and ``P_k-P_{k-1}disc`` on simplices (P2-P1disc: stable only for k >= 4 on special
meshes, Scott & Vogelius 1985).
"""

from __future__ import annotations

import basix

__all__ = ["ELEMENT_PAIRS", "check_pair"]

#: Named velocity/pressure element pairs: ((family, degree), (family, degree)).
ELEMENT_PAIRS = {
    "P2-P1": (("Lagrange", 2), ("Lagrange", 1)),  # Taylor-Hood (Q2-Q1 on quadrilaterals)
    "taylor-hood": (("Lagrange", 2), ("Lagrange", 1)),
    "P3-P2": (("Lagrange", 3), ("Lagrange", 2)),
    "P2-P0": (("Lagrange", 2), ("DG", 0)),
    "Q2-P1disc": (("Lagrange", 2), ("DPC", 1)),  # quadrilaterals / hexahedra only
    "P3-P1disc": (("Lagrange", 3), ("DG", 1)),
}


def check_pair(fu: str, ku: int, fp: str, kp: int, cell: basix.CellType) -> None:
    """Refuse element pairs that are not inf-sup stable or do not exist on the cell.

    Never communicates.

    Args:
        fu: Velocity family (must be continuous Lagrange).
        ku: Velocity degree.
        fp: Pressure family (``"Lagrange"``, ``"DG"`` or ``"DPC"``).
        kp: Pressure degree.
        cell: The basix cell type of the mesh.

    Raises:
        ValueError: The pair is not inf-sup stable or does not exist on ``cell``,
            naming the pair.
    """
    pair = f"(({fu!r}, {ku}), ({fp!r}, {kp}))"
    if fu not in ("Lagrange", "P", "CG", "Q"):
        raise ValueError(
            f"elements={pair}: the velocity must be a continuous Lagrange element, got {fu!r}"
        )
    if fp in ("Lagrange", "P", "CG", "Q") and kp >= ku:
        raise ValueError(
            f"elements={pair}: equal-order (or higher-order) continuous pressure is not "
            "inf-sup stable (the pressure would show spurious modes); use 'P2-P1' "
            "(Taylor-Hood), 'P3-P2' or 'P2-P0'"
        )
    simplex = cell in (basix.CellType.triangle, basix.CellType.tetrahedron)
    if fp == "DPC" and simplex:
        raise ValueError(
            f"elements={pair}: DPC pressures exist on quadrilaterals/hexahedra only, not on "
            f"{cell.name}; use 'P2-P0' or 'P2-P1' on simplices"
        )
    # discontinuous pressures: P_k-P_{k-2}disc (P2-P0, P3-P1disc) and Q_k-P_{k-1}disc are
    # stable; P_k-P_{k-1}disc on simplices (P2-P1disc) is not for k < 4 in 2D (Scott-Vogelius
    # needs special meshes), nor Q1-P0
    if fp == "DPC" and (ku < 2 or kp > ku - 1):
        raise ValueError(
            f"elements={pair}: a DPC{kp} pressure with a Q{ku} velocity is not inf-sup stable; "
            "use 'Q2-P1disc'"
        )
    if fp == "DG" and kp > ku - 2:
        raise ValueError(
            f"elements={pair}: a discontinuous degree-{kp} pressure with a degree-{ku} "
            "velocity is not inf-sup stable (P2-P1disc locks or shows spurious pressure "
            "modes); use 'P2-P0' (or 'P3-P1disc'), or 'Q2-P1disc' on quadrilaterals"
        )
