"""Compile UFL forms with swarm integrals into ordinary ``dolfinx.fem.Form`` objects.

``form(a)`` compiles every integral of ``a`` with the extended FFCx generator of
:mod:`mpic_fenicsx.quadrature.codegen` into one cffi module (cached on disk and per
process), and builds one DOLFINx Form from the kernel addresses with
``dolfinx.fem.form_cpp_class(dtype)(spaces, integrals, coefficients, constants, ...)``.

The coefficients passed to DOLFINx are the form's coefficients without the particle
fields, plus a DG0 "cell index" Function (value ``c`` in local cell ``c``); the
constants are the form's constants plus one scalar Constant holding the slot index
of this Form's data block in the module's ``mpic_slots`` table.

A :class:`_Binding` owns the data block: per-particle element tables (tabulated with
basix for all particles at once, in FFCx's layout), reference weights and field
pointers.  It is rebuilt when ``swarm.version`` changes - eagerly by a listener the
swarm calls after each change, and as a check whenever DOLFINx reads
``form._cpp_object`` (i.e. before every assembly) - without recompiling anything.
"""

from __future__ import annotations

import threading
import weakref
from collections.abc import Sequence

import basix
import numpy as np
import numpy.typing as npt
import ufl

import dolfinx
import dolfinx.fem
import dolfinx.fem.petsc
from dolfinx import cpp as _cpp
from dolfinx.fem import IntegralType
from ffcx.element_interface import basix_index

from mpic_fenicsx.quadrature.codegen import CompiledSource, generate_form_module
from mpic_fenicsx.quadrature.jit import compile_module
from mpic_fenicsx.quadrature.measure import ParticleField, swarm_of_integral

__all__ = ["LinearProblem", "NonlinearProblem", "SwarmForm", "form", "has_swarm_integrals"]

_ITYPES = {
    "cell": IntegralType.cell,
    "exterior_facet": IntegralType.exterior_facet,
    "interior_facet": IntegralType.interior_facet,
    "vertex": IntegralType.vertex,
}

_compiled: dict[tuple, tuple[CompiledSource, object]] = {}
_lock = threading.Lock()


# ----------------------------------------------------------------- slots
class _SlotTable:
    """Free list of data-block slots of one compiled module."""

    def __init__(self, module, n):
        self.module = module
        self.free = list(range(n - 1, 0, -1))  # slot 0 stays unused (NULL)

    def acquire(self) -> int:
        if not self.free:
            raise RuntimeError("too many live swarm forms sharing one compiled module")
        return self.free.pop()

    def release(self, i: int) -> None:
        try:
            self.module.lib.mpic_set_slot(i, 0)
        except Exception:  # pragma: no cover - interpreter shutdown
            pass
        self.free.append(i)


_slot_tables: dict[int, _SlotTable] = {}


def _slots_of(module) -> _SlotTable:
    from mpic_fenicsx.quadrature.codegen import NUM_SLOTS

    t = _slot_tables.get(id(module))
    if t is None:
        t = _SlotTable(module, NUM_SLOTS)
        _slot_tables[id(module)] = t
    return t


# ------------------------------------------------------------- geometry
def _coordinate_element(mesh):
    return mesh.ufl_domain().ufl_coordinate_element()


def abs_detJ(mesh, cells: np.ndarray, X: np.ndarray) -> np.ndarray:
    """|det J| (or the pseudo-determinant) of the cell map at reference points X
    of the given cells, vectorised."""
    cells = np.asarray(cells, dtype=np.int32)
    n = len(cells)
    tdim = mesh.topology.dim
    gdim = mesh.geometry.dim
    if n == 0:
        return np.zeros(0)
    el = _coordinate_element(mesh).sub_elements[0]
    tab = el.tabulate(1, np.ascontiguousarray(X, dtype=np.float64))  # (1+tdim, n, ndofs)
    dphi = tab[1 : 1 + tdim]
    xg = mesh.geometry.x[mesh.geometry.dofmaps[0][cells]][:, :, :gdim]  # (n, ndofs, gdim)
    J = np.einsum("pki,jpk->pij", xg, dphi)
    if gdim == tdim:
        return np.abs(np.linalg.det(J))
    return np.sqrt(np.linalg.det(np.einsum("pki,pkj->pij", J, J)))


