"""Test configuration.

MPI is initialised before DOLFINx or PETSc are imported. Under ``mpiexec`` a test
that fails on some ranks only would leave the others waiting in a collective, so a
failure prints its report and aborts every rank: the run fails at once instead of
hanging.
"""

import gc
import sys

from mpi4py import MPI

import pytest


def pytest_runtest_logreport(report):
    comm = MPI.COMM_WORLD
    if comm.size > 1 and report.failed:
        sys.stderr.write(
            f"\n[rank {comm.rank}] {report.nodeid} {report.when} failed:\n{report.longreprtext}\n"
        )
        sys.stderr.flush()
        comm.Abort(1)


@pytest.fixture(autouse=True)
def _collect_between_tests():
    """Under mpiexec, free what a test left (meshes, swarms, PETSc objects) on every rank
    at the same point, after each test.

    The garbage collector would otherwise free their communicators at different times on
    different ranks; the MPI library then has to find context ids free on all ranks at
    once, and after some hundred tests it runs out ("Cannot allocate context ID because
    of fragmentation").
    """
    yield
    comm = MPI.COMM_WORLD
    if comm.size > 1:
        gc.collect()
        comm.barrier()
