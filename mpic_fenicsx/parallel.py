"""Errors inside collective operations: one rank's failure becomes every rank's error.

A collective operation that fails on one rank while the others go on into the next
MPI call hangs the run. The operations of this package therefore split their work into
local phases and communication, and close every local phase that can fail with
:func:`agree` (or the :func:`agreed` context manager): the ranks exchange one flag;
if any rank failed, every rank raises the same exception type with a message that
names the failing rank(s) and the original message (the offending value).

Example:
    >>> with agreed(comm, "relocate"):
    ...     check_positions(x)          # local; may raise ValueError on one rank
    ... # here every rank has either passed or raised the same ValueError
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

from mpi4py import MPI

__all__ = ["CollectiveError", "agree", "agreed"]

# Exception types re-created on the other ranks with their message; any other type is
# reported as a RuntimeError there (its name is kept in the message).
_REBUILDABLE: tuple[type[BaseException], ...] = (
    ValueError,
    TypeError,
    KeyError,
    IndexError,
    RuntimeError,
    FileNotFoundError,
    PermissionError,
    IsADirectoryError,
    NotADirectoryError,
    FileExistsError,
    OSError,
    NotImplementedError,
    ArithmeticError,
    ZeroDivisionError,
    OverflowError,
    FloatingPointError,
    MemoryError,
    AssertionError,
)


class CollectiveError(RuntimeError):
    """Raised on every rank when a rank failed with an exception of another type.

    An exception: raising or reading it never communicates (the agreement that raises it is
    collective).
    """


def _message(e: BaseException) -> str:
    if isinstance(e, KeyError) and len(e.args) == 1:
        return str(e.args[0])
    return str(e)


def _type_of(name: str) -> type[BaseException]:
    for t in _REBUILDABLE:
        if t.__name__ == name:
            return t
    return CollectiveError


def agree(comm: MPI.Comm, error: BaseException | None, what: str = "") -> None:
    """Raise on every rank the error that any rank had (collective).

    Every rank must call it, with its own local error or ``None``. If no rank failed
    it returns after one small allreduce. Otherwise every rank raises an exception of
    the type of the lowest failing rank's error (``CollectiveError`` for types that
    cannot be rebuilt from a message), whose message names each failing rank and
    quotes its error. On a failing rank the original exception is chained as the
    cause.

    Args:
        comm: The communicator of the collective operation.
        error: This rank's exception, or None.
        what: Name of the operation, used in the message (e.g. ``"relocate"``).

    Raises:
        The agreed exception, on every rank, if any rank passed an error.
    """
    failed = 0 if error is None else 1
    if comm.size == 1:
        if error is not None:
            raise error
        return
    if int(comm.allreduce(failed, op=MPI.SUM)) == 0:
        return
    mine = None if error is None else (type(error).__name__, _message(error))
    reports = comm.allgather(mine)
    bad = [(r, rep) for r, rep in enumerate(reports) if rep is not None]
    first_type = _type_of(bad[0][1][0])
    where = f"{what} failed" if what else "collective operation failed"
    parts = [
        f"rank {r}: {msg}" if first_type.__name__ == tname else f"rank {r}: {tname}: {msg}"
        for r, (tname, msg) in bad
    ]
    ranks = ", ".join(str(r) for r, _ in bad)
    text = f"{where} on rank(s) {ranks} of {comm.size}: " + "; ".join(parts)
    exc = first_type(text)
    if error is not None:
        raise exc from error
    raise exc


@contextlib.contextmanager
def agreed(comm: MPI.Comm, what: str = "") -> Iterator[None]:
    """Run a *local* block, then :func:`agree` on its outcome (collective).

    The block must not communicate: a rank that fails inside it skips straight to the
    agreement, which the other ranks reach at the end of their block.

    Args:
        comm: The communicator.
        what: Name of the operation, for the message.
    """
    err: BaseException | None = None
    try:
        yield
    except Exception as e:
        err = e
    agree(comm, err, what)