def cell_volumes(mesh) -> np.ndarray:
    """Volumes of the owned cells."""
    tdim = mesh.topology.dim
    nown = mesh.topology.index_map(tdim).size_local
    ct = basix.CellType[mesh.ufl_domain().ufl_cell().cellname]
    deg = _coordinate_element(mesh).embedded_superdegree
    pts, wts = basix.make_quadrature(ct, max(1, 2 * deg * tdim))
    cells = np.repeat(np.arange(nown, dtype=np.int32), len(wts))
    d = abs_detJ(mesh, cells, np.tile(pts, (nown, 1))).reshape(nown, len(wts))
    return d @ wts


def reference_weights(swarm) -> np.ndarray:
    """Per-particle weights as the kernels need them: physical weight / |detJ(X_p)|.

    Taken from :mod:`mpic_fenicsx.quadrature.weights` (cached there per swarm version
    and weight scheme).  Interim fallback if that module is missing: the Gauss
    reference weights of field ``"gauss_weight"``, else cell volume / particle count.
    """
    try:
        from mpic_fenicsx.quadrature import weights as _w
    except ImportError:  # interim, until the weights module exists
        _w = None
    if _w is not None:
        if hasattr(_w, "reference_weights"):
            return _w.reference_weights(swarm)
        phys = np.asarray(_w.physical_weights(swarm), dtype=np.float64)
        return np.ascontiguousarray(phys / abs_detJ(swarm.mesh, swarm.cells, swarm.X))
    if "gauss_weight" in swarm.fields:
        return np.ascontiguousarray(swarm.fields["gauss_weight"], dtype=np.float64)
    counts = np.diff(np.asarray(swarm.cell_offsets))
    phys = (cell_volumes(swarm.mesh) / np.maximum(counts, 1))[np.asarray(swarm.cells)]
    return np.ascontiguousarray(phys / abs_detJ(swarm.mesh, swarm.cells, swarm.X))


def cell_index_function(mesh) -> dolfinx.fem.Function:
    """DG0 Function whose value in local cell c is c (owned and ghost cells)."""
    f = getattr(mesh, "_mpic_cell_index", None)
    if f is None:
        V = dolfinx.fem.functionspace(mesh, ("DG", 0))
        f = dolfinx.fem.Function(V, name="mpic_cell_index")
        tdim = mesh.topology.dim
        im = mesh.topology.index_map(tdim)
        n = im.size_local + im.num_ghosts
        dofs = V.dofmap.list[:n, 0]
        f.x.array[dofs] = np.arange(n, dtype=f.x.array.dtype)
        mesh._mpic_cell_index = f
    return f


