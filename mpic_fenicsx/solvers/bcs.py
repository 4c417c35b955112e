"""Boundary-condition helpers for :class:`mpic_fenicsx.solvers.stokes.StokesSolver`.

Every helper returns a small spec object; the solver turns all specs into rows of one
:class:`~mpic_fenicsx.solvers.constraints.LinearConstraint` (Dirichlet values are
prescribed dofs, i.e. entries of g with zero rows of P; periodicity is u_slave =
u_master). Nothing here touches the matrix.

Where a condition applies (``where``):

* a wall name of the bounding box: ``"left"``/``"right"`` (x min/max), ``"bottom"``/
  ``"top"`` (y min/max in 2D; z in 3D), ``"front"``/``"back"`` (y min/max in 3D), or
  ``"all"`` / a list of names;
* a callable marker ``x -> bool array`` (as for ``dolfinx.mesh.locate_entities_boundary``);
* a tuple ``(facet_meshtags, value)``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from mpi4py import MPI

import dolfinx
import dolfinx.fem
import dolfinx.mesh
import numpy as np

__all__ = [
    "BoundaryCondition",
    "Periodic",
    "free_slip",
    "no_slip",
    "periodic_x",
    "prescribed_velocity",
    "simple_shear",
    "wall_facets",
]

_WALLS_2D = {"left": (0, 0), "right": (0, 1), "bottom": (1, 0), "top": (1, 1)}
_WALLS_3D = {
    "left": (0, 0),
    "right": (0, 1),
    "front": (1, 0),
    "back": (1, 1),
    "bottom": (2, 0),
    "top": (2, 1),
}


def _walls(gdim: int) -> dict:
    return _WALLS_2D if gdim == 2 else _WALLS_3D


def _bbox(msh) -> np.ndarray:
    x = msh.geometry.x
    gdim = msh.geometry.dim
    lo = x[:, :gdim].min(axis=0) if len(x) else np.full(gdim, np.inf)
    hi = x[:, :gdim].max(axis=0) if len(x) else np.full(gdim, -np.inf)
    lo, hi = np.ascontiguousarray(lo, dtype=np.float64), np.ascontiguousarray(hi, dtype=np.float64)
    msh.comm.Allreduce(MPI.IN_PLACE, lo, op=MPI.MIN)
    msh.comm.Allreduce(MPI.IN_PLACE, hi, op=MPI.MAX)
    return np.vstack([lo, hi])


def _check_where(where, gdim: int) -> None:
    names = _walls(gdim)
    if isinstance(where, str):
        if where != "all" and where not in names:
            raise ValueError(
                f"where={where!r} is not a wall name; use one of {sorted(names)} or 'all'"
            )
    elif isinstance(where, tuple) and len(where) == 2 and hasattr(where[0], "find"):
        pass
    elif callable(where):
        pass
    elif isinstance(where, Sequence) and where and all(isinstance(w, str) for w in where):
        for w in where:
            _check_where(w, gdim)
    else:
        raise ValueError(
            f"where={where!r}: expected a wall name, a list of names, a marker callable or "
            "(meshtags, value)"
        )


def wall_facets(msh, where, tol: float = 1e-10) -> list[tuple[np.ndarray, int | None]]:
    """Boundary facets of ``where`` as a list of (facets, normal axis or None).

    Collective.
    """
    gdim = msh.geometry.dim
    fdim = msh.topology.dim - 1
    _check_where(where, gdim)
    msh.topology.create_connectivity(fdim, msh.topology.dim)
    names = _walls(gdim)
    if isinstance(where, str) or (isinstance(where, Sequence) and not isinstance(where, tuple)):
        lst = (
            list(names) if where == "all" else ([where] if isinstance(where, str) else list(where))
        )
        bb = _bbox(msh)
        scale = max(1.0, float(np.max(bb[1] - bb[0])))
        out = []
        for w in lst:
            ax, side = names[w]
            val = bb[side, ax]
            f = dolfinx.mesh.locate_entities_boundary(
                msh, fdim, lambda x, ax=ax, val=val: np.abs(x[ax] - val) < tol * scale
            )
            out.append((f, ax))
        return out
    if isinstance(where, tuple):
        tags, value = where
        return [(np.asarray(tags.find(value), dtype=np.int32), _normal_axis(msh, tags.find(value)))]
    f = dolfinx.mesh.locate_entities_boundary(msh, fdim, where)
    return [(f, _normal_axis(msh, f))]


def _normal_axis(msh, facets) -> int | None:
    """The common axis of the normals of axis-aligned facets (collective), else None."""
    gdim = msh.geometry.dim
    fdim = msh.topology.dim - 1
    facets = np.asarray(facets, dtype=np.int32)
    spread = np.zeros(gdim)
    if len(facets):
        msh.topology.create_connectivity(fdim, 0)
        geom = dolfinx.mesh.entities_to_geometry(msh, fdim, facets)
        xf = msh.geometry.x[geom][:, :, :gdim]  # (nf, nv, gdim)
        spread = np.ptp(xf, axis=1)  # (nf, gdim)
        flat = spread < 1e-12 * max(1.0, float(np.max(spread)) if spread.size else 1.0)
        ok = np.all(flat, axis=0).astype(np.int32)  # axes flat on all local facets
    else:
        ok = np.ones(gdim, dtype=np.int32)
    ok = np.ascontiguousarray(ok, dtype=np.int32)
    msh.comm.Allreduce(MPI.IN_PLACE, ok, op=MPI.MIN)
    axes = np.flatnonzero(ok)
    return int(axes[0]) if len(axes) == 1 else None


def _value_fn(value, gdim: int, what: str) -> Callable:
    if callable(value):
        return value
    v = np.asarray(value, dtype=np.float64)
    if v.shape == ():
        v = np.full(gdim, float(v))
    if v.shape != (gdim,):
        raise ValueError(
            f"{what}={value!r}: expected a scalar, a length-{gdim} vector or a callable"
        )
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{what}={value!r} must be finite")
    return lambda x: np.tile(v[:, None], (1, x.shape[1]))


@dataclass
class BoundaryCondition:
    """Prescribed velocity components on a part of the boundary.

    A description: creating it never communicates.

    Attributes:
        where: see the module docstring.
        value: constant (scalar / gdim vector) or callable ``x -> (gdim, n)``.
        components: velocity components constrained: ``None`` all, ``"normal"`` the
            wall-normal one (axis-aligned walls), or a tuple of ints.
        name: for messages.
    """

    where: object
    value: object = 0.0
    components: object = None
    name: str = "prescribed_velocity"

    def apply(self, constraint, V, block: int = 0) -> list[tuple[np.ndarray, tuple[int, ...]]]:
        """Add the prescribed dofs to ``constraint``; return (facets, components, normal axis).

        Collective (the walls' extents and normals are agreed over the mesh's communicator).
        """
        msh = V.mesh
        gdim = msh.geometry.dim
        fdim = msh.topology.dim - 1
        fn0 = _value_fn(self.value, gdim, "value")

        def fn(x):
            r = np.asarray(fn0(x), dtype=np.float64)
            if r.ndim == 1:
                r = np.tile(r[:, None], (1, x.shape[1])) if r.shape == (gdim,) else r[None, :]
            return r[:gdim]

        uval = dolfinx.fem.Function(V)
        uval.interpolate(fn)
        covered = []
        for facets, ax in wall_facets(msh, self.where):
            if self.components is None:
                comps = tuple(range(gdim))
            elif self.components == "normal":
                if ax is None:
                    raise ValueError(
                        f"{self.name}: the facets of where={self.where!r} are not on one "
                        "axis-aligned plane; free slip needs axis-aligned walls"
                    )
                comps = (ax,)
            else:
                comps = tuple(int(c) for c in self.components)
            for c in comps:
                dofs = dolfinx.fem.locate_dofs_topological(V.sub(c), fdim, facets)
                constraint.add_dirichlet(block, dofs, uval.x.array[dofs])
            covered.append((facets, comps, ax))
        return covered


@dataclass
class Periodic:
    """Periodicity along ``axis`` (velocity and pressure): x_axis = max slaved to min.

    A description: creating it never communicates.
    """

    axis: int = 0
    bounds: tuple[float, float] | None = None
    tol: float = 1e-8
    name: str = field(default="periodic")


def _check_where_arg(where, name):
    if where is None:
        raise ValueError(f"{name}: where=None; give a wall name, marker or (meshtags, value)")
    names = set(_WALLS_3D) | {"all"}
    lst = [where] if isinstance(where, str) else (list(where) if isinstance(where, list) else [])
    for w in lst:
        if not isinstance(w, str) or w not in names:
            raise ValueError(
                f"{name}: where={where!r}: {w!r} is not a wall name; use one of {sorted(names)}"
            )


def no_slip(where="all") -> BoundaryCondition:
    """U = 0 on ``where``.

    Not collective.
    """
    _check_where_arg(where, "no_slip")
    return BoundaryCondition(where, 0.0, None, "no_slip")


def free_slip(where="all") -> BoundaryCondition:
    """U . n = 0 on axis-aligned walls (tangential components and stress free).

    Not collective.
    """
    _check_where_arg(where, "free_slip")
    return BoundaryCondition(where, 0.0, "normal", "free_slip")


def prescribed_velocity(where, value, components=None) -> BoundaryCondition:
    """U = value (constant, vector or callable ``x -> (gdim, n)``) on ``where``.

    Not collective.

    ``components``: ``None`` (all), ``"normal"`` or a tuple of component indices.
    """
    _check_where_arg(where, "prescribed_velocity")
    if not callable(value):
        v = np.asarray(value, dtype=np.float64)
        if v.ndim > 1 or not np.all(np.isfinite(v)):
            raise ValueError(
                f"prescribed_velocity: value={value!r} must be a finite scalar, vector or a "
                "callable"
            )
    if components is not None and components != "normal":
        try:
            comps = tuple(int(c) for c in components)
        except TypeError as e:
            raise ValueError(
                f"prescribed_velocity: components={components!r} must be None, 'normal' or ints"
            ) from e
        if not comps or any(c < 0 or c > 2 for c in comps):
            raise ValueError(f"prescribed_velocity: components={components!r} must be in 0..gdim-1")
    return BoundaryCondition(where, value, components, "prescribed_velocity")


def simple_shear(
    velocity: float = 1.0, bottom: float | None = None, axis: int = 0
) -> list[BoundaryCondition]:
    """Simple shear between the bottom and top walls.

    Not collective.

    Top wall: tangential velocity ``+velocity`` along ``axis`` (default x), zero normal
    velocity; bottom wall: ``-velocity`` if ``bottom is None`` else ``bottom``.
    Combine with :func:`periodic_x` for a periodic shear box.
    """
    try:
        V = float(velocity)
        Vb = -V if bottom is None else float(bottom)
    except (TypeError, ValueError) as e:
        raise ValueError(
            f"simple_shear: velocity={velocity!r}, bottom={bottom!r} must be numbers"
        ) from e
    if not (np.isfinite(V) and np.isfinite(Vb)):
        raise ValueError(f"simple_shear: velocity={velocity!r}, bottom={bottom!r} must be finite")
    if axis not in (0, 1):
        raise ValueError(f"simple_shear: axis={axis!r} must be 0 (x) or 1 (y in 3D)")

    def val(s):
        def f(x):
            out = np.zeros((x.shape[0], x.shape[1]))
            out[axis] = s
            return out

        return f

    return [
        BoundaryCondition("top", val(V), None, "simple_shear"),
        BoundaryCondition("bottom", val(Vb), None, "simple_shear"),
    ]


def periodic_x(bounds: tuple[float, float] | None = None, tol: float = 1e-8) -> Periodic:
    """Periodicity in x (the right wall is slaved to the left wall), all fields.

    Not collective.
    """
    if bounds is not None:
        try:
            lo, hi = (float(b) for b in bounds)
        except (TypeError, ValueError) as e:
            raise ValueError(f"periodic_x: bounds={bounds!r} must be (x_min, x_max)") from e
        if not hi > lo:
            raise ValueError(f"periodic_x: bounds={bounds!r} must satisfy x_min < x_max")
    if not tol > 0:
        raise ValueError(f"periodic_x: tol={tol!r} must be > 0")
    return Periodic(0, bounds, tol, "periodic_x")
