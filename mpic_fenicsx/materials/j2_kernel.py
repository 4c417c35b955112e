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

In plane strain the solver reads only the in-plane block ``c[:, :2, :2, :2, :2]`` of the
tangent: ``tangent_dim=2`` forms just those 16 of the 81 components (the same sums).
:func:`update_linear_incremental` is the finite-strain solver's whole particle update
(``f = I + g``, return mapping, ``F_{n+1} = f F_n``, ``sigma = tau/J``, ``c/J``) in
one loop, without the temporaries of the separate numpy steps.
"""

from __future__ import annotations

import numpy as np

__all__ = ["incremental_buffers", "update_linear", "update_linear_incremental"]

_CDEF = """
int mpic_j2_linear(int64_t n, const double* f, const double* be_n, const double* ep_n,
                   const double* K, const double* G, const double* sy0, const double* H, double tol,
                   int want_tangent, int tdim, double* tau, double* be, double* ep,
                   double* dgamma, int8_t* yielded, double* c);
int mpic_j2_linear_ul(int64_t n, int d, const double* g, const double* Fn, const double* be_n,
                      const double* ep_n, const int32_t* phase, const double* K,
                      const double* G, const double* sy0, const double* H, double tol,
                      double* tau, double* be, double* ep, double* dgamma, int8_t* yielded,
                      double* c, double* Fn1, double* sigma, double* cd);
"""

_SOURCE = r"""
/* -O3 for this module (unrolled and vectorised tangent loops: 30 % fewer instructions
   than the JIT's -O2); no fast-math, so the same floating-point operations */
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC optimize("O3")
#endif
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
  if (a[0][2] == 0.0 && a[1][2] == 0.0)
  {
    /* block diagonal (plane strain): one rotation diagonalises the 2 x 2 block exactly
       (the sweeps below would only rotate by round-off after it) */
    const double apq = a[0][1];
    lam[0] = a[0][0];
    lam[1] = a[1][1];
    lam[2] = a[2][2];
    double c = 1.0, s = 0.0;
    if (fabs(apq) > 1e-300 && fabs(apq) > 1e-17 * scale)
    {
      const double theta = (a[1][1] - a[0][0]) / (2.0 * apq);
      const double t = (theta >= 0.0 ? 1.0 : -1.0) / (fabs(theta) + sqrt(theta * theta + 1.0));
      c = 1.0 / sqrt(t * t + 1.0);
      s = t * c;
      lam[0] = a[0][0] - t * apq;
      lam[1] = a[1][1] + t * apq;
    }
    const double q[9] = {c, s, 0.0, -s, c, 0.0, 0.0, 0.0, 1.0};
    memcpy(Q, q, sizeof q);
    return 0;
  }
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

/* one particle (see update_linear); returns 1 if the trial b_e is not positive definite.
   Inlined into j2_point for each constant t (2, 3): the tangent loops then have fixed
   trip counts, and the tangent sums into a local array (no aliasing with the outputs). */