# --------------------------------------------------------------- binding
class _Binding:
    """The runtime data block of one Form (one swarm), rebound on swarm changes."""

    def __init__(self, swarm, compiled: CompiledSource, module, field_names: dict[int, str], dtype):
        self._swarm = weakref.ref(swarm)
        self.compiled = compiled
        self.module = module
        self.field_names = field_names
        self.real_dtype = np.real(np.zeros(1, dtype=dtype)).dtype
        self.version = None
        self.empty = np.zeros(0, dtype=np.int32)
        self._arrays: list = []
        self._fields_bound: dict[str, object] = {}
        self._weights_src = None
        self.block = np.zeros(len(compiled.entries), dtype=np.uintp)
        table = _slots_of(module)
        self.slot = table.acquire()
        self.constant = dolfinx.fem.Constant(swarm.mesh, np.asarray(self.slot, dtype=dtype))
        self._finalizer = weakref.finalize(self, table.release, self.slot)
        ref = weakref.ref(self)

        def listener(sw, ref=ref):
            b = ref()
            if b is not None:
                try:
                    b.rebuild()
                except Exception:
                    b.version = None  # retried (and reported) at the next assembly

        self._listener = listener
        swarm._listeners.append(listener)
        weakref.finalize(self, _remove_listener, self._swarm, listener)
        self.rebuild()

    @property
    def swarm(self):
        s = self._swarm()
        if s is None:
            raise RuntimeError("the swarm of this form no longer exists")
        return s

    def rebuild(self) -> None:
        sw = self.swarm
        rdt = self.real_dtype
        X = np.ascontiguousarray(sw.X, dtype=np.float64)
        offsets = np.ascontiguousarray(sw.cell_offsets, dtype=np.int64)
        counts = np.diff(offsets)
        n = len(X)
        tabs: dict = {}
        arrays = []
        fields_bound = {}
        for entry in self.compiled.entries:
            if entry.kind == "offsets":
                a = offsets
            elif entry.kind == "weights":
                src = reference_weights(sw)
                self._weights_src = src
                a = np.ascontiguousarray(src, dtype=rdt)
            elif entry.kind == "table" and n == 0:
                a = np.zeros((0, entry.width), dtype=rdt)  # basix.ufl cannot tabulate at no points
            elif entry.kind == "table":
                element, avg, ld, fc = entry.spec
                assert avg is None
                comp, _, _ = element.get_component_element(fc)
                order = int(sum(ld))
                key = (comp, order)
                if key not in tabs:
                    tabs[key] = comp.tabulate(order, X)
                a = np.ascontiguousarray(tabs[key][basix_index(ld)], dtype=rdt)
                if a.shape != (n, entry.width):
                    raise RuntimeError(f"table layout mismatch {a.shape} != {(n, entry.width)}")
            elif entry.kind == "field":
                name = self.field_names[entry.coefficient]
                if name not in sw.fields:
                    raise KeyError(f"the swarm has no field {name!r} any more")
                src = sw.fields[name]
                fields_bound[name] = src
                a = np.asarray(src).reshape(n, int(np.prod(src.shape[1:], dtype=np.int64)))
                if a.dtype != rdt or not a.flags.c_contiguous:
                    a = np.ascontiguousarray(a, dtype=rdt)
                if a.shape[1] != entry.width:
                    raise ValueError(
                        f"particle field {name!r} has {a.shape[1]} values per particle, the "
                        f"form was compiled for {entry.width}"
                    )
            else:  # pragma: no cover
                raise RuntimeError(entry.kind)
            arrays.append(a)
        block = np.array([a.ctypes.data for a in arrays], dtype=np.uintp)
        self._arrays = arrays
        self.block = block
        self._fields_bound = fields_bound
        self.module.lib.mpic_set_slot(self.slot, int(block.ctypes.data))
        self.empty = np.flatnonzero(counts == 0).astype(np.int32)
        # Rebuilds follow swarm changes, which are collective: agree on empty cells here
        # so that every rank raises (or repopulates) together instead of one rank alone.
        self.num_empty_global = int(sw.comm.allreduce(len(self.empty)))
        self.version = sw.version

    def _stale(self, sw) -> bool:
        if self.version != sw.version:
            return True
        for name, src in self._fields_bound.items():
            cur = sw.fields.get(name)
            if cur is not src:
                return True
            if src.dtype != self.real_dtype:
                return True  # converted copy: refresh the values
        if self._weights_src is not None and reference_weights(sw) is not self._weights_src:
            return True  # weight scheme changed
        return False

    def ensure(self) -> None:
        """Rebind if the swarm changed; raise for empty cells."""
        sw = self.swarm
        if self._stale(sw):
            self.rebuild()
        if self.num_empty_global:
            pc = getattr(sw, "population_control", None)
            if pc is not None:
                pc.apply(sw)
                if self._stale(sw):
                    self.rebuild()
            if self.num_empty_global:
                raise_empty_cells(sw, self.empty, self.num_empty_global)


def raise_empty_cells(swarm, empty, num_global: int) -> None:
    cells = ", ".join(str(int(c)) for c in empty[:8])
    more = "" if len(empty) <= 8 else f" (and {len(empty) - 8} more)"
    here = f"local cells {cells}{more} on rank {swarm.mesh.comm.rank}" if len(empty) else "none on this rank"
    raise ValueError(
        f"{num_global} owned cell(s) of the swarm measure have no particles ({here}). "
        "Integration at the particles would "
        "be singular there; add particles or attach population control "
        "(swarm.population_control)."
    )


def _remove_listener(swarm_ref, listener) -> None:
    sw = swarm_ref()
    if sw is not None:
        try:
            sw._listeners.remove(listener)
        except ValueError:
            pass


# ------------------------------------------------------------------ Form
class SwarmForm(dolfinx.fem.Form):
    """A ``dolfinx.fem.Form`` whose swarm data are refreshed before each use."""

    def __init__(self, cpp_form, binding: _Binding, code=None, module=None):
        self.__dict__["_mpic_binding"] = binding
        super().__init__(cpp_form, None, code, module)

    @property
    def _cpp_object(self):
        b = self.__dict__.get("_mpic_binding")
        if b is not None:
            b.ensure()
        return self.__dict__["_mpic_cpp"]

    @_cpp_object.setter
    def _cpp_object(self, value):
        self.__dict__["_mpic_cpp"] = value

    @property
    def swarm(self):
        return self._mpic_binding.swarm

    def rebind(self) -> None:
        """Force a rebuild of the data block."""
        self._mpic_binding.rebuild()


