"""Explicit Runge-Kutta advection of particles in a velocity field.

The velocity is either a DOLFINx ``Function`` (vector valued, value size gdim, any
degree and family that ``Function.eval`` supports) or a vectorised Python callable
``u(x, t) -> (n, gdim)``.

Every Runge-Kutta stage point is located afresh, starting from the particle's current
(owned) cell with :meth:`Locator.walk`, which finds owned and ghost cells of this rank.
The Function is evaluated there with ``Function.eval`` (vectorised C++). Stage points
that no local cell contains are looked up with a collective global search; they are
sent to the owning rank, evaluated there, and the values are sent back.

Stage points outside the domain (possible near a boundary with outflow or a large time
step) are *clamped*: the velocity is evaluated at the point of the particle's current
cell closest (in reference coordinates) to the stage point. A velocity is therefore
always finite and never extrapolated beyond the cell. A callable is evaluated as given
at every stage point, inside the domain or not.

The ghost values of a Function must be up to date (as they are after ``interpolate``
or after ``x.scatter_forward()``).
"""

from __future__ import annotations

from collections.abc import Callable

import dolfinx
import numpy as np
from mpi4py import MPI

from mpic_fenicsx.swarm.geometry import clamp_to_reference_cell
from mpic_fenicsx.swarm.locate import pack_rows, unpack_rows

__all__ = ["advect", "wrap_periodic", "TABLEAUS"]

#: Butcher tableaus (A, b, c) of the explicit schemes, by order.
TABLEAUS: dict[int, tuple[list[list[float]], list[float], list[float]]] = {
    # forward Euler
    1: ([[]], [1.0], [0.0]),
    # explicit midpoint
    2: ([[], [0.5]], [0.0, 1.0], [0.0, 0.5]),
    # Shu-Osher strong-stability-preserving RK3
    3: ([[], [1.0], [0.25, 0.25]], [1 / 6, 1 / 6, 2 / 3], [0.0, 1.0, 0.5]),
    # classic RK4
    4: ([[], [0.5], [0.0, 0.5], [0.0, 0.0, 1.0]], [1 / 6, 1 / 3, 1 / 3, 1 / 6], [0.0, 0.5, 0.5, 1.0]),
}


def _check_periodic(periodic, gdim: int) -> dict[int, tuple[float, float]]:
    """Normalise ``periodic`` to {axis: (lo, hi)} (empty for None)."""
    if periodic is None:
        return {}
    try:
        items = dict(periodic).items()
    except (TypeError, ValueError) as e:
        raise ValueError(f"periodic={periodic!r}: expected a mapping {{axis: (lo, hi)}}, e.g. {{0: (0.0, 8.0)}}") from e
    out = {}
    for ax, bounds in items:
        if isinstance(ax, bool) or not isinstance(ax, (int, np.integer)) or not 0 <= int(ax) < gdim:
            raise ValueError(f"periodic={periodic!r}: axis {ax!r} must be an int in 0..{gdim - 1}")
        try:
            lo, hi = (float(b) for b in bounds)
        except (TypeError, ValueError) as e:
            raise ValueError(f"periodic={periodic!r}: bounds of axis {ax} must be (lo, hi)") from e
        if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo):
            raise ValueError(f"periodic={periodic!r}: bounds of axis {ax} must be finite with lo < hi")
        out[int(ax)] = (lo, hi)
    return out


def wrap_periodic(x: np.ndarray, periodic) -> np.ndarray:
    """Wrap the coordinates of ``x`` (n, gdim) into ``[lo, hi)`` along each periodic axis
    (in place; returns ``x``). ``periodic``: ``{axis: (lo, hi)}`` or None."""
    for ax, (lo, hi) in _check_periodic(periodic, x.shape[1]).items():
        c = x[:, ax]
        out = (c < lo) | (c >= hi)
        if out.any():
            w = lo + np.mod(c[out] - lo, hi - lo)
            w[w >= hi] = lo  # round-off of mod for c just below lo
            c[out] = w
    return x


