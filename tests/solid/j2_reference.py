"""Independent pointwise integration of finite-strain J2 (for the solid tests).

One material point, one step at a time, written without the package's code: matrix
logarithm / exponential from scipy (no eigen-decomposition), the scalar return
equation by bracketing (brentq), no tangent.
"""

import itertools

import numpy as np
from scipy.linalg import expm, logm
from scipy.optimize import brentq


def integrate(F_list, E, nu, sigma_y, H=0.0):
    """Cauchy stress and effective plastic strain after each F of F_list (3x3,
    F_list[0] = I), linear hardening sigma_y + H eps_p."""
    G = E / (2 * (1 + nu))
    K = E / (3 * (1 - 2 * nu))
    eye = np.eye(3)
    be = eye.copy()
    ep = 0.0
    out = []
    for Fa, Fb in itertools.pairwise(F_list):
        f = Fb @ np.linalg.inv(Fa)
        bt = f @ be @ f.T
        eps = 0.5 * np.real(logm(bt))
        eps = 0.5 * (eps + eps.T)
        tr = np.trace(eps)
        e = eps - tr / 3 * eye
        s = 2 * G * e
        q = np.sqrt(1.5 * np.sum(s * s))
        sy = sigma_y + H * ep
        if q > sy:
            g = brentq(
                lambda x: q - 3 * G * x - (sigma_y + H * (ep + x)),
                0.0,
                q / (3 * G),
                xtol=1e-15,
                rtol=1e-15,
            )
            nrm = s / np.sqrt(np.sum(s * s))
            eps = eps - g * np.sqrt(1.5) * nrm
            ep += g
        tr = np.trace(eps)
        tau = K * tr * eye + 2 * G * (eps - tr / 3 * eye)
        be = expm(2 * eps)
        out.append((tau / np.linalg.det(Fb), ep))
    return out
