"""Particles as data: who they are and where."""

from mpic_fenicsx.swarm.population import PopulationControl
from mpic_fenicsx.swarm.swarm import POLICIES, RelocationCounts, Swarm

__all__ = ["POLICIES", "PopulationControl", "RelocationCounts", "Swarm"]
