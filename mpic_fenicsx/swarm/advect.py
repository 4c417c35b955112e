"""Explicit Runge-Kutta advection of particles in a velocity field.

The velocity is either a DOLFINx ``Function`` (vector valued, value size gdim) or a
vectorised Python callable ``u(x, t) -> (n, gdim)``.

The first stage of every scheme is at the particles themselves, whose cells and
reference coordinates the swarm holds: a Function with a Lagrange-type (identity
mapped) element is evaluated there from basix's polynomial set and the element's
coefficient matrix, with no search (other elements use ``Function.eval`` in the known
cells). Every later stage point is located from the particle's current (owned) cell
with :meth:`Locator.walk`, which finds owned and ghost cells of this rank and their
reference coordinates, and evaluated the same way. Stage points that no local cell
contains are found by the collective :meth:`Locator.locate_global`; the rank owning
their cell evaluates them and the values come back with the answer.

Stage points outside the domain (possible near a boundary with outflow or a large time
step) are *clamped*: the velocity is evaluated at the point of the particle's current
cell closest (in reference coordinates) to the stage point. A velocity is therefore
always finite and never extrapolated beyond the cell. A callable is evaluated as given
at every stage point, inside the domain or not.

:func:`advect` is collective and all or nothing: the new positions are computed into a
temporary and the swarm changes only when the final relocation succeeds. A failure on
one rank (a callable that raises, a non-finite velocity, a particle outside with
``policy="error"``) is raised on every rank (:func:`mpic_fenicsx.parallel.agree`) and
leaves the swarm as it was.

The ghost values of a Function must be up to date (as they are after ``interpolate``
or after ``x.scatter_forward()``).
"""

from __future__ import annotations

from collections.abc import Callable

from mpi4py import MPI

import basix
import dolfinx
import numpy as np

from mpic_fenicsx.parallel import agreed
from mpic_fenicsx.swarm.geometry import clamp_to_reference_cell

__all__ = ["TABLEAUS", "advect", "wrap_periodic"]

#: Butcher tableaus (A, b, c) of the explicit schemes, by order.
TABLEAUS: dict[int, tuple[list[list[float]], list[float], list[float]]] = {
    # forward Euler
    1: ([[]], [1.0], [0.0]),
    # explicit midpoint
    2: ([[], [0.5]], [0.0, 1.0], [0.0, 0.5]),
    # Shu-Osher strong-stability-preserving RK3
    3: ([[], [1.0], [0.25, 0.25]], [1 / 6, 1 / 6, 2 / 3], [0.0, 1.0, 0.5]),
    # classic RK4
    4: (
        [[], [0.5], [0.0, 0.5], [0.0, 0.0, 1.0]],
        [1 / 6, 1 / 3, 1 / 3, 1 / 6],
        [0.0, 0.5, 0.5, 1.0],
    ),
}


def _check_periodic(periodic, gdim: int) -> dict[int, tuple[float, float]]:
    """Normalise ``periodic`` to {axis: (lo, hi)} (empty for None)."""
    if periodic is None:
        return {}
    try:
        items = dict(periodic).items()
    except (TypeError, ValueError) as e:
        raise ValueError(
            f"periodic={periodic!r}: expected a mapping {{axis: (lo, hi)}}, e.g. {{0: (0.0, 8.0)}}"
        ) from e
    out = {}
    for ax, bounds in items:
        if isinstance(ax, bool) or not isinstance(ax, (int, np.integer)) or not 0 <= int(ax) < gdim:
            raise ValueError(f"periodic={periodic!r}: axis {ax!r} must be an int in 0..{gdim - 1}")
        try:
            lo, hi = (float(b) for b in bounds)
        except (TypeError, ValueError) as e:
            raise ValueError(f"periodic={periodic!r}: bounds of axis {ax} must be (lo, hi)") from e
        if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo):
            raise ValueError(
                f"periodic={periodic!r}: bounds of axis {ax} must be finite with lo < hi"
            )
        out[int(ax)] = (lo, hi)
    return out


def wrap_periodic(x: np.ndarray, periodic) -> np.ndarray:
    """Wrap coordinates into ``[lo, hi)`` along each periodic axis, in place.

    Not collective.

    Args:
        x: Positions, shape (n, gdim); modified in place.
        periodic: ``{axis: (lo, hi)}`` or None.

    Returns:
        ``x``.
    """
    for ax, (lo, hi) in _check_periodic(periodic, x.shape[1]).items():
        c = x[:, ax]
        out = (c < lo) | (c >= hi)
        if out.any():
            w = lo + np.mod(c[out] - lo, hi - lo)
            w[w >= hi] = lo  # round-off of mod for c just below lo
            c[out] = w
    return x


