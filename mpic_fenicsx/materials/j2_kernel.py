r"""Compiled finite-strain J2 return mapping and consistent tangent (linear hardening).

The same algorithm as :meth:`mpic_fenicsx.materials.j2.J2Material.update` (Hencky
elasticity, radial return in principal logarithmic strains, exponential map, the
spatial tangent of the Lie derivative of :math:`\tau`), one loop over the particles in
C (compiled once per process through :mod:`mpic_fenicsx.quadrature.jit`).  The
spectral decomposition of the symmetric trial :math:`b_e` is a cyclic Jacobi iteration
(to round-off); with linear hardening :math:`\sigma_y = \sigma_{y0} + H\bar\varepsilon_p`
the return equation has the closed-form root
:math:`\Delta\gamma = (q^{tr} - \sigma_y(\bar\varepsilon_{p,n}))/(3G + H)`.
``J2Material`` uses it when every phase hardens linearly (perfect plasticity included);
other laws take the numpy path.  Tests compare both paths to round-off.
"""

from __future__ import annotations

import numpy as np

__all__ = ["update_linear"]

_CDEF = """
int mpic_j2_linear(int64_t n, const double* f, const double* be_n, const double* ep_n,
                   const double* K, const double* G, const double* sy0, const double* H, double tol,
                   int want_tangent, double* tau, double* be, double* ep, double* dgamma,
                   int8_t* yielded, double* c);
"""

