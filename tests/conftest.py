"""Test configuration: MPI is initialised before DOLFINx or PETSc are imported."""

from mpi4py import MPI  # noqa: F401
