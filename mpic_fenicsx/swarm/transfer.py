"""Between particles and mesh: particle data onto a finite-element space, and back.

:func:`project` is the L2 projection of particle data onto a space ``V`` by particle
quadrature: find ``u`` in ``V`` with

    m(u, v) = sum_p w_p f(x_p) . v(x_p)     for all v in V,

the right-hand side integrated at the particles with their weights (``swarm.dx``). The
mass matrix ``m`` is assembled either at the particles too (``mass="particles"``, the
default) or at Gauss points (``mass="gauss"``, exact for affine cells):

- ``"particles"``: ``m(u, v) = sum_p w_p u(x_p) . v(x_p)``. Both sides use the same
  quadrature, so ``u`` is the weighted least-squares fit of the particle values in
  ``V``: a function of ``V`` sampled at the particles is reproduced to round-off,
  whatever the weight scheme, and the projection is local to where the data are. It
  needs enough particles for the fit to be unique (at least the local dimension of
  ``V`` per cell for a discontinuous space); otherwise the matrix is singular and
  :func:`project` raises.
- ``"gauss"``: the exact mass matrix. Always invertible, but a function of ``V`` is
  reproduced only as far as the particle weights integrate ``f v`` exactly (to
  round-off with ``Swarm.gauss`` or ``moment:k`` weights of high enough k, not with
  ``volume`` or ``voronoi`` weights). The choice when cells may hold too few particles.

:func:`interpolate` writes the values of a Function (any UFL expression) at the
particles into a particle field, with the compiled evaluation of
:mod:`mpic_fenicsx.quadrature.evaluate` (no point search: each particle's cell and
reference coordinates are known).
"""

from __future__ import annotations

import dolfinx
import dolfinx.fem.petsc
import numpy as np
import ufl

from mpic_fenicsx.parallel import agreed

__all__ = ["MASS_CHOICES", "interpolate", "project"]

#: Where :func:`project` assembles the mass matrix.
MASS_CHOICES = ("particles", "gauss")


def _source(swarm, f):
    """A UFL expression for f (a particle field name or a UFL expression)."""
    if isinstance(f, str):
        if f not in swarm.fields:
            raise ValueError(f"no particle field {f!r}; fields are {sorted(swarm.fields)}")
        return swarm.ufl_field(f)
    try:
        return ufl.as_ufl(f)
    except (TypeError, ValueError, ufl.UFLException) as e:
        raise TypeError(
            f"f must be a particle field name or a UFL expression, got {type(f).__name__}"
        ) from e


def project(
    swarm, f, V: dolfinx.fem.FunctionSpace, mass: str = "particles"
) -> dolfinx.fem.Function:
    """L2 projection of particle data onto V by particle quadrature.

    Collective. See the module docstring for the two choices of mass matrix. The
    system is solved with a direct solver (MUMPS); a singular or failed solve raises
    on every rank.

    Args:
        swarm: The swarm (its weight scheme integrates the right-hand side).
        f: The data: the name of a particle field, or a UFL expression (particle
            fields, Functions, ``SpatialCoordinate``, ...) whose shape is V's value shape.
        V: The target space (on the swarm's mesh).
        mass: ``"particles"`` (default) or ``"gauss"``.

    Returns:
        A new Function of V (ghosts updated).

    Raises:
        ValueError: unknown ``mass``, a space on another mesh, a shape mismatch, an
            unknown field, or a singular particle mass matrix (too few particles).
        TypeError: f is neither a field name nor a UFL expression.
    """
    from petsc4py import PETSc

    from mpic_fenicsx.quadrature.forms import form

    if mass not in MASS_CHOICES:
        raise ValueError(f"unknown mass={mass!r}; expected one of {MASS_CHOICES}")
    if V.mesh is not swarm.mesh:
        raise ValueError(
            "V is a space on another mesh than the swarm's; project onto a space of swarm.mesh"
        )
    expr = _source(swarm, f)
    want = tuple(V.value_shape)
    if tuple(expr.ufl_shape) != want:
        raise ValueError(f"f has shape {tuple(expr.ufl_shape)}, V has value shape {want}")
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    dx_m = swarm.dx if mass == "particles" else ufl.dx(domain=swarm.mesh)
    a = form(ufl.inner(u, v) * dx_m)
    L = form(ufl.inner(expr, v) * swarm.dx)
    A = dolfinx.fem.petsc.assemble_matrix(a)
    A.assemble()
    b = dolfinx.fem.petsc.assemble_vector(L)
    b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
    out = dolfinx.fem.Function(V)
    ksp = PETSc.KSP().create(swarm.comm)
    try:
        ksp.setOperators(A)
        ksp.setType("preonly")
        pc = ksp.getPC()
        pc.setType("lu")
        pc.setFactorSolverType("mumps")
        pc.setFactorSetUpSolverType()
        pc.getFactorMatrix().setMumpsIcntl(24, 1)  # detect null pivots instead of failing
        pc.getFactorMatrix().setMumpsCntl(3, 1e-12)
        ksp.solve(b, out.x.petsc_vec)
        reason = ksp.getConvergedReason()
        null = pc.getFactorMatrix().getMumpsInfog(28)
        r = b.duplicate()
        A.mult(out.x.petsc_vec, r)
        r.axpy(-1.0, b)
        res, bn = r.norm(), b.norm()
        r.destroy()
    finally:
        ksp.destroy()
        A.destroy()
        b.destroy()
    with agreed(swarm.comm, "project"):
        if reason < 0 or null > 0 or not np.isfinite(res) or res > 1e-8 * max(bn, 1e-300):
            raise ValueError(
                f"project: the {mass} mass matrix of {V.ufl_element()} is singular or the "
                f"solve failed ({null} null pivot(s), residual {res:.3g} of |b| = {bn:.3g}, "
                f"KSP reason {reason}): too few particles for a least-squares fit in this "
                "space; use mass='gauss' or add particles"
            )
    out.x.scatter_forward()
    return out


def interpolate(swarm, u, name: str) -> np.ndarray:
    """Write the values of a Function (or any UFL expression) at the particles into a field.

    Not collective (the evaluation is local: scatter ``u`` forward first if it was
    changed). Like :meth:`Swarm.add_field`, a new field must then exist on every rank
    before the next collective call: call it on every rank.

    Args:
        swarm: The swarm.
        u: A ``dolfinx.fem.Function`` or a UFL expression on the swarm's mesh.
        name: The particle field to write; created (float64, the value shape of
            ``u``) if it does not exist, otherwise it must be float64 of that shape.

    Returns:
        The field array, shape ``(num_local, *value_shape)``.

    Raises:
        ValueError: an existing field of another dtype or shape, an invalid name.
    """
    expr = ufl.as_ufl(u)
    shape = tuple(expr.ufl_shape)
    if name in swarm.fields:
        have = swarm.fields[name]
        if have.dtype != np.float64 or have.shape[1:] != shape:
            raise ValueError(
                f"field {name!r} is {have.dtype} with per-particle shape {have.shape[1:]}; "
                f"the values of u are float64 of shape {shape}"
            )
    values = np.asarray(swarm.evaluate(expr), dtype=np.float64).reshape(swarm.num_local, *shape)
    if name not in swarm.fields:
        swarm.add_field(name, shape=shape)
    arr = swarm.fields[name]
    arr[:] = values  # fields are read in place: no version change needed
    return arr
