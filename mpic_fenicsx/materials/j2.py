r"""Finite-strain J2 plasticity on particle arrays (vectorised over particles).

Model (Simo 1992; de Souza Neto, Peric & Owen 2008, ch. 14):

* multiplicative split :math:`F = F_e F_p`, zero plastic spin; the elastic state is
  the elastic left Cauchy-Green tensor :math:`b_e = F_e F_e^T` (3x3 per particle, also
  in plane strain);
* Hencky (logarithmic) elasticity: with :math:`\varepsilon_e = \tfrac12\ln b_e`, the
  Kirchhoff stress is
  :math:`\tau = K\,\mathrm{tr}\,\varepsilon_e\,I + 2G\,\mathrm{dev}\,\varepsilon_e`;
* von Mises yield (eq. 8 of the seed text) written for the Kirchhoff stress,
  :math:`q = \sqrt{3/2}\,\lVert \mathrm{dev}\,\tau\rVert \le \sigma_y(\bar\varepsilon_p)`
  (equal to eq. 8 at small elastic volume change, :math:`\tau = J\sigma`);
* associative flow; the effective plastic strain of eq. (9) advances by the plastic
  multiplier :math:`\Delta\gamma` (:math:`\Delta\bar\varepsilon_p = \Delta\gamma`).

Return mapping (backward Euler, exponential map), for an incremental deformation
gradient :math:`f = F_{n+1}F_n^{-1}`:

1. trial :math:`b_e^{tr} = f\,b_{e,n}f^T`; batched ``eigh``
   :math:`b_e^{tr} = \sum_a \lambda_a\,n_a\otimes n_a`;
   :math:`\varepsilon^{tr}_a = \tfrac12 \ln\lambda_a`;
2. trial Kirchhoff stress in principal axes, :math:`q^{tr}`; if
   :math:`q^{tr} > \sigma_y(\bar\varepsilon_{p,n})` solve
   :math:`q^{tr} - 3G\Delta\gamma - \sigma_y(\bar\varepsilon_{p,n}+\Delta\gamma)=0` by a
   vectorised scalar Newton iteration (radial return of the deviator);
3. :math:`\mathrm{dev}\,\tau = \beta\,\mathrm{dev}\,\tau^{tr}`,
   :math:`\beta = 1-3G\Delta\gamma/q^{tr}`;
   :math:`\varepsilon_e = \varepsilon^{tr} - \Delta\gamma\sqrt{3/2}\,\bar N`;
   :math:`b_{e,n+1} = \sum_a e^{2\varepsilon_{e,a}} n_a\otimes n_a` (exponential map).

Consistent tangent.  :func:`J2Material.update` returns the spatial tangent of the
Lie derivative of the Kirchhoff stress,
:math:`\mathcal L_v\tau = \delta\tau - l\tau - \tau l^T = \mathsf c : l`,
:math:`l = \nabla_x\delta u`.  It is assembled in the principal frame of
:math:`b_e^{tr}`: with :math:`d_{ab}=\partial\tau_a/\partial\varepsilon^{tr}_b` (the
small-strain consistent tangent of radial return, eq. 7.120 of de Souza Neto et al.)
and :math:`\hat l = Q^T l Q`,

.. math::
   \delta\hat\tau_{aa} = \sum_b d_{ab}\hat l_{bb},\qquad
   \delta\hat\tau_{ab} =
   G\beta\,\Gamma_{ab}\,(\lambda_b\hat l_{ab} + \lambda_a\hat l_{ba})\ (a\ne b),

:math:`\Gamma_{ab} = (\ln\lambda_a-\ln\lambda_b)/(\lambda_a-\lambda_b)` (its limit
:math:`1/\lambda_a` for equal eigenvalues, evaluated without cancellation), then
:math:`\mathsf c_{ijkl} = T_{ijkl} - \delta_{ik}\tau_{jl} - \tau_{il}\delta_{jk}`.  The
Updated-Lagrangian stiffness is :math:`\int (\nabla^s_x v : \mathsf c/J : \nabla^s_x\delta u
+ \nabla_x v : \nabla_x\delta u\,\sigma)\,dv` (material + geometric/initial-stress
parts), see :mod:`mpic_fenicsx.solvers.solid`.

Phases: per particle ``int`` index into the list of :class:`J2Phase` objects.

Nothing here communicates: every function works on the particle arrays it is given.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mpic_fenicsx.materials.hardening import (
    Hardening,
    LinearHardening,
    SwiftHardening,
    VoceHardening,
)

__all__ = [
    "J2Material",
    "J2Phase",
    "J2Update",
    "LinearHardening",
    "SwiftHardening",
    "VoceHardening",
    "deviator",
    "elastic_tangent",
    "von_mises",
]

_SQ32 = np.sqrt(1.5)
# flat (ab)(cd) positions in a 9x9 principal-frame tangent: (aa)(bb); (ab)(ab), (ab)(ba) for a != b
_A, _B = (x.ravel() for x in np.meshgrid(range(3), range(3), indexing="ij"))
_DIAG = (4 * _A) * 9 + 4 * _B
_OFF = np.flatnonzero(_A != _B)
_OFF_A, _OFF_B = _A[_OFF], _B[_OFF]
_ABAB = (3 * _OFF_A + _OFF_B) * 9 + 3 * _OFF_A + _OFF_B
_ABBA = (3 * _OFF_A + _OFF_B) * 9 + 3 * _OFF_B + _OFF_A


def deviator(t: np.ndarray) -> np.ndarray:
    """Deviatoric part of (n, 3, 3) tensors (eq. 10)."""
    return t - np.trace(t, axis1=-2, axis2=-1)[..., None, None] * np.eye(3) / 3.0


def von_mises(t: np.ndarray) -> np.ndarray:
    """Von Mises equivalent stress sqrt(3/2 s:s) of (n, 3, 3) tensors."""
    s = deviator(t)
    return np.sqrt(1.5 * np.einsum("...ij,...ij->...", s, s))


def elastic_tangent(K: float, G: float) -> np.ndarray:
    """Isotropic small-strain stiffness K I x I + 2G (I_s - I x I / 3), shape (3, 3, 3, 3)."""
    d = np.eye(3)
    II = np.einsum("ij,kl->ijkl", d, d)
    Is = 0.5 * (np.einsum("ik,jl->ijkl", d, d) + np.einsum("il,jk->ijkl", d, d))
    return K * II + 2.0 * G * (Is - II / 3.0)


@dataclass(frozen=True)
class J2Phase:
    """Elastic constants and hardening law of one phase.

    Args:
        E: Young's modulus (> 0).
        nu: Poisson's ratio, in (-1, 0.5).
        hardening: A hardening law, or a float: the yield stress of perfect plasticity.
    """

    E: float
    nu: float
    hardening: Hardening | float

    def __post_init__(self):
        """Validate E, nu and the hardening law (a number is a perfectly plastic sigma_y0)."""
        E = float(self.E)
        nu = float(self.nu)
        if not np.isfinite(E) or E <= 0.0:
            raise ValueError(f"Young's modulus must be positive, got E={self.E!r}")
        if not np.isfinite(nu) or not (-1.0 < nu < 0.5):
            raise ValueError(f"Poisson's ratio must lie in (-1, 0.5), got nu={self.nu!r}")
        h = self.hardening
        if not isinstance(h, Hardening):
            h = LinearHardening(float(h), 0.0)  # validates sigma_y0 > 0
        object.__setattr__(self, "E", E)
        object.__setattr__(self, "nu", nu)
        object.__setattr__(self, "hardening", h)
        h.check(self.G)

    @property
    def G(self) -> float:
        """Shear modulus ``E / (2 (1 + nu))`` [Pa]."""
        return self.E / (2.0 * (1.0 + self.nu))

    @property
    def K(self) -> float:
        """Bulk modulus ``E / (3 (1 - 2 nu))`` [Pa]."""
        return self.E / (3.0 * (1.0 - 2.0 * self.nu))

    @property
    def lmbda(self) -> float:
        """First Lame parameter ``E nu / ((1 + nu)(1 - 2 nu))`` [Pa]."""
        return self.E * self.nu / ((1.0 + self.nu) * (1.0 - 2.0 * self.nu))


@dataclass
class J2Update:
    """Result of :meth:`J2Material.update` for n particles.

    Attributes:
        tau: Kirchhoff stress (n, 3, 3).
        be: elastic left Cauchy-Green tensor at the end of the step (n, 3, 3).
        eps_p: effective plastic strain (n,).
        dgamma: plastic multiplier of the step (n,) (0 where elastic).
        tangent: spatial Lie-derivative tangent c of tau (n, 3, 3, 3, 3), see module doc;
            its in-plane block (n, 2, 2, 2, 2) when asked with ``tangent_dim=2``.
        yielded: mask of particles that flowed plastically in this step (n,).
    """

    tau: np.ndarray
    be: np.ndarray
    eps_p: np.ndarray
    dgamma: np.ndarray
    tangent: np.ndarray | None
    yielded: np.ndarray


def _log_divided_difference(lam: np.ndarray) -> np.ndarray:
    """Gamma_ab = (ln l_a - ln l_b)/(l_a - l_b), shape (n, 3, 3), stable for l_a ~ l_b."""
    la = lam[:, :, None]
    lb = lam[:, None, :]
    diff = la - lb
    r = np.log(la) - np.log(lb)
    close = np.abs(diff) <= 1e-6 * np.maximum(la, lb)
    with np.errstate(divide="ignore", invalid="ignore"):
        g = np.where(close, 0.0, r / np.where(close, 1.0, diff))
    # logarithmic mean ~ geometric mean (1 + ln(a/b)^2/24 + ...)
    g_close = (1.0 - r * r / 24.0) / np.sqrt(la * lb)
    return np.where(close, g_close, g)


class J2Material:
    """Finite-strain J2 plasticity with isotropic hardening, one or several phases.

    Args:
        phases: One :class:`J2Phase` or a sequence (selected per particle by index).
        tol: Relative tolerance of the scalar return-mapping Newton iteration.
        max_iterations: Its iteration limit (RuntimeError beyond).
        compiled: Use the compiled kernel (:mod:`mpic_fenicsx.materials.j2_kernel`) when
            every phase hardens linearly (perfect plasticity included); False: numpy.

    With ``SolidSolver(..., kinematics="small")`` the solver uses
    :class:`mpic_fenicsx.materials.j2_small.J2SmallStrain` with the same phases.
    """

    kinematics = "finite"

    def __init__(
        self,
        phases: J2Phase | Sequence[J2Phase],
        tol: float = 1e-13,
        max_iterations: int = 60,
        compiled: bool = True,
    ):
        """Store the phases and their moduli; arguments as in the class docstring."""
        if isinstance(phases, J2Phase):
            phases = [phases]
        phases = list(phases)
        if not phases or not all(isinstance(p, J2Phase) for p in phases):
            raise ValueError(
                f"phases must be a J2Phase or a non-empty sequence of them, got {phases!r}"
            )
        self.phases = phases
        self.tol = float(tol)
        self.max_iterations = int(max_iterations)
        self._K = np.array([p.K for p in phases])
        self._G = np.array([p.G for p in phases])
        linear = all(type(p.hardening) is LinearHardening for p in phases)
        self.compiled = bool(compiled) and linear
        if linear:
            self._sy0 = np.array([p.hardening.sigma_y0 for p in phases])
            self._H = np.array([p.hardening.H for p in phases])

    # ------------------------------------------------------- solver paths
    @property
    def in_plane_tangent(self) -> bool:
        """Whether :meth:`update` takes ``tangent_dim`` (False where a subclass overrides it).

        Not collective.
        """
        return type(self).update is J2Material.update

    @property
    def incremental(self) -> bool:
        """Whether :meth:`update_incremental` computes what :meth:`update` would.

        True for a compiled material whose :meth:`update` is not overridden (a subclass
        that changes :meth:`update` keeps the solver on it). Not collective.
        """
        return self.compiled and self.in_plane_tangent

    # ------------------------------------------------------------ helpers
    def _phase_index(self, phase, n: int) -> np.ndarray:
        if phase is None:
            return np.zeros(n, dtype=np.int32)
        phase = np.asarray(phase).reshape(-1)
        if phase.shape != (n,):
            raise ValueError(f"phase must have shape ({n},), got {phase.shape}")
        if n and (phase.min() < 0 or phase.max() >= len(self.phases)):
            bad = phase[(phase < 0) | (phase >= len(self.phases))][0]
            raise ValueError(
                f"material index {int(bad)} out of range: {len(self.phases)} phase(s) defined"
            )
        return phase.astype(np.int32, copy=False)

    def _hardening(self, eps: np.ndarray, phase: np.ndarray):
        sy = np.empty_like(eps)
        dsy = np.empty_like(eps)
        for k, p in enumerate(self.phases):
            m = phase == k
            if m.any():
                sy[m] = p.hardening.value(eps[m])
                dsy[m] = p.hardening.derivative(eps[m])
        return sy, dsy

    def yield_stress(self, eps_p, phase=None) -> np.ndarray:
        """Current yield stress sigma_y(eps_p) of each particle (phase 0 if ``phase`` is None)."""
        eps_p = np.asarray(eps_p, dtype=np.float64).reshape(-1)
        return self._hardening(eps_p, self._phase_index(phase, len(eps_p)))[0]

    def initial_state(self, n: int) -> dict[str, np.ndarray]:
        """Virgin state of n particles: b_e = I, eps_p = 0."""
        return {"be": np.tile(np.eye(3), (n, 1, 1)), "eps_p": np.zeros(n)}

    def return_map(
        self,
        q_tr: np.ndarray,
        G: np.ndarray,
        eps_p_n: np.ndarray,
        phase: np.ndarray,
        yielded: np.ndarray,
    ) -> np.ndarray:
        r"""Plastic multipliers of the radial return (finite- and small-strain models share it).

        Solves :math:`q^{tr} - 3G\Delta\gamma - \sigma_y(\bar\varepsilon_{p,n}+\Delta\gamma) = 0`
        by a vectorised scalar Newton iteration for the ``yielded`` particles; 0 elsewhere.

        Args:
            q_tr: Trial von Mises stresses (n,).
            G: Shear modulus per particle (n,).
            eps_p_n: Effective plastic strains at the step start (n,).
            phase: Phase index per particle (n,).
            yielded: Mask of the particles whose trial state lies outside the yield surface (n,).

        Raises:
            RuntimeError: no convergence in ``max_iterations``.
        """
        dgamma = np.zeros(len(q_tr))
        idx = np.flatnonzero(yielded)
        if idx.size:
            qy, Gy, ey, py = q_tr[idx], G[idx], eps_p_n[idx], phase[idx]
            dg = np.zeros(idx.size)
            for _ in range(self.max_iterations):
                sy, dsy = self._hardening(ey + dg, py)
                r = qy - 3.0 * Gy * dg - sy
                dg = dg + r / (3.0 * Gy + dsy)
                if not (np.abs(r) > self.tol * sy).any():
                    break
            else:
                raise RuntimeError(
                    f"J2 return mapping did not converge in {self.max_iterations} iterations "
                    f"(max residual {np.abs(r).max():.3e})"
                )
            dgamma[idx] = dg
        return dgamma

    # ------------------------------------------------------------- update
    def update(
        self, f, be_n, eps_p_n, phase=None, tangent: bool = True, tangent_dim: int = 3
    ) -> J2Update:
        """Return mapping for the incremental deformation gradients f (n, 3, 3).

        Args:
            f: F_{n+1} F_n^{-1} per particle (plane strain: f[:, 2, 2] = 1, f[:, :2, 2] = 0).
            be_n: elastic left Cauchy-Green tensors at the step start (n, 3, 3).
            eps_p_n: effective plastic strains at the step start (n,).
            phase: per-particle phase index (n,) or None (phase 0).
            tangent: also compute the consistent spatial tangent.
            tangent_dim: 3, or 2: the tangent is only its in-plane block
                ``c[:, :2, :2, :2, :2]`` (what a plane-strain solver reads; the compiled
                kernel forms only those components).

        Raises:
            ValueError: ``tangent_dim`` is not 2 or 3.
            FloatingPointError: a trial b_e that is not positive definite (det f <= 0).
            RuntimeError: the scalar return mapping did not converge.
        """
        if tangent_dim not in (2, 3):
            raise ValueError(f"tangent_dim must be 2 or 3, got tangent_dim={tangent_dim!r}")
        f = np.asarray(f, dtype=np.float64)
        n = f.shape[0]
        be_n = np.asarray(be_n, dtype=np.float64).reshape(n, 3, 3)
        eps_p_n = np.asarray(eps_p_n, dtype=np.float64).reshape(n)
        phase = self._phase_index(phase, n)
        K = self._K[phase]
        G = self._G[phase]
        if self.compiled:
            from mpic_fenicsx.materials.j2_kernel import update_linear

            tau, be, ep, dg, y, c = update_linear(
                f,
                be_n,
                eps_p_n,
                K,
                G,
                self._sy0[phase],
                self._H[phase],
                self.tol,
                tangent,
                tangent_dim,
            )
            return J2Update(tau=tau, be=be, eps_p=ep, dgamma=dg, tangent=c, yielded=y)

        bt = f @ be_n @ np.swapaxes(f, 1, 2)
        bt = 0.5 * (bt + np.swapaxes(bt, 1, 2))
        lam, Q = np.linalg.eigh(bt)
        if n and not (np.all(np.isfinite(lam)) and lam.min() > 0.0):
            raise FloatingPointError(
                "trial elastic left Cauchy-Green tensor is not positive definite (det f <= 0)"
            )
        eps_tr = 0.5 * np.log(lam)
        vol = eps_tr.sum(axis=1)
        edev = eps_tr - vol[:, None] / 3.0
        sdev_tr = 2.0 * G[:, None] * edev
        q_tr = _SQ32 * np.linalg.norm(sdev_tr, axis=1)
        sy_n, _ = self._hardening(eps_p_n, phase)
        yielded = q_tr - sy_n > self.tol * sy_n

        dgamma = self.return_map(q_tr, G, eps_p_n, phase, yielded)
        idx = np.flatnonzero(yielded)
        beta = np.ones(n)
        if idx.size:
            beta[idx] = 1.0 - 3.0 * G[idx] * dgamma[idx] / q_tr[idx]
        tau_p = K[:, None] * vol[:, None] + beta[:, None] * sdev_tr
        eps_e = vol[:, None] / 3.0 + beta[:, None] * edev
        Qt = np.swapaxes(Q, 1, 2)
        tau = (Q * tau_p[:, None, :]) @ Qt
        be = (Q * np.exp(2.0 * eps_e)[:, None, :]) @ Qt
        eps_p = eps_p_n + dgamma

        c = None
        if tangent:
            c = self._tangent(lam, Q, tau, K, G, beta, dgamma, q_tr, sdev_tr, yielded, eps_p, phase)
            if tangent_dim == 2:
                c = np.ascontiguousarray(c[:, :2, :2, :2, :2])
        return J2Update(tau=tau, be=be, eps_p=eps_p, dgamma=dgamma, tangent=c, yielded=yielded)

    def update_incremental(self, g, F_n, be_n, eps_p_n, phase=None, out=None):
        """The finite-strain solver's particle update in one compiled pass.

        What :class:`~mpic_fenicsx.solvers.kinematics.FiniteStrain` does with
        :meth:`update` (f = I + g, the return mapping, the in-plane tangent block in 2D,
        F_{n+1} = f F_n, J, sigma = tau/J, c/J), to the bit, in one loop of C (no
        temporaries per step).  Only for a compiled material (:attr:`compiled`).
        Not collective.

        Args:
            g: Gradients of the displacement increment on the configuration n (n, d, d).
            F_n: Deformation gradients at the step start (n, 3, 3).
            be_n: Elastic left Cauchy-Green tensors at the step start (n, 3, 3).
            eps_p_n: Effective plastic strains at the step start (n,).
            phase: Per-particle phase index (n,) or None (phase 0).
            out: The arrays of an earlier result of the same n and d, to be
                overwritten (see :func:`mpic_fenicsx.materials.j2_kernel.
                update_linear_incremental`), or None.

        Returns:
            (J2Update with the (n, d, d, d, d) tangent block, F_{n+1}, Cauchy stress
            (n, 3, 3), c/J (n, d, d, d, d)), or None if a particle inverted (J <= 0) or
            its stress is not finite.

        Raises:
            RuntimeError: the material is not compiled (a hardening law other than linear).
            FloatingPointError: a trial b_e that is not positive definite.
        """
        if not self.compiled:
            raise RuntimeError(
                "J2Material.update_incremental needs the compiled kernel (linear hardening)"
            )
        from mpic_fenicsx.materials.j2_kernel import update_linear_incremental

        g = np.asarray(g, dtype=np.float64)
        phase = self._phase_index(phase, g.shape[0])
        if out is not None:
            res, Fn1, sigma, cd = out
            y = res.yielded.view(np.int8)
            out = (res.tau, res.be, Fn1, sigma, res.eps_p, res.dgamma, y, res.tangent, cd)
        r = update_linear_incremental(
            g, F_n, be_n, eps_p_n, phase, self._K, self._G, self._sy0, self._H, self.tol, out
        )
        if r is None:
            return None
        (tau, be, ep, dg, y, c), Fn1, sigma, cd = r
        res = J2Update(tau=tau, be=be, eps_p=ep, dgamma=dg, tangent=c, yielded=y)
        return res, Fn1, sigma, cd

    def _tangent(self, lam, Q, tau, K, G, beta, dgamma, q_tr, sdev_tr, yielded, eps_p, phase):
        n = len(lam)
        one = np.ones(3)
        Id = np.eye(3) - np.outer(one, one) / 3.0
        # d_ab = d tau_a / d eps_tr_b (principal small-strain consistent tangent)
        d = K[:, None, None] * np.outer(one, one)[None] + 2.0 * (G * beta)[:, None, None] * Id[None]
        idx = np.flatnonzero(yielded)
        if idx.size:
            _, dsy = self._hardening(eps_p[idx], phase[idx])
            Gy = G[idx]
            Nb = sdev_tr[idx] / np.linalg.norm(sdev_tr[idx], axis=1)[:, None]
            coef = 6.0 * Gy**2 * (dgamma[idx] / q_tr[idx] - 1.0 / (3.0 * Gy + dsy))
            d[idx] += coef[:, None, None] * Nb[:, :, None] * Nb[:, None, :]
        Gam = _log_divided_difference(lam)
        gb = (G * beta)[:, None, None] * Gam  # (n, a, b)
        # principal-frame tangent as (n, 9, 9) over the index pairs (ab), (cd)
        Th = np.zeros((n, 81))
        Th[:, _DIAG] = d.reshape(n, 9)
        gbo = gb.reshape(n, 9)[:, _OFF]
        Th[:, _ABAB] = gbo * lam[:, _OFF_B]
        Th[:, _ABBA] = gbo * lam[:, _OFF_A]
        # rotate to the spatial frame: T_ijkl = Q_ia Q_jb Q_kc Q_ld Th_abcd, i.e. with
        # M_(ab),(ij) = Q_ia Q_jb the batched 9x9 product M^T Th M
        M = (Q[:, :, None, :, None] * Q[:, None, :, None, :]).reshape(n, 9, 9)  # [p, (ij), (ab)]
        T = (M @ Th.reshape(n, 9, 9) @ np.swapaxes(M, 1, 2)).reshape(n, 3, 3, 3, 3)
        dI = np.eye(3)
        T -= dI[None, :, None, :, None] * tau[:, None, :, None, :]
        T -= tau[:, :, None, None, :] * dI[None, None, :, :, None]
        return T
