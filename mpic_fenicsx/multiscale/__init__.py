"""Multiscale (FE²) particle-in-cell: RVEs on micro particles and RVE-backed macro materials.

Asgari & Moresi (2012), section 4: :mod:`.rve` (BCs from F_macro, homogenized
stress and consistent tangent), :mod:`.cells` (DP/TRIP unit cells, image phase maps, gmsh
body-fitted cells), :mod:`.fe2` (a macro material whose particles own RVEs).
"""

from mpic_fenicsx.multiscale.cells import MESHES_DIR, mesh_from_geo
from mpic_fenicsx.multiscale.rve import (
    DP_FRACTIONS,
    RVE,
    TRIP_FRACTIONS,
    RVEResult,
    check_deformation_gradient,
    dp_unit_cell,
    embed,
    first_pk_tangent_to_spatial,
    phase_fractions,
    phase_from_image,
    trip_unit_cell,
)

__all__ = [
    "DP_FRACTIONS",
    "MESHES_DIR",
    "RVE",
    "TRIP_FRACTIONS",
    "RVEResult",
    "check_deformation_gradient",
    "dp_unit_cell",
    "embed",
    "first_pk_tangent_to_spatial",
    "mesh_from_geo",
    "phase_fractions",
    "phase_from_image",
    "trip_unit_cell",
]
