"""The quadrature degree DOLFINx would use for the integrals of a UFL form.

``dolfinx.fem.form`` hands a form to FFCx, which runs UFL's form analysis
(``ufl.algorithms.compute_form_data`` with pull-backs, integral scaling and geometry
lowering) and then, per integral, takes the degree from the measure's metadata
(``dx(degree=q)`` or ``metadata={"quadrature_degree": q}``) when it is given and
non-negative, and otherwise the largest entry of UFL's ``estimated_polynomial_degree``
(the integrand's estimated total degree plus that of the integral scaling, ``|det J|``
for cell integrals). Integrals of one type and subdomain with the same metadata are
summed first, so their estimate is that of the sum.

This module runs the same analysis (the UFL calls FFCx makes, with FFCx's options) and
reads the degrees the same way, so that :meth:`Swarm.gauss(mesh, form=...)
<mpic_fenicsx.swarm.swarm.Swarm.gauss>` puts its particles at the points of the rule
DOLFINx uses for the form's ``dx`` integrals.

Nothing here communicates.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
import ufl
from ufl.algorithms import compute_form_data

__all__ = ["cell_quadrature_degree", "quadrature_degrees"]


def _forms(form) -> list[ufl.Form]:
    if isinstance(form, ufl.Form):
        return [form]
    if isinstance(form, Sequence) and not isinstance(form, (str, bytes)):
        out: list[ufl.Form] = []
        for f in form:
            if f is not None:
                out += _forms(f)
        return out
    raise TypeError(
        f"form must be a ufl.Form or a (nested) sequence of them, got {type(form).__name__}; "
        "pass the UFL form (written with ufl.dx), not a compiled dolfinx.fem.Form"
    )


def quadrature_degrees(
    form: ufl.Form | Sequence, dtype: npt.DTypeLike = np.float64
) -> dict[tuple[str, object], list[int]]:
    """The quadrature degree FFCx gives each integral of a form (as ``dolfinx.fem.form``).

    Not collective.

    Args:
        form: A UFL form, or a (nested) sequence of forms (e.g. ``[a, L]``), written with
            UFL measures (``ufl.dx``, ``ufl.ds``, ...). Integrals with a custom rule (the
            swarm measure, quadrature elements) have no degree and are left out.
        dtype: Scalar type the form would be compiled for (complex types keep the
            complex conjugates, as FFCx does).

    Returns:
        ``{(integral_type, subdomain_id): [degree, ...]}``: one degree per group of
        integrals FFCx compiles with one rule (integrals that differ in their metadata
        stay separate), for all forms together, sorted.

    Raises:
        TypeError: ``form`` is not a UFL form (e.g. an already compiled
            ``dolfinx.fem.Form``).
    """
    complex_mode = np.issubdtype(np.dtype(dtype), np.complexfloating)
    out: dict[tuple[str, object], list[int]] = {}
    for f in _forms(form):
        if f.empty():
            continue
        fd = compute_form_data(
            f,
            do_apply_function_pullbacks=True,
            do_apply_integral_scaling=True,
            do_apply_geometry_lowering=True,
            preserve_geometry_types=(ufl.classes.Jacobian,),
            do_apply_restrictions=True,
            do_append_everywhere_integrals=False,
            complex_mode=complex_mode,
        )
        for idata in fd.integral_data:
            for itg in idata.integrals:
                md = itg.metadata()
                if "quadrature_points" in md or any(
                    e.has_custom_quadrature for e in ufl.algorithms.extract_elements(itg)
                ):
                    continue
                qd = int(md.get("quadrature_degree", -1))
                if qd < 0:
                    qd = int(np.max(md["estimated_polynomial_degree"]))
                sid = idata.subdomain_id
                key = (
                    idata.integral_type,
                    sid[0] if isinstance(sid, tuple) and len(sid) == 1 else sid,
                )
                out.setdefault(key, []).append(qd)
    return {k: sorted(set(v)) for k, v in out.items()}


def cell_quadrature_degree(form: ufl.Form | Sequence, dtype: npt.DTypeLike = np.float64) -> int:
    """The highest quadrature degree DOLFINx uses for the cell (``dx``) integrals of forms.

    Not collective.

    ``Swarm.gauss(mesh, cell_quadrature_degree([a, L]))`` (or ``Swarm.gauss(mesh,
    form=[a, L])``) reproduces ``dolfinx.fem.form`` to round-off for every ``dx``
    integral of that degree, and for the others too when they are integrated exactly by
    a rule of that degree (polynomial integrands on affine cells, whose estimate is an
    upper bound of their degree). A non-polynomial integrand whose estimate is lower
    than the maximum is integrated more accurately than by DOLFINx, not to round-off
    alike: give such integrals a swarm of their own degree (one form per swarm).

    Args:
        form: UFL form(s), as for :func:`quadrature_degrees`.
        dtype: Scalar type.

    Returns:
        The largest degree over the cell integrals of all forms.

    Raises:
        ValueError: the forms have no cell integral with a degree.
        TypeError: ``form`` is not a UFL form.
    """
    degs = [
        d
        for (itype, _), ds in quadrature_degrees(form, dtype).items()
        if itype == "cell"
        for d in ds
    ]
    if not degs:
        raise ValueError(
            f"form has no cell (dx) integral with a quadrature degree (integral types: "
            f"{sorted({k[0] for k in quadrature_degrees(form, dtype)})}); "
            "Swarm.gauss reproduces the dx integrals of a form"
        )
    return max(degs)
