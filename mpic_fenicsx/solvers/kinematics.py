r"""Kinematics of :class:`~mpic_fenicsx.solvers.solid.SolidSolver`: finite or small strain.

Each class provides the particle fields, the UFL internal force and stiffness, the
material update at the particles and the commit of its state.  In both, the unknown
of an increment is the displacement increment :math:`\Delta u` on the grid and
``g = swarm.evaluate(grad(du))`` its gradient at the particles.

* :class:`FiniteStrain` (``kinematics="finite"``, updated Lagrangian, eqs. 2-6 of the
  seed text): :math:`f = I + g`, :math:`F_{n+1} = fF_n`;
  :math:`F_{int} = \int\sigma:\nabla_x v\,j\,dv_n`,
  :math:`K = \int\nabla^s_x v:(\mathsf c/J):\nabla^s_x\delta u\,j\,dv_n
  + \int\nabla_x v:(\nabla_x\delta u\,\sigma)\,j\,dv_n` with a material of
  :class:`~mpic_fenicsx.materials.j2.J2Material` type; the mesh (``"follow"``) or the
  particles (``"reset"``) move after each increment.
* :class:`SmallStrain` (``kinematics="small"``):
  :math:`\Delta\varepsilon = \mathrm{sym}\,g`, :math:`F_{int} = \int\sigma:\nabla^s v\,dv`,
  :math:`K = \int\nabla^s v:\mathsf D:\nabla^s\delta u\,dv` on the fixed grid (nothing
  moves) with a material of :class:`~mpic_fenicsx.materials.j2_small.J2SmallStrain` type
  (a ``J2Material`` is converted with the same phases).
"""

from __future__ import annotations

import numpy as np
import ufl

__all__ = ["FiniteStrain", "SmallStrain", "make_kinematics"]


def _read_only(a: np.ndarray) -> np.ndarray:
    v = a.view()
    v.flags.writeable = False
    return v


_CDEF = """
int mpic_finite_stress(int64_t n, int d, int t, const double* f, const double* Fn,
                       const double* tau, const double* c, double* Fn1, double* sigma,
                       double* cd);
"""

_SOURCE = r"""
#include <math.h>
#include <stdint.h>

/* Per particle: F_{n+1} = f F_n, J = det F_{n+1}, sigma = tau / J and the in-plane
   (d < 3) or full block of c / J (c given as (t, t, t, t) per particle, t >= d).
   Returns 1 if a particle has J <= 0 or a non-finite tau (outputs then incomplete). */
int mpic_finite_stress(int64_t n, int d, int t, const double* f, const double* Fn,
                       const double* tau, const double* c, double* Fn1, double* sigma,
                       double* cd)
{
  const int64_t t4 = (int64_t)t * t * t * t, d4 = (int64_t)d * d * d * d;
  for (int64_t p = 0; p < n; ++p)
  {
    const double* a = f + 9 * p;
    const double* b = Fn + 9 * p;
    double* F = Fn1 + 9 * p;
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j)
        F[3 * i + j] = a[3 * i] * b[j] + a[3 * i + 1] * b[3 + j] + a[3 * i + 2] * b[6 + j];
    const double J = F[0] * (F[4] * F[8] - F[5] * F[7]) - F[1] * (F[3] * F[8] - F[5] * F[6])
                     + F[2] * (F[3] * F[7] - F[4] * F[6]);
    const double* tp = tau + 9 * p;
    double sum = 0.0;
    for (int m = 0; m < 9; ++m)
      sum += tp[m];
    if (!(J > 0.0) || !isfinite(sum))
      return 1;
    for (int m = 0; m < 9; ++m)
      sigma[9 * p + m] = tp[m] / J;
    const double* cp = c + t4 * p;
    double* o = cd + d4 * p;
    for (int i = 0; i < d; ++i)
      for (int j = 0; j < d; ++j)
        for (int k = 0; k < d; ++k)
          for (int l = 0; l < d; ++l)
            *o++ = cp[((i * t + j) * t + k) * t + l] / J;
  }
  return 0;
}
"""