static inline __attribute__((always_inline)) int
j2_point_t(const double* fp, const double* bn, double epn, double Kp, double Gp, double sy0p,
           double Hp, double tol, int want_tangent, const int t, double* tp, double* bp,
           double* epo, double* dgo, int8_t* yo, double* cout)
{
  const int t2 = t * t, t4 = t2 * t2;
  double cp[81];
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
    return 1;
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
  const double syn = sy0p + Hp * epn;
  const int y = (q - syn) > tol * syn;
  const double dg = y ? (q - syn) / (3.0 * Gp + Hp) : 0.0;
  const double beta = y ? 1.0 - 3.0 * Gp * dg / q : 1.0;
  *yo = (int8_t)y;
  *dgo = dg;
  *epo = epn + dg;
  double ta[3], ee[3];
  for (int a = 0; a < 3; ++a)
  {
    ta[a] = Kp * vol + beta * s[a];
    ee[a] = exp(2.0 * (vol / 3.0 + beta * ed[a]));
  }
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
    return 0;
  /* principal tangent d_ab and off-diagonal coefficients gb_ab = G beta Gamma_ab */
  double d[3][3], gb[3][3];
  double coef = 0.0, Nb[3] = {0.0, 0.0, 0.0};
  if (y)
  {
    const double ns = sqrt(ss);
    for (int a = 0; a < 3; ++a)
      Nb[a] = s[a] / ns;
    coef = 6.0 * Gp * Gp * (dg / q - 1.0 / (3.0 * Gp + Hp));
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
      /* ln la - ln lb, exactly: e = ln(lam) / 2 and the factors 2 are exact */
      const double r = 2.0 * (e[a] - e[b]);
      const double m = la > lb ? la : lb;
      double g;
      if (fabs(la - lb) <= 1e-6 * m)
        g = (1.0 - r * r / 24.0) / sqrt(la * lb);
      else
        g = r / (la - lb);
      gb[a][b] = Gp * beta * g;
    }
  /* T = sum_ab d_ab A_a x A_b + sum_{a!=b} gb_ab B_ab x (lam_b B_ab + lam_a B_ba),
     A_a = n_a x n_a, B_ab = n_a x n_b (t x t blocks over (ij), i, j < t), then the
     tau terms; only the components with every index below t are formed (t = 2:
     the in-plane block of plane strain, the same sums in the same order) */
  double A[3][9], B[3][3][9];
  for (int a = 0; a < 3; ++a)
    for (int b = 0; b < 3; ++b)
      for (int i = 0; i < t; ++i)
        for (int j = 0; j < t; ++j)
          B[a][b][t * i + j] = Q[3 * i + a] * Q[3 * j + b];
  for (int a = 0; a < 3; ++a)
    memcpy(A[a], B[a][a], 9 * sizeof(double));
  for (int m = 0; m < t4; ++m)
    cp[m] = 0.0;
  for (int a = 0; a < 3; ++a)
  {
    double w[9];
    for (int kl = 0; kl < t2; ++kl)
      w[kl] = d[a][0] * A[0][kl] + d[a][1] * A[1][kl] + d[a][2] * A[2][kl];
    for (int ij = 0; ij < t2; ++ij)
    {
      const double x = A[a][ij];
      for (int kl = 0; kl < t2; ++kl)
        cp[t2 * ij + kl] += x * w[kl];
    }
    for (int b = 0; b < 3; ++b)
    {
      if (a == b)
        continue;
      for (int kl = 0; kl < t2; ++kl)
        w[kl] = gb[a][b] * (lam[b] * B[a][b][kl] + lam[a] * B[b][a][kl]);
      for (int ij = 0; ij < t2; ++ij)
      {
        const double x = B[a][b][ij];
        for (int kl = 0; kl < t2; ++kl)
          cp[t2 * ij + kl] += x * w[kl];
      }
    }
  }
  for (int i = 0; i < t; ++i)
    for (int j = 0; j < t; ++j)
      for (int l = 0; l < t; ++l)
      {
        cp[t2 * (t * i + j) + t * i + l] -= tp[3 * j + l]; /* delta_ik tau_jl */
        cp[t2 * (t * i + j) + t * j + l] -= tp[3 * i + l]; /* tau_il delta_jk */
      }
  memcpy(cout, cp, t4 * sizeof(double));
  return 0;
}

static int j2_point(const double* fp, const double* bn, double epn, double Kp, double Gp,
                    double sy0p, double Hp, double tol, int want_tangent, int t, double* tp,
                    double* bp, double* epo, double* dgo, int8_t* yo, double* cp)
{
  if (t == 2)
    return j2_point_t(fp, bn, epn, Kp, Gp, sy0p, Hp, tol, want_tangent, 2, tp, bp, epo, dgo, yo,
                      cp);
  return j2_point_t(fp, bn, epn, Kp, Gp, sy0p, Hp, tol, want_tangent, 3, tp, bp, epo, dgo, yo,
                    cp);
}

int mpic_j2_linear(int64_t n, const double* f, const double* be_n, const double* ep_n,
                   const double* K, const double* G, const double* sy0, const double* H, double tol,
                   int want_tangent, int tdim, double* tau, double* be, double* ep,
                   double* dgamma, int8_t* yielded, double* c)
{
  int bad = 0;
  const int64_t t4 = (int64_t)tdim * tdim * tdim * tdim;
  for (int64_t p = 0; p < n; ++p)
    bad |= j2_point(f + 9 * p, be_n + 9 * p, ep_n[p], K[p], G[p], sy0[p], H[p], tol,
                    want_tangent, tdim, tau + 9 * p, be + 9 * p, ep + p, dgamma + p,
                    yielded + p, c + t4 * p);
  return bad;
}

/* The finite-strain solver's update in one pass: f = I + g (g: (n, d, d) gradients of
   the displacement increment on the configuration n), the return mapping with the
   constants of each particle's phase, the tangent's t = d block, F_{n+1} = f F_n,
   J = det F_{n+1}, sigma = tau / J and c / J.  Returns 1 if a trial b_e is not positive
   definite, 2 if J <= 0 or tau is not finite somewhere (outputs then incomplete). */
