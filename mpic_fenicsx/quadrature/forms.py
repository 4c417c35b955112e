"""Compile UFL forms with swarm integrals into ordinary ``dolfinx.fem.Form`` objects.

``form(a)`` compiles every integral of ``a`` with the extended FFCx generator of
:mod:`mpic_fenicsx.quadrature.codegen` into one cffi module (cached on disk and per
process), and builds one DOLFINx Form from the kernel addresses with
``dolfinx.fem.form_cpp_class(dtype)(spaces, integrals, coefficients, constants, ...)``.

The coefficients passed to DOLFINx are the form's coefficients without the particle
fields, plus a DG0 "cell index" Function (value ``c`` in local cell ``c``); the
constants are the form's constants plus one 4-component Constant holding the address
of the form's data block (:class:`~mpic_fenicsx.quadrature.state.DataBlock`).

The data the kernels read (offsets, weights, element tables, particle fields) belong
to the swarm's :class:`~mpic_fenicsx.quadrature.state.QuadratureState`, shared by every
form and expression of that swarm. A swarm change only advances ``swarm.version``;
reading ``form._cpp_object`` (what DOLFINx does before every assembly) compares
versions and, if stale, rebuilds locally, once per version. No getter communicates.

Collective: :func:`form` (compilation errors are raised on every rank; it creates the
cell-index Function and agrees on empty cells). Not collective: everything a
:class:`SwarmForm` does after creation.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence

import dolfinx
import dolfinx.fem
import dolfinx.fem.petsc
import numpy as np
import numpy.typing as npt
import ufl
from dolfinx import cpp as _cpp
from dolfinx.fem import IntegralType

from mpic_fenicsx.parallel import agreed
from mpic_fenicsx.quadrature.codegen import CompiledSource, generate_form_module
from mpic_fenicsx.quadrature.jit import compile_module
from mpic_fenicsx.quadrature.measure import ParticleField, compilable, swarm_of_integral
from mpic_fenicsx.quadrature.solve_check import check_solve
from mpic_fenicsx.quadrature.state import DataBlock, quadrature_state

__all__ = ["LinearProblem", "NonlinearProblem", "SwarmForm", "form", "has_swarm_integrals"]

_ITYPES = {
    "cell": IntegralType.cell,
    "exterior_facet": IntegralType.exterior_facet,
    "interior_facet": IntegralType.interior_facet,
    "vertex": IntegralType.vertex,
}

_compiled: dict[tuple, tuple[CompiledSource, object]] = {}
_lock = threading.Lock()


def cell_index_function(mesh) -> dolfinx.fem.Function:
    """DG0 Function whose value in local cell c is c (owned and ghost cells).

    Collective on first call for a mesh (it creates a function space); cached on the
    mesh afterwards.
    """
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


# ------------------------------------------------------------------ Form
class SwarmForm(dolfinx.fem.Form):
    """A ``dolfinx.fem.Form`` whose swarm data are refreshed before each use.

    Reading ``_cpp_object`` (DOLFINx does it before every assembly, and for ``rank``
    or ``function_spaces``) points the data block at the swarm's current quadrature
    state. That is a version comparison when nothing changed, and a local rebuild
    (once per swarm version, shared with every other form of the swarm) when
    something did. Not collective.
    """

    def __init__(self, cpp_form, block: DataBlock, code=None, module=None):
        """Wrap a compiled C++ form and the data block its kernels read."""
        self.__dict__["_mpic_block"] = block
        super().__init__(cpp_form, None, code, module)

    @property
    def _cpp_object(self):
        b = self.__dict__.get("_mpic_block")
        if b is not None:
            b.refresh()
            b.state.check_empty_cells()
        return self.__dict__["_mpic_cpp"]

    @_cpp_object.setter
    def _cpp_object(self, value):
        self.__dict__["_mpic_cpp"] = value

    @property
    def swarm(self):
        """The swarm whose particles are this form's integration points. Not collective."""
        return self._mpic_block.state.swarm

    @property
    def data_block(self) -> DataBlock:
        """The data block of this form (addresses of the swarm's runtime arrays).

        Not collective: reading it does not rebuild it (the getter of ``_cpp_object``
        does, locally).
        """
        return self._mpic_block

    def rebind(self) -> None:
        """Force the data block to be rebuilt from the swarm (not collective)."""
        self._mpic_block.version = None
        self._mpic_block.refresh()


