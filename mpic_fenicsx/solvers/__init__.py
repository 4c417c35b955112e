"""Solvers: linear constraints by reduction, boundary conditions, Stokes flow."""

from __future__ import annotations

from mpic_fenicsx.solvers.bcs import (
    BoundaryCondition,
    Periodic,
    free_slip,
    no_slip,
    periodic_x,
    prescribed_velocity,
    simple_shear,
)
from mpic_fenicsx.solvers.constraints import DofLayout, LinearConstraint, periodic_constraint
from mpic_fenicsx.solvers.stokes import ELEMENT_PAIRS, StokesSolver

__all__ = [
    "ELEMENT_PAIRS",
    "BoundaryCondition",
    "DofLayout",
    "LinearConstraint",
    "Periodic",
    "StokesSolver",
    "free_slip",
    "no_slip",
    "periodic_constraint",
    "periodic_x",
    "prescribed_velocity",
    "simple_shear",
]
