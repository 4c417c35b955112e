"""The swarm measure and per-particle UFL coefficients.

``swarm.dx`` is an ordinary ``ufl.Measure("dx")`` whose metadata asks FFCx for a
*custom* quadrature rule on a fixed set of generic placeholder points. The points
are interior, non-symmetric and deterministic per cell type, so FFCx classifies its
element tables (zeros / ones / piecewise / varying) exactly as it would for real
particle positions.  :mod:`mpic_fenicsx.quadrature.codegen` recognises the
placeholder rule in FFCx's IR and turns its point-dependent tables, weights and
loop bound into runtime data of the current cell.

The metadata also carries a :class:`SwarmTag` whose UFL signature is a constant, so
that forms over different swarms with the same integrand share one compiled module.

The points and weights in the metadata of ``swarm.dx`` are :class:`PlaceholderArray`
objects: :func:`mpic_fenicsx.form` swaps them for the arrays before FFCx sees the form,
while any other compiler (``dolfinx.fem.form``, DOLFINx's ``LinearProblem``) fails
on them with a ``ValueError`` that names :func:`mpic_fenicsx.form`, instead of
integrating at the placeholder points.

``swarm.ufl_field(name)`` is a :class:`ParticleField`: a ``ufl.Coefficient`` on a
basix quadrature element with the same placeholder points.  FFCx sees a
point-varying ("quadrature") table for it; the code generator replaces every access
to it by a read of the particle's value in the swarm's field array.

Nothing here communicates: the measure, the tags and the particle-field coefficients are
UFL objects built on each rank.
"""

from __future__ import annotations

import weakref

import basix
import basix.ufl
import numpy as np
import ufl

__all__ = [
    "ParticleField",
    "PlaceholderArray",
    "SwarmTag",
    "compilable",
    "particle_field",
    "placeholder_rule",
    "swarm_measure",
]

_USE_MPIC_FORM = (
    "integrals over a swarm measure (swarm.dx) and particle fields must be compiled with "
    "mpic_fenicsx.form (or mpic_fenicsx.LinearProblem / NonlinearProblem, or DOLFINx's "
    "problem classes given forms compiled by mpic_fenicsx.form); dolfinx.fem.form would "
    "integrate at placeholder points"
)

#: Number of placeholder points.  Not equal to the dimension of any supported
#: scalar element (so no table can look like a "quadrature" identity table).
NUM_PLACEHOLDER_POINTS = 11

_RULES: dict[str, tuple[np.ndarray, np.ndarray]] = {}


def _generic(n: int, d: int) -> np.ndarray:
    """Deterministic generic numbers in (0.05, 0.95).

    Fractional parts of multiples of square roots of primes (a Kronecker sequence).
    """
    primes = np.array([2.0, 3.0, 5.0, 7.0, 11.0, 13.0, 17.0])[:d]
    k = np.arange(1, n + 1, dtype=np.float64)[:, None]
    u = np.mod(k * np.sqrt(primes)[None, :] + 0.1234, 1.0)
    return 0.05 + 0.9 * u


def placeholder_rule(cellname: str) -> tuple[np.ndarray, np.ndarray]:
    """Generic interior points and positive weights for a reference cell."""
    if cellname in _RULES:
        return _RULES[cellname]
    n = NUM_PLACEHOLDER_POINTS
    ct = basix.CellType[cellname]
    tdim = basix.topology(ct).__len__() - 1
    if cellname in ("interval", "quadrilateral", "hexahedron"):
        pts = _generic(n, tdim)
    else:
        # barycentric coordinates from generic positive numbers
        u = _generic(n, tdim + 1)
        bary = u / u.sum(axis=1)[:, None]
        pts = np.ascontiguousarray(bary[:, 1:])
    vol = float(basix.cell.volume(ct))
    wts = vol / n * (1.0 + 0.1 * _generic(n, 1)[:, 0])
    wts *= vol / wts.sum()
    pts = np.ascontiguousarray(pts, dtype=np.float64)
    pts.setflags(write=False)
    wts.setflags(write=False)
    _RULES[cellname] = (pts, wts)
    return pts, wts


class SwarmTag:
    """Marker carried in the metadata of a swarm measure.

    Its UFL signature is constant, so the form signature (hence the compiled module)
    does not depend on which swarm a form integrates over.
    """

    ufl_signature = "mpic_swarm"

    def __init__(self, swarm):
        """Tag the measure of ``swarm`` (held by a weak reference)."""
        self._swarm = weakref.ref(swarm)

    @property
    def swarm(self):
        """The tagged swarm; raises if it no longer exists."""
        s = self._swarm()
        if s is None:
            raise RuntimeError("the swarm of this measure no longer exists")
        return s

    def __repr__(self) -> str:
        """Fixed text (the tag enters UFL signatures through it)."""
        return "SwarmTag()"