_SOURCE = r"""
#include <math.h>
#include <stdint.h>
#include <string.h>

/* symmetric 3x3 A (row major) = Q diag(lam) Q^T, cyclic Jacobi; returns 0 on success */
static int jacobi3(const double* A, double* lam, double* Q)
{
  double a[3][3], v[3][3];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
    {
      a[i][j] = 0.5 * (A[3 * i + j] + A[3 * j + i]);
      v[i][j] = (i == j) ? 1.0 : 0.0;
    }
  const double scale = fabs(a[0][0]) + fabs(a[1][1]) + fabs(a[2][2])
                      + fabs(a[0][1]) + fabs(a[0][2]) + fabs(a[1][2]);
  if (!(scale > 0.0) || !isfinite(scale))
    return 1;
  for (int sweep = 0; sweep < 60; ++sweep)
  {
    const double off = fabs(a[0][1]) + fabs(a[0][2]) + fabs(a[1][2]);
    if (off <= 1e-300 || off <= 1e-17 * scale)
      break;
    for (int p = 0; p < 2; ++p)
      for (int q = p + 1; q < 3; ++q)
      {
        const double apq = a[p][q];
        if (fabs(apq) <= 1e-300)
          continue;
        const double theta = (a[q][q] - a[p][p]) / (2.0 * apq);
        const double t = (theta >= 0.0 ? 1.0 : -1.0) / (fabs(theta) + sqrt(theta * theta + 1.0));
        const double c = 1.0 / sqrt(t * t + 1.0), s = t * c;
        for (int k = 0; k < 3; ++k)
        {
          const double akp = a[k][p], akq = a[k][q];
          a[k][p] = c * akp - s * akq;
          a[k][q] = s * akp + c * akq;
        }
        for (int k = 0; k < 3; ++k)
        {
          const double apk = a[p][k], aqk = a[q][k];
          a[p][k] = c * apk - s * aqk;
          a[q][k] = s * apk + c * aqk;
        }
        for (int k = 0; k < 3; ++k)
        {
          const double vkp = v[k][p], vkq = v[k][q];
          v[k][p] = c * vkp - s * vkq;
          v[k][q] = s * vkp + c * vkq;
        }
      }
  }
  for (int i = 0; i < 3; ++i)
  {
    lam[i] = a[i][i];
    for (int j = 0; j < 3; ++j)
      Q[3 * i + j] = v[i][j];
  }
  return 0;
}

int mpic_j2_linear(int64_t n, const double* f, const double* be_n, const double* ep_n,
                   const double* K, const double* G, const double* sy0, const double* H, double tol,
                   int want_tangent, double* tau, double* be, double* ep, double* dgamma,
                   int8_t* yielded, double* c)
{
  int bad = 0;
  for (int64_t p = 0; p < n; ++p)
  {
    const double* fp = f + 9 * p;
    const double* bn = be_n + 9 * p;
    double fb[9], bt[9], lam[3], Q[9];
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j)
      {
        double s = 0.0;
        for (int k = 0; k < 3; ++k)
          s += fp[3 * i + k] * bn[3 * k + j];
        fb[3 * i + j] = s;
      }
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j)
      {
        double s = 0.0;
        for (int k = 0; k < 3; ++k)
          s += fb[3 * i + k] * fp[3 * j + k];
        bt[3 * i + j] = s;
      }
    if (jacobi3(bt, lam, Q) || !(lam[0] > 0.0 && lam[1] > 0.0 && lam[2] > 0.0))
    {
      bad = 1;
      continue;
    }
    const double Kp = K[p], Gp = G[p];
    double e[3], ed[3], s[3];
    for (int a = 0; a < 3; ++a)
      e[a] = 0.5 * log(lam[a]);
    const double vol = e[0] + e[1] + e[2];
    double ss = 0.0;
    for (int a = 0; a < 3; ++a)
    {
      ed[a] = e[a] - vol / 3.0;
      s[a] = 2.0 * Gp * ed[a];
      ss += s[a] * s[a];
    }
    const double q = sqrt(1.5 * ss);
    const double syn = sy0[p] + H[p] * ep_n[p];
    const int y = (q - syn) > tol * syn;
    const double dg = y ? (q - syn) / (3.0 * Gp + H[p]) : 0.0;
    const double beta = y ? 1.0 - 3.0 * Gp * dg / q : 1.0;
    yielded[p] = (int8_t)y;
    dgamma[p] = dg;
    ep[p] = ep_n[p] + dg;
    double ta[3], ee[3];
    for (int a = 0; a < 3; ++a)
    {
      ta[a] = Kp * vol + beta * s[a];
      ee[a] = exp(2.0 * (vol / 3.0 + beta * ed[a]));
    }
    double* tp = tau + 9 * p;
    double* bp = be + 9 * p;
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j)
      {
        double st = 0.0, sb = 0.0;
        for (int a = 0; a < 3; ++a)
        {
          const double qq = Q[3 * i + a] * Q[3 * j + a];
          st += qq * ta[a];
          sb += qq * ee[a];
        }
        tp[3 * i + j] = st;
        bp[3 * i + j] = sb;
      }
    if (!want_tangent)
      continue;
    /* principal tangent d_ab and off-diagonal coefficients gb_ab = G beta Gamma_ab */
    double d[3][3], gb[3][3];
    double coef = 0.0, Nb[3] = {0.0, 0.0, 0.0};
    if (y)
    {
      const double ns = sqrt(ss);
      for (int a = 0; a < 3; ++a)
        Nb[a] = s[a] / ns;
      coef = 6.0 * Gp * Gp * (dg / q - 1.0 / (3.0 * Gp + H[p]));
    }
    for (int a = 0; a < 3; ++a)
      for (int b = 0; b < 3; ++b)
      {
        d[a][b] = Kp + 2.0 * Gp * beta * ((a == b ? 1.0 : 0.0) - 1.0 / 3.0) + coef * Nb[a] * Nb[b];
        if (a == b)
        {
          gb[a][b] = 0.0;
          continue;
        }
        const double la = lam[a], lb = lam[b];
        const double r = log(la) - log(lb);
        const double m = la > lb ? la : lb;
        double g;
        if (fabs(la - lb) <= 1e-6 * m)
          g = (1.0 - r * r / 24.0) / sqrt(la * lb);
        else
          g = r / (la - lb);
        gb[a][b] = Gp * beta * g;
      }
    /* T = sum_ab d_ab A_a x A_b + sum_{a!=b} gb_ab B_ab x (lam_b B_ab + lam_a B_ba),
       A_a = n_a x n_a, B_ab = n_a x n_b (9-vectors over (ij)), then the tau terms */
    double A[3][9], B[3][3][9];
    for (int a = 0; a < 3; ++a)
      for (int b = 0; b < 3; ++b)
        for (int i = 0; i < 3; ++i)
          for (int j = 0; j < 3; ++j)
            B[a][b][3 * i + j] = Q[3 * i + a] * Q[3 * j + b];
    for (int a = 0; a < 3; ++a)
      memcpy(A[a], B[a][a], 9 * sizeof(double));
    double* cp = c + 81 * p;
    for (int m = 0; m < 81; ++m)
      cp[m] = 0.0;
    for (int a = 0; a < 3; ++a)
    {
      double w[9];
      for (int kl = 0; kl < 9; ++kl)
        w[kl] = d[a][0] * A[0][kl] + d[a][1] * A[1][kl] + d[a][2] * A[2][kl];
      for (int ij = 0; ij < 9; ++ij)
      {
        const double x = A[a][ij];
        for (int kl = 0; kl < 9; ++kl)
          cp[9 * ij + kl] += x * w[kl];
      }
      for (int b = 0; b < 3; ++b)
      {
        if (a == b)
          continue;
        for (int kl = 0; kl < 9; ++kl)
          w[kl] = gb[a][b] * (lam[b] * B[a][b][kl] + lam[a] * B[b][a][kl]);
        for (int ij = 0; ij < 9; ++ij)
        {
          const double x = B[a][b][ij];
          for (int kl = 0; kl < 9; ++kl)
            cp[9 * ij + kl] += x * w[kl];
        }
      }
    }
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j)
        for (int l = 0; l < 3; ++l)
        {
          cp[27 * i + 9 * j + 3 * i + l] -= tp[3 * j + l]; /* delta_ik tau_jl */
          cp[27 * i + 9 * j + 3 * j + l] -= tp[3 * i + l]; /* tau_il delta_jk */
        }
  }
  return bad;
}
"""


