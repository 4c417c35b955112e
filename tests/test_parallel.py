"""One rank's error inside a collective is raised on every rank."""

from mpi4py import MPI

import pytest

from mpic_fenicsx.parallel import CollectiveError, agree, agreed


def test_agree_without_error_returns():
    agree(MPI.COMM_WORLD, None, "nothing")


@pytest.mark.parametrize("exc", [ValueError, TypeError, FileNotFoundError, KeyError])
def test_error_on_last_rank_is_raised_everywhere(exc):
    comm = MPI.COMM_WORLD
    bad = comm.size - 1
    with pytest.raises(exc) as info:
        with agreed(comm, "the test operation"):
            if comm.rank == bad:
                raise exc("offending value 1.5e300")
    msg = str(info.value)
    assert "offending value 1.5e300" in msg
    if comm.size > 1:
        assert f"rank {bad}" in msg and "the test operation" in msg


def test_unrebuildable_type_becomes_collective_error():
    class Odd(Exception):
        pass

    comm = MPI.COMM_WORLD
    if comm.size == 1:
        with pytest.raises(Odd):
            agree(comm, Odd("x"))
        return
    err = Odd("strange") if comm.rank == 0 else None
    with pytest.raises(CollectiveError, match="Odd: strange"):
        agree(comm, err, "op")


def test_several_failing_ranks_are_all_named():
    comm = MPI.COMM_WORLD
    err = ValueError(f"value {comm.rank}") if comm.rank % 2 == 0 else None
    with pytest.raises(ValueError) as info:
        agree(comm, err, "op")
    for r in range(0, comm.size, 2):
        assert f"value {r}" in str(info.value)