def has_swarm_integrals(a) -> bool:
    """Whether ``a`` is a UFL form with an integral over a swarm measure. Not collective."""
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


def field_dtypes(coefficients) -> tuple[dict[str, np.dtype], tuple[str, ...]]:
    """The dtypes of the particle fields among coefficients.

    Returns name -> dtype, and the key (one entry per coefficient, "" for the others)
    the compiled modules depend on.
    """
    named = {c.mpic_name: c.mpic_dtype for c in coefficients if isinstance(c, ParticleField)}
    key = tuple(c.mpic_dtype.name if isinstance(c, ParticleField) else "" for c in coefficients)
    return named, key


def _compile(a: ufl.Form, dtype, form_compiler_options, comm):
    _, dtypes = field_dtypes(a.coefficients())
    key = (
        a.signature(),
        np.dtype(dtype).name,
        repr(sorted((form_compiler_options or {}).items())),
        dtypes,
    )
    with _lock:
        hit = _compiled.get(key)
        if hit is None:
            src = generate_form_module(compilable(a), dtype, form_compiler_options)
            mod = compile_module(comm, src.source, src.cdef, key=src.cache_key(repr(key)))
            hit = (src, mod)
            _compiled[key] = hit
    return hit


def _check_particle_fields(a: ufl.Form) -> None:
    """Particle fields may appear only in integrals over a swarm measure."""
    for itg in a.integrals():
        if swarm_of_integral(itg) is not None:
            continue
        for c in ufl.algorithms.extract_coefficients(itg.integrand()):
            if isinstance(c, ParticleField):
                raise ValueError(
                    f"particle field {c.mpic_name!r} is used in an integral of type "
                    f"{itg.integral_type()!r} "
                    f"(subdomain {itg.subdomain_id()!r}) that is not over the swarm measure; "
                    "particle fields have values only at the particles: integrate that term "
                    "with swarm.dx"
                )


def _check_same_mesh(a: ufl.Form, mesh) -> None:
    """Arguments and Functions of a swarm form must live on the swarm's mesh."""
    cpp = mesh._cpp_object
    where = []
    for arg in a.arguments():
        V = arg.ufl_function_space()
        if getattr(V, "mesh", None) is not None and V.mesh._cpp_object is not cpp:
            where.append(
                f"the {'test' if arg.number() == 0 else 'trial'} function (argument {arg.number()})"
            )
    for c in a.coefficients():
        V = getattr(c, "function_space", None)
        if not isinstance(c, ParticleField) and V is not None and V.mesh._cpp_object is not cpp:
            where.append(f"the Function {getattr(c, 'name', str(c))!r}")
    if where:
        raise ValueError(
            f"{', '.join(where)} of the form live(s) on another mesh than the swarm's "
            f"(mesh {mesh.name!r}, {mesh.topology.index_map(mesh.topology.dim).size_global} "
            "cells): "
            "a swarm integrates over its own mesh; build the function spaces on swarm.mesh, or "
            "the swarm on the mesh of the spaces"
        )


def _default_entities(mesh, itype: IntegralType) -> np.ndarray:
    top = mesh.topology
    tdim = top.dim
    if itype == IntegralType.cell:
        return np.arange(top.index_map(tdim).size_local, dtype=np.int32)
    top.create_connectivity(tdim - 1, tdim)
    top.create_connectivity(tdim, tdim - 1)
    if itype == IntegralType.exterior_facet:
        facets = _cpp.mesh.exterior_facet_indices(
            top._cpp_object if hasattr(top, "_cpp_object") else top
        )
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
    """The coefficients DOLFINx packs for a compiled swarm kernel, and its particle fields.

    Not collective.

    Args:
        swarm: The swarm the kernel integrates or evaluates over.
        original: The UFL coefficients in their original order.
        positions: For each FFCx coefficient number, its original position.

    Returns:
        The C++ Functions DOLFINx packs (without the cell-index Function) and a map
        from FFCx coefficient number to particle-field name.
    """
    coeffs = []
    field_names = {}
    for i, p in enumerate(positions):
        c = original[p]
        if isinstance(c, ParticleField):
            if c.mpic_swarm is not swarm:
                raise ValueError(f"particle field {c.mpic_name!r} belongs to another swarm")
            field_names[i] = c.mpic_name
            continue
        cpp = getattr(c, "_cpp_object", None)
        if cpp is None:
            raise TypeError(f"coefficient {c} is not a dolfinx.fem.Function")
        coeffs.append(cpp)
    return coeffs, field_names