def _check(order, dt, t) -> tuple[int, float, float]:
    if (
        isinstance(order, bool)
        or not isinstance(order, (int, np.integer))
        or int(order) not in TABLEAUS
    ):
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
    """Evaluate a DOLFINx Function at reference points of the swarm's local cells.

    For Lagrange-type (identity-mapped) blocked elements the values come from the
    swarm's own cells and reference coordinates, with no search: the Function is
    expanded once per step in the orthonormal polynomial set of its element on every
    local cell (``coeffs[c] = C^T u_c``, with basix's coefficient matrix C), and at
    particle p in cell c the value is ``P(X_p) . coeffs[c]`` (P: basix's polynomial
    set, tabulated for all points at once). Other elements fall back to
    ``Function.eval`` at the pushed-forward points, in the cells already known.
    """

    def __init__(self, swarm, u: dolfinx.fem.Function):
        self.swarm = swarm
        self.u = u
        V = u.function_space
        mesh = V.mesh
        if (
            mesh is not swarm.mesh
            and mesh.topology.index_map(mesh.topology.dim).size_global
            != swarm.locator.num_cells_global
        ):
            raise ValueError("the velocity Function must live on the swarm's mesh")
        gdim = swarm.mesh.geometry.dim
        vs = int(np.prod(V.value_shape, dtype=np.int64))
        if vs != gdim:
            raise ValueError(
                f"velocity Function must have value size gdim={gdim}, got value shape "
                f"{V.value_shape}"
            )
        self.gdim = gdim
        self._coeffs: np.ndarray | None = None
        self._fast = self._fast_element(V)
        self._closed = None  # the scalar element when its basis has a closed form

    def _fast_element(self, V):
        """(basix element, block size) when values can be tabulated directly, else None."""
        try:
            el = V.ufl_element()
            be = el.basix_element
            bs = int(el.block_size)
            sub = V.component() if hasattr(V, "component") else V._cpp_object.component()
        except (AttributeError, TypeError, NotImplementedError, RuntimeError):
            return None
        if (
            len(sub) == 0
            and bs == self.gdim == V.dofmap.bs
            and be.map_type == basix.MapType.identity
            # Permutations are applied to the dofmap by DOLFINx, not at run time.
            and (be.dof_transformations_are_identity or be.dof_transformations_are_permutations)
            and be.cell_type == self.swarm.locator.geom.basix_cell
            and be.value_size == 1
        ):
            return be, bs
        return None

    def _cell_coeffs(self) -> np.ndarray:
        """Coefficients of u in the polynomial set, per local cell, (ncells, npoly, gdim)."""
        if self._coeffs is None:
            be, bs = self._fast
            dm = np.asarray(self.u.function_space.dofmap.list)
            dofs = np.asarray(self.u.x.array, dtype=np.float64).reshape(-1, bs)[
                dm
            ]  # (nc, ndofs, bs)
            C = np.asarray(be.coefficient_matrix)  # (ndofs, npoly)
            self._coeffs = np.ascontiguousarray(np.einsum("dk,cdb->ckb", C, dofs))
        return self._coeffs

    def at(self, cells: np.ndarray, X: np.ndarray) -> np.ndarray:
        """Velocity at reference points X of local (owned or ghost) cells; not collective."""
        if len(cells) == 0:
            return np.zeros((0, self.gdim))
        if self._fast is None:
            geom = self.swarm.locator.geom
            return self._eval(geom.push_forward(cells, X), cells)
        be, bs = self._fast
        if self._closed is None:
            from mpic_fenicsx.quadrature.tabulate import has_closed_form

            el = self.u.function_space.ufl_element()
            sub = el.sub_elements[0] if el.block_size > 1 else el
            self._closed = sub if has_closed_form(sub, 0) else False
        if self._closed is not False:
            # P1/P2 on simplices: the basis in closed form, inline in one C loop with the dofs
            from mpic_fenicsx.swarm.kernels import lagrange_values

            return lagrange_values(
                self._closed, cells, X, self.u.function_space.dofmap.list, self.u.x.array, bs
            )
        P = basix.polynomials.tabulate_polynomial_set(
            be.cell_type, be.polyset_type, be.embedded_superdegree, 0, X
        )[0]
        a = self._cell_coeffs()[cells]  # (n, npoly, gdim)
        return np.einsum("pk,pkb->pb", np.ascontiguousarray(P.T), a)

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
        return self.at(cells, clamp_to_reference_cell(geom.basix_cell, geom.pull_back(cells, x)))

    def at_particles(self, t: float) -> np.ndarray:
        """Velocity at the particles, from their own cells and reference coordinates."""
        return self.at(self.swarm.cells, self.swarm.X)

    def __call__(self, x: np.ndarray, guess: np.ndarray, t: float) -> np.ndarray:
        """Velocity at stage points x (collective)."""
        loc = self.swarm.locator
        comm = loc.comm
        with agreed(comm, "advect"):
            found = loc.walk(x, guess)
            self.last_cells = found.cells  # where the stage points are (-1: not on this rank)
            here = found.cells >= 0
            miss = np.nonzero(~here)[0]
            if len(miss) == 0:
                vel = self.at(found.cells, found.X)
            else:
                vel = np.zeros((len(x), self.gdim))
                vel[here] = self.at(found.cells[here], found.X[here])
        nmiss = int(comm.allreduce(len(miss), op=MPI.MAX)) if comm.size > 1 else len(miss)
        if nmiss == 0:
            return vel
        # Stage points no local cell contains: the owner of their cell, if any, evaluates.
        hits = loc.locate_global(x[miss], evaluate=self.at, value_template=vel[:0], what="advect")
        with agreed(comm, "advect"):
            got = hits.owner >= 0
            vel[miss[got]] = hits.values[got]
            out = miss[~got]
            vel[out] = self._clamped(x[out], guess[out])
        return vel


