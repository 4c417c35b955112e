"""Test configuration.

MPI is initialised before DOLFINx or PETSc are imported. Under ``mpiexec`` a test
that fails on some ranks only would leave the others waiting in a collective, so a
failure prints its report and aborts every rank: the run fails at once instead of
hanging.
"""

import sys

from mpi4py import MPI


def pytest_runtest_logreport(report):
    comm = MPI.COMM_WORLD
    if comm.size > 1 and report.failed:
        sys.stderr.write(f"\n[rank {comm.rank}] {report.nodeid} {report.when} failed:\n{report.longreprtext}\n")
        sys.stderr.flush()
        comm.Abort(1)