def _swarm_form(a: ufl.Form, dtype, form_compiler_options, jit_options, entity_maps) -> SwarmForm:
    swarm = _swarm_of_form(a)
    mesh = swarm.mesh
    comm = mesh.comm
    with agreed(comm, "mpic_fenicsx.form"):
        _check_particle_fields(a)
        (domain,) = a.ufl_domains()
        cargo = domain.ufl_cargo()
        if cargo is not None and cargo is not mesh._cpp_object:
            raise ValueError(
                "the form's mesh is not the mesh of the swarm: build the form with the "
                "swarm's mesh (swarm.mesh), or a swarm on the form's mesh"
            )
        _check_same_mesh(a, mesh)
        src, mod = _compile(a, dtype, form_compiler_options, comm)
        coeffs, field_names = kernel_coefficients(
            swarm, a.coefficients(), src.original_coefficient_positions
        )
    coeffs.append(cell_index_function(mesh)._cpp_object)  # collective on first use
    block = DataBlock(swarm, src.entries, field_names, field_dtypes(a.coefficients())[0], dtype)
    constants = [c._cpp_object for c in a.constants()] + [block.constant._cpp_object]

    sd = a.subdomain_data().get(domain, {})
    integrals: dict = {}
    needs_perm = False
    active = np.arange(len(coeffs), dtype=np.int8)
    for k in src.kernels:
        itype = _ITYPES[k.integral_type]
        data = next((d for d in sd.get(k.integral_type, []) if d is not None), None)
        ents = _entities(mesh, itype, k.subdomain_id, data)
        # The integrals constructor keys DOLFINx's per-argument domains by position:
        # number the kernels of each type 0, 1, ...; the entities select the cells.
        sid = len(integrals.get(itype, []))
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
    f = SwarmForm(cpp, block, code=src.source, module=mod)
    state = quadrature_state(swarm)
    if state.agree_empty_cells() and swarm.population_control is not None:
        swarm.population_control.apply(swarm)  # collective, like this function
        state.agree_empty_cells()
    with agreed(comm, "mpic_fenicsx.form"):
        f._cpp_object  # bind now (local): the agreed empty-cell count raises on every rank
    return f