def _module():
    from mpic_fenicsx.quadrature.jit import compile_module

    return compile_module(None, _SOURCE, _CDEF)  # cached per process after the first call


def update_linear(f, be_n, eps_p_n, K, G, sy0, H, tol: float, tangent: bool = True):
    """Return mapping of n particles with per-particle constants (not collective).

    Args:
        f: Incremental deformation gradients (n, 3, 3).
        be_n: Elastic left Cauchy-Green tensors at the step start (n, 3, 3).
        eps_p_n: Effective plastic strains at the step start (n,).
        K: Bulk modulus [Pa] per particle (n,).
        G: Shear modulus [Pa] per particle (n,).
        sy0: Initial yield stress [Pa] per particle (n,).
        H: Linear hardening modulus [Pa] per particle (n,).
        tol: Relative yield tolerance (as ``J2Material.tol``).
        tangent: Also compute the spatial tangent.

    Returns:
        (tau (n, 3, 3), be (n, 3, 3), eps_p (n,), dgamma (n,), yielded (n,) bool,
        tangent (n, 3, 3, 3, 3) or None).

    Raises:
        FloatingPointError: a trial b_e that is not positive definite or not finite.
    """
    mod = _module()
    ffi, lib = mod.ffi, mod.lib
    n = len(eps_p_n)

    def c(a, shape):
        return np.ascontiguousarray(np.broadcast_to(np.asarray(a, dtype=np.float64), shape))

    f, be_n = c(f, (n, 3, 3)), c(be_n, (n, 3, 3))
    ep_n, K, G, sy0, H = (c(a, (n,)) for a in (eps_p_n, K, G, sy0, H))
    tau, be = np.empty((n, 3, 3)), np.empty((n, 3, 3))
    ep, dg = np.empty(n), np.empty(n)
    y = np.empty(n, dtype=np.int8)
    ct = np.empty((n, 3, 3, 3, 3)) if tangent else np.empty(1)

    def d(a):
        return ffi.cast("double*", a.ctypes.data)

    bad = lib.mpic_j2_linear(
        n,
        d(f),
        d(be_n),
        d(ep_n),
        d(K),
        d(G),
        d(sy0),
        d(H),
        float(tol),
        int(bool(tangent)),
        d(tau),
        d(be),
        d(ep),
        d(dg),
        ffi.cast("int8_t*", y.ctypes.data),
        d(ct),
    )
    if bad:
        raise FloatingPointError(
            "trial elastic left Cauchy-Green tensor is not positive definite (det f <= 0)"
        )
    return tau, be, ep, dg, y.astype(bool), (ct if tangent else None)