int mpic_j2_linear_ul(int64_t n, int d, const double* g, const double* Fn, const double* be_n,
                      const double* ep_n, const int32_t* phase, const double* K,
                      const double* G, const double* sy0, const double* H, double tol,
                      double* tau, double* be, double* ep, double* dgamma, int8_t* yielded,
                      double* c, double* Fn1, double* sigma, double* cd)
{
  const int64_t d2 = d * d, d4 = d2 * d2;
  for (int64_t p = 0; p < n; ++p)
  {
    double fp[9] = {1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0};
    for (int i = 0; i < d; ++i)
      for (int j = 0; j < d; ++j)
        fp[3 * i + j] += g[d2 * p + d * i + j];
    const int k = phase[p];
    double* tp = tau + 9 * p;
    double* cp = c + d4 * p;
    if (j2_point(fp, be_n + 9 * p, ep_n[p], K[k], G[k], sy0[k], H[k], tol, 1, d, tp,
                 be + 9 * p, ep + p, dgamma + p, yielded + p, cp))
      return 1;
    const double* b = Fn + 9 * p;
    double* F = Fn1 + 9 * p;
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j)
        F[3 * i + j] = fp[3 * i] * b[j] + fp[3 * i + 1] * b[3 + j] + fp[3 * i + 2] * b[6 + j];
    const double J = F[0] * (F[4] * F[8] - F[5] * F[7]) - F[1] * (F[3] * F[8] - F[5] * F[6])
                     + F[2] * (F[3] * F[7] - F[4] * F[6]);
    double sum = 0.0;
    for (int m = 0; m < 9; ++m)
      sum += tp[m];
    if (!(J > 0.0) || !isfinite(sum))
      return 2;
    for (int m = 0; m < 9; ++m)
      sigma[9 * p + m] = tp[m] / J;
    for (int64_t m = 0; m < d4; ++m)
      cd[d4 * p + m] = cp[m] / J;
  }
  return 0;
}
"""


def _module():
    from mpic_fenicsx.quadrature.jit import compile_module

    return compile_module(None, _SOURCE, _CDEF)  # cached per process after the first call


def update_linear(
    f, be_n, eps_p_n, K, G, sy0, H, tol: float, tangent: bool = True, tangent_dim: int = 3
):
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
        tangent_dim: t = 3, or 2: only the in-plane block ``c[:, :2, :2, :2, :2]`` of the
            tangent (all plane strain needs; a fifth of the work), to the bit.

    Returns:
        (tau (n, 3, 3), be (n, 3, 3), eps_p (n,), dgamma (n,), yielded (n,) bool,
        tangent (n, t, t, t, t) or None).

    Raises:
        FloatingPointError: a trial b_e that is not positive definite or not finite.
    """
    if tangent_dim not in (2, 3):
        raise ValueError(f"tangent_dim must be 2 or 3, got tangent_dim={tangent_dim!r}")
    mod = _module()
    ffi, lib = mod.ffi, mod.lib
    n = len(eps_p_n)
    t = int(tangent_dim)

    def c(a, shape):
        return np.ascontiguousarray(np.broadcast_to(np.asarray(a, dtype=np.float64), shape))

    f, be_n = c(f, (n, 3, 3)), c(be_n, (n, 3, 3))
    ep_n, K, G, sy0, H = (c(a, (n,)) for a in (eps_p_n, K, G, sy0, H))
    tau, be = np.empty((n, 3, 3)), np.empty((n, 3, 3))
    ep, dg = np.empty(n), np.empty(n)
    y = np.empty(n, dtype=np.int8)
    ct = np.empty((n, t, t, t, t)) if tangent else np.empty(1)

    def d(a):
        return ffi.from_buffer("double[]", a)  # a tenth of the cost of casting a.ctypes.data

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
        t,
        d(tau),
        d(be),
        d(ep),
        d(dg),
        ffi.from_buffer("int8_t[]", y),
        d(ct),
    )
    if bad:
        raise FloatingPointError(
            "trial elastic left Cauchy-Green tensor is not positive definite (det f <= 0)"
        )
    return tau, be, ep, dg, y.astype(bool), (ct if tangent else None)


