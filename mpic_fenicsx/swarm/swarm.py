"""The Swarm: material particles living in a DOLFINx mesh.

A swarm owns, per local particle, its position ``x``, its owning local cell ``cells``
(always a cell owned by this rank), its reference coordinates ``X`` in that cell, a
global id, and any number of named fields. Particles are kept sorted by (cell, id), so
the particles of owned cell c are ``[cell_offsets[c], cell_offsets[c + 1])``.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

from mpi4py import MPI

import basix
import dolfinx
import numpy as np
import numpy.typing as npt

from mpic_fenicsx.parallel import agreed
from mpic_fenicsx.swarm import seeding
from mpic_fenicsx.swarm.locate import Locator
from mpic_fenicsx.swarm.relocation import (
    POLICIES,
    RelocationCounts,
    SwarmRelocation,
    _check_policy,
)

__all__ = ["CELL_TYPES", "MAX_PER_CELL", "POLICIES", "RelocationCounts", "Swarm"]

#: Largest ``per_cell`` that :meth:`Swarm.fill` accepts.
MAX_PER_CELL = 100_000
_FIELD_DTYPES = (np.dtype(np.float64), np.dtype(np.int32))


#: Cell types a swarm can live in.
CELL_TYPES = ("interval", "triangle", "quadrilateral", "tetrahedron", "hexahedron")


def _check_mesh(mesh) -> None:
    """A DOLFINx mesh of one supported cell type (the same on every rank)."""
    if not isinstance(mesh, dolfinx.mesh.Mesh):
        raise TypeError(f"mesh must be a dolfinx.mesh.Mesh, got {type(mesh).__name__}")
    names = [dolfinx.cpp.mesh.to_string(ct) for ct in mesh.topology.entity_types[-1]]
    if len(names) != 1 or names[0] not in CELL_TYPES:
        raise ValueError(
            f"a swarm needs a mesh of one cell type among {CELL_TYPES}, got a mesh of "
            f"{' and '.join(names)} cells"
        )


class Swarm(SwarmRelocation):
    """Particles in a DOLFINx mesh, with named per-particle fields.

    Collective: each rank passes its own points (global coordinates, anywhere in the
    domain); they are located and sent to the ranks owning their cells. An error on
    any rank (bad points, points outside with policy ``"error"``) is raised on every
    rank.

    Args:
        mesh: The DOLFINx mesh (triangles, quadrilaterals, tetrahedra, hexahedra;
            affine or higher-degree geometry).
        points: This rank's particle positions, one point per row: shape (n, gdim),
            or (n, 3) with zero trailing coordinates. A DOLFINx-style array of
            coordinates per row (shape (gdim, n) or (3, n)) is refused when its shape or
            its values show it (pass ``points.T``); with 2 or 3 points in 2D, or 3 in
            3D, the two layouts have the same shape and rows are read as points.
        policy: What to do with points outside the mesh: ``"error"`` (default) raises
            ``ValueError``, ``"remove"`` drops and counts them, ``"clamp"`` moves them
            onto the closest boundary point.

    Raises:
        ValueError: non-finite points, wrong shape, points outside the mesh (policy
            ``"error"``), unknown policy.
    """

    def __init__(self, mesh: dolfinx.mesh.Mesh, points: npt.ArrayLike, policy: str = "error"):
        _check_policy(policy)
        self._init_empty(mesh)
        with agreed(self.comm, "Swarm"):
            x = self._check_points(points, "points")
        ids = self._new_ids(len(x))
        #: Counts of the creation (outside points removed or clamped).
        self.creation_counts = self._place(
            x, np.full(len(x), -1, np.int32), ids, {}, policy, keep=False, what="Swarm"
        )

    # ---------------------------------------------------------------- creation
    def _init_empty(self, mesh: dolfinx.mesh.Mesh) -> None:
        _check_mesh(mesh)
        self.mesh = mesh
        self.comm: MPI.Intracomm = mesh.comm
        self._loc = Locator(mesh)
        tdim, gdim = mesh.topology.dim, mesh.geometry.dim
        self._x = np.zeros((0, gdim))
        self._X = np.zeros((0, tdim))
        self._cells = np.zeros(0, dtype=np.int32)
        self._ids = np.zeros(0, dtype=np.int64)
        self._fields: dict[str, np.ndarray] = {}
        self._defaults: dict[str, Any] = {}
        self._next_id = 0
        self._offsets = np.zeros(self._loc.num_owned + 1, dtype=np.int64)
        #: Incremented after every change of positions, cells, particle set, fields or
        #: weight scheme. Bound forms compare it before they run (nothing else happens
        #: at a change: see :mod:`mpic_fenicsx.quadrature.state`).
        self.version = 0
        #: Population control applied after every relocation, or None.
        self.population_control = None
        #: Total particles removed so far (all ranks), by any operation.
        self.removed_total = 0
        #: Attributes that other modules attach (weight scheme, bound data, ...).
        self._attached: dict[str, Any] = {}

    @classmethod
    def _from_layout(cls, mesh, X_ref: np.ndarray, ids: np.ndarray, cells: np.ndarray) -> Swarm:
        self = cls.__new__(cls)
        self._init_empty(mesh)
        x = self._loc.geom.push_forward(cells, X_ref)
        self._set_state(x, cells, X_ref, ids, {})
        self.creation_counts = RelocationCounts()
        self._next_id = int(self.comm.allreduce(int(ids.max()) + 1 if len(ids) else 0, op=MPI.MAX))
        return self

    @classmethod
    def fill(
        cls, mesh: dolfinx.mesh.Mesh, per_cell: int, layout: str = "random", seed: int = 0
    ) -> Swarm:
        """Seed per_cell particles in every cell.

        Collective.

        The layout does not depend on the number of ranks: random draws are keyed by
        the original (input) cell index.

        Args:
            mesh: The mesh.
            per_cell: Particles per cell (>= 1; a perfect power k**tdim for
                ``layout="regular"``).
            layout: ``"random"`` (uniform in the reference cell) or ``"regular"``
                (a sub-grid, see :func:`seeding.regular_reference_points`).
            seed: Random seed.

        Returns:
            The new swarm.
        """
        if isinstance(per_cell, bool) or not isinstance(per_cell, (int, np.integer)):
            raise TypeError(f"per_cell must be an int, got {per_cell!r}")
        if per_cell < 1:
            raise ValueError(f"per_cell must be >= 1, got per_cell={per_cell}")
        if per_cell > MAX_PER_CELL:
            raise ValueError(
                f"per_cell={per_cell} is above MAX_PER_CELL={MAX_PER_CELL}; refine the mesh "
                "instead "
                "(the cost of the weights and of the kernels grows with the particles of a cell)"
            )
        if layout not in seeding.LAYOUTS:
            raise ValueError(f"unknown layout={layout!r}; expected one of {seeding.LAYOUTS}")
        seed = seeding.check_seed(seed)
        _check_mesh(mesh)
        tdim = mesh.topology.dim
        nown = mesh.topology.index_map(tdim).size_local
        orig = np.asarray(mesh.topology.original_cell_index[:nown], dtype=np.int64)
        cells = np.repeat(np.arange(nown, dtype=np.int32), per_cell)
        ids = (orig[:, None] * per_cell + np.arange(per_cell)).reshape(-1)
        cell_type = basix.CellType[dolfinx.cpp.mesh.to_string(mesh.topology.cell_type)]
        if layout == "random":
            X = seeding.random_reference_points(cell_type, tdim, int(seed), ids)
        else:
            X = np.tile(seeding.regular_reference_points(cell_type, tdim, per_cell), (nown, 1))
        swarm = cls._from_layout(mesh, X, ids, cells)
        swarm._next_id = int(mesh.topology.index_map(tdim).size_global) * per_cell
        return swarm

    @classmethod
    def gauss(cls, mesh: dolfinx.mesh.Mesh, degree: int | None = None, *, form=None) -> Swarm:
        """Particles exactly at the points of basix's default quadrature rule of a degree.

        Collective.

        The points are those DOLFINx/FFCx use for ``dx(degree=degree)``, in basix's
        order within each cell; the reference weight of each point is stored in the
        float64 field ``"gauss_weight"``.

        Args:
            mesh: The mesh.
            degree: Polynomial degree the rule integrates exactly (>= 0).
            form: Instead of ``degree``: UFL form(s) written with ``ufl.dx`` (e.g.
                ``[a, L]``); the degree is the one DOLFINx would use for their cell
                integrals (:func:`~mpic_fenicsx.quadrature.degree.cell_quadrature_degree`:
                the measure's ``quadrature_degree``, else UFL's estimate, as in FFCx).

        Raises:
            ValueError: a negative or non-integral degree; both or neither of
                ``degree`` and ``form``.
        """
        if (degree is None) == (form is None):
            raise ValueError(
                f"Swarm.gauss needs exactly one of degree and form, got degree={degree!r} and "
                f"form={'None' if form is None else type(form).__name__}"
            )
        if form is not None:
            from mpic_fenicsx.quadrature.degree import cell_quadrature_degree

            degree = cell_quadrature_degree(form)
        if isinstance(degree, bool) or not isinstance(degree, (int, np.integer)) or degree < 0:
            raise ValueError(f"degree must be a non-negative int, got degree={degree!r}")
        _check_mesh(mesh)
        tdim = mesh.topology.dim
        cell_type = basix.CellType[dolfinx.cpp.mesh.to_string(mesh.topology.cell_type)]
        pts, wts = basix.make_quadrature(cell_type, int(degree))
        nq = len(wts)
        nown = mesh.topology.index_map(tdim).size_local
        orig = np.asarray(mesh.topology.original_cell_index[:nown], dtype=np.int64)
        cells = np.repeat(np.arange(nown, dtype=np.int32), nq)
        ids = (orig[:, None] * nq + np.arange(nq)).reshape(-1)
        swarm = cls._from_layout(mesh, np.tile(pts, (nown, 1)), ids, cells)
        swarm._next_id = int(mesh.topology.index_map(tdim).size_global) * nq
        swarm.add_field("gauss_weight", value=0.0)
        swarm._fields["gauss_weight"][:] = np.tile(wts, nown)
        swarm._attached["weight_scheme"] = "gauss"
        return swarm

    # ------------------------------------------------------------- properties
    @property
    def x(self) -> np.ndarray:
        """Positions, shape (num_local, gdim). Call :meth:`relocate` after changing them.

        Not collective (reading or writing positions; relocation is collective).
        """
        return self._x

    @x.setter
    def x(self, value: npt.ArrayLike) -> None:
        value = np.asarray(value, dtype=np.float64)
        if value.shape != self._x.shape:
            raise ValueError(f"x must have shape {self._x.shape}, got {value.shape}")
        self._x[:] = value

    @property
    def cells(self) -> np.ndarray:
        """Owning local cell of each particle (always an owned cell), shape (num_local,).

        Not collective.
        """
        return self._cells

    @property
    def X(self) -> np.ndarray:
        """Reference coordinates in the owning cell, shape (num_local, tdim).

        Not collective.
        """
        return self._X

    @property
    def ids(self) -> np.ndarray:
        """Global particle ids (unique over all ranks), shape (num_local,).

        Not collective.
        """
        return self._ids

    @property
    def num_local(self) -> int:
        """Particles on this rank.

        Not collective.
        """
        return len(self._x)

    @property
    def num_global(self) -> int:
        """Particles on all ranks.

        Collective (one allreduce, which also agrees :attr:`removed_total`).
        """
        local = np.array([self.num_local, self._removed_pending], dtype=np.int64)
        tot = self.comm.allreduce(local, op=MPI.SUM) if self.comm.size > 1 else local
        self._removed_agreed += int(tot[1])
        self._removed_pending = 0
        return int(tot[0])

    @property
    def cell_offsets(self) -> np.ndarray:
        """CSR offsets over owned cells, shape (num_owned_cells + 1,).

        Not collective.
        """
        return self._offsets

    @property
    def particles_per_cell(self) -> np.ndarray:
        """Particle count of every owned cell.

        Not collective.
        """
        return np.diff(self._offsets)

    @property
    def fields(self) -> Mapping[str, np.ndarray]:
        """Read-only mapping of field name to array ``(n, *shape)``; values may be written.

        Not collective (reading or writing values in place never communicates).
        """
        return MappingProxyType(self._fields)

    @property
    def locator(self) -> Locator:
        """The point locator (geometry, neighbours, migration) of the mesh.

        Not collective.
        """
        return self._loc

    # ---------------------------------------------------------------- fields
    def add_field(
        self,
        name: str,
        shape: tuple[int, ...] | int = (),
        dtype: npt.DTypeLike = np.float64,
        value=0,
    ) -> np.ndarray:
        """Add a per-particle field.

        Not collective: any rank may call it alone, but every rank must hold the same
        fields before the next collective operation (which checks it and raises on every
        rank otherwise).

        Args:
            name: Field name (a Python identifier, not already used).
            shape: Shape of the value at one particle (``()`` scalar, ``(3,)``,
                ``(3, 3)``, ...).
            dtype: ``np.float64`` or ``np.int32``.
            value: Initial value (broadcast to every particle); also the value given
                to particles added later without this field.

        Returns:
            The field array, shape ``(num_local, *shape)``.
        """
        if not isinstance(name, str) or not name.isidentifier():
            raise ValueError(f"field name must be a Python identifier, got {name!r}")
        if name in self._fields:
            raise ValueError(f"field {name!r} already exists")
        shape = (shape,) if isinstance(shape, (int, np.integer)) else tuple(shape)
        if any((not isinstance(s, (int, np.integer))) or s < 1 for s in shape):
            raise ValueError(f"field shape must be a tuple of positive ints, got shape={shape!r}")
        dt = np.dtype(dtype)
        if dt not in _FIELD_DTYPES:
            raise TypeError(f"field dtype must be float64 or int32, got dtype={dt}")
        try:
            given = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise TypeError(
                f"field {name!r}: value must be a number or an array of numbers, got {value!r}"
            ) from e
        if dt == np.int32 and not (
            np.all(np.isfinite(given)) and np.array_equal(given, np.round(given))
        ):
            raise ValueError(
                f"field {name!r} is int32: value must be integral, got value={value!r}"
            )
        if not np.all(np.isfinite(given)):
            raise ValueError(f"field {name!r}: value must be finite, got value={value!r}")
        try:
            default = np.broadcast_to(given.astype(dt), shape).copy()
        except ValueError as e:
            raise ValueError(
                f"field {name!r}: value of shape {given.shape} does not fit the per-particle shape "
                f"{shape}"
            ) from e
        self._fields[name] = np.broadcast_to(default, (self.num_local, *shape)).copy()
        self._defaults[name] = default
        self._changed()
        return self._fields[name]

    def remove_field(self, name: str) -> None:
        """Delete a field.

        Not collective (see :meth:`add_field`).
        """
        if name not in self._fields:
            raise KeyError(f"no field {name!r}; fields are {sorted(self._fields)}")
        del self._fields[name], self._defaults[name]
        self._changed()

    def _check_field_values(self, name: str, values: npt.ArrayLike, n: int) -> np.ndarray:
        if name not in self._fields:
            raise ValueError(f"unknown field {name!r}; fields are {sorted(self._fields)}")
        ref = self._fields[name]
        arr = np.asarray(values)
        want = (n, *ref.shape[1:])
        if arr.shape != want:
            raise ValueError(f"field {name!r} needs shape {want}, got {arr.shape}")
        if arr.dtype != ref.dtype and not np.can_cast(arr.dtype, ref.dtype, casting="same_kind"):
            raise TypeError(
                f"field {name!r} has dtype {ref.dtype}, got values of dtype {arr.dtype}"
            )
        return arr.astype(ref.dtype, copy=False)

    # ------------------------------------------------------- adding / removing
    def add_particles(
        self, x: npt.ArrayLike, policy: str = "error", **fields: npt.ArrayLike
    ) -> RelocationCounts:
        """Add particles at positions x.

        Collective (ranks may pass none). All or nothing: an error on any rank is
        raised on every rank and no particle is added.

        Args:
            x: Positions, shape (m, gdim).
            policy: Outside-the-mesh policy, as for the constructor.
            **fields: Values of existing fields for the new particles, each of shape
                ``(m, *field_shape)``; fields not given take their default value.

        Returns:
            Relocation counts of the new particles.
        """
        with self._transaction():
            with agreed(self.comm, "add_particles"):
                _check_policy(policy)
                x = self._check_points(x, "x")
                vals = {k: self._check_field_values(k, v, len(x)) for k, v in fields.items()}
            ids = self._new_ids(len(x))
            return self._place(
                x, np.full(len(x), -1, np.int32), ids, vals, policy, keep=True, what="add_particles"
            )

    def remove(self, mask: npt.ArrayLike) -> int:
        """Remove the local particles where mask is True.

        Not collective: any rank may call it alone. The particles removed are added
        to :attr:`removed_total` at the next collective operation.

        Returns:
            Number of particles removed on this rank.
        """
        mask = np.asarray(mask)
        if mask.dtype != np.bool_ or mask.shape != (self.num_local,):
            raise ValueError(
                f"mask must be a bool array of shape ({self.num_local},), got {mask.dtype} "
                f"{mask.shape}"
            )
        keep = ~mask
        n = int(mask.sum())
        if n == 0:
            return 0
        self._set_state(
            self._x[keep],
            self._cells[keep],
            self._X[keep],
            self._ids[keep],
            {k: v[keep] for k, v in self._fields.items()},
            presorted=True,  # a subset of sorted particles is sorted
        )
        self._removed_pending += n
        return n

    @property
    def removed_total(self) -> int:
        """Particles removed so far on all ranks, by any operation.

        Not collective. Removals by the collective operations (relocate, advect,
        population control) are counted when they return; those by the local
        :meth:`remove` are agreed at the next collective operation (relocate,
        advect, add_particles, population control, :attr:`num_global`).
        """
        return self._removed_agreed

    @removed_total.setter
    def removed_total(self, value: int) -> None:
        self._removed_agreed = int(value)
        self._removed_pending = 0

    def _agree_removed(self) -> int:
        """Fold the local removals into :attr:`removed_total` (collective); return it."""
        pending = self._removed_pending
        self._removed_agreed += (
            int(self.comm.allreduce(pending, op=MPI.SUM)) if self.comm.size > 1 else pending
        )
        self._removed_pending = 0
        return self._removed_agreed

    # -------------------------------------------------------------- relocation
    def relocate(self, policy: str = "remove") -> RelocationCounts:
        """Find owning cells and reference coordinates after positions changed.

        Collective. Each particle is looked for in its current cell, then across the
        facets it crossed, then in the cells sharing a vertex with it, then among all
        local cells, then by a global search. Particles that now belong to another rank
        are sent there with all their fields. A particle is in the domain if and only
        if some cell contains it to :data:`~mpic_fenicsx.swarm.locate.INSIDE_TOL` in
        reference coordinates; every other particle is outside and is handled by the
        policy. The attached population control, if any, runs afterwards.

        The call is all or nothing: if it fails on any rank (non-finite positions, a
        particle outside with ``policy="error"``, a failure of population control),
        every rank raises the same exception type naming the failing rank
        (:func:`mpic_fenicsx.parallel.agree`) and the swarm is left exactly as it was
        before the call (cells, reference coordinates, ids, fields, version; the
        positions as the caller set them).

        Args:
            policy: For particles that left the domain: ``"remove"`` (counted),
                ``"error"`` (``ValueError`` with the position), ``"clamp"`` (moved
                onto the closest boundary point).

        Returns:
            Global counts (moved, migrated, removed, clamped).

        Raises:
            ValueError: unknown policy, non-finite positions, or (policy ``"error"``)
                particles outside the mesh; on every rank.
        """
        return self._relocate(self._x, policy, "relocate")

    # ---------------------------------------------------------------- geometry
    def geometry_changed(self, follow: bool = False) -> RelocationCounts | None:
        """Tell the swarm that the mesh nodes moved.

        Collective when ``follow`` is False (it relocates); not collective
        otherwise. Every rank whose mesh moved must call it.

        Args:
            follow: If True the particles move with the mesh (their reference
                coordinates stay, positions are pushed forward). Otherwise positions
                stay and the particles are relocated in the moved mesh.
        """
        self._loc.geometry_changed()
        if follow:
            self._x = self._loc.geom.push_forward(self._cells, self._X)
            self._changed()
            return None
        return self.relocate()

    # --------------------------------------------------- delegated operations
    def advect(
        self, u, dt: float, order: int = 4, t: float = 0.0, policy: str = "remove"
    ) -> RelocationCounts:
        """Move particles by explicit Runge-Kutta in a velocity field and relocate.

        Collective. All or nothing: a failure on any rank is raised on every rank and
        leaves the swarm as it was.

        See :func:`mpic_fenicsx.swarm.advect.advect`.
        """
        from mpic_fenicsx.swarm.advect import advect

        return advect(self, u, dt, order=order, t=t, policy=policy)

    def write(self, path: str, t: float = 0.0):
        """Write particles and fields as one time of a VTK series (ParaView, ``pyvista.read``).

        Collective. See :func:`mpic_fenicsx.swarm.vtk_output.write`.

        Returns:
            The path of the ``.pvd`` time index.
        """
        from mpic_fenicsx.swarm.vtk_output import write

        return write(self, path, t)

    def write_vtx(self, path: str, t: float = 0.0, engine: str = "BP5"):
        """Append a step of particles and fields to per-rank VTX (ADIOS2) files.

        Collective. See :func:`mpic_fenicsx.swarm.vtx_output.write_vtx`.

        Returns:
            The files of all ranks.
        """
        from mpic_fenicsx.swarm.vtx_output import write_vtx

        return write_vtx(self, path, t, engine=engine)

    def checkpoint(self, path: str, extra: dict | None = None):
        """Save every particle and field exactly: one file per rank and an index.

        Collective (it also agrees :attr:`removed_total`, so that the checkpoint counts
        the particles removed by local :meth:`remove` calls). See
        :func:`mpic_fenicsx.swarm.checkpoint.checkpoint`.

        Args:
            path: The checkpoint directory.
            extra: JSON-serialisable data stored in the index
                (:func:`mpic_fenicsx.swarm.checkpoint.read_extra`).

        Returns:
            The checkpoint directory.
        """
        from mpic_fenicsx.swarm.checkpoint import checkpoint

        self._agree_removed()
        return checkpoint(self, path, extra=extra)

    @classmethod
    def restart(cls, path: str, mesh: dolfinx.mesh.Mesh) -> Swarm:
        """Restore a checkpoint on a mesh (any number of ranks, bitwise).

        Collective. See :func:`mpic_fenicsx.swarm.checkpoint.restart`.
        """
        from mpic_fenicsx.swarm.checkpoint import restart

        return restart(path, mesh)

    @property
    def dx(self):
        """UFL measure integrating at the particles with their weights.

        Not collective (forms built with it are compiled collectively by
        :func:`mpic_fenicsx.form`).
        """
        from mpic_fenicsx.quadrature.measure import swarm_measure

        return swarm_measure(self)

    def ufl_field(self, name: str):
        """UFL coefficient standing for a per-particle field. Not collective."""
        from mpic_fenicsx.quadrature.measure import particle_field

        return particle_field(self, name)

    def evaluate(self, expr) -> np.ndarray:
        """Values of a UFL expression at every local particle, ``(num_local, *shape)``.

        Not collective: see :func:`mpic_fenicsx.quadrature.evaluate.evaluate`.
        """
        from mpic_fenicsx.quadrature.evaluate import evaluate

        return evaluate(self, expr)

    def set_weights(self, scheme: str) -> None:
        """Select the integration weight scheme (``volume``, ``voronoi``, ``moment:k``).

        Collective. See :func:`mpic_fenicsx.quadrature.weights.set_weights`.
        """
        from mpic_fenicsx.quadrature.weights import set_weights

        set_weights(self, scheme)

    def weight_report(self) -> dict[str, Any]:
        """Scheme, fallback and empty cells, min/max/total weight and mesh volume.

        Collective. See :func:`mpic_fenicsx.quadrature.weights.weight_report`.
        """
        from mpic_fenicsx.quadrature.weights import weight_report

        return weight_report(self)

    @property
    def weights(self) -> np.ndarray:
        """Physical integration weight of every local particle.

        Not collective: computed from the local particles on first use after a change
        (the collective operations that change the particles agree on the fallbacks).
        """
        from mpic_fenicsx.quadrature.weights import physical_weights

        return physical_weights(self)

    def __repr__(self) -> str:
        """Size, fields, cell type and version (local values)."""
        return (
            f"Swarm(num_local={self.num_local}, fields={sorted(self._fields)}, "
            f"cell={self._loc.geom.cell_type}, version={self.version})"
        )

    # ------------------------------------------------------ particles <-> mesh
    def project(self, f, V, mass: str = "particles"):
        """L2 projection of a particle field or UFL expression onto V by particle quadrature.

        Collective. See :func:`mpic_fenicsx.swarm.transfer.project`.
        """
        from mpic_fenicsx.swarm.transfer import project

        return project(self, f, V, mass=mass)

    def interpolate(self, u, name: str) -> np.ndarray:
        """Write the values of a Function (or UFL expression) at the particles into field ``name``.

        Not collective (call it on every rank). See
        :func:`mpic_fenicsx.swarm.transfer.interpolate`.
        """
        from mpic_fenicsx.swarm.transfer import interpolate

        return interpolate(self, u, name)