def _check(order, dt, t) -> tuple[int, float, float]:
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or int(order) not in TABLEAUS:
        raise ValueError(f"order must be one of {sorted(TABLEAUS)}, got order={order!r}")
    try:
        dtf = float(dt)
    except (TypeError, ValueError) as e:
        raise ValueError(f"dt must be a finite positive number, got dt={dt!r}") from e
    if not np.isfinite(dtf) or dtf <= 0.0:
        raise ValueError(f"dt must be a finite positive number, got dt={dt!r}")
    tf = float(t)
    if not np.isfinite(tf):
        raise ValueError(f"t must be finite, got t={t!r}")
    return int(order), dtf, tf


class _FunctionVelocity:
    """Evaluate a DOLFINx Function at arbitrary points near the swarm's particles."""

    def __init__(self, swarm, u: dolfinx.fem.Function):
        self.swarm = swarm
        self.u = u
        mesh = u.function_space.mesh
        if mesh is not swarm.mesh and mesh.topology.index_map(mesh.topology.dim).size_global != swarm.locator.num_cells_global:
            raise ValueError("the velocity Function must live on the swarm's mesh")
        gdim = swarm.mesh.geometry.dim
        vs = int(np.prod(u.function_space.value_shape, dtype=np.int64))
        if vs != gdim:
            raise ValueError(
                f"velocity Function must have value size gdim={gdim}, got value shape {u.function_space.value_shape}"
            )
        self.gdim = gdim

    def _eval(self, x: np.ndarray, cells: np.ndarray) -> np.ndarray:
        if len(x) == 0:
            return np.zeros((0, self.gdim))
        x3 = np.zeros((len(x), 3))
        x3[:, : x.shape[1]] = x
        v = self.u.eval(x3, np.ascontiguousarray(cells, dtype=np.int32))
        return np.asarray(v, dtype=np.float64).reshape(len(x), self.gdim)

    def _clamped(self, x: np.ndarray, cells: np.ndarray) -> np.ndarray:
        """Velocity at the point of `cells` closest (in reference coordinates) to x."""
        geom = self.swarm.locator.geom
        X = clamp_to_reference_cell(geom.basix_cell, geom.pull_back(cells, x))
        return self._eval(geom.push_forward(cells, X), cells)

    def __call__(self, x: np.ndarray, guess: np.ndarray, t: float) -> np.ndarray:
        loc = self.swarm.locator
        comm = loc.comm
        n = len(x)
        vel = np.zeros((n, self.gdim))
        found = loc.walk(x, guess)
        here = found.cells >= 0
        vel[here] = self._eval(x[here], found.cells[here])
        miss = np.nonzero(~here)[0]
        nmiss = int(comm.allreduce(len(miss), op=MPI.SUM))
        if nmiss == 0:
            return vel
        # Collective global search for stage points no local cell contains.
        owners = loc.global_owners(x[miss]) if comm.size > 1 else np.full(len(miss), -1, np.int32)
        outside = owners < 0
        out_idx = miss[outside]
        vel[out_idx] = self._clamped(x[out_idx], guess[out_idx])
        if comm.size == 1:
            return vel
        send = miss[~outside]
        # Route stage points to their owners; the owner evaluates and replies.
        rows = pack_rows([x[send], send.astype(np.int64), np.full(len(send), loc.rank, np.int32)])
        recv = loc.exchange_global(rows, owners[~outside])
        rx, ridx, rsrc = unpack_rows(recv, [x[:0], np.zeros(0, np.int64), np.zeros(0, np.int32)])
        f = loc.search(rx, "owned")
        lost = f.cells < 0
        if lost.any():
            # On the boundary within the global search's padding: closest owned cell.
            g = loc.search(rx[lost], "owned", tol=1e-6)
            f.cells[lost] = g.cells
        ok = f.cells >= 0
        rvel = np.zeros((len(rx), self.gdim))
        rvel[ok] = self._eval(rx[ok], f.cells[ok])
        reply = pack_rows([ridx, rvel, ok.astype(np.int8)])
        back = loc.exchange_global(reply, rsrc)
        bidx, bvel, bok = unpack_rows(back, [np.zeros(0, np.int64), np.zeros((0, self.gdim)), np.zeros(0, np.int8)])
        good = bok.astype(bool)
        vel[bidx[good]] = bvel[good]
        bad = bidx[~good]
        vel[bad] = self._clamped(x[bad], guess[bad])
        return vel


