"""Records, results, errors and transactions of the increments of a solid solver.

The solver is :class:`~mpic_fenicsx.solvers.solid.SolidSolver`.

* :class:`IncrementRecord` - what one (sub-)increment did (iterations, residuals,
  reactions, time);
* :class:`StepResult` - what one :meth:`SolidSolver.step` did: how far it got, the
  committed and the failed sub-increments; it iterates over the committed records;
* :class:`IncrementDiverged` - raised inside an increment to make the step cut back;
  :class:`IncrementFailed` - the step gave up after every cut-back;
* :func:`save_state` / :func:`restore_state` - the bitwise copy of everything an
  increment may change (particles, every particle field, the mesh nodes, the trial
  state), put back after a failed increment;
* :func:`backtrack` - the backtracking line search of a Newton step.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "IncrementDiverged",
    "IncrementFailed",
    "IncrementRecord",
    "StepResult",
    "backtrack",
    "newton_rates",
    "restore_state",
    "save_state",
]


@dataclass
class IncrementRecord:
    """What one (sub-)increment did.

    Plain data: reading it never communicates.

    Attributes:
        index: Step number.
        t0, t1: Load times (load factors) at its start and end.
        converged: Whether it was committed.
        iterations: Newton iterations.
        residuals: Residual norms, one per iteration (line-search trials excluded).
        energies: ``|dU . R|`` per iteration.
        reactions: Reaction force per BC name at the last iterate (see ``SolidSolver``).
        cutbacks: Cut-backs of the step before this attempt.
        seconds: Wall time.
        reason: Why it failed ("" if it converged).
        line_search: Step lengths the line search took (1.0 = full Newton step).
    """

    index: int
    t0: float
    t1: float
    converged: bool
    iterations: int
    residuals: list = field(default_factory=list)
    energies: list = field(default_factory=list)
    reactions: dict = field(default_factory=dict)
    cutbacks: int = 0
    seconds: float = 0.0
    reason: str = ""
    line_search: list = field(default_factory=list)

    def as_dict(self) -> dict:
        """The record's fields as a plain dict (for JSON output).

        Not collective.
        """
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass
class StepResult:
    """What :meth:`SolidSolver.step` did.

    Plain data: reading it never communicates.

    Iterating, ``len`` and indexing give the committed records (the former return
    value of ``step``).

    Attributes:
        index: Step number.
        t_start: Time at the start of the step.
        t_target: Time the step was asked to reach.
        t_reached: Time of the last committed state (``solver.t``).
        converged: True when ``t_reached == t_target``.
        committed: Records of the committed sub-increments.
        failed: Records of the failed attempts (restored).
        reason: Why the step stopped early ("" if it converged).
    """

    index: int
    t_start: float
    t_target: float
    t_reached: float
    converged: bool = False
    committed: list = field(default_factory=list)
    failed: list = field(default_factory=list)
    reason: str = ""

    @property
    def cutbacks(self) -> int:
        """Number of failed attempts (each one halved the sub-increment).

        Not collective.
        """
        return len(self.failed)

    def __iter__(self) -> Iterator[IncrementRecord]:
        """Iterate over the committed records."""
        return iter(self.committed)

    def __len__(self) -> int:
        """Number of committed records."""
        return len(self.committed)

    def __getitem__(self, i):
        """Committed record (or records, for a slice) ``i``."""
        return self.committed[i]


class IncrementDiverged(Exception):
    """Raised inside an increment to make :meth:`SolidSolver.step` halve it and retry.

    An exception: never communicates.

    Raised by :meth:`SolidSolver.increment` or the material update.
    """


class IncrementFailed(RuntimeError):
    """:meth:`SolidSolver.step` gave up: a sub-increment failed after every cut-back.

    An exception: never communicates.

    The sub-increments that converged before stay committed; the particle state and
    the mesh are those at :attr:`t_reached` (``== solver.t``).

    Attributes:
        index: The step (increment) number.
        t_start: Time at the start of the step.
        t_target: Time the step was asked to reach.
        t_reached: Time of the last committed state.
        committed: Records of the sub-increments of this step that were committed.
        result: The :class:`StepResult` of the step.
    """

    def __init__(
        self,
        message: str,
        index: int,
        t_start: float,
        t_target: float,
        t_reached: float,
        committed: list[IncrementRecord],
        result: StepResult | None = None,
    ):
        """Exception with ``message``; the other arguments are stored as attributes."""
        super().__init__(message)
        self.index = index
        self.t_start = t_start
        self.t_target = t_target
        self.t_reached = t_reached
        self.committed = committed
        self.result = result


def backtrack(
    apply: Callable[[float], None],
    evaluate: Callable[[], tuple],
    r_old: float,
    max_halvings: int,
    rec: IncrementRecord,
):
    """Backtracking line search along a Newton step: alpha = 1, 1/2, 1/4, ...

    Collective exactly when ``evaluate`` is (the decisions depend only on its norms).

    Args:
        apply: ``apply(alpha)`` puts the iterate at the step's start plus ``alpha`` times
            the step.
        evaluate: Material update and residual at the current iterate: returns
            ``(result, norm)``; raises :class:`IncrementDiverged` on an invalid particle
            state, which counts as no decrease.
        r_old: The residual norm at the step's start.
        max_halvings: Halvings tried after the full step.
        rec: The increment's record; the accepted alpha is appended to its
            ``line_search``.

    Returns:
        ``result`` at the accepted point: the first alpha with
        ``norm <= (1 - 1e-4 alpha) r_old``, else the valid trial of smallest norm.

    Raises:
        IncrementDiverged: every trial gave an invalid particle state.
    """
    best = None
    alpha = 1.0
    for _ in range(max_halvings + 1):
        apply(alpha)
        try:
            out, r = evaluate()
        except IncrementDiverged:
            out, r = None, np.inf
        if out is not None and np.isfinite(r):
            if r <= (1.0 - 1e-4 * alpha) * r_old:
                rec.line_search.append(alpha)
                return out
            if best is None or r < best[1]:
                best = (alpha, r)
        alpha *= 0.5
    if best is None:
        raise IncrementDiverged("line search: every trial step gave an invalid particle state")
    apply(best[0])
    rec.line_search.append(best[0])
    return evaluate()[0]


def newton_rates(residuals: Sequence[float], floor: float = 1e-13) -> list[float]:
    """Observed convergence orders log(r_{k+1}/r_k)/log(r_k/r_{k-1}).

    Not collective.

    Only residuals above ``floor * max(residuals)`` (round-off) are used.
    """
    r = np.asarray([x for x in residuals if x > floor * max(residuals)], dtype=np.float64)
    out = []
    for k in range(1, len(r) - 1):
        den = np.log(r[k] / r[k - 1])
        if den < 0:
            out.append(float(np.log(r[k + 1] / r[k]) / den))
    return out


# ------------------------------------------------------------- transactions
@dataclass
class SavedState:
    """Everything an increment may change: particles, all fields, mesh nodes, trial."""

    x: np.ndarray
    X: np.ndarray
    cells: np.ndarray
    ids: np.ndarray
    fields: dict
    defaults: dict
    next_id: int
    removed_total: int
    removed_pending: int | None
    mesh_x: np.ndarray
    trial: object
    extra: dict


def save_state(solver) -> SavedState:
    """Copy of everything an increment or its commit may change (local)."""
    sw = solver.swarm
    return SavedState(
        x=sw.x.copy(),
        X=sw.X.copy(),
        cells=sw.cells.copy(),
        ids=sw.ids.copy(),
        fields={k: v.copy() for k, v in sw.fields.items()},
        defaults={k: np.array(v, copy=True) for k, v in sw._defaults.items()},
        next_id=int(sw._next_id),
        removed_total=int(sw.removed_total),
        removed_pending=getattr(sw, "_removed_pending", None),
        mesh_x=solver.mesh.geometry.x.copy(),
        trial=solver._trial,
        extra={"u": solver.u.x.array.copy()},
    )


def restore_state(solver, st: SavedState) -> None:
    """Put back a :func:`save_state` copy bit for bit.

    Local; every rank calls it after the same failure. Arrays are written in place
    where the particle set is unchanged, so bound forms see the values without a
    rebuild.
    """
    sw = solver.swarm
    solver.du.x.array[:] = 0.0
    solver.u.x.array[:] = st.extra["u"]
    solver._trial = st.trial
    xg = solver.mesh.geometry.x
    mesh_moved = not np.array_equal(xg, st.mesh_x)
    if mesh_moved:
        xg[:] = st.mesh_x
        sw.locator.geometry_changed()
    same_set = (
        sw.num_local == len(st.ids)
        and np.array_equal(sw.ids, st.ids)
        and np.array_equal(sw.cells, st.cells)
        and list(sw.fields) == list(st.fields)
        and all(
            sw.fields[k].shape == v.shape and sw.fields[k].dtype == v.dtype
            for k, v in st.fields.items()
        )
    )
    sw._next_id = st.next_id
    sw.removed_total = st.removed_total
    if st.removed_pending is not None:
        sw._removed_pending = st.removed_pending
    if same_set:
        moved = mesh_moved or not (np.array_equal(sw.x, st.x) and np.array_equal(sw.X, st.X))
        sw.x = st.x
        sw.X[:] = st.X
        for k, v in st.fields.items():
            sw.fields[k][:] = v
        if moved:
            sw._changed()
    else:
        sw._defaults = dict(st.defaults)
        sw._set_state(st.x, st.cells, st.X, st.ids, {k: v.copy() for k, v in st.fields.items()})
