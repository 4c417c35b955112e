"""Isotropic hardening laws sigma_y(eps_p) for J2 plasticity, with derivatives.

Every law maps the accumulated (effective) plastic strain ``eps_p`` (eq. 9 of the
seed text, dimensionless) to the current uniaxial yield stress ``sigma_y`` and its
slope ``H'(eps_p) = d sigma_y / d eps_p``, vectorised over numpy arrays.

* :class:`LinearHardening`  ``sigma_y = sigma_y0 + H eps_p``
* :class:`VoceHardening`    ``sigma_y = sigma_y0 + (sigma_inf - sigma_y0)(1 - exp(-delta eps_p))
  + H eps_p``
* :class:`SwiftHardening`   ``sigma_y = sigma_y0 (1 + H eps_p)**n``  (eq. 47).  ``H`` is
  dimensionless here: the paper prints "(93 MPa, 0.21)" for (H, n), but ``H eps_p`` is
  added to 1, so ``H`` can only be a pure number.

``check(shear_modulus)`` raises ``ValueError`` when the law would make the scalar
return-mapping equation (and the algorithmic tangent) singular: the slope of the
return equation is ``-(3 G + H')``, so ``3 G + H'(eps_p) > 0`` is required for every
``eps_p >= 0``.

Nothing here communicates: every function works on the particle arrays it is given.
"""

from __future__ import annotations

import abc

import numpy as np

__all__ = ["Hardening", "LinearHardening", "SwiftHardening", "VoceHardening"]


def _positive(name: str, value: float) -> float:
    value = float(value)
    if not np.isfinite(value) or value <= 0.0:
        raise ValueError(f"{name} must be a finite positive number, got {name}={value!r}")
    return value


def _finite(name: str, value: float) -> float:
    value = float(value)
    if not np.isfinite(value):
        raise ValueError(f"{name} must be finite, got {name}={value!r}")
    return value


class Hardening(abc.ABC):
    """Base class: ``value(eps_p)``, ``derivative(eps_p)``, ``min_slope()``."""

    sigma_y0: float

    @abc.abstractmethod
    def value(self, eps_p):
        """Yield stress sigma_y(eps_p)."""

    @abc.abstractmethod
    def derivative(self, eps_p):
        """Hardening slope H'(eps_p) = d sigma_y / d eps_p."""

    @abc.abstractmethod
    def min_slope(self) -> float:
        """Infimum of H'(eps_p) over eps_p >= 0."""

    def check(self, shear_modulus: float) -> None:
        """Raise ValueError if 3 G + H'(eps_p) <= 0 for some eps_p >= 0."""
        m = self.min_slope()
        if 3.0 * shear_modulus + m <= 0.0:
            raise ValueError(
                f"{self!r}: hardening slope H' reaches {m:g} <= -3G = {-3.0 * shear_modulus:g}; "
                "the return mapping and the algorithmic tangent would be singular. Use a "
                "softening slope above -3G."
            )


class LinearHardening(Hardening):
    """``sigma_y = sigma_y0 + H eps_p`` (H < 0: linear softening, must exceed -3G)."""

    def __init__(self, sigma_y0: float, H: float = 0.0):
        """Initial yield stress ``sigma_y0`` > 0 [Pa] and slope ``H`` [Pa]."""
        self.sigma_y0 = _positive("sigma_y0", sigma_y0)
        self.H = _finite("H", H)

    def value(self, eps_p):
        """Yield stress ``sigma_y0 + H eps_p``."""
        return self.sigma_y0 + self.H * np.asarray(eps_p, dtype=np.float64)

    def derivative(self, eps_p):
        """Constant slope ``H``, shaped like ``eps_p``."""
        return np.full_like(np.asarray(eps_p, dtype=np.float64), self.H)

    def min_slope(self) -> float:
        """The constant slope ``H``."""
        return self.H

    def __repr__(self) -> str:
        """Law name and parameters."""
        return f"LinearHardening(sigma_y0={self.sigma_y0:g}, H={self.H:g})"


class VoceHardening(Hardening):
    """``sigma_y = sigma_y0 + (sigma_inf - sigma_y0)(1 - exp(-delta eps_p)) + H eps_p``."""

    def __init__(self, sigma_y0: float, sigma_inf: float, delta: float, H: float = 0.0):
        """Initial and saturation stresses [Pa] > 0, rate ``delta`` > 0, linear slope ``H``."""
        self.sigma_y0 = _positive("sigma_y0", sigma_y0)
        self.sigma_inf = _positive("sigma_inf", sigma_inf)
        self.delta = _positive("delta", delta)
        self.H = _finite("H", H)

    def value(self, eps_p):
        """Yield stress of the Voce law plus the linear term."""
        e = np.asarray(eps_p, dtype=np.float64)
        return (
            self.sigma_y0
            + (self.sigma_inf - self.sigma_y0) * (-np.expm1(-self.delta * e))
            + self.H * e
        )

    def derivative(self, eps_p):
        """Slope ``delta (sigma_inf - sigma_y0) exp(-delta eps_p) + H``."""
        e = np.asarray(eps_p, dtype=np.float64)
        return self.delta * (self.sigma_inf - self.sigma_y0) * np.exp(-self.delta * e) + self.H

    def min_slope(self) -> float:
        """``H`` plus the exponential slope at ``eps_p = 0`` when that is negative."""
        return self.H + min(0.0, self.delta * (self.sigma_inf - self.sigma_y0))

    def __repr__(self) -> str:
        """Law name and parameters."""
        return (
            f"VoceHardening(sigma_y0={self.sigma_y0:g}, sigma_inf={self.sigma_inf:g}, "
            f"delta={self.delta:g}, H={self.H:g})"
        )


class SwiftHardening(Hardening):
    """Swift law, eq. (47): ``sigma_y = sigma_y0 (1 + H eps_p)**n``, H dimensionless.

    Requires ``H >= 0`` and ``n >= 0`` (then sigma_y never decreases).
    """

    def __init__(self, sigma_y0: float, H: float, n: float):
        """Initial yield stress ``sigma_y0`` > 0 [Pa], ``H`` >= 0 and exponent ``n`` >= 0."""
        self.sigma_y0 = _positive("sigma_y0", sigma_y0)
        H = _finite("H", H)
        n = _finite("n", n)
        if H < 0.0:
            raise ValueError(
                f"Swift hardening needs H >= 0 (dimensionless), got H={H!r}: 1 + H eps_p "
                "would vanish and the yield stress and tangent become singular"
            )
        if n < 0.0:
            raise ValueError(f"Swift hardening needs an exponent n >= 0, got n={n!r}")
        self.H = H
        self.n = n

    def value(self, eps_p):
        """Yield stress ``sigma_y0 (1 + H eps_p)**n``."""
        e = np.asarray(eps_p, dtype=np.float64)
        return self.sigma_y0 * (1.0 + self.H * e) ** self.n

    def derivative(self, eps_p):
        """Slope ``sigma_y0 n H (1 + H eps_p)**(n - 1)``."""
        e = np.asarray(eps_p, dtype=np.float64)
        return self.sigma_y0 * self.n * self.H * (1.0 + self.H * e) ** (self.n - 1.0)

    def min_slope(self) -> float:
        """Zero: with ``H, n >= 0`` the law never softens."""
        return 0.0

    def __repr__(self) -> str:
        """Law name and parameters."""
        return f"SwiftHardening(sigma_y0={self.sigma_y0:g}, H={self.H:g}, n={self.n:g})"
