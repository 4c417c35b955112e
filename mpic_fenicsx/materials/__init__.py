"""Constitutive updates on particle arrays (vectorised numpy, no mesh).

Modules: :mod:`.tensors` (invariants, deviators, Jaumann rotation, Voigt/Mandel maps),
:mod:`.viscous`, :mod:`.maxwell` (Moresi et al. 2003 viscoelasticity with an elastic
time step and a moving-window stress history), :mod:`.plasticity` (Drucker-Prager /
von Mises yield as a viscosity cap, strain softening) and :mod:`.composite`
(per-particle material index dispatch, the fields a scene needs, and the UFL viscosity
for Newton).  See ``docs/theory_stokes.md`` for the equation -> function map.

Nothing here communicates: every function works on the particle arrays it is given.
"""

from __future__ import annotations

from mpic_fenicsx.materials.composite import Material, Rheology
from mpic_fenicsx.materials.maxwell import (
    discrete_relaxation_time,
    effective_viscosity,
    elastic_time_step,
    history_coefficient,
    history_stress_term,
    history_weight,
    maxwell_stress,
    update_history,
)
from mpic_fenicsx.materials.plasticity import (
    drucker_prager_from_angle,
    plastic_strain_rate,
    softened,
    softening_fraction,
    update_plastic_strain,
    yield_stress,
    yield_viscosity,
    yield_viscosity_derivatives,
)
from mpic_fenicsx.materials.tensors import (
    deviator,
    double_contraction,
    invariant_II,
    jaumann_rotate,
    mandel_to_tensor,
    mandel_to_tensor4,
    rotation_exponential,
    skew,
    sym,
    tensor4_to_mandel,
    tensor4_to_voigt,
    tensor_to_mandel,
    tensor_to_voigt,
    voigt_to_tensor,
    voigt_to_tensor4,
)
from mpic_fenicsx.materials.viscous import lookup, viscosity, viscous_stress

__all__ = [
    "Material",
    "Rheology",
    "deviator",
    "discrete_relaxation_time",
    "double_contraction",
    "drucker_prager_from_angle",
    "effective_viscosity",
    "elastic_time_step",
    "history_coefficient",
    "history_stress_term",
    "history_weight",
    "invariant_II",
    "jaumann_rotate",
    "lookup",
    "mandel_to_tensor",
    "mandel_to_tensor4",
    "maxwell_stress",
    "plastic_strain_rate",
    "rotation_exponential",
    "skew",
    "softened",
    "softening_fraction",
    "sym",
    "tensor4_to_mandel",
    "tensor4_to_voigt",
    "tensor_to_mandel",
    "tensor_to_voigt",
    "update_history",
    "update_plastic_strain",
    "viscosity",
    "viscous_stress",
    "voigt_to_tensor",
    "voigt_to_tensor4",
    "yield_stress",
    "yield_viscosity",
    "yield_viscosity_derivatives",
]
