r"""Small-strain J2 plasticity on particle arrays (vectorised over particles).

The textbook model beside the finite-strain one of :mod:`mpic_fenicsx.materials.j2`
(de Souza Neto, Peric & Owen 2008, Box 7.3-7.4), with the same :class:`J2Phase`
objects (elastic constants, hardening law):

* additive split :math:`\varepsilon = \varepsilon^e + \varepsilon^p` of the
  infinitesimal strain :math:`\varepsilon = \mathrm{sym}\,\nabla u`;
* linear isotropic elasticity
  :math:`\sigma = K\,\mathrm{tr}\,\varepsilon^e I + 2G\,\mathrm{dev}\,\varepsilon^e`;
* von Mises yield
  :math:`q = \sqrt{3/2}\,\lVert \mathrm{dev}\,\sigma\rVert \le \sigma_y(\bar\varepsilon_p)`,
  associative flow, :math:`\Delta\bar\varepsilon_p = \Delta\gamma`.

Radial return for a strain increment :math:`\Delta\varepsilon`: trial
:math:`s^{tr} = 2G\,\mathrm{dev}(\varepsilon_{n+1} - \varepsilon^p_n)`; if
:math:`q^{tr} > \sigma_y(\bar\varepsilon_{p,n})` solve
:math:`q^{tr} - 3G\Delta\gamma - \sigma_y(\bar\varepsilon_{p,n}+\Delta\gamma) = 0`
(:meth:`J2Material.return_map`), then :math:`s = \beta s^{tr}`,
:math:`\beta = 1 - 3G\Delta\gamma/q^{tr}`,
:math:`\varepsilon^p_{n+1} = \varepsilon^p_n + \Delta\gamma\sqrt{3/2}\,\bar N`,
:math:`\bar N = s^{tr}/\lVert s^{tr}\rVert`.  Consistent tangent

.. math::
   \mathsf D = K\,I\otimes I + 2G\beta\,\mathbb I_{dev}
   + 6G^2\Big(\frac{\Delta\gamma}{q^{tr}} - \frac{1}{3G+H'}\Big)\bar N\otimes\bar N

(last term only where the particle flows).  Plane strain: :math:`\varepsilon_{33} = 0`
(and :math:`\varepsilon_{i3} = 0`), the state stays 3x3 (:math:`\sigma_{33}\ne 0`).

Nothing here communicates: every function works on the particle arrays it is given.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mpic_fenicsx.materials.j2 import J2Material, J2Phase

__all__ = ["J2SmallStrain", "J2SmallUpdate"]

_SQ32 = np.sqrt(1.5)
_I = np.eye(3)
_II = np.einsum("ij,kl->ijkl", _I, _I)
_IS = 0.5 * (np.einsum("ik,jl->ijkl", _I, _I) + np.einsum("il,jk->ijkl", _I, _I))
_IDEV = _IS - _II / 3.0


@dataclass
class J2SmallUpdate:
    """Result of :meth:`J2SmallStrain.update` for n particles.

    Attributes:
        stress: Cauchy stress (n, 3, 3).
        eps: total strain at the end of the step (n, 3, 3).
        eps_pl: plastic strain tensor at the end of the step (n, 3, 3).
        eps_p: effective plastic strain (n,).
        dgamma: plastic multiplier of the step (n,) (0 where elastic).
        tangent: consistent tangent d sigma / d eps (n, 3, 3, 3, 3), or None.
        yielded: mask of particles that flowed plastically in this step (n,).
    """

    stress: np.ndarray
    eps: np.ndarray
    eps_pl: np.ndarray
    eps_p: np.ndarray
    dgamma: np.ndarray
    tangent: np.ndarray | None
    yielded: np.ndarray


class J2SmallStrain:
    """Small-strain J2 plasticity with isotropic hardening, one or several phases.

    Args:
        phases: One :class:`J2Phase` or a sequence (selected per particle by index).
        tol: Relative tolerance of the scalar return-mapping Newton iteration.
        max_iterations: Its iteration limit (RuntimeError beyond).
    """

    kinematics = "small"

    def __init__(
        self, phases: J2Phase | Sequence[J2Phase], tol: float = 1e-13, max_iterations: int = 60
    ):
        """Share the phases and return mapping of a :class:`J2Material`; arguments as above."""
        self._j2 = J2Material(phases, tol=tol, max_iterations=max_iterations)
        self.phases = self._j2.phases
        self.tol = self._j2.tol

    def initial_state(self, n: int) -> dict[str, np.ndarray]:
        """Virgin state of n particles: zero total and plastic strain tensors, eps_p = 0."""
        return {"eps": np.zeros((n, 3, 3)), "eps_pl": np.zeros((n, 3, 3)), "eps_p": np.zeros(n)}

    def yield_stress(self, eps_p, phase=None) -> np.ndarray:
        """Current yield stress sigma_y(eps_p) per particle."""
        return self._j2.yield_stress(eps_p, phase)

    def update(
        self, deps, eps_n, eps_pl_n, eps_p_n, phase=None, tangent: bool = True
    ) -> J2SmallUpdate:
        """Radial return for the strain increments ``deps`` (n, 3, 3).

        Args:
            deps: Strain increments sym(grad du) (n, 3, 3), symmetric.
            eps_n: Total strains at the step start (n, 3, 3).
            eps_pl_n: Plastic strain tensors at the step start (n, 3, 3).
            eps_p_n: Effective plastic strains at the step start (n,).
            phase: Per-particle phase index (n,) or None (phase 0).
            tangent: Also compute the consistent tangent.

        Raises:
            ValueError: arrays of the wrong shape or a phase index out of range.
            FloatingPointError: non-finite strains.
            RuntimeError: the scalar return mapping did not converge.
        """
        deps = np.asarray(deps, dtype=np.float64)
        if deps.ndim != 3 or deps.shape[1:] != (3, 3):
            raise ValueError(f"deps must have shape (n, 3, 3), got {deps.shape}")
        n = deps.shape[0]
        eps_n = np.asarray(eps_n, dtype=np.float64).reshape(n, 3, 3)
        eps_pl_n = np.asarray(eps_pl_n, dtype=np.float64).reshape(n, 3, 3)
        eps_p_n = np.asarray(eps_p_n, dtype=np.float64).reshape(n)
        phase = self._j2._phase_index(phase, n)
        K = self._j2._K[phase]
        G = self._j2._G[phase]
        eps = eps_n + 0.5 * (deps + np.swapaxes(deps, 1, 2))
        if n and not np.all(np.isfinite(eps)):
            raise FloatingPointError("non-finite strain")
        ee = eps - eps_pl_n
        vol = np.trace(ee, axis1=1, axis2=2)
        edev = ee - vol[:, None, None] * _I / 3.0
        s_tr = 2.0 * G[:, None, None] * edev
        norm = np.sqrt(np.einsum("pij,pij->p", s_tr, s_tr))
        q_tr = _SQ32 * norm
        sy_n, _ = self._j2._hardening(eps_p_n, phase)
        yielded = q_tr - sy_n > self.tol * sy_n
        dgamma = self._j2.return_map(q_tr, G, eps_p_n, phase, yielded)
        idx = np.flatnonzero(yielded)
        beta = np.ones(n)
        N = np.zeros((n, 3, 3))
        if idx.size:
            beta[idx] = 1.0 - 3.0 * G[idx] * dgamma[idx] / q_tr[idx]
            N[idx] = s_tr[idx] / norm[idx, None, None]
        stress = K[:, None, None] * vol[:, None, None] * _I + beta[:, None, None] * s_tr
        eps_pl = eps_pl_n + (_SQ32 * dgamma)[:, None, None] * N
        c = None
        if tangent:
            c = (
                K[:, None, None, None, None] * _II
                + (2.0 * G * beta)[:, None, None, None, None] * _IDEV
            )
            if idx.size:
                _, dsy = self._j2._hardening(eps_p_n[idx] + dgamma[idx], phase[idx])
                Gy = G[idx]
                coef = 6.0 * Gy**2 * (dgamma[idx] / q_tr[idx] - 1.0 / (3.0 * Gy + dsy))
                c[idx] += coef[:, None, None, None, None] * np.einsum(
                    "pij,pkl->pijkl", N[idx], N[idx]
                )
        return J2SmallUpdate(
            stress=stress,
            eps=eps,
            eps_pl=eps_pl,
            eps_p=eps_p_n + dgamma,
            dgamma=dgamma,
            tangent=c,
            yielded=yielded,
        )
