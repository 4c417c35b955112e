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
            state), or None if a particle inverted or went non-finite.
        """
        n, d = g.shape[0], g.shape[1]
        f = np.zeros((n, 3, 3))
        f[:, [0, 1, 2], [0, 1, 2]] = 1.0
        f[:, :d, :d] += g
        fl = swarm.fields
        # The committed history is read-only to the material: a model that wrote into
        # it would change the state of a step that may still fail.
        res = self.material.update(
            f, _read_only(fl["be"]), _read_only(fl["eps_p"]), _read_only(fl["material"])
        )
        Fn1 = f @ fl["F"]
        J = np.linalg.det(Fn1)
        if np.any(J <= 0) or not np.all(np.isfinite(res.tau)):
            return None
        sigma = res.tau / J[:, None, None]
        return (
            sigma,
            res.tangent[:, :d, :d, :d, :d] / J[:, None, None, None, None],
            (res, Fn1, sigma),
        )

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