def incremental_buffers(n: int, d: int) -> tuple:
    """Output arrays of :func:`update_linear_incremental` for n particles in d dimensions.

    Not collective.

    (tau, be, F_{n+1}, sigma (n, 3, 3), eps_p, dgamma (n,), yielded (n,) int8, tangent,
    c / J (n, d, d, d, d)).
    """
    t3 = [np.empty((n, 3, 3)) for _ in range(4)]
    t4 = [np.empty((n, d, d, d, d)) for _ in range(2)]
    return (*t3, np.empty(n), np.empty(n), np.empty(n, dtype=np.int8), *t4)


def update_linear_incremental(
    g, F_n, be_n, eps_p_n, phase, K, G, sy0, H, tol: float, out: tuple | None = None
):
    """The finite-strain solver's particle update in one compiled pass (not collective).

    ``f = I + g``, the return mapping of :func:`update_linear` with the constants of
    each particle's phase and the tangent's in-plane (d = 2) or full (d = 3) block, then
    ``F_{n+1} = f F_n``, ``J = det F_{n+1}``, ``sigma = tau / J`` and ``c / J``: the
    same numbers as :func:`update_linear` followed by those products, to the bit.

    Args:
        g: Gradients of the displacement increment on the configuration n (n, d, d).
        F_n: Deformation gradients at the step start (n, 3, 3).
        be_n: Elastic left Cauchy-Green tensors at the step start (n, 3, 3).
        eps_p_n: Effective plastic strains at the step start (n,).
        phase: Phase index per particle (n,) int32, each in range of the tables.
        K: Bulk modulus [Pa] per phase.
        G: Shear modulus [Pa] per phase.
        sy0: Initial yield stress [Pa] per phase.
        H: Linear hardening modulus [Pa] per phase.
        tol: Relative yield tolerance (as ``J2Material.tol``).
        out: Arrays to write into, as :func:`incremental_buffers` makes them (a solver
            that keeps only its latest iterate reuses them: fresh pages for the 1.4 MB
            of outputs of 1728 plane-strain particles cost as much as the update);
            None: new arrays.

    Returns:
        ((tau, be, eps_p, dgamma, yielded, tangent (n, d, d, d, d)), F_{n+1} (n, 3, 3),
        sigma (n, 3, 3), c / J (n, d, d, d, d)), or None where a particle has
        ``J <= 0`` or a non-finite stress.

    Raises:
        FloatingPointError: a trial b_e that is not positive definite or not finite.
    """
    mod = _module()
    ffi, lib = mod.ffi, mod.lib
    g = np.ascontiguousarray(g, dtype=np.float64)
    n, d = g.shape[0], g.shape[1]

    def c(a, shape, dtype=np.float64):
        a = np.ascontiguousarray(a, dtype=dtype)
        if a.shape != shape:
            raise ValueError(f"expected an array of shape {shape}, got {a.shape}")
        return a

    F_n, be_n = c(F_n, (n, 3, 3)), c(be_n, (n, 3, 3))
    ep_n, phase = c(eps_p_n, (n,)), c(phase, (n,), np.int32)
    K, G, sy0, H = (np.ascontiguousarray(a, dtype=np.float64) for a in (K, G, sy0, H))
    if out is None:
        out = incremental_buffers(n, d)
    else:
        shapes = ((3, 3),) * 4 + ((),) * 3 + ((d, d, d, d),) * 2
        for k, (a, sh) in enumerate(zip(out, shapes, strict=True)):
            if (
                not isinstance(a, np.ndarray)
                or a.shape != (n, *sh)
                or a.dtype != (np.int8 if k == 6 else np.float64)
                or not (a.flags.c_contiguous and a.flags.writeable)
            ):
                raise ValueError(
                    f"out must be the arrays of incremental_buffers(n, d) for n = {n}, d = {d}"
                )
    tau, be, Fn1, sigma, ep, dg, y, ct, cd = out

    def p(a):
        return ffi.from_buffer("double[]", a)

    code = lib.mpic_j2_linear_ul(
        n,
        d,
        p(g),
        p(F_n),
        p(be_n),
        p(ep_n),
        ffi.from_buffer("int32_t[]", phase),
        p(K),
        p(G),
        p(sy0),
        p(H),
        float(tol),
        p(tau),
        p(be),
        p(ep),
        p(dg),
        ffi.from_buffer("int8_t[]", y),
        p(ct),
        p(Fn1),
        p(sigma),
        p(cd),
    )
    if code == 1:
        raise FloatingPointError(
            "trial elastic left Cauchy-Green tensor is not positive definite (det f <= 0)"
        )
    if code:
        return None
    return (tau, be, ep, dg, y.view(bool), ct), Fn1, sigma, cd