class _CallableVelocity:
    def __init__(self, swarm, u: Callable):
        self.u = u
        self.gdim = swarm.mesh.geometry.dim

    def __call__(self, x: np.ndarray, guess: np.ndarray, t: float) -> np.ndarray:
        v = np.asarray(self.u(x, t), dtype=np.float64)
        if v.ndim == 2 and v.shape == (len(x), 3) and self.gdim < 3:
            v = v[:, : self.gdim]
        if v.shape != (len(x), self.gdim):
            raise ValueError(f"velocity callable must return shape ({len(x)}, {self.gdim}), got {v.shape}")
        return v


def advect(swarm, u, dt: float, order: int = 4, t: float = 0.0, policy: str = "remove", periodic=None):
    """Move the particles one explicit Runge-Kutta step in a velocity field, then relocate.

    Collective over the swarm's communicator.

    Args:
        swarm: The :class:`~mpic_fenicsx.swarm.Swarm`.
        u: Velocity: a vector ``dolfinx.fem.Function`` on the swarm's mesh (value size
            gdim) or a vectorised callable ``u(x, t)`` taking positions (n, gdim) and
            returning velocities (n, gdim).
        dt: Time step (> 0).
        order: 1 (forward Euler), 2 (explicit midpoint), 3 (SSP RK3) or 4 (classic RK4).
        t: Time at the start of the step (passed to a callable as ``t + c_i dt``; a
            Function is taken as frozen over the step).
        policy: What :meth:`Swarm.relocate` does with particles that end outside the
            domain: ``"remove"``, ``"error"`` or ``"clamp"``.
        periodic: ``{axis: (lo, hi)}`` for a periodic box (e.g. ``{0: (0.0, 8.0)}``):
            every stage point and the final position are wrapped into ``[lo, hi)``
            along that axis, so particles leaving through one side re-enter through
            the other. The velocity must be periodic too (e.g. a Stokes solution
            with :func:`~mpic_fenicsx.solvers.bcs.periodic_x`). Default None: no wrap.

    Returns:
        The :class:`~mpic_fenicsx.swarm.RelocationCounts` of the final relocation.

    Raises:
        ValueError: invalid order, dt or policy; a velocity of the wrong shape.
    """
    from mpic_fenicsx.swarm.swarm import _check_policy

    order, dt, t = _check(order, dt, t)
    _check_policy(policy)
    periodic = _check_periodic(periodic, swarm.mesh.geometry.dim)
    if isinstance(u, dolfinx.fem.Function):
        vel = _FunctionVelocity(swarm, u)
    elif callable(u):
        vel = _CallableVelocity(swarm, u)
    else:
        raise TypeError(f"u must be a dolfinx.fem.Function or a callable u(x, t), got {type(u).__name__}")
    A, b, c = TABLEAUS[order]
    x0 = swarm.x.copy()
    guess = swarm.cells
    k: list[np.ndarray] = []
    for i in range(len(b)):
        xs = x0.copy()
        for j, a in enumerate(A[i]):
            if a != 0.0:
                xs += (dt * a) * k[j]
        if periodic:
            wrap_periodic(xs, periodic)
        k.append(vel(xs, guess, t + c[i] * dt))
    x1 = x0.copy()
    for j, bj in enumerate(b):
        if bj != 0.0:
            x1 += (dt * bj) * k[j]
    if periodic:
        wrap_periodic(x1, periodic)
    swarm.x = x1
    return swarm.relocate(policy)
