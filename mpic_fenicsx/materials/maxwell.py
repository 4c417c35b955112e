"""Maxwell viscoelasticity with an independent elastic time step (Moresi et al. 2003).

Seed eqs. 14-23.  A Maxwell body adds viscous and elastic strain rates,
``D = tau/(2 eta) + tau^J/(2 mu)`` (eq. 15), ``tau^J`` the Jaumann rate (eq. 18, a = 0).
The stress rate is discretised over the *elastic time step* ``dt_e`` [s] (eq. 16):
``tau^J ~ (tau - tau_hat)/dt_e`` where ``tau_hat`` is the stress history at
``t - dt_e`` carried (rotated) to the current configuration.  Solving for ``tau`` gives
eqs. 20-23::

    tau = 2 eta_eff D + (eta_eff / (mu dt_e)) tau_hat
        = 2 eta_eff (D + tau_hat / (2 mu dt_e)),
    eta_eff = eta mu dt_e / (eta + mu dt_e).

Sign convention for the Stokes solver: the total deviatoric stress is
``tau = 2 eta_eff D(u) + tau_e`` with ``tau_e = (eta_eff/(mu dt_e)) tau_hat``
(:func:`history_stress_term`); ``tau_e`` is a known tensor, so in the weak form
``int tau : D(v) dx`` it moves to the right-hand side as ``- int tau_e : D(v) dx``.

Limits (``s = mu dt_e / eta``, the elastic step over the Maxwell time ``eta/mu``):

* ``s >> 1``: ``eta_eff -> eta`` and ``tau_e -> 0``: viscous flow (elasticity not
  resolved by ``dt_e``).
* ``s << 1``: ``eta_eff -> mu dt_e`` and ``tau_e -> tau_hat``: incremental Hooke's
  law ``tau = tau_hat + 2 mu dt_e D`` (elastic).

Moving-window history (Moresi et al. 2003, sec. on the elastic time step; the form
used by Underworld): the advection step ``dt`` may be smaller than ``dt_e``; instead of
storing the stress at ``t - dt_e``, ONE history tensor per particle is kept and
relaxed towards the current stress with weight ``phi = dt/dt_e``::

    tau_hat <- (1 - phi) R tau_hat R^T + phi tau,     phi = min(dt/dt_e, 1),

with ``R`` the rotation over the step (:func:`~.tensors.jaumann_rotate`).  For
``dt = dt_e`` (``phi = 1``) this is backward Euler for the Maxwell equation with step
``dt_e``.  For constant ``D`` the scheme has the exact discrete solution (no rotation)
``tau_n = 2 eta D (1 - a r^(n-1))`` with ``a = eta/(eta + mu dt_e)`` and
``r = 1 - mu dt/(eta + mu dt_e)``: it relaxes with the time constant
``eta/mu + dt_e`` (:func:`discrete_relaxation_time`) instead of ``eta/mu``, a
first-order error in ``s``; see ``docs/elastic_time_step.md``.

Nothing here communicates: every function works on the particle arrays it is given.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from mpic_fenicsx.materials.tensors import jaumann_rotate

__all__ = [
    "discrete_relaxation_time",
    "effective_viscosity",
    "elastic_time_step",
    "history_coefficient",
    "history_stress_term",
    "history_weight",
    "maxwell_stress",
    "update_history",
]


def _check_dt(value, name: str) -> float:
    v = float(value)
    if not np.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be a positive finite time [s], got {name}={value!r}")
    return v


def _compliance(mu) -> np.ndarray:
    """1/mu with 1/inf = 0 (an infinitely stiff spring: viscous)."""
    mu = np.asarray(mu, dtype=np.float64)
    if np.any(~(mu > 0)):
        raise ValueError(
            f"shear modulus mu must be > 0 (inf for no elasticity), got min(mu)={np.min(mu)!r}"
        )
    return 1.0 / mu


def effective_viscosity(eta: npt.ArrayLike, mu: npt.ArrayLike, dt_e: float) -> np.ndarray:
    """Viscoelastic effective viscosity (seed eq. 21).

    ``eta_eff = eta mu dt_e / (eta + mu dt_e) = eta / (1 + eta/(mu dt_e))``.

    Args:
        eta: Shear viscosity [Pa s], (n,) or scalar.
        mu: Shear modulus [Pa], (n,) or scalar; ``inf`` gives ``eta_eff = eta``.
        dt_e: Elastic time step [s].

    Returns:
        ``eta_eff`` [Pa s], broadcast shape of ``eta`` and ``mu``.
    """
    dt_e = _check_dt(dt_e, "dt_e")
    eta = np.asarray(eta, dtype=np.float64)
    return eta / (1.0 + eta * _compliance(mu) / dt_e)


def history_coefficient(eta_eff: npt.ArrayLike, mu: npt.ArrayLike, dt_e: float) -> np.ndarray:
    """Dimensionless factor ``eta_eff / (mu dt_e)`` multiplying ``tau_hat`` (in [0, 1])."""
    dt_e = _check_dt(dt_e, "dt_e")
    return np.asarray(eta_eff, dtype=np.float64) * _compliance(mu) / dt_e


def history_stress_term(
    eta_eff: npt.ArrayLike, mu: npt.ArrayLike, dt_e: float, tau_hat: npt.ArrayLike
) -> np.ndarray:
    """Elastic history stress ``tau_e = (eta_eff / (mu dt_e)) tau_hat`` [Pa] (eq. 20).

    The total deviatoric stress is ``tau = 2 eta_eff D + tau_e``; ``eta_eff`` may be
    the plastically capped viscosity (then ``tau = 2 eta_eff D_eff`` with
    ``D_eff = D + tau_hat/(2 mu dt_e)``, eq. 22-23).

    Args:
        eta_eff: (n,) effective viscosity [Pa s].
        mu: (n,) or scalar shear modulus [Pa] (``inf``: no history, ``tau_e = 0``).
        dt_e: Elastic time step [s].
        tau_hat: (n, d, d) rotated stress history [Pa].

    Returns:
        (n, d, d) ``tau_e``.
    """
    k = np.broadcast_to(history_coefficient(eta_eff, mu, dt_e), (np.shape(tau_hat)[0],))
    return k[:, None, None] * np.asarray(tau_hat, dtype=np.float64)


def maxwell_stress(eta_eff: npt.ArrayLike, D: npt.ArrayLike, tau_e: npt.ArrayLike) -> np.ndarray:
    """Total deviatoric stress ``tau = 2 eta_eff D + tau_e`` [Pa], (n, d, d)."""
    return 2.0 * np.asarray(eta_eff, dtype=np.float64)[:, None, None] * np.asarray(
        D, dtype=np.float64
    ) + np.asarray(tau_e, dtype=np.float64)


def history_weight(dt: float, dt_e: float) -> float:
    """Window weight ``phi = min(dt/dt_e, 1)`` of the new stress in the history."""
    dt = _check_dt(dt, "dt")
    dt_e = _check_dt(dt_e, "dt_e")
    return min(dt / dt_e, 1.0)


def update_history(
    tau_hat: npt.ArrayLike,
    tau_new: npt.ArrayLike,
    W: npt.ArrayLike | None,
    dt: float,
    dt_e: float,
    method: str = "exact",
) -> np.ndarray:
    """Advance the stress history over one converged step (rotate, then average).

    ``tau_hat <- (1 - phi) R tau_hat R^T + phi tau_new`` with ``phi = min(dt/dt_e, 1)``
    and ``R`` the Jaumann rotation over ``dt`` with spin ``W`` (the old history lives
    in the configuration at the start of the step; ``tau_new``, the stress of the
    converged step, already lives in the current one).

    Args:
        tau_hat: (n, d, d) history at the start of the step [Pa].
        tau_new: (n, d, d) total deviatoric stress of the step [Pa]
            (``2 eta_eff D + tau_e``).
        W: (n, d, d) spin ``(L - L^T)/2`` [1/s] at the particles, or None (no rotation).
        dt: Advection time step [s].
        dt_e: Elastic time step [s].
        method: ``"exact"`` (``R = exp(dt W)``) or ``"euler"``
            (``tau + dt (W tau - tau W)``); see :func:`~.tensors.jaumann_rotate`.

    Returns:
        (n, d, d) new history (a new array).
    """
    phi = history_weight(dt, dt_e)
    tau_hat = np.asarray(tau_hat, dtype=np.float64)
    tau_new = np.asarray(tau_new, dtype=np.float64)
    if tau_new.shape != tau_hat.shape:
        raise ValueError(
            f"tau_new must have the shape of tau_hat {tau_hat.shape}, got {tau_new.shape}"
        )
    rot = tau_hat if W is None else jaumann_rotate(tau_hat, W, dt, method=method)
    return (1.0 - phi) * rot + phi * tau_new


def discrete_relaxation_time(eta: npt.ArrayLike, mu: npt.ArrayLike, dt_e: float) -> np.ndarray:
    """Relaxation time [s] of the windowed scheme, ``eta/mu + dt_e`` (for ``dt << dt_e``).

    The continuous Maxwell time is ``eta/mu``; the excess ``dt_e`` is the lag of the
    moving-window average.
    """
    dt_e = _check_dt(dt_e, "dt_e")
    return np.asarray(eta, dtype=np.float64) * _compliance(mu) + dt_e


def elastic_time_step(eta: float, mu: float, rel_error: float = 0.01) -> float:
    """An elastic time step that resolves a Maxwell time to relative error ``rel_error``.

    Returns ``dt_e = rel_error * eta / mu`` [s]: the windowed scheme then relaxes with
    time constant ``(1 + rel_error) eta/mu``.  Choose ``eta, mu`` of the material
    whose elasticity matters (the stiff, cold lithosphere); materials with much
    smaller Maxwell times then behave viscously, as intended by Moresi et al. (2003).
    See ``docs/elastic_time_step.md``.
    """
    if not (0 < rel_error):
        raise ValueError(f"rel_error must be > 0, got rel_error={rel_error!r}")
    return float(rel_error) * float(eta) / float(mu)