class PlaceholderArray:
    """Stands for the placeholder points or weights in the metadata of ``swarm.dx``.

    Converting it to an array (what FFCx does with custom quadrature metadata) raises a
    ``ValueError`` naming :func:`mpic_fenicsx.form`; :func:`compilable` replaces it by
    the array itself.
    """

    def __init__(self, array: np.ndarray, what: str):
        """Hold the fixed placeholder ``array`` standing for ``what``."""
        self.array = array
        self.what = what
        #: Constant UFL signature (the placeholder rule is fixed per cell type).
        self.ufl_signature = f"mpic_placeholder_{what}_{array.shape}"

    def __array__(self, dtype=None, copy=None):
        """Refuse: the real points and weights are runtime data of mpic_fenicsx.form."""
        raise ValueError(_USE_MPIC_FORM)

    def __len__(self) -> int:
        """Refuse, as :meth:`__array__`."""
        raise ValueError(_USE_MPIC_FORM)

    def __repr__(self) -> str:
        """Name of the placeholder."""
        return f"PlaceholderArray({self.what})"


def compilable(form: ufl.Form) -> ufl.Form:
    """The form with the placeholder metadata of swarm integrals made real arrays.

    Only :func:`mpic_fenicsx.form` calls this, right before code generation.
    """
    integrals = []
    changed = False
    for itg in form.integrals():
        md = itg.metadata() or {}
        if isinstance(md.get("quadrature_points"), PlaceholderArray):
            md = dict(md)
            md["quadrature_points"] = md["quadrature_points"].array
            md["quadrature_weights"] = md["quadrature_weights"].array
            itg = itg.reconstruct(metadata=md)
            changed = True
        integrals.append(itg)
    return ufl.Form(integrals) if changed else form


def _tag(swarm) -> SwarmTag:
    from mpic_fenicsx.quadrature.state import quadrature_state

    st = quadrature_state(swarm)
    if st.tag is None:
        st.tag = SwarmTag(swarm)
    return st.tag


def swarm_measure(swarm) -> ufl.Measure:
    """The UFL cell measure whose integration points are the particles of ``swarm``."""
    mesh = swarm.mesh
    cellname = mesh.ufl_domain().ufl_cell().cellname
    pts, wts = placeholder_rule(cellname)
    md = {
        "quadrature_rule": "custom",
        "quadrature_points": PlaceholderArray(pts, "points"),
        "quadrature_weights": PlaceholderArray(wts, "weights"),
        "mpic_swarm": _tag(swarm),
    }
    return ufl.Measure("dx", domain=mesh, metadata=md)


class ParticleField(ufl.Coefficient):
    """A UFL coefficient whose value at a particle is read from a swarm field."""

    def __init__(self, function_space, swarm, name: str):
        """A UFL coefficient standing for the swarm's field ``name``."""
        super().__init__(function_space)
        self._mpic_swarm = weakref.ref(swarm)
        self.mpic_name = name

    @property
    def mpic_swarm(self):
        """The field's swarm; raises if it no longer exists."""
        s = self._mpic_swarm()
        if s is None:
            raise RuntimeError(f"the swarm of particle field {self.mpic_name!r} no longer exists")
        return s

    @property
    def mpic_dtype(self) -> np.dtype:
        """The dtype of the swarm field now (float64 or int32)."""
        sw = self.mpic_swarm
        if self.mpic_name not in sw.fields:
            raise KeyError(
                f"the swarm has no field {self.mpic_name!r} any more; fields are "
                f"{sorted(sw.fields)}"
            )
        return np.dtype(sw.fields[self.mpic_name].dtype)

    @property
    def _cpp_object(self):
        # DOLFINx's own form compiler asks every coefficient for its C++ Function.
        raise ValueError(f"particle field {self.mpic_name!r}: {_USE_MPIC_FORM}")

    def __str__(self) -> str:
        """Name in UFL output."""
        return f"particle_field_{self.mpic_name}"


def particle_field(swarm, name: str) -> ParticleField:
    """UFL coefficient standing for the per-particle field ``name`` of ``swarm``.

    The value shape is the field's per-particle shape (scalar, vector, any tensor).
    Only usable inside integrals over ``swarm.dx`` and in ``swarm.evaluate``.
    """
    if name not in swarm.fields:
        raise KeyError(f"swarm has no field {name!r}; fields are {sorted(swarm.fields)}")
    shape = tuple(int(s) for s in np.asarray(swarm.fields[name]).shape[1:])
    from mpic_fenicsx.quadrature.state import quadrature_state

    cache = quadrature_state(swarm).particle_fields
    f = cache.get(name)
    if f is not None and f.ufl_shape == shape:
        return f
    domain = swarm.mesh.ufl_domain()
    cellname = domain.ufl_cell().cellname
    pts, wts = placeholder_rule(cellname)
    el = basix.ufl.quadrature_element(cellname, value_shape=shape, points=pts, weights=wts)
    f = ParticleField(ufl.FunctionSpace(domain, el), swarm, name)
    cache[name] = f
    return f


def swarm_of_integral(integral: ufl.Integral):
    """The swarm whose measure an integral uses, or None."""
    md = integral.metadata() or {}
    tag = md.get("mpic_swarm")
    return tag.swarm if isinstance(tag, SwarmTag) else None
