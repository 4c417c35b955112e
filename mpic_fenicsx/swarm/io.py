"""Particle output and exact checkpoint / restart (one import for both).

- :func:`write` (:mod:`.vtk_output`): a VTK time series, a ``.pvd`` of per-rank
  ``.vtp`` pieces, that ParaView and ``pyvista.read`` open.
- :func:`write_vtx` (:mod:`.vtx_output`): ADIOS2 BP files in DOLFINx's VTX schema,
  one per rank (the PyPI ``adios2`` has no MPI).
- :func:`checkpoint` / :func:`restart` (:mod:`.checkpoint`): one file per rank plus an
  index; restart onto any number of ranks, bitwise. :func:`read_extra` reads the data a
  caller stored in the index (local).

Every other function here is collective.
"""

from __future__ import annotations

from mpic_fenicsx.swarm.checkpoint import (
    FORMAT_VERSION,
    checkpoint,
    mesh_fingerprint,
    read_extra,
    restart,
)
from mpic_fenicsx.swarm.vtk_output import write
from mpic_fenicsx.swarm.vtx_output import write_vtx

__all__ = [
    "FORMAT_VERSION",
    "checkpoint",
    "mesh_fingerprint",
    "read_extra",
    "restart",
    "write",
    "write_vtx",
]