class _CallableVelocity:
    def __init__(self, swarm, u: Callable):
        self.u = u
        self.swarm = swarm
        self.gdim = swarm.mesh.geometry.dim

    def at_particles(self, t: float) -> np.ndarray:
        return self(self.swarm.x, self.swarm.cells, t)

    def __call__(self, x: np.ndarray, guess: np.ndarray, t: float) -> np.ndarray:
        with agreed(self.swarm.comm, "advect"):
            v = np.asarray(self.u(x, t), dtype=np.float64)
            if v.ndim == 2 and v.shape == (len(x), 3) and self.gdim < 3:
                v = v[:, : self.gdim]
            if v.shape != (len(x), self.gdim):
                raise ValueError(
                    f"velocity callable must return shape ({len(x)}, {self.gdim}), got {v.shape}"
                )
        return v


def _check_finite(swarm, k: np.ndarray, stage: int) -> None:
    if np.isfinite(k.sum()):
        return  # (a sum is finite only if every term is)
    bad = ~np.isfinite(k).all(axis=1)
    if bad.any():
        i = int(np.nonzero(bad)[0][0])
        raise ValueError(
            f"non-finite velocity at {int(bad.sum())} particle(s) in Runge-Kutta stage "
            f"{stage + 1}, e.g. "
            f"particle id {int(swarm.ids[i])} at {swarm.x[i].tolist()}: velocity {k[i].tolist()}"
        )


def advect(
    swarm, u, dt: float, order: int = 4, t: float = 0.0, policy: str = "remove", periodic=None
):
    """Move the particles one explicit Runge-Kutta step in a velocity field, then relocate.

    Collective. All or nothing: if any rank fails (invalid arguments, a callable that
    raises, a non-finite velocity, a failed relocation or population control), every
    rank raises the same exception type naming the failing rank and the swarm is left
    exactly as it was before the call. The swarm's positions must be located (as they
    are after any collective operation): the first stage uses its cells and reference
    coordinates.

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
        ValueError: invalid order, dt or policy; a velocity of the wrong shape; a
            non-finite velocity; particles outside with ``policy="error"``.
        TypeError: u is neither a Function nor a callable.
    """
    from mpic_fenicsx.swarm.swarm import _check_policy

    comm = swarm.comm
    with agreed(comm, "advect"):
        order, dt, t = _check(order, dt, t)
        _check_policy(policy)
        periodic = _check_periodic(periodic, swarm.mesh.geometry.dim)
        if isinstance(u, dolfinx.fem.Function):
            vel = _FunctionVelocity(swarm, u)
        elif callable(u):
            vel = _CallableVelocity(swarm, u)
        else:
            raise TypeError(
                f"u must be a dolfinx.fem.Function or a callable u(x, t), got {type(u).__name__}"
            )
    A, b, c = TABLEAUS[order]
    x0 = swarm.x
    guess = swarm.cells
    k: list[np.ndarray] = []
    for i in range(len(b)):
        if i == 0 or not any(a != 0.0 for a in A[i]):
            # The stage point is the particle itself: its cell and X are known.
            ki = vel.at_particles(t + c[i] * dt)
        else:
            xs = x0.copy()
            for j, a in enumerate(A[i]):
                if a != 0.0:
                    xs += (dt * a) * k[j]
            if periodic:
                wrap_periodic(xs, periodic)
            ki = vel(xs, guess, t + c[i] * dt)
        with agreed(comm, "advect"):
            _check_finite(swarm, ki, i)
        k.append(ki)
    # New positions in a temporary: the swarm changes only if the relocation succeeds.
    x1 = x0.copy()
    for j, bj in enumerate(b):
        if bj != 0.0:
            x1 += (dt * bj) * k[j]
    if periodic:
        wrap_periodic(x1, periodic)
    # The walks to the new positions start from the cells of the last stage point (nearer
    # to them than the particles' cells); -1 (not on this rank) starts from the cell.
    start = getattr(vel, "last_cells", None)
    return swarm._relocate(x1, policy, "advect", start=start)
