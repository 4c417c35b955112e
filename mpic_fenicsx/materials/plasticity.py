"""Drucker-Prager / von Mises yield as an effective-viscosity cap, with strain softening.

Yield stress (pressure ``p`` [Pa] positive in compression, ``sigma = tau - p I``)::

    tau_y = max( max(C(eps_p), 0) + mu_f(eps_p) p , tau_min )

``C`` the cohesion [Pa], ``mu_f`` the friction coefficient (von Mises: ``mu_f = 0``;
the plane-strain Drucker-Prager fit of Mohr-Coulomb with friction angle ``phi`` is
``C cos(phi) + p sin(phi)``, see :func:`drucker_prager_from_angle`), ``tau_min >= 0``
a floor that keeps ``tau_y`` non-negative in tension (negative ``p``).

Linear strain softening between accumulated plastic strains ``eps_0 < eps_1``::

    C(eps_p) = C0 (1 - softening * s(eps_p)),  s = clip((eps_p - eps_0)/(eps_1 - eps_0), 0, 1)

(and the same law for ``mu_f`` with its own ``friction_softening``).

The cap (Moresi et al. 2003; the "viscosity limiter" of Underworld): with the
viscoelastic viscosity ``eta_ve`` and the effective strain rate ``D_eff``
(``D`` for viscous materials, ``D + tau_hat/(2 mu dt_e)`` for viscoelastic ones) the
trial stress is ``2 eta_ve edot_II``; where it exceeds ``tau_y``::

    eta_eff = tau_y / (2 edot_II)    (else eta_eff = eta_ve),

so ``tau_II = 2 eta_eff edot_II <= tau_y``.  ``edot_II = sqrt(1/2 D_eff':D_eff' + floor^2)``
with a tiny ``floor`` [1/s] (>= 0): never a division by zero, never NaN.  At ``D = 0``
the trial stress is ``2 eta_ve floor`` (negligible): the point does not yield unless
``tau_y`` is below it; :func:`yield_viscosity` also guards ``edot_II = 0`` itself.

Viscoplastic (Kelvin-type) regularisation (Duretz, de Borst & Le Pourhiet 2019): a
dashpot ``eta_vp`` [Pa s] (>= 0) in parallel with the plastic slider, so that a yielding
point carries an overstress, ``tau_II = tau_y + 2 eta_vp edot_p_II`` (their
``F = tau_II - tau_y - eta_vp lambda_dot`` with ``lambda_dot = 2 edot_p_II``). With the
strain split ``edot_II = tau_II/(2 eta_ve) + edot_p_II`` this gives, where yielding::

    eta_eff = eta_ve (eta_y + eta_vp) / (eta_ve + eta_vp),   eta_y = tau_y / (2 edot_II),

continuous with ``eta_ve`` at the yield point and equal to the cap for ``eta_vp = 0``.
The consistent tangent ``d tau_II / d edot_II = 2 eta_ve eta_vp / (eta_ve + eta_vp)`` is
positive (zero without regularisation: the ideally plastic tangent is singular in the
direction of the strain rate), and the dashpot sets a length scale that band widths
converge to under mesh refinement.

Spiegelman et al. (2016) law (``law="harmonic"``): viscous and plastic viscosities in
series at every point, with no yield test, ``eta_eff = eta_ve eta_y / (eta_ve + eta_y)``
(a smooth under-estimate of the cap; used by the Spiegelman brick benchmark).

Plastic strain rate (the part of ``D_eff`` not taken by the viscoelastic element)::

    edot_p_II = edot_II - tau_II / (2 eta_ve) = edot_II (1 - eta_eff / eta_ve) >= 0,

zero where not yielding; the accumulated plastic strain on the particles advances as
``eps_p <- eps_p + dt * edot_p_II``.

Nothing here communicates: every function works on the particle arrays it is given.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

__all__ = [
    "drucker_prager_from_angle",
    "plastic_strain_rate",
    "softened",
    "softening_fraction",
    "update_plastic_strain",
    "yield_stress",
    "yield_viscosity",
    "yield_viscosity_derivatives",
]

#: The laws that combine the viscoelastic viscosity with the yield stress.
YIELD_LAWS = ("cap", "harmonic")


def softening_fraction(eps_p: npt.ArrayLike, eps_0: float, eps_1: float) -> np.ndarray:
    """Progress ``s = clip((eps_p - eps_0)/(eps_1 - eps_0), 0, 1)`` of linear softening.

    ``eps_1 == eps_0`` gives a step (``s = 1`` for ``eps_p >= eps_0``).
    """
    e = np.asarray(eps_p, dtype=np.float64)
    if eps_1 < eps_0:
        raise ValueError(f"softening needs eps_0 <= eps_1, got eps_0={eps_0!r}, eps_1={eps_1!r}")
    if eps_1 == eps_0:
        return (e >= eps_0).astype(np.float64)
    return np.clip((e - eps_0) / (eps_1 - eps_0), 0.0, 1.0)


def softened(
    value0: npt.ArrayLike,
    softening: npt.ArrayLike,
    eps_p: npt.ArrayLike,
    eps_0: npt.ArrayLike,
    eps_1: npt.ArrayLike,
) -> np.ndarray:
    """``value0 (1 - softening s(eps_p))``, linear softening.

    Goes from ``value0`` to ``value0 (1 - softening)`` between ``eps_0`` and ``eps_1``
    (arrays broadcast).
    """
    e = np.asarray(eps_p, dtype=np.float64)
    e0 = np.asarray(eps_0, dtype=np.float64)
    e1 = np.asarray(eps_1, dtype=np.float64)
    width = e1 - e0
    if np.any(width < 0):
        raise ValueError("softening needs eps_0 <= eps_1")
    step = (e >= e0).astype(np.float64)
    safe = np.where(width > 0, width, 1.0)
    s = np.where(width > 0, np.clip((e - e0) / safe, 0.0, 1.0), step)
    return np.asarray(value0, dtype=np.float64) * (
        1.0 - np.asarray(softening, dtype=np.float64) * s
    )


def yield_stress(
    cohesion: npt.ArrayLike,
    friction: npt.ArrayLike,
    p: npt.ArrayLike | None,
    tau_min: npt.ArrayLike = 0.0,
) -> np.ndarray:
    """Yield stress ``tau_y = max(max(C, 0) + mu_f p, tau_min)`` [Pa].

    Args:
        cohesion: ``C`` [Pa] per particle (already softened).
        friction: friction coefficient ``mu_f`` [-] per particle (0: von Mises).
        p: pressure [Pa], positive in compression; None means 0 (allowed only if
            every ``mu_f`` is 0).
        tau_min: lower bound [Pa] (>= 0) applied after the pressure term.
    """
    C = np.maximum(np.asarray(cohesion, dtype=np.float64), 0.0)
    mf = np.asarray(friction, dtype=np.float64)
    if p is None:
        if np.any(mf != 0):
            raise ValueError("pressure p is required where the friction coefficient is non-zero")
        pterm = 0.0
    else:
        pterm = mf * np.asarray(p, dtype=np.float64)
    return np.maximum(C + pterm, np.asarray(tau_min, dtype=np.float64))


def drucker_prager_from_angle(cohesion: float, friction_angle_deg: float) -> tuple[float, float]:
    """Plane-strain Drucker-Prager matching Mohr-Coulomb: ``(C cos(phi), sin(phi))``.

    Returns the (cohesion, friction coefficient) pair for :func:`yield_stress`, so that
    ``tau_y = C cos(phi) + p sin(phi)``.
    """
    phi = np.deg2rad(float(friction_angle_deg))
    return float(cohesion) * float(np.cos(phi)), float(np.sin(phi))


def _check_law(law: str, eta_vp) -> None:
    if law not in YIELD_LAWS:
        raise ValueError(f"law={law!r}: expected one of {YIELD_LAWS}")
    evp = np.asarray(eta_vp, dtype=np.float64)
    if not np.all(np.isfinite(evp) & (evp >= 0)):
        raise ValueError(
            f"eta_vp={eta_vp!r}: the viscoplastic regularisation viscosity must be finite and >= 0"
        )
    if law == "harmonic" and np.any(evp != 0):
        raise ValueError(
            f"eta_vp={eta_vp!r}: the regularisation applies to law='cap' only "
            "(law='harmonic' is smooth)"
        )


def yield_viscosity(
    eta_ve: npt.ArrayLike,
    edot_II: npt.ArrayLike,
    tau_y: npt.ArrayLike,
    eta_vp: npt.ArrayLike = 0.0,
    law: str = "cap",
) -> tuple[np.ndarray, np.ndarray]:
    """Cap ``eta_ve`` so that ``2 eta edot_II <= tau_y`` (plus the regularisation's overstress).

    Args:
        eta_ve: (n,) viscous or viscoelastic viscosity [Pa s].
        edot_II: (n,) second invariant of the (effective) strain rate [1/s], >= 0.
        tau_y: (n,) yield stress [Pa], >= 0.
        eta_vp: (n,) or scalar viscoplastic regularisation viscosity [Pa s], >= 0
            (0: the ideally plastic cap).
        law: ``"cap"`` (where the trial stress ``2 eta_ve edot_II`` exceeds ``tau_y``:
            ``eta_ve (eta_y + eta_vp)/(eta_ve + eta_vp)``, ``eta_y = tau_y/(2 edot_II)``)
            or ``"harmonic"`` (``eta_ve eta_y/(eta_ve + eta_y)`` everywhere).

    Returns:
        ``(eta_eff, yielding)``: (n,) viscosity and the (n,) bool mask of yielding
        particles (trial stress ``> tau_y``, for both laws).  Finite for
        ``edot_II = 0`` (such a particle does not yield, and keeps ``eta_ve``).

    Raises:
        ValueError: an unknown ``law``, a negative ``eta_vp``, or ``eta_vp > 0`` with
            ``law="harmonic"``.
    """
    _check_law(law, eta_vp)
    eta_ve = np.asarray(eta_ve, dtype=np.float64)
    e = np.asarray(edot_II, dtype=np.float64)
    ty = np.asarray(tau_y, dtype=np.float64)
    evp = np.asarray(eta_vp, dtype=np.float64)
    if law == "harmonic":  # 1/eta = 1/eta_ve + 2 edot_II/tau_y
        den = ty + 2.0 * eta_ve * e
        eta = np.where(den > 0, eta_ve * ty / np.where(den > 0, den, 1.0), eta_ve)
        return eta, 2.0 * eta_ve * e > ty
    yielding = 2.0 * eta_ve * e > ty
    safe = np.where(yielding, e, 1.0)
    eta_y = ty / (2.0 * safe)
    # eta_vp = 0 takes eta_y itself (bit-identical to the unregularised cap)
    reg = np.where(evp > 0, eta_ve * (eta_y + evp) / (eta_ve + evp), eta_y)
    eta = np.where(yielding, reg, eta_ve)
    return eta, yielding


def yield_viscosity_derivatives(
    eta_ve: npt.ArrayLike,
    edot_II: npt.ArrayLike,
    tau_y: npt.ArrayLike,
    eta_vp: npt.ArrayLike = 0.0,
    law: str = "cap",
) -> tuple[np.ndarray, np.ndarray]:
    """Partial derivatives of :func:`yield_viscosity`'s ``eta_eff`` (the Newton tangent).

    Returns:
        ``(d eta_eff / d edot_II, d eta_eff / d tau_y)`` per particle (cap: both 0
        where the particle does not yield or ``edot_II = 0``). The consistent stress tangent
        along the strain rate is ``d tau_II / d edot_II = 2 (eta_eff + edot_II
        d eta_eff / d edot_II)``, ``2 eta_ve eta_vp / (eta_ve + eta_vp)`` at a yielding
        point of the cap (0 without regularisation).
    """
    _check_law(law, eta_vp)
    eta_ve = np.asarray(eta_ve, dtype=np.float64)
    e = np.asarray(edot_II, dtype=np.float64)
    ty = np.asarray(tau_y, dtype=np.float64)
    evp = np.asarray(eta_vp, dtype=np.float64)
    if law == "harmonic":
        den = ty + 2.0 * eta_ve * e
        f = np.where(den > 0, 2.0 * eta_ve**2 / np.where(den > 0, den, 1.0) ** 2, 0.0)
        return -f * ty, f * e
    pos = e > 0
    es = np.where(pos, e, 1.0)
    yielding = (2.0 * eta_ve * e > ty) & pos
    k = np.where(yielding, eta_ve / (eta_ve + evp), 0.0)
    return -k * ty / (2.0 * es**2), k / (2.0 * es)


def plastic_strain_rate(
    eta_eff: npt.ArrayLike, eta_ve: npt.ArrayLike, edot_II: npt.ArrayLike
) -> np.ndarray:
    """``edot_p_II = edot_II (1 - eta_eff/eta_ve)`` [1/s], clipped at 0.

    Equal to ``edot_II - tau_II/(2 eta_ve)`` with ``tau_II = 2 eta_eff edot_II``;
    zero where ``eta_eff == eta_ve`` (not yielding).
    """
    eta_ve = np.asarray(eta_ve, dtype=np.float64)
    ratio = np.asarray(eta_eff, dtype=np.float64) / np.where(eta_ve > 0, eta_ve, 1.0)
    return np.maximum(np.asarray(edot_II, dtype=np.float64) * (1.0 - ratio), 0.0)


def update_plastic_strain(eps_p: npt.ArrayLike, edot_p_II: npt.ArrayLike, dt: float) -> np.ndarray:
    """``eps_p + dt edot_p_II`` (explicit accumulation over the converged step)."""
    if not (float(dt) >= 0):
        raise ValueError(f"dt must be >= 0, got dt={dt!r}")
    return np.asarray(eps_p, dtype=np.float64) + float(dt) * np.asarray(edot_p_II, dtype=np.float64)
