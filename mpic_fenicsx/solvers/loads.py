r"""Loads and displacement conditions of :class:`~mpic_fenicsx.solvers.solid.SolidSolver`.

* :class:`DisplacementBC` - prescribed displacement increments on grid nodes;
* :class:`Traction` - surface traction :math:`\int t\cdot v\,ds` per unit area of the
  grid at :math:`t_n` (a dead load within the increment);
* :class:`Pressure` - :math:`-\int p\,n\cdot v\,da` on the *current* configuration
  (follower load).  With :math:`f = I + \nabla_n\Delta u`, :math:`j = \det f` and
  Nanson's formula :math:`n\,da = j f^{-T} n_n\,da_n`, the term assembled on the grid
  at :math:`t_n` is :math:`-\int p\,j\,(f^{-T}n_n)\cdot v\,da_n`.  It depends on
  :math:`\Delta u`, so the solver adds its derivative (the load stiffness,
  ``ufl.derivative``) to the tangent and Newton stays quadratic.  With
  ``follower=False`` (and always with ``kinematics="small"``) the pressure acts on the
  grid at :math:`t_n` with its normal there.  In ``mode="reset"`` the grid returns to
  its original shape after every increment, so a follower load acts on the original
  boundary moved by the current increment only: follower loads at large deformation
  need ``mode="follow"``;
* :class:`BodyForce` - :math:`\int b\cdot v\,dv` per unit volume of the grid at
  :math:`t_n`, integrated at the particles.

Load values (``value``):

* numbers (a gdim vector; a scalar for :class:`Pressure`): scaled by the load time,
  ``value * t``;
* a UFL expression (e.g. built from ``ufl.SpatialCoordinate(mesh)``), used as it is;
* a callable ``value(x, t)`` of the UFL spatial coordinate x (of the grid at
  :math:`t_n`) and the load time t (a DOLFINx Constant): it must return a UFL
  expression (use ``ufl.sin`` etc., not numpy), evaluated at the quadrature points /
  particles, so spatially varying loads are exact, not interpolated;
* a callable ``value(t)`` of one argument returning numbers (the former API).

Where a surface load acts: ``where=(facet_meshtags, id or ids)``, or ``ds=`` a
``ufl.Measure("ds", ...)`` on the solver's mesh, or neither (the whole boundary).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from mpi4py import MPI

import numpy as np
import ufl
from dolfinx import fem

__all__ = [
    "BodyForce",
    "DirichletConditions",
    "DisplacementBC",
    "Pressure",
    "Traction",
    "affine_increment",
]


@dataclass
class DisplacementBC:
    """Prescribed displacement increments on grid nodes.

    Collective (its dofs and reactions are agreed over the space's communicator).

    Args:
        marker: ``marker(x) -> bool array`` on node coordinates x (3, m) of the
            *initial* mesh (as for ``dolfinx.fem.locate_dofs_geometrical``).
        value: ``value(x, t0, t1) -> (gdim, m)`` displacement increment over
            [t0, t1] at the current node coordinates x (3, m); None = fixed.
        components: Constrained components (default: all).
        name: Key of the reaction force in ``solver.history``.  A dof constrained by
            several BCs counts in the reaction of the first of them in the solver's
            ``bcs`` list only.
    """

    marker: Callable
    value: Callable | None = None
    components: Sequence[int] | None = None
    name: str | None = None


class DirichletConditions:
    """The DOLFINx BCs of a list of :class:`DisplacementBC` on a vector space V.

    ``homogeneous`` (zero, for Newton corrections) and ``increments`` (the prescribed
    increments, for the predictor) are lists of ``dolfinx.fem.DirichletBC``.  Reactions:
    a dof constrained by several BCs belongs to the first of them in ``bcs`` only.

    Collective (construction).
    """

    def __init__(self, V, bcs: Sequence[DisplacementBC]):
        """Locate the dofs of ``bcs`` on ``V`` and build their DOLFINx BCs. Collective."""
        d = V.mesh.geometry.dim
        self.V = V
        self.comm = V.mesh.comm
        self.gdim = d
        self.entries = []  # (bc, comp, dofs_V, V_i, dofs_i, name, g, reaction dofs)
        self.homogeneous, self.increments = [], []
        imap, bs = V.dofmap.index_map, V.dofmap.index_map_bs
        nown = imap.size_local * bs
        claimed = np.zeros((imap.size_local + imap.num_ghosts) * bs, dtype=bool)
        for n_bc, bc in enumerate(bcs):
            if not isinstance(bc, DisplacementBC):
                raise TypeError(f"bcs[{n_bc}] must be a DisplacementBC, got {bc!r}")
            comps = range(d) if bc.components is None else bc.components
            name = bc.name or f"bc{n_bc}"
            for c_ in comps:
                if not 0 <= int(c_) < d:
                    raise ValueError(f"bcs[{n_bc}]: component {c_!r} out of range for gdim={d}")
                Vs = V.sub(int(c_))
                Vi, _ = Vs.collapse()
                dofs = fem.locate_dofs_geometrical((Vs, Vi), bc.marker)
                g = fem.Function(Vi)
                self.homogeneous.append(fem.dirichletbc(fem.Function(Vi), dofs, Vs))
                self.increments.append(fem.dirichletbc(g, dofs, Vs))
                react = dofs[0][(~claimed[dofs[0]]) & (dofs[0] < nown)]
                claimed[dofs[0]] = True
                self.entries.append((bc, int(c_), dofs[0], Vi, dofs[1], name, g, react))

    def set_increments(self, t0: float, t1: float) -> bool:
        """Fill the increment BC values over [t0, t1].

        Collective.

        Returns:
            True if any value is nonzero (on any rank).
        """
        nonzero = 0
        for bc, comp, dofs, Vi, dofs_i, _, g, _ in self.entries:
            g.x.array[:] = 0.0
            if bc.value is not None and len(dofs):
                x = Vi.tabulate_dof_coordinates()[dofs_i].T
                vals = np.asarray(bc.value(x, t0, t1), dtype=np.float64)[comp]
                g.x.array[dofs_i] = vals
                nonzero = max(nonzero, int(np.any(vals != 0.0)))
        return bool(self.comm.allreduce(nonzero, op=MPI.MAX))

    def reactions(self, b) -> dict:
        """Reaction force per BC name.

        Collective. The reaction is the sum of the residual vector ``b`` over the owned
        dofs assigned to each BC.
        """
        arr = b.array_r
        names: dict = {}
        for entry in self.entries:
            names.setdefault(entry[5], len(names))
        local = np.zeros((len(names), self.gdim))
        for _, comp, _, _, _, name, _, react in self.entries:
            if len(react):
                local[names[name], comp] += float(arr[react].sum())
        total = np.empty_like(local)
        self.comm.Allreduce(local, total, op=MPI.SUM)  # one buffer reduction, no pickling
        return {name: total[k].tolist() for name, k in names.items()}


def affine_increment(F_of_t: Callable[[float], np.ndarray]) -> Callable:
    """BC value for a homogeneous deformation x = F(t) X.

    Not collective.

    The increment at the current position x is (F(t1) F(t0)^{-1} - I) x (valid in both
    mesh modes).
    """

    def value(x, t0, t1):
        F0 = np.asarray(F_of_t(t0), dtype=np.float64)
        F1 = np.asarray(F_of_t(t1), dtype=np.float64)
        d = F0.shape[0]
        A = F1 @ np.linalg.inv(F0) - np.eye(d)
        return A @ x[:d]

    return value


@dataclass
class Traction:
    """Surface traction ``t . v ds`` per unit area of the grid at t_n (see module doc).

    A description: creating it never communicates.

    Args:
        value: gdim numbers (scaled by the load time t), a UFL vector expression, a
            callable ``value(x, t)`` returning one, or ``value(t) -> gdim floats``.
        ds: A ``ufl.Measure("ds", ...)`` (with subdomain id) on the solver's mesh.
        where: ``(facet_meshtags, id or sequence of ids)`` instead of ``ds``.
    """

    value: object
    ds: ufl.Measure | None = None
    where: tuple | None = None

    def at(self, t: float) -> np.ndarray:
        """Value at load time t of a constant or ``value(t)`` traction.

        Not collective.
        """
        if callable(self.value):
            return np.asarray(self.value(t), dtype=np.float64)
        return t * np.asarray(self.value, dtype=np.float64)


@dataclass
class Pressure:
    """Pressure ``-p n . v da`` on the current configuration (follower load).

    A description: creating it never communicates.

    Args:
        value: A number (scaled by the load time t), a UFL scalar expression, a callable
            ``value(x, t)`` returning one, or ``value(t) -> float``.  Positive p pushes
            against the outward normal.
        ds, where: As for :class:`Traction`.
        follower: False: the normal and area of the grid at t_n (dead within an increment).
    """

    value: object
    ds: ufl.Measure | None = None
    where: tuple | None = None
    follower: bool = True


@dataclass
class BodyForce:
    """Body force ``b . v dv`` per unit volume of the grid at t_n, at the particles.

    A description: creating it never communicates.

    Args:
        value: gdim numbers (scaled by the load time t), a UFL vector expression, a
            callable ``value(x, t)`` returning one, or ``value(t) -> gdim floats``.
    """

    value: object


# ------------------------------------------------------------------ assembly
@dataclass
class LoadContext:
    """What the load terms need from the solver (UFL objects)."""

    mesh: object
    v: object
    time: fem.Constant
    dx: object
    f: object | None  # incremental deformation gradient (None: small kinematics)


def _n_args(fn) -> int:
    try:
        return len(inspect.signature(fn).parameters)
    except (TypeError, ValueError):
        return 2


def _value(value, shape: tuple, ctx: LoadContext, what: str, updaters: list):
    """UFL expression of a load value (see module doc).

    Old-style ``value(t)`` callables get a Constant refreshed by ``updaters``.
    """
    mesh = ctx.mesh
    if isinstance(value, ufl.core.expr.Expr):
        expr = value
    elif callable(value) and _n_args(value) == 1:
        c = fem.Constant(mesh, np.zeros(shape))

        def update(t, c=c, fn=value):
            val = np.asarray(fn(t), dtype=np.float64)
            if val.shape != shape or not np.all(np.isfinite(val)):
                raise ValueError(
                    f"{what}: value({t!r}) = {val!r}; expected finite numbers of shape {shape}"
                )
            c.value[...] = val

        updaters.append(update)
        expr = c
    elif callable(value):
        try:
            expr = value(ufl.SpatialCoordinate(mesh), ctx.time)
        except TypeError as e:
            raise TypeError(
                f"{what}: value(x, t) must build a UFL expression from the UFL x and t "
                f"(ufl.sin, not numpy): {e}"
            ) from e
        if not isinstance(expr, ufl.core.expr.Expr):
            try:
                expr = (
                    ufl.as_ufl(expr)
                    if shape == ()
                    else ufl.as_vector(list(np.asarray(expr, float)))
                )
            except (TypeError, ValueError) as e:
                raise TypeError(
                    f"{what}: value(x, t) must return a UFL expression, got {expr!r}"
                ) from e
    else:
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise TypeError(
                f"{what}: value={value!r} is not numbers, a UFL expression or a callable"
            ) from e
        if arr.shape != shape or not np.all(np.isfinite(arr)):
            raise ValueError(f"{what}: value={value!r}; expected finite numbers of shape {shape}")
        c = fem.Constant(mesh, arr)
        expr = ctx.time * c
    if tuple(expr.ufl_shape) != shape:
        raise ValueError(f"{what}: value has UFL shape {expr.ufl_shape}, expected {shape}")
    return expr


def _surface(load, mesh, what: str):
    if load.ds is not None and load.where is not None:
        raise ValueError(
            f"{what}: give ds or where, not both (ds={load.ds!r}, where={load.where!r})"
        )
    if load.where is not None:
        w = load.where
        if not (
            isinstance(w, tuple) and len(w) == 2 and hasattr(w[0], "find") and hasattr(w[0], "dim")
        ):
            raise ValueError(f"{what}: where={w!r}; expected (facet meshtags, id or ids)")
        tags, ids = w
        if tags.dim != mesh.topology.dim - 1:
            raise ValueError(
                f"{what}: where has meshtags of dimension {tags.dim}; facet tags have "
                f"dimension {mesh.topology.dim - 1}"
            )
        ids_t = (int(ids),) if np.ndim(ids) == 0 else tuple(int(i) for i in ids)
        if not ids_t:
            raise ValueError(f"{what}: where={w!r} names no ids")
        return ufl.Measure("ds", domain=mesh, subdomain_data=tags)(
            ids_t if len(ids_t) > 1 else ids_t[0]
        )
    if load.ds is not None:
        if not isinstance(load.ds, ufl.Measure) or load.ds.integral_type() != "exterior_facet":
            raise ValueError(f"{what}: ds={load.ds!r} is not an exterior-facet ufl.Measure")
        return load.ds
    return ufl.Measure("ds", domain=mesh)


def external_forms(loads: Sequence, ctx: LoadContext):
    """UFL external virtual work of ``loads``.

    Returns:
        (all terms, the terms that depend on the displacement increment (follower
        loads), value updaters ``u(t)``).
    """
    d = ctx.mesh.geometry.dim
    total = follower = None
    updaters: list = []
    v = ctx.v
    for k, load in enumerate(loads):
        what = f"loads[{k}] ({type(load).__name__})"
        if isinstance(load, Traction):
            term = ufl.dot(_value(load.value, (d,), ctx, what, updaters), v) * _surface(
                load, ctx.mesh, what
            )
            dep = False
        elif isinstance(load, Pressure):
            p = _value(load.value, (), ctx, what, updaters)
            n = ufl.FacetNormal(ctx.mesh)
            ds = _surface(load, ctx.mesh, what)
            if load.follower and ctx.f is not None:
                j = ufl.det(ctx.f)
                term = -p * j * ufl.dot(ufl.dot(ufl.inv(ctx.f).T, n), v) * ds
                dep = True
            else:
                term = -p * ufl.dot(n, v) * ds
                dep = False
        elif isinstance(load, BodyForce):
            term = ufl.dot(_value(load.value, (d,), ctx, what, updaters), v) * ctx.dx
            dep = False
        else:
            raise TypeError(f"{what}: expected Traction, Pressure or BodyForce, got {load!r}")
        total = term if total is None else total + term
        if dep:
            follower = term if follower is None else follower + term
    return total, follower, updaters