def _finite_stress(f, Fn, tau, c, d: int):
    """(F_{n+1}, sigma, c/J in-plane) per particle, or None if one inverted or went non-finite."""
    from mpic_fenicsx.quadrature.jit import compile_module

    mod = compile_module(None, _SOURCE, _CDEF)  # cached per process after the first call
    n = f.shape[0]
    f, Fn, tau, c = (np.ascontiguousarray(a, dtype=np.float64) for a in (f, Fn, tau, c))
    t = c.shape[1]
    Fn1, sigma = np.empty((n, 3, 3)), np.empty((n, 3, 3))
    cd = np.empty((n, d, d, d, d))
    ffi = mod.ffi

    def ptr(a):
        return ffi.from_buffer("double[]", a)

    bad = mod.lib.mpic_finite_stress(
        n, d, t, ptr(f), ptr(Fn), ptr(tau), ptr(c), ptr(Fn1), ptr(sigma), ptr(cd)
    )
    return None if bad else (Fn1, sigma, cd)


def _ensure(swarm, name: str, shape=(), dtype=np.float64, value=None) -> None:
    if name not in swarm.fields:
        if shape == ():
            swarm.add_field(name, dtype=dtype, value=0 if value is None else value)
        else:
            swarm.add_field(name, shape=shape)
            if value is not None:
                swarm.fields[name][:] = value


class FiniteStrain:
    """Finite-strain updated-Lagrangian kinematics (see module doc).

    Not collective: the forms are UFL and the updates work on the local particles.
    """

    name = "finite"
    moves = True
    FIELDS = ("F", "be", "eps_p", "stress", "material")

    def __init__(self, material):
        """Kinematics of ``material`` (TypeError unless it is a finite-strain one)."""
        if getattr(material, "kinematics", "finite") != "finite":
            raise TypeError(
                f"kinematics='finite' needs a finite-strain material, got {type(material).__name__}"
            )
        self.material = material
        self._last = None  # the arrays of the last compiled update (reused)

    def setup_fields(self, swarm) -> None:
        """Add the missing fields of :attr:`FIELDS` to ``swarm``, in the virgin state.

        Not collective.
        """
        st = self.material.initial_state(swarm.num_local)
        _ensure(swarm, "F", (3, 3), value=np.eye(3))
        _ensure(swarm, "be", (3, 3), value=st["be"])
        _ensure(swarm, "eps_p")
        _ensure(swarm, "stress", (3, 3))
        _ensure(swarm, "material", dtype=np.int32)

    def forms(self, du, v, w, sig, C, dxp):
        """(stiffness, internal force, incremental deformation gradient f) in UFL.

        Not collective.
        """
        d = du.ufl_shape[0]
        f = ufl.Identity(d) + ufl.grad(du)
        finv = ufl.inv(f)
        j = ufl.det(f)

        def gx(z):
            return ufl.dot(ufl.grad(z), finv)

        i, jj, k, l_ = ufl.indices(4)
        Cw = ufl.as_tensor(C[i, jj, k, l_] * ufl.sym(gx(w))[k, l_], (i, jj))
        a = (
            ufl.inner(Cw, ufl.sym(gx(v))) * j * dxp
            + ufl.inner(ufl.dot(gx(w), sig), gx(v)) * j * dxp
        )
        return a, ufl.inner(sig, gx(v)) * j * dxp, f

    def update(self, swarm, g: np.ndarray):
        """Material update for the gradients g (n, d, d) of du.

        Not collective.

        Returns:
            (Cauchy stress (n, 3, 3), in-plane form tangent c/J (n, d, d, d, d), trial
            state), or None if a particle inverted or went non-finite.  With a compiled
            material (``material.incremental``) the arrays are those of the previous
            call, overwritten: only the latest trial state is valid.
        """
        n, d = g.shape[0], g.shape[1]
        fl = swarm.fields
        if getattr(self.material, "incremental", False):
            # the whole update in one compiled pass (same numbers as below), into the
            # arrays of the previous iterate: the solver keeps only the latest trial
            prev = self._last
            if prev is not None and (len(prev[1]) != n or prev[3].shape[1] != d):
                prev = None
            out = self.material.update_incremental(
                g, fl["F"], fl["be"], fl["eps_p"], fl["material"], out=prev
            )
            self._last = out
            if out is None:
                return None
            res, Fn1, sigma, c = out
            return sigma, c, (res, Fn1, sigma)
        f = np.zeros((n, 3, 3))
        f[:, [0, 1, 2], [0, 1, 2]] = 1.0
        f[:, :d, :d] += g
        # A plane-strain solver reads only the in-plane block of the tangent; a
        # material that can form just that block is asked for it.
        kw = (
            {"tangent_dim": d}
            if d == 2 and getattr(self.material, "in_plane_tangent", False)
            else {}
        )
        # The committed history is read-only to the material: a model that wrote into
        # it would change the state of a step that may still fail.
        res = self.material.update(
            f, _read_only(fl["be"]), _read_only(fl["eps_p"]), _read_only(fl["material"]), **kw
        )
        out = _finite_stress(f, fl["F"], res.tau, res.tangent, d)
        if out is None:
            return None
        Fn1, sigma, c = out
        return sigma, c, (res, Fn1, sigma)

    def commit(self, swarm, trial) -> None:
        """Write the trial state of :meth:`update` into the particle fields.

        Not collective.
        """
        res, Fn1, sigma = trial
        fl = swarm.fields
        fl["F"][:] = Fn1
        fl["be"][:] = res.be
        fl["eps_p"][:] = res.eps_p
        fl["stress"][:] = sigma


