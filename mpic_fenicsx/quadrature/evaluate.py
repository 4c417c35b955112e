"""Values of UFL expressions at the particles.

The expression is compiled by FFCx's :class:`ExpressionGenerator` on the placeholder
points, with the same runtime substitution as the swarm integrals (tables, loop bound
and particle fields from the swarm's data block; see :mod:`.codegen`).  A small C
driver in the same module loops over the owned cells and calls the kernel with the
coefficients and constants that DOLFINx packs (``dolfinx.fem.pack_coefficients`` of
a rank-0 Form holding the kernel, plus a column with the cell index), writing the
values of the particles of each cell contiguously (particles are sorted by cell).

Not collective: the data are the swarm's quadrature state
(:mod:`mpic_fenicsx.quadrature.state`), refreshed locally when the swarm changed, and
no DOLFINx object that communicates is created. The first call for a new expression
compiles it (a file lock, no MPI).
"""

from __future__ import annotations

import threading
import weakref

import dolfinx
import dolfinx.fem
import numpy as np
import ufl
from dolfinx.fem import IntegralType

from mpic_fenicsx.quadrature.codegen import expression_signature, generate_expression_module
from mpic_fenicsx.quadrature.forms import field_dtypes, kernel_coefficients
from mpic_fenicsx.quadrature.jit import compile_module
from mpic_fenicsx.quadrature.measure import placeholder_rule
from mpic_fenicsx.quadrature.state import DataBlock, quadrature_state

__all__ = ["evaluate"]

_compiled: dict = {}
_lock = threading.Lock()
# expression -> {(cell, dtype, field dtypes): signature key}: FFCx's signature renumbers
# the whole expression tree, a cost paid on every call otherwise (UFL hashes and compares
# expressions structurally, with coefficients by identity, so an equal expression has the
# same signature). Weak keys: an entry must not keep the expression's Functions, and so
# their meshes and communicators, alive after the caller dropped them.
_signatures: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_MAX_PREPARED = 32
_CTYPES = {
    "float64": "double*",
    "float32": "float*",
    "complex128": "double _Complex*",
    "complex64": "float _Complex*",
}


def _signature(expr, cellname: str, dtype, field_dtypes: tuple) -> tuple:
    k = (cellname, np.dtype(dtype).name, field_dtypes)
    try:
        per_expr = _signatures.get(expr)
    except TypeError:  # unhashable or not weakly referenceable: compute every time
        per_expr = None
    hit = None if per_expr is None else per_expr.get(k)
    if hit is None:
        pts, _ = placeholder_rule(cellname)
        hit = (expression_signature(expr, pts), np.dtype(dtype).name, field_dtypes)
        try:
            _signatures.setdefault(expr, {})[k] = hit
        except TypeError:
            pass
    return hit


def _compile(expr, cellname: str, dtype, field_dtypes: tuple):
    key = _signature(expr, cellname, dtype, field_dtypes)
    with _lock:
        hit = _compiled.get(key)
        if hit is None:
            src = generate_expression_module(expr, cellname, dtype)
            mod = compile_module(None, src.source, src.cdef, key=src.cache_key(repr(key)))
            hit = (key, src, mod)
            _compiled[key] = hit
    return hit


class _Prepared:
    """What an evaluation of one expression on one swarm reuses from call to call.

    The compiled module, the data block, and the DOLFINx Form holding the kernel with
    the expression's Functions and Constants (packed again at every call: their values
    may change, the objects do not).
    """

    def __init__(self, swarm, expr, dtype):
        mesh = swarm.mesh
        self.shape = tuple(expr.ufl_shape)
        if not ufl.domain.extract_domains(expr):
            # spatially constant expression: attach the mesh through a zero term
            x = ufl.SpatialCoordinate(mesh)
            expr = expr + 0 * x[0] if self.shape == () else expr + ufl.zero(self.shape) * x[0]
        cellname = dolfinx.cpp.mesh.to_string(mesh.topology.cell_type)
        original = ufl.algorithms.extract_coefficients(expr)
        dtypes, fdt = field_dtypes(original)
        key, src, self.mod = _compile(expr, cellname, dtype, fdt)
        coeffs, field_names = kernel_coefficients(
            swarm, original, src.original_coefficient_positions
        )
        cache = quadrature_state(swarm).expression_blocks
        bkey = (key, tuple(sorted(field_names.items())))
        block = cache.get(bkey)
        if block is None:
            block = DataBlock(swarm, src.entries, field_names, dtypes, dtype)
            cache[bkey] = block
        self.block = block
        constants = [c._cpp_object for c in ufl.algorithms.analysis.extract_constants(expr)]
        constants.append(block.constant._cpp_object)
        tdim = mesh.topology.dim
        self.nown = nown = mesh.topology.index_map(tdim).size_local
        self.cells = np.arange(nown, dtype=np.int32)
        ptr = int(self.mod.ffi.cast("uintptr_t", getattr(self.mod.lib, src.kernels[0].cname)))
        active = np.arange(len(coeffs), dtype=np.int8)
        cpp = dolfinx.fem.form_cpp_class(dtype)(
            [],
            {IntegralType.cell: [(0, ptr, self.cells, active)]},
            coeffs,
            constants,
            False,
            [],
            mesh._cpp_object,
        )
        self.form = dolfinx.fem.Form(cpp)
        self.has_coefficients = bool(coeffs)
        self.packed: np.ndarray | None = None  # coefficients and cell index per cell
        self.real_dtype = np.real(np.zeros(1, dtype=dtype)).dtype