def has_swarm_integrals(a) -> bool:
    return isinstance(a, ufl.Form) and any(swarm_of_integral(i) is not None for i in a.integrals())


def _swarm_of_form(a: ufl.Form):
    swarms = []
    for itg in a.integrals():
        s = swarm_of_integral(itg)
        if s is not None and not any(s is t for t in swarms):
            swarms.append(s)
    for c in a.coefficients():
        if isinstance(c, ParticleField) and not any(c.mpic_swarm is t for t in swarms):
            swarms.append(c.mpic_swarm)
    if len(swarms) != 1:
        raise NotImplementedError("a form may integrate over the particles of one swarm only")
    return swarms[0]


def _compile(a: ufl.Form, dtype, form_compiler_options, comm):
    key = (a.signature(), np.dtype(dtype).name, repr(sorted((form_compiler_options or {}).items())))
    with _lock:
        hit = _compiled.get(key)
        if hit is None:
            src = generate_form_module(a, dtype, form_compiler_options)
            mod = compile_module(comm, src.source, src.cdef)
            hit = (src, mod)
            _compiled[key] = hit
    return hit


def _default_entities(mesh, itype: IntegralType) -> np.ndarray:
    top = mesh.topology
    tdim = top.dim
    if itype == IntegralType.cell:
        return np.arange(top.index_map(tdim).size_local, dtype=np.int32)
    top.create_connectivity(tdim - 1, tdim)
    top.create_connectivity(tdim, tdim - 1)
    if itype == IntegralType.exterior_facet:
        facets = _cpp.mesh.exterior_facet_indices(top._cpp_object if hasattr(top, "_cpp_object") else top)
    elif itype == IntegralType.interior_facet:
        f2c = top.connectivity(tdim - 1, tdim)
        nf = top.index_map(tdim - 1).size_local
        nc = np.diff(f2c.offsets)[:nf]
        facets = np.flatnonzero(nc == 2).astype(np.int32)
    else:
        raise NotImplementedError(f"default domain of {itype}")
    cpp_top = top._cpp_object if hasattr(top, "_cpp_object") else top
    return np.asarray(_cpp.fem.compute_integration_domains(itype, cpp_top, facets), dtype=np.int32)


def _entities(mesh, itype: IntegralType, sid: int, data) -> np.ndarray:
    if sid == -1:
        return _default_entities(mesh, itype)
    if data is None:
        return np.zeros(0, dtype=np.int32)
    ((_, ents),) = dolfinx.fem.forms.get_integration_domains(itype, data, [sid])
    return np.asarray(ents, dtype=np.int32)


def kernel_coefficients(swarm, original, positions) -> tuple[list, dict[int, str]]:
    """The packed coefficients of a compiled swarm kernel, and its particle fields.

    Args:
        swarm: The swarm the kernel integrates or evaluates over.
        original: The UFL coefficients in their original order.
        positions: For each FFCx coefficient number, its original position.

    Returns:
        The C++ Functions DOLFINx packs (the cell-index Function last) and a map from
        FFCx coefficient number to particle-field name.
    """
    coeffs = []
    field_names = {}
    for i, p in enumerate(positions):
        c = original[p]
        if isinstance(c, ParticleField):
            if c.mpic_swarm is not swarm:
                raise ValueError("particle field of another swarm")
            field_names[i] = c.mpic_name
            continue
        if not hasattr(c, "_cpp_object"):
            raise TypeError(f"coefficient {c} is not a dolfinx.fem.Function")
        coeffs.append(c._cpp_object)
    coeffs.append(cell_index_function(swarm.mesh)._cpp_object)
    return coeffs, field_names


