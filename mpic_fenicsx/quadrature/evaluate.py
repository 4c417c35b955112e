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
# expression -> signature key: FFCx's signature renumbers the whole expression tree, a
# cost paid on every call otherwise (UFL hashes and compares expressions structurally,
# with coefficients by identity, so an equal expression has the same signature)
_signatures: dict = {}
_MAX_SIGNATURES = 64


def _signature(expr, cellname: str, dtype, field_dtypes: tuple) -> tuple:
    k = (expr, cellname, np.dtype(dtype).name, field_dtypes)
    try:
        hit = _signatures.get(k)
    except TypeError:  # unhashable: compute every time
        hit, k = None, None
    if hit is None:
        pts, _ = placeholder_rule(cellname)
        hit = (expression_signature(expr, pts), np.dtype(dtype).name, field_dtypes)
        if k is not None:
            if len(_signatures) >= _MAX_SIGNATURES:
                _signatures.pop(next(iter(_signatures)))
            _signatures[k] = hit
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


def evaluate(swarm, expr, dtype=None) -> np.ndarray:
    """Values of a UFL expression at every local particle, shape ``(num_local, *value_shape)``.

    ``expr`` may contain Functions and their derivatives, Constants, particle fields
    (``swarm.ufl_field``), ``SpatialCoordinate`` and cell geometry quantities.
    Not collective: the ghost values of the Functions are used as they are (scatter
    them forward first if they were changed, as for ``Function.eval``).
    """
    mesh = swarm.mesh
    if dtype is None:
        dtype = dolfinx.default_scalar_type
    expr = ufl.as_ufl(expr)
    shape = tuple(expr.ufl_shape)
    n = swarm.num_local
    if not ufl.domain.extract_domains(expr):
        # spatially constant expression: attach the mesh through a zero term
        x = ufl.SpatialCoordinate(mesh)
        expr = expr + 0 * x[0] if shape == () else expr + ufl.zero(shape) * x[0]
    cellname = dolfinx.cpp.mesh.to_string(mesh.topology.cell_type)
    original = ufl.algorithms.extract_coefficients(expr)
    dtypes, fdt = field_dtypes(original)
    key, src, mod = _compile(expr, cellname, dtype, fdt)

    coeffs, field_names = kernel_coefficients(swarm, original, src.original_coefficient_positions)

    cache = quadrature_state(swarm).expression_blocks
    bkey = (key, tuple(sorted(field_names.items())))
    block = cache.get(bkey)
    if block is None:
        block = DataBlock(swarm, src.entries, field_names, dtypes, dtype)
        cache[bkey] = block
    block.refresh()

    constants = [c._cpp_object for c in ufl.algorithms.analysis.extract_constants(expr)]
    constants.append(block.constant._cpp_object)
    tdim = mesh.topology.dim
    nown = mesh.topology.index_map(tdim).size_local
    cells = np.arange(nown, dtype=np.int32)
    ptr = int(mod.ffi.cast("uintptr_t", getattr(mod.lib, src.kernels[0].cname)))
    active = np.arange(len(coeffs), dtype=np.int8)
    cpp = dolfinx.fem.form_cpp_class(dtype)(
        [],
        {IntegralType.cell: [(0, ptr, cells, active)]},
        coeffs,
        constants,
        False,
        [],
        mesh._cpp_object,
    )
    f = dolfinx.fem.Form(cpp)
    if coeffs:
        packed = dolfinx.fem.pack_coefficients(f)[(IntegralType.cell, 0)]
        packed = np.asarray(packed, dtype=dtype)
        packed = packed.reshape(nown, packed.size // nown if nown else 0)
    else:
        packed = np.zeros((nown, 0), dtype=dtype)
    # the cell index is the last packed value the kernel reads
    packed = np.ascontiguousarray(np.column_stack([packed, cells.astype(dtype)]), dtype=dtype)
    consts = np.ascontiguousarray(dolfinx.fem.pack_constants(f), dtype=dtype)
    rdt = np.real(np.zeros(1, dtype=dtype)).dtype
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
    ctype = {
        "float64": "double*",
        "float32": "float*",
        "complex128": "double _Complex*",
        "complex64": "float _Complex*",
    }
    st = ctype[np.dtype(dtype).name]
    rt = ctype[rdt.name]
    mod.lib.mpic_eval_driver(
        nown,
        ffi.cast(st, out.ctypes.data),
        vs,
        ffi.cast("int64_t*", offsets.ctypes.data),
        ffi.cast(st, packed.ctypes.data),
        packed.shape[1],
        ffi.cast(st, consts.ctypes.data),
        ffi.cast(rt, x.ctypes.data),
        ffi.cast("int32_t*", dofmap.ctypes.data),
        ncd,
    )
    return out.reshape((n, *shape))