def form(
    form: ufl.Form | Sequence,
    dtype: npt.DTypeLike = dolfinx.default_scalar_type,
    form_compiler_options: dict | None = None,
    jit_options: dict | None = None,
    entity_maps=None,
):
    """Compile UFL forms to ``dolfinx.fem.Form`` objects (nested lists for block systems).

    Collective. Forms with integrals over a swarm measure are compiled with runtime
    particle quadrature (see module docstring); all other forms go to
    ``dolfinx.fem.form``. ``None`` entries and already compiled forms are passed
    through. A compilation error on any rank is raised on every rank.

    Args:
        form: A UFL form, or a (nested) sequence of them.
        dtype: Scalar type of the forms.
        form_compiler_options: FFCx options.
        jit_options: DOLFINx JIT options (forms without swarm integrals).
        entity_maps: Entity maps, as for ``dolfinx.fem.form``.

    Returns:
        The compiled form(s): :class:`SwarmForm` for forms with swarm integrals.

    Raises:
        ValueError: a particle field outside a swarm integral, a swarm of another
            mesh, cells without particles (and no population control).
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
def _scalar_type():
    from petsc4py import PETSc

    return PETSc.ScalarType


class LinearProblem(dolfinx.fem.petsc.LinearProblem):
    """``dolfinx.fem.petsc.LinearProblem`` with its forms compiled by :func:`form`.

    Collective. Takes the arguments of DOLFINx's class; ``a``, ``L`` and ``P`` may
    contain swarm integrals. DOLFINx's own class works as well when given forms
    compiled by :func:`form`.

    Unlike DOLFINx's, :meth:`solve` checks its result: a KSP that did not converge, or
    a direct solve that leaves ``|b - A x| / |b| > residual_tol`` (a singular matrix,
    for example a degree-2 element with one particle per cell), raises
    ``RuntimeError`` on every rank, naming the cells with too few particles.
    ``residual_tol=None`` (keyword) turns the check off.
    """

    def __init__(self, a, L, *args, residual_tol: float | None = 1e-6, **kwargs):
        ok = isinstance(residual_tol, float | int) and not isinstance(residual_tol, bool)
        if residual_tol is not None and not (ok and residual_tol > 0):
            raise ValueError(
                f"residual_tol must be a positive number or None, got {residual_tol!r}"
            )
        self._residual_tol = None if residual_tol is None else float(residual_tol)
        self._check_swarm = None
        if not isinstance(a, dolfinx.fem.Form) and has_swarm_integrals(a):
            self._check_swarm = _swarm_of_form(a)
        opts = {k: kwargs.get(k) for k in ("form_compiler_options", "jit_options", "entity_maps")}
        dtype = _scalar_type()
        if kwargs.get("u") is None and not isinstance(L, dolfinx.fem.Form):
            # DOLFINx reads the unknown's space from the UFL right-hand side
            if isinstance(L, Sequence):
                kwargs["u"] = [
                    dolfinx.fem.Function(Li.arguments()[0].ufl_function_space()) for Li in L
                ]
            else:
                kwargs["u"] = dolfinx.fem.Function(L.arguments()[0].ufl_function_space())
        a = form(a, dtype, **opts)
        L = form(L, dtype, **opts)
        if kwargs.get("P") is not None:
            kwargs["P"] = form(kwargs["P"], dtype, **opts)
        super().__init__(a, L, *args, **kwargs)

    def __del__(self):
        """Release DOLFINx's PETSc objects, if its constructor got to create them.

        DOLFINx's ``__del__`` reads what its ``__init__`` sets; a ValueError raised
        before it (a bad ``residual_tol``, a form error) leaves none of it. Local.
        """
        if hasattr(self, "_solver"):
            super().__del__()

    def solve(self):
        """Solve, then check the solve (see the class). Collective.

        Returns:
            The solution function(s), as DOLFINx's ``solve``.

        Raises:
            RuntimeError: The KSP diverged, or a direct solve left a relative residual
                above ``residual_tol``.
        """
        u = super().solve()
        space = None if isinstance(u, Sequence) else u.function_space
        check_solve(
            self.solver, self.A, self.b, self.x, self._residual_tol, self._check_swarm, space
        )
        return u


class NonlinearProblem(dolfinx.fem.petsc.NonlinearProblem):
    """``dolfinx.fem.petsc.NonlinearProblem`` with its forms compiled by :func:`form`.

    Collective. Takes the arguments of DOLFINx's class; if ``J`` is not given it is
    derived from the UFL residual (``ufl.derivative``, as DOLFINx does) before both
    are compiled.
    """

    def __init__(self, F, u, *args, **kwargs):
        opts = {k: kwargs.get(k) for k in ("form_compiler_options", "jit_options", "entity_maps")}
        dtype = _scalar_type()
        J = kwargs.get("J")
        if J is None:
            if isinstance(F, dolfinx.fem.Form):
                raise ValueError("NonlinearProblem given a compiled residual needs the Jacobian J")
            J = dolfinx.fem.forms.derivative_block(F, u)
        kwargs["J"] = form(J, dtype, **opts)
        if kwargs.get("P") is not None:
            kwargs["P"] = form(kwargs["P"], dtype, **opts)
        super().__init__(form(F, dtype, **opts), u, *args, **kwargs)