def _swarm_form(a: ufl.Form, dtype, form_compiler_options, jit_options, entity_maps) -> SwarmForm:
    swarm = _swarm_of_form(a)
    (domain,) = a.ufl_domains()
    cargo = domain.ufl_cargo()
    mesh = swarm.mesh
    if cargo is not None and cargo is not mesh._cpp_object:
        raise ValueError("the form's mesh is not the mesh of the swarm")
    src, mod = _compile(a, dtype, form_compiler_options, mesh.comm)

    original = a.coefficients()
    coeffs, field_names = kernel_coefficients(swarm, original, src.original_coefficient_positions)
    ncoeffs = len(coeffs)
    binding = _Binding(swarm, src, mod, field_names, dtype)
    constants = [c._cpp_object for c in a.constants()] + [binding.constant._cpp_object]

    sd = a.subdomain_data().get(domain, {})
    integrals: dict = {}
    needs_perm = False
    active = np.arange(ncoeffs, dtype=np.int8)
    ids_used: dict = {}
    for k in src.kernels:
        ids_used.setdefault(k.integral_type, set()).add(k.subdomain_id)
    for k in src.kernels:
        itype = _ITYPES[k.integral_type]
        data = next((d for d in sd.get(k.integral_type, []) if d is not None), None)
        ents = _entities(mesh, itype, k.subdomain_id, data)
        sid = k.subdomain_id
        if sid == -1:  # DOLFINx wants a non-negative id for the default domain
            used = ids_used[k.integral_type]
            sid = 0 if 0 not in used else max(used) + 1
        ptr = int(mod.ffi.cast("uintptr_t", getattr(mod.lib, k.cname)))
        integrals.setdefault(itype, []).append((sid, ptr, ents, active))
        if itype == IntegralType.interior_facet:
            needs_perm = True
    spaces = [arg.ufl_function_space() for arg in a.arguments()]
    for V in spaces:
        if V.element.needs_dof_transformations:
            needs_perm = True
    if needs_perm:
        mesh.topology.create_entity_permutations()
    _entity_maps = [] if entity_maps is None else [m._cpp_object for m in entity_maps]
    ftype = dolfinx.fem.form_cpp_class(dtype)
    cpp = ftype(
        [V._cpp_object for V in spaces],
        integrals,
        coeffs,
        constants,
        needs_perm,
        _entity_maps,
        mesh._cpp_object,
    )
    f = SwarmForm(cpp, binding, code=src.source, module=mod)
    binding.ensure()  # population control / empty-cell error already at creation
    return f


def form(
    form: ufl.Form | Sequence,
    dtype: npt.DTypeLike = dolfinx.default_scalar_type,
    form_compiler_options: dict | None = None,
    jit_options: dict | None = None,
    entity_maps=None,
):
    """Compile UFL form(s) to ``dolfinx.fem.Form`` (nested lists for block systems).

    Forms with integrals over a swarm measure are compiled with runtime particle
    quadrature (see module docstring); all other forms go to ``dolfinx.fem.form``.
    ``None`` entries and already compiled forms are passed through.
    """

    def _create(f):
        if f is None or isinstance(f, dolfinx.fem.Form):
            return f
        if isinstance(f, (list, tuple)):
            return [_create(g) for g in f]
        if isinstance(f, ufl.Form) and (
            has_swarm_integrals(f) or any(isinstance(c, ParticleField) for c in f.coefficients())
        ):
            return _swarm_form(f, dtype, form_compiler_options, jit_options, entity_maps)
        return dolfinx.fem.form(
            f,
            dtype=dtype,
            form_compiler_options=form_compiler_options,
            jit_options=jit_options,
            entity_maps=entity_maps,
        )

    return _create(form)


# -------------------------------------------------------------- problems
class _PatchedCreateForm:
    """Make dolfinx.fem.petsc compile through :func:`form` during a constructor."""

    _rlock = threading.RLock()

    def __enter__(self):
        self._rlock.acquire()
        self._saved = dolfinx.fem.petsc._create_form

        def _create_form(f, dtype=None, **kw):
            if dtype is None:
                from petsc4py import PETSc

                dtype = PETSc.ScalarType
            return form(f, dtype=dtype, **kw)

        dolfinx.fem.petsc._create_form = _create_form
        return self

    def __exit__(self, *exc):
        dolfinx.fem.petsc._create_form = self._saved
        self._rlock.release()
        return False


class LinearProblem(dolfinx.fem.petsc.LinearProblem):
    """``dolfinx.fem.petsc.LinearProblem`` compiling its forms with :func:`form`."""

    def __init__(self, a, L, *args, **kwargs):
        with _PatchedCreateForm():
            super().__init__(a, L, *args, **kwargs)


class NonlinearProblem(dolfinx.fem.petsc.NonlinearProblem):
    """``dolfinx.fem.petsc.NonlinearProblem`` compiling its forms with :func:`form`."""

    def __init__(self, F, u, *args, **kwargs):
        with _PatchedCreateForm():
            super().__init__(F, u, *args, **kwargs)
