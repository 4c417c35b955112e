"""mpic_fenicsx: material particles as the integration points of DOLFINx assembly.

The particle-in-cell finite element method of Moresi, Dufour & Muhlhaus (2003) and its
multiscale extension by Asgari & Moresi (2012), built on DOLFINx 0.11.
"""

from __future__ import annotations

import importlib.metadata

from mpi4py import MPI  # noqa: F401  (MPI must be initialised before dolfinx/petsc4py)

from mpic_fenicsx.compat import check_versions

check_versions()

# E402: an unsupported DOLFINx/PETSc stack is refused by check_versions() with a clear
# ImportError before these modules use its API
from mpic_fenicsx.quadrature.forms import LinearProblem, NonlinearProblem, form  # noqa: E402
from mpic_fenicsx.swarm import PopulationControl, Swarm  # noqa: E402

try:
    __version__ = importlib.metadata.version("mpic_fenicsx")
except importlib.metadata.PackageNotFoundError:  # pragma: no cover
    __version__ = "0+unknown"

__all__ = ["LinearProblem", "NonlinearProblem", "PopulationControl", "Swarm", "__version__", "form"]
