"""Particle quadrature: UFL forms integrated at the particles of a swarm.

``swarm.dx`` (:func:`~mpic_fenicsx.quadrature.measure.swarm_measure`),
``swarm.ufl_field`` (:func:`~mpic_fenicsx.quadrature.measure.particle_field`),
``swarm.evaluate`` (:func:`~mpic_fenicsx.quadrature.evaluate.evaluate`) and
:func:`~mpic_fenicsx.quadrature.forms.form` (plus ``LinearProblem`` /
``NonlinearProblem``) compile through FFCx with runtime quadrature tables; the
resulting ``dolfinx.fem.Form`` objects are assembled by DOLFINx's own assemblers.
"""

from mpic_fenicsx.quadrature.measure import particle_field, swarm_measure

__all__ = ["particle_field", "swarm_measure"]