def _prepared(swarm, expr, dtype) -> _Prepared:
    """The cached :class:`_Prepared` of (expr, dtype) on ``swarm`` (built on a miss)."""
    cache = quadrature_state(swarm).expression_blocks
    dt = np.dtype(dtype).name
    # the same expression object again (a solver's iterates): found by identity, which
    # is safe while the entry holds the object, and costs no structural UFL hash/compare
    kid = ("prepared-id", id(expr), dt)
    hit = cache.get(kid)
    if hit is not None and hit[0] is expr:
        return hit[1]
    try:
        k = ("prepared", expr, dt)
        hit = cache.get(k)
    except TypeError:  # unhashable: prepare every time
        return _Prepared(swarm, expr, dtype)
    if hit is None:
        hit = _Prepared(swarm, expr, dtype)
        _bounded_put(cache, "prepared", k, hit)
    _bounded_put(cache, "prepared-id", kid, (expr, hit))
    return hit


def _bounded_put(cache: dict, kind: str, key, value) -> None:
    """``cache[key] = value``, first dropping the oldest entry of ``kind`` beyond the bound."""
    if key not in cache:
        old = [c for c in cache if c[0] == kind]
        if len(old) >= _MAX_PREPARED:
            del cache[old[0]]
    cache[key] = value


def evaluate(swarm, expr, dtype=None) -> np.ndarray:
    """Values of a UFL expression at every local particle, shape ``(num_local, *value_shape)``.

    ``expr`` may contain Functions and their derivatives, Constants, particle fields
    (``swarm.ufl_field``), ``SpatialCoordinate`` and cell geometry quantities.
    Not collective: the ghost values of the Functions are used as they are (scatter
    them forward first if they were changed, as for ``Function.eval``).  The kernel
    and the DOLFINx objects of an expression are kept with the swarm's quadrature
    state (the last 32 expressions), so that evaluating the same expression again,
    e.g. once per Newton iterate, only packs its coefficients and runs the kernel.
    """
    mesh = swarm.mesh
    if dtype is None:
        dtype = dolfinx.default_scalar_type
    pr = _prepared(swarm, ufl.as_ufl(expr), dtype)
    shape = pr.shape
    n = swarm.num_local
    pr.block.refresh()
    mod, f, nown, cells = pr.mod, pr.form, pr.nown, pr.cells
    if pr.has_coefficients:
        coeffs = dolfinx.fem.pack_coefficients(f)[(IntegralType.cell, 0)]
        coeffs = coeffs.reshape(nown, coeffs.size // nown if nown else 0)
    else:
        coeffs = np.zeros((nown, 0), dtype=dtype)
    # the cell index is the last packed value the kernel reads (a column set once)
    packed = pr.packed
    if packed is None or packed.shape[1] != coeffs.shape[1] + 1:
        packed = pr.packed = np.empty((nown, coeffs.shape[1] + 1), dtype=dtype)
        packed[:, -1] = cells
    packed[:, :-1] = coeffs
    consts = np.ascontiguousarray(dolfinx.fem.pack_constants(f), dtype=dtype)
    rdt = pr.real_dtype
    x = mesh.geometry.x
    if x.dtype != rdt or not x.flags.c_contiguous:
        x = np.ascontiguousarray(x, dtype=rdt)
    dofmap = mesh.geometry.dofmaps[0]
    if dofmap.dtype != np.int32 or not dofmap.flags.c_contiguous:  # pragma: no cover
        dofmap = np.ascontiguousarray(dofmap, dtype=np.int32)
    ncd = dofmap.shape[1]
    vs = int(np.prod(shape, dtype=int))
    out = np.zeros((n, vs), dtype=dtype)  # FFCx kernels add to their output
    offsets = np.ascontiguousarray(swarm.cell_offsets, dtype=np.int64)
    ffi = mod.ffi
    if consts.size == 0:
        consts = np.zeros(1, dtype=dtype)
    st = _CTYPES[np.dtype(dtype).name]
    rt = _CTYPES[rdt.name]

    def buf(ptr_type: str, a: np.ndarray):
        # from_buffer costs a tenth of casting a.ctypes.data (the arrays outlive the call)
        return ffi.from_buffer(ptr_type[:-1] + "[]", a)

    mod.lib.mpic_eval_driver(
        nown,
        buf(st, out),
        vs,
        buf("int64_t*", offsets),
        buf(st, packed),
        packed.shape[1],
        buf(st, consts),
        buf(rt, x),
        buf("int32_t*", dofmap),
        ncd,
    )
    return out.reshape((n, *shape))