class SmallStrain:
    """Small-strain kinematics on the fixed grid (see module doc).

    Not collective: the forms are UFL and the updates work on the local particles.
    """

    name = "small"
    moves = False
    FIELDS = ("eps", "eps_pl", "eps_p", "stress", "material")

    def __init__(self, material):
        """Kinematics of ``material``; a ``J2Material`` is converted to ``J2SmallStrain``."""
        from mpic_fenicsx.materials.j2 import J2Material
        from mpic_fenicsx.materials.j2_small import J2SmallStrain

        if isinstance(material, J2Material):
            material = J2SmallStrain(
                material.phases, tol=material.tol, max_iterations=material.max_iterations
            )
        if getattr(material, "kinematics", None) != "small":
            raise TypeError(
                "kinematics='small' needs a small-strain material (J2SmallStrain or a "
                f"J2Material to convert), got {type(material).__name__}"
            )
        self.material = material

    def setup_fields(self, swarm) -> None:
        """Add the missing fields of :attr:`FIELDS` to ``swarm`` (zero strains).

        Not collective.
        """
        _ensure(swarm, "eps", (3, 3))
        _ensure(swarm, "eps_pl", (3, 3))
        _ensure(swarm, "eps_p")
        _ensure(swarm, "stress", (3, 3))
        _ensure(swarm, "material", dtype=np.int32)

    def forms(self, du, v, w, sig, C, dxp):
        """(stiffness, internal force, None) in UFL on the fixed grid.

        Not collective.
        """
        i, jj, k, l_ = ufl.indices(4)
        Cw = ufl.as_tensor(C[i, jj, k, l_] * ufl.sym(ufl.grad(w))[k, l_], (i, jj))
        a = ufl.inner(Cw, ufl.sym(ufl.grad(v))) * dxp
        return a, ufl.inner(sig, ufl.sym(ufl.grad(v))) * dxp, None

    def update(self, swarm, g: np.ndarray):
        """Material update for the strain increment sym(g) (returns as FiniteStrain.update).

        Not collective.
        """
        n, d = g.shape[0], g.shape[1]
        deps = np.zeros((n, 3, 3))
        deps[:, :d, :d] = 0.5 * (g + np.swapaxes(g, 1, 2))
        fl = swarm.fields
        res = self.material.update(
            deps,
            _read_only(fl["eps"]),
            _read_only(fl["eps_pl"]),
            _read_only(fl["eps_p"]),
            _read_only(fl["material"]),
        )
        if not np.all(np.isfinite(res.stress)):
            return None
        return res.stress, res.tangent[:, :d, :d, :d, :d], (res, None, res.stress)

    def commit(self, swarm, trial) -> None:
        """Write the trial state of :meth:`update` into the particle fields.

        Not collective.
        """
        res = trial[0]
        fl = swarm.fields
        fl["eps"][:] = res.eps
        fl["eps_pl"][:] = res.eps_pl
        fl["eps_p"][:] = res.eps_p
        fl["stress"][:] = res.stress


def make_kinematics(kinematics: str, material):
    """The kinematics object for ``kinematics`` ("finite" or "small"). Not collective."""
    if kinematics == "finite":
        return FiniteStrain(material)
    if kinematics == "small":
        return SmallStrain(material)
    raise ValueError(f"kinematics must be 'finite' or 'small', got kinematics={kinematics!r}")
