"""Compiled kernels of the weight schemes: moment fitting and discrete Voronoi, per cell.

The per-cell problems of :mod:`mpic_fenicsx.quadrature.weights` are small (a few
moments, tens of particles) and many (one per cell). Solved one cell at a time in
Python, the call overhead dominates; solved in lock-step with numpy, the batch pays for
its slowest cell. These C loops run every cell to completion, with the same algorithms:

* :func:`moment_fit` - ``min ||w - w0||`` subject to ``V w = b``, ``w >= 0`` per cell:
  first the active-set iterations of ``weights._active_set_batched`` (equality
  constrained minimiser on a free set, accepted when it satisfies the KKT conditions);
  for cells they do not settle, the exact least-distance programme of
  ``weights._ldp_cell`` (equality eliminated by a pivoted Householder QR of ``V^T``,
  Lawson & Hanson's reduction of the LDP to NNLS, and the same polish on the support).
  The minimiser is unique, so the weights are those of the Python algorithms to
  round-off; a cell is reported infeasible when no non-negative solution exists.
* :func:`voronoi_affine` - discrete Voronoi volumes on affine cells: each reference
  sample goes to the particle of its cell nearest in physical distance (first on ties,
  as ``np.argmin``), with the physical distance written as in the numpy code.

The module is compiled once with the project's cffi JIT (:mod:`mpic_fenicsx.quadrature.jit`)
and cached on disk. Local: no communication.

Nothing here communicates: every kernel works on the local cells it is given.
"""

from __future__ import annotations

import numpy as np

__all__ = ["MAX_MOMENTS", "MAX_PARTICLES", "moment_fit", "voronoi_affine"]

#: Largest particle count per cell and moment count the kernels take (fixed-size work
#: arrays); larger cells go to the NumPy/SciPy versions of the same algorithms.
MAX_PARTICLES = 512
MAX_MOMENTS = 128

_CDEF = """
int mpic_moment_fit(int ncells, int m, const int* counts, const double* QT, const int64_t* start,
                    const double* b,
                    const double* scale, double tol, int maxit, double* out, int* status);
void mpic_voronoi_affine(int ncells, const int* counts, int S, int gdim, int tdim, const double* x0,
                         const double* J, const double* Xs, const double* ws, const double* detJ,
                         const double* vol, const double* x, const int64_t* start, double* out);
"""

_SOURCE = r"""
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC optimize("O3")
#endif
#include <math.h>
#include <string.h>
#include <stdlib.h>
#include <stdint.h>

#define MPIC_MAXC 512
#define MPIC_MAXM 128
#define MPIC_INLINE static inline __attribute__((always_inline))

/* ---------------------------------------------------------------- small dense LA */

/* Cholesky solve of the SPD system A x = r (n x n, row-major, A overwritten).
   Returns 0 on success, -1 if A is not numerically positive definite. */
MPIC_INLINE int chol_solve(int n, double* A, double* r)
{
  for (int j = 0; j < n; ++j) {
    double d = A[j * n + j];
    for (int k = 0; k < j; ++k) d -= A[j * n + k] * A[j * n + k];
    if (!(d > 0.0)) return -1;
    d = sqrt(d);
    A[j * n + j] = d;
    for (int i = j + 1; i < n; ++i) {
      double s = A[i * n + j];
      for (int k = 0; k < j; ++k) s -= A[i * n + k] * A[j * n + k];
      A[i * n + j] = s / d;
    }
  }
  for (int i = 0; i < n; ++i) {
    double s = r[i];
    for (int k = 0; k < i; ++k) s -= A[i * n + k] * r[k];
    r[i] = s / A[i * n + i];
  }
  for (int i = n - 1; i >= 0; --i) {
    double s = r[i];
    for (int k = i + 1; k < n; ++k) s -= A[k * n + i] * r[k];
    r[i] = s / A[i * n + i];
  }
  return 0;
}

/* Householder QR with column pivoting of A (rows x cols, column-major, lda = rows),
   overwritten by R (upper part) and the reflectors v (below the diagonal, v_k = 1
   implied): H_k = I - tau_k v v^T. tau[min(rows, cols)], piv[cols].
   Returns the numerical rank (|R_kk| > rtol |R_00|). */
static int qrp(int rows, int cols, double* A, double* tau, int* piv, double rtol)
{
  int kmax = rows < cols ? rows : cols;
  for (int j = 0; j < cols; ++j) piv[j] = j;
  for (int k = 0; k < kmax; ++k) tau[k] = 0.0;
  double r00 = 0.0;
  int rank = 0;
  for (int k = 0; k < kmax; ++k) {
    /* pivot: the remaining column of largest norm (below row k) */
    int best = k;
    double bn = -1.0;
    for (int j = k; j < cols; ++j) {
      double s = 0.0;
      for (int i = k; i < rows; ++i) s += A[j * rows + i] * A[j * rows + i];
      if (s > bn) { bn = s; best = j; }
    }
    if (best != k) {
      for (int i = 0; i < rows; ++i) {
        double t = A[k * rows + i]; A[k * rows + i] = A[best * rows + i]; A[best * rows + i] = t;
      }
      int t = piv[k]; piv[k] = piv[best]; piv[best] = t;
    }
    double* a = A + k * rows;
    double nrm = sqrt(bn > 0.0 ? bn : 0.0);
    if (k == 0) r00 = nrm;
    if (nrm == 0.0 || nrm <= rtol * r00) break;
    double alpha = a[k] > 0 ? -nrm : nrm;
    double v0 = a[k] - alpha;
    for (int i = k + 1; i < rows; ++i) a[i] /= v0;
    tau[k] = -v0 / alpha;
    a[k] = alpha;
    for (int j = k + 1; j < cols; ++j) {
      double* b = A + j * rows;
      double s = b[k];
      for (int i = k + 1; i < rows; ++i) s += a[i] * b[i];
      s *= tau[k];
      b[k] -= s;
      for (int i = k + 1; i < rows; ++i) b[i] -= s * a[i];
    }
    rank = k + 1;
  }
  return rank;
}

/* B <- Q B with Q = H_0 H_1 ... H_{r-1} (from qrp); B rows x ncol, column-major. */
static void apply_q(int rows, int r, const double* A, const double* tau, int ncol, double* B)
{
  for (int k = r - 1; k >= 0; --k) {
    if (tau[k] == 0.0) continue;
    const double* a = A + k * rows;
    for (int j = 0; j < ncol; ++j) {
      double* x = B + j * rows;
      double s = x[k];
      for (int i = k + 1; i < rows; ++i) s += a[i] * x[i];
      s *= tau[k];
      x[k] -= s;
      for (int i = k + 1; i < rows; ++i) x[i] -= s * a[i];
    }
  }
}

/* x <- Q^T x (length rows). */
static void apply_qt(int rows, int r, const double* A, const double* tau, double* x)
{
  for (int k = 0; k < r; ++k) {
    if (tau[k] == 0.0) continue;
    const double* a = A + k * rows;
    double s = x[k];
    for (int i = k + 1; i < rows; ++i) s += a[i] * x[i];
    s *= tau[k];
    x[k] -= s;
    for (int i = k + 1; i < rows; ++i) x[i] -= s * a[i];
  }
}

/* Minimum-norm solution d (length n) of M d = rhs for M (m x n, row-major, any rank):
   with M^T P = Q R (pivoted QR, rank r), d = Q [y; 0] and R11^T y = (P^T rhs)[:r]; for
   a consistent system this is the SVD solution. Returns r. Work: n*m + 2*(n + m). */
static int min_norm_solve(int m, int n, const double* M, const double* rhs, double* d, double* work)
{
  double* A = work;          /* M^T: n x m column-major == M row-major */
  double* tau = A + n * m;
  double* y = tau + (n > m ? n : m);
  int piv[MPIC_MAXM];
  memcpy(A, M, sizeof(double) * n * m);
  int r = qrp(n, m, A, tau, piv, 1e-12);
  for (int i = 0; i < r; ++i) {
    double s = rhs[piv[i]];
    for (int k = 0; k < i; ++k) s -= A[i * n + k] * y[k];
    y[i] = s / A[i * n + i];
  }
  for (int i = 0; i < n; ++i) d[i] = i < r ? y[i] : 0.0;
  apply_q(n, r, A, tau, 1, d);
  return r;
}

/* Least-squares solution x (cols) of min ||A x - f|| for A (rows x cols, column-major,
   copied) of full column rank. Returns 0, or -1 if rank deficient.
   Work: rows*cols + max(rows, cols) + rows. */
static int lsq_solve(int rows, int cols, const double* Ain, const double* f, double* x,
                     double* work)
{
  double* A = work;
  double* tau = A + rows * cols;
  double* q = tau + (rows > cols ? rows : cols);
  int piv[MPIC_MAXC];
  if (cols > rows) return -1;
  memcpy(A, Ain, sizeof(double) * rows * cols);
  int r = qrp(rows, cols, A, tau, piv, 1e-14);
  if (r < cols) return -1;
  memcpy(q, f, sizeof(double) * rows);
  apply_qt(rows, r, A, tau, q);
  for (int i = cols - 1; i >= 0; --i) {
    double s = q[i];
    for (int k = i + 1; k < cols; ++k) s -= A[k * rows + i] * q[k];
    q[i] = s / A[i * rows + i];
  }
  for (int j = 0; j < cols; ++j) x[piv[j]] = q[j];
  return 0;
}

/* Lawson & Hanson's NNLS: min ||E u - f||, u >= 0; E rows x cols, column-major.
   Returns 0 on success, -1 at the iteration limit. Work: 3*rows*cols + 4*(rows+cols).
   *optimal is set to 0 where it stops early on dependent passive columns (the last
   iterate is kept: not proven optimal), else 1. */
static int nnls(int rows, int cols, const double* E, const double* f, double* u, double* work,
                int* optimal)
{
  *optimal = 1;
  int P[MPIC_MAXC], idx[MPIC_MAXC];
  double* r = work;              /* rows */
  double* g = r + rows;          /* cols */
  double* z = g + cols;          /* cols */
  double* EP = z + cols;         /* rows * cols */
  double* zP = EP + rows * cols; /* cols */
  double* lw = zP + cols;        /* lsq work */
  double enorm = 0.0;
  for (int j = 0; j < cols; ++j) {
    double s = 0.0;
    for (int i = 0; i < rows; ++i) s += fabs(E[j * rows + i]);
    if (s > enorm) enorm = s;
  }
  double tol = 10.0 * 2.220446049250313e-16 * enorm * (rows > cols ? rows : cols);
  for (int j = 0; j < cols; ++j) { u[j] = 0.0; P[j] = 0; }
  int maxiter = 3 * cols + 10;
  for (int iter = 0; iter < maxiter; ++iter) {
    for (int i = 0; i < rows; ++i) {
      double s = f[i];
      for (int j = 0; j < cols; ++j) s -= E[j * rows + i] * u[j];
      r[i] = s;
    }
    int t = -1;
    double gmax = tol;
    for (int j = 0; j < cols; ++j) {
      double s = 0.0;
      for (int i = 0; i < rows; ++i) s += E[j * rows + i] * r[i];
      g[j] = s;
      if (!P[j] && s > gmax) { gmax = s; t = j; }
    }
    if (t < 0) return 0;
    P[t] = 1;
    for (int inner = 0; inner < 3 * cols + 10; ++inner) {
      int np = 0;
      for (int j = 0; j < cols; ++j)
        if (P[j]) { memcpy(EP + np * rows, E + j * rows, sizeof(double) * rows); idx[np++] = j; }
      if (lsq_solve(rows, np, EP, f, zP, lw) != 0) {
        P[t] = 0; /* dependent passive columns: keep the last iterate */
        *optimal = 0;
        return 0;
      }
      for (int j = 0; j < cols; ++j) z[j] = 0.0;
      int allpos = 1;
      for (int k = 0; k < np; ++k) { z[idx[k]] = zP[k]; if (zP[k] <= 0.0) allpos = 0; }
      if (allpos) { memcpy(u, z, sizeof(double) * cols); break; }
      double alpha = 2.0;
      int jmin = -1;
      for (int k = 0; k < np; ++k) {
        int j = idx[k];
        if (z[j] <= 0.0) {
          double den = u[j] - z[j];
          double a = den > 0.0 ? u[j] / den : 0.0;
          if (a < alpha) { alpha = a; jmin = j; }
        }
      }
      for (int j = 0; j < cols; ++j) u[j] += alpha * (z[j] - u[j]);
      if (jmin >= 0) u[jmin] = 0.0;
      for (int k = 0; k < np; ++k) {
        int j = idx[k];
        if (u[j] <= 0.0) { P[j] = 0; u[j] = 0.0; }
      }
    }
  }
  return -1;
}

MPIC_INLINE double norm2(int n, const double* x)
{
  double s = 0.0;
  for (int i = 0; i < n; ++i) s += x[i] * x[i];
  return sqrt(s);
}

/* out = V w - b (V: m x c row-major) */
MPIC_INLINE void residual(int m, int c, const double* V, const double* w, const double* b,
                          double* out)
{
  for (int j = 0; j < m; ++j) {
    double s = 0.0;
    for (int p = 0; p < c; ++p) s += V[j * c + p] * w[p];
    out[j] = s - b[j];
  }
}

/* weights._ok: w >= 0 and ||V w - b|| <= tol ||b|| */
MPIC_INLINE int accept(int m, int c, const double* V, const double* w, const double* b, double tol,
                       double* tmp)
{
  for (int p = 0; p < c; ++p) if (!(w[p] >= 0.0)) return 0;
  residual(m, c, V, w, b, tmp);
  return norm2(m, tmp) <= tol * norm2(m, b);
}

/* accept() for basis values q stored particle-major (c x m): every particle is read once,
   and the m sums, each over the particles in their order, are independent. */
MPIC_INLINE int accept_q(int m, int c, const double* q, const double* w, const double* b,
                         double tol, double* tmp)
{
  for (int p = 0; p < c; ++p) if (!(w[p] >= 0.0)) return 0;
  for (int j = 0; j < m; ++j) tmp[j] = 0.0;
  for (int p = 0; p < c; ++p) {
    const double* v = q + (size_t)p * m;
    for (int j = 0; j < m; ++j) tmp[j] += v[j] * w[p];
  }
  for (int j = 0; j < m; ++j) tmp[j] -= b[j];
  return norm2(m, tmp) <= tol * norm2(m, b);
}

/* The active-set iterations of weights._active_set_batched, for one cell, on its basis
   values q stored particle-major (c x m, as the swarm holds them). The Gram matrix is
   accumulated particle by particle: its m(m+1)/2 sums are independent (no chain of
   dependent additions), each is still summed in the order of the particles, and the
   particles outside the free set F are skipped (their terms were exact zeros). */
MPIC_INLINE int active_set_m(int m, int c, const double* q, const double* b, double w0,
                             double tol, int maxit, double* w, double* work)
{
  int F[MPIC_MAXC], negw[MPIC_MAXC], negmu[MPIC_MAXC];
  double* A = work;          /* m*m */
  double* lam = A + m * m;   /* m */
  double* tmp = lam + m;     /* m */
  double* vs = tmp + m;      /* m: sums of the basis over F */
  double eps = 1e-13 / c;
  int nf = c;
  for (int p = 0; p < c; ++p) F[p] = 1;
  for (int it = 0; it < maxit; ++it) {
    for (int i = 0; i < m; ++i) {
      vs[i] = 0.0;
      for (int j = 0; j <= i; ++j) A[i * m + j] = 0.0;
    }
    for (int p = 0; p < c; ++p) {
      if (!F[p]) continue;
      const double* v = q + (size_t)p * m;
      for (int i = 0; i < m; ++i) {
        const double vi = v[i];
        for (int j = 0; j <= i; ++j) A[i * m + j] += vi * v[j];
        vs[i] += vi;
      }
    }
    for (int i = 0; i < m; ++i) {
      for (int j = 0; j < i; ++j) A[j * m + i] = A[i * m + j];
      lam[i] = b[i] - vs[i] * w0;
    }
    if (chol_solve(m, A, lam) != 0) return 0;
    int finite = 1, anyw = 0, anymu = 0;
    for (int p = 0; p < c; ++p) {
      const double* v = q + (size_t)p * m;
      double s = 0.0;
      for (int i = 0; i < m; ++i) s += v[i] * lam[i];
      if (!isfinite(s)) finite = 0;
      w[p] = F[p] ? w0 + s : 0.0;
      negw[p] = F[p] && w[p] < 0.0;
      negmu[p] = !F[p] && (-(w0 + s) < -eps);
      anyw |= negw[p];
      anymu |= negmu[p];
    }
    if (!finite) return 0;
    if (!anyw && !anymu && accept_q(m, c, q, w, b, tol, tmp)) return 1;
    nf = 0;
    for (int p = 0; p < c; ++p) {
      F[p] = anyw ? (F[p] && !negw[p]) : (F[p] || negmu[p]);
      nf += F[p];
    }
    if (nf < m) return 0;
  }
  return 0;
}

/* active_set_m with the number of moments a compile-time constant for the common
   sizes (dim P_k in 1-3D for k <= 3), so that its small loops are unrolled; the
   operations and their order are the same. */
static int active_set(int m, int c, const double* q, const double* b, double w0, double tol,
                      int maxit, double* w, double* work)
{
  switch (m) {
    case 3: return active_set_m(3, c, q, b, w0, tol, maxit, w, work);
    case 4: return active_set_m(4, c, q, b, w0, tol, maxit, w, work);
    case 6: return active_set_m(6, c, q, b, w0, tol, maxit, w, work);
    case 10: return active_set_m(10, c, q, b, w0, tol, maxit, w, work);
    default: return active_set_m(m, c, q, b, w0, tol, maxit, w, work);
  }
}

/* The exact least-distance solve of weights._ldp_cell, for one cell. */
static int ldp(int m, int c, const double* V, const double* b, double w0, double tol, double* w,
               double* work)
{
  double* A = work;               /* c*m (V^T column-major = V row-major) */
  double* tau = A + c * m;        /* c */
  double* y = tau + c;            /* c */
  double* Q = y + c;              /* c*c */
  double* wp = Q + c * c;         /* c */
  double* rhs = wp + c;           /* m */
  double* E = rhs + m;            /* (c+1)*c */
  double* f = E + (c + 1) * c;    /* c+1 */
  double* u = f + c + 1;          /* c */
  double* tmp = u + c;            /* m + c */
  double* rr = tmp + m + c;       /* c + 1 */
  double* rest = rr + c + 1;      /* nnls / polish work */
  int piv[MPIC_MAXM];
  memcpy(A, V, sizeof(double) * c * m);
  int r = qrp(c, m, A, tau, piv, 1e-12);
  if (r == 0) return 0;
  /* wp = w0 + dp, dp the minimum-norm solution of V dp = b - V w0 */
  for (int j = 0; j < m; ++j) {
    double s = 0.0;
    for (int p = 0; p < c; ++p) s += V[j * c + p] * w0;
    rhs[j] = b[j] - s;
  }
  for (int i = 0; i < r; ++i) {
    double s = rhs[piv[i]];
    for (int k = 0; k < i; ++k) s -= A[i * c + k] * y[k];
    y[i] = s / A[i * c + i];
  }
  for (int i = 0; i < c; ++i) wp[i] = i < r ? y[i] : 0.0;
  apply_q(c, r, A, tau, 1, wp);
  for (int i = 0; i < c; ++i) wp[i] += w0;
  residual(m, c, V, wp, b, tmp);
  if (norm2(m, tmp) > tol * norm2(m, b)) return 0; /* V w = b has no solution at all */
  if (r < c) {
    /* N = Q[:, r:] (c x (c - r)); min ||z|| s.t. N z >= -wp by NNLS on
       E = [N^T; -wp^T] ((c-r+1) x c), f = e_last (Lawson & Hanson, ch. 23) */
    int nn = c - r, rows = nn + 1;
    for (int j = 0; j < c * c; ++j) Q[j] = 0.0;
    for (int j = 0; j < c; ++j) Q[j * c + j] = 1.0;
    apply_q(c, r, A, tau, c, Q);          /* column-major: column j is Q e_j */
    for (int p = 0; p < c; ++p) {         /* E column-major, column p */
      for (int k = 0; k < nn; ++k) E[p * rows + k] = Q[(r + k) * c + p];
      E[p * rows + nn] = -wp[p];
    }
    for (int k = 0; k < rows; ++k) f[k] = 0.0;
    f[nn] = 1.0;
    int optimal;
    if (nnls(rows, c, E, f, u, rest, &optimal) != 0) return 0;
    for (int k = 0; k < rows; ++k) {
      double s = -f[k];
      for (int p = 0; p < c; ++p) s += E[p * rows + k] * u[p];
      rr[k] = s;
    }
    if (fabs(rr[nn]) < 1e-14) return 0;  /* the constraints N z >= -wp are incompatible */
    for (int p = 0; p < c; ++p) {
      double s = wp[p];
      for (int k = 0; k < nn; ++k) s += Q[(r + k) * c + p] * (-rr[k] / rr[nn]);
      w[p] = s;
    }
  } else {
    memcpy(w, wp, sizeof(double) * c);
  }
  for (int p = 0; p < c; ++p) if (w[p] < 0.0) w[p] = 0.0;
  /* polish on the support: w_sup += lstsq(V[:, sup], b - V w), kept if non-negative */
  int ns = 0, sup[MPIC_MAXC];
  for (int p = 0; p < c; ++p) if (w[p] > 0.0) sup[ns++] = p;
  if (ns > 0) {
    double* Vs = rest;              /* m x ns */
    double* d = Vs + m * ns;        /* c + m */
    double* lw = d + c + m;
    residual(m, c, V, w, b, tmp);
    for (int j = 0; j < m; ++j) tmp[j] = -tmp[j];
    int okd;
    if (ns >= m) {
      for (int j = 0; j < m; ++j)
        for (int k = 0; k < ns; ++k) Vs[j * ns + k] = V[j * c + sup[k]];
      min_norm_solve(m, ns, Vs, tmp, d, lw);
      okd = 1;
    } else {
      for (int k = 0; k < ns; ++k)     /* column-major m x ns */
        for (int j = 0; j < m; ++j) Vs[k * m + j] = V[j * c + sup[k]];
      okd = lsq_solve(m, ns, Vs, tmp, d, lw) == 0;
    }
    if (okd) {
      int nonneg = 1;
      for (int k = 0; k < ns; ++k) if (w[sup[k]] + d[k] < 0.0) nonneg = 0;
      if (nonneg) for (int k = 0; k < ns; ++k) w[sup[k]] += d[k];
    }
  }
  return accept(m, c, V, w, b, tol, tmp);
}

/* Whether no w >= 0 can meet the moments of a cell to tol: the non-negative least-squares
   fit min ||V w - b||, w >= 0 (m rows: cheap; q particle-major is V column-major) gives
   the smallest residual of any non-negative w. The exact least-distance solve costs
   O(c^4) before it finds the same, so a cell with no solution is refused here. Returns
   1 only when that residual exceeds tol ||b|| by a margin (0 where NNLS stops early or
   is not proven optimal).
   Used from 2m particles on: below, the exact solve is as cheap. */
static int nnls_misses(int m, int c, const double* q, const double* b, double tol, double* u,
                       double* work)
{
  double r[MPIC_MAXM];
  int optimal;
  if (nnls(m, c, q, b, u, work, &optimal) != 0 || !optimal) return 0;
  for (int j = 0; j < m; ++j) r[j] = -b[j];
  for (int p = 0; p < c; ++p) {
    const double* v = q + (size_t)p * m;
    for (int j = 0; j < m; ++j) r[j] += v[j] * u[p];
  }
  return norm2(m, r) > 4.0 * tol * norm2(m, b);
}

int mpic_moment_fit(int ncells, int m, const int* counts, const double* QT, const int64_t* start,
                    const double* b,
                    const double* scale, double tol, int maxit, double* out, int* status)
{
  int cmax = 1;
  for (int i = 0; i < ncells; ++i) if (counts[i] > cmax) cmax = counts[i];
  if (cmax > MPIC_MAXC || m > MPIC_MAXM) return -1;
  size_t nwork = (size_t)(8 * (cmax + m + 2) * (cmax + m + 2) + 64);
  double* work = (double*)malloc(sizeof(double) * (nwork + (size_t)(m * cmax + m + cmax)));
  if (!work) return -2;
  double* V = work + nwork;   /* m x c, row-major */
  double* bi = V + m * cmax;  /* m */
  double* wi = bi + m;        /* c */
  for (int i = 0; i < ncells; ++i) {
    const int c = counts[i];
    const double w0 = 1.0 / c;
    const double* q = QT + (size_t)start[i] * m;
    /* every cell scaled to unit volume: weights O(1/c), the same tolerances everywhere */
    for (int j = 0; j < m; ++j) bi[j] = b[(size_t)i * m + j] / scale[i];
    int st = 0;
    if (c >= m) {
      if (active_set(m, c, q, bi, w0, tol, maxit, wi, work)) st = 1;
      else if (c < 2 * m || !nnls_misses(m, c, q, bi, tol, wi, work)) {
        /* the exact solve works on the moment-major transpose */
        for (int p = 0; p < c; ++p)
          for (int j = 0; j < m; ++j) V[j * c + p] = q[p * m + j];
        if (ldp(m, c, V, bi, w0, tol, wi, work)) st = 2;
      }
    }
    status[i] = st;
    if (st) for (int p = 0; p < c; ++p) out[start[i] + p] = wi[p] * scale[i];
  }
  free(work);
  return 0;
}

/* Nearest particle of every sample of one cell: for each particle in turn, a loop over
   all samples keeps the running minimum of |x_p|^2 - 2 x_s . x_p (strict <: the first
   particle on ties, as np.argmin). The sample loop has no branches and vectorises. */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__)
__attribute__((target_clones("avx2", "default")))
#endif
static void nearest(int S, int c, const double* restrict xs0, const double* restrict xs1,
                    const double* restrict xs2, const double* restrict xpT0,
                    const double* restrict xpT1,
                    const double* restrict xpT2, const double* restrict pp, double* restrict bd,
                    int* restrict best)
{
  for (int s = 0; s < S; ++s) {
    bd[s] = pp[0] - 2.0 * (xs0[s] * xpT0[0] + xs1[s] * xpT1[0] + xs2[s] * xpT2[0]);
    best[s] = 0;
  }
  for (int p = 1; p < c; ++p) {
    const double a0 = xpT0[p], a1 = xpT1[p], a2 = xpT2[p], q = pp[p];
    for (int s = 0; s < S; ++s) {
      double v = q - 2.0 * (xs0[s] * a0 + xs1[s] * a1 + xs2[s] * a2);
      int lt = v < bd[s];
      bd[s] = lt ? v : bd[s];
      best[s] = lt ? p : best[s];
    }
  }
}

void mpic_voronoi_affine(int ncells, const int* counts, int S, int gdim, int tdim, const double* x0,
                         const double* J, const double* Xs, const double* ws, const double* detJ,
                         const double* vol, const double* x, const int64_t* start, double* out)
{
  double xpT[3][MPIC_MAXC], pp[MPIC_MAXC], acc[MPIC_MAXC];
  double* buf = (double*)malloc(sizeof(double) * 8 * (size_t)S + sizeof(int) * (size_t)S + 64);
  if (!buf) return;
  double* xs0 = buf;
  double* xs1 = xs0 + S;
  double* xs2 = xs1 + S;
  double* bd = xs2 + S;
  double* XT = bd + S;       /* reference samples, one row per direction (3 x S) */
  double* dv = XT + 3 * S;   /* sample volumes of the cell */
  int* best = (int*)(dv + S);
  for (int k = 0; k < 3; ++k)
    for (int s = 0; s < S; ++s) XT[k * S + s] = k < tdim ? Xs[s * tdim + k] : 0.0;
  for (int i = 0; i < ncells; ++i) {
    const int c = counts[i];
    const double* x0i = x0 + (size_t)i * gdim;
    const double* Ji = J + (size_t)i * gdim * tdim;
    const double* xpi = x + (size_t)start[i] * gdim;
    double tot = 0.0;
    for (int s = 0; s < S; ++s) tot += ws[s] * detJ[i];
    double sc = vol[i] / tot;
    for (int d = 0; d < 3; ++d)
      for (int p = 0; p < c; ++p) xpT[d][p] = d < gdim ? xpi[p * gdim + d] : 0.0;
    for (int p = 0; p < c; ++p) {
      double s = 0.0;
      for (int d = 0; d < gdim; ++d) s += xpi[p * gdim + d] * xpi[p * gdim + d];
      pp[p] = s;
      acc[p] = 0.0;
    }
    double* xsd[3] = {xs0, xs1, xs2};
    for (int d = 0; d < 3; ++d) {
      double* o = xsd[d];
      if (d >= gdim) { for (int s = 0; s < S; ++s) o[s] = 0.0; continue; }
      double j0 = Ji[d * tdim], j1 = tdim > 1 ? Ji[d * tdim + 1] : 0.0,
          j2 = tdim > 2 ? Ji[d * tdim + 2] : 0.0;
      double o0 = x0i[d];
      const double* X0 = XT; const double* X1 = XT + S; const double* X2 = XT + 2 * S;
      if (tdim == 3)
        for (int s = 0; s < S; ++s) o[s] = o0 + ((j0 * X0[s] + j1 * X1[s]) + j2 * X2[s]);
      else if (tdim == 2)
        for (int s = 0; s < S; ++s) o[s] = o0 + (j0 * X0[s] + j1 * X1[s]);
      else
        for (int s = 0; s < S; ++s) o[s] = o0 + j0 * X0[s];
    }
    nearest(S, c, xs0, xs1, xs2, xpT[0], xpT[1], xpT[2], pp, bd, best);
    for (int s = 0; s < S; ++s) dv[s] = ws[s] * detJ[i] * sc;
    for (int s = 0; s < S; ++s) acc[best[s]] += dv[s];
    for (int p = 0; p < c; ++p) out[start[i] + p] += acc[p];
  }
  free(buf);
}
"""


def _lib():
    from mpic_fenicsx.quadrature.jit import compile_module

    return compile_module(None, _SOURCE, _CDEF)  # cached per process after the first call


def _ptr(ffi, a: np.ndarray, ctype: str = "double*"):
    return ffi.cast(ctype, ffi.from_buffer(a))


def moment_fit(
    QT: np.ndarray,
    start: np.ndarray,
    c,
    b: np.ndarray,
    scale: np.ndarray,
    tol: float,
    maxit: int,
    out: np.ndarray,
) -> np.ndarray:
    """Non-negative moment weights of the cells whose ``c`` particles start at ``start``.

    Each cell is scaled to unit volume (``b / scale``, ``w0 = 1/c``), solved, and its
    weights times ``scale`` are written into ``out`` (cells without a solution are
    left untouched).

    Args:
        QT: Basis values at every local particle, shape (num_local, m).
        start: First particle of each cell, shape (ncells,).
        c: Particles per cell: one int for all cells, or one per cell.
        b: Moments of each cell, shape (ncells, m).
        scale: Volume of each cell, shape (ncells,).
        tol: Relative moment residual accepted.
        maxit: Active-set iterations before the exact least-distance solve.
        out: Weights of every local particle, written in place (float64, contiguous).

    Returns:
        Status of each cell (ncells,): 1 active set, 2 least-distance solve, 0 no
        non-negative solution.
    """
    QT = np.ascontiguousarray(QT, dtype=np.float64)
    start = np.ascontiguousarray(start, dtype=np.int64)
    b = np.ascontiguousarray(b, dtype=np.float64)
    scale = np.ascontiguousarray(scale, dtype=np.float64)
    nc, m = b.shape
    status = np.zeros(nc, dtype=np.intc)
    if nc == 0:
        return status
    counts = np.ascontiguousarray(np.broadcast_to(np.asarray(c, dtype=np.intc), (nc,)))
    if not (out.flags.c_contiguous and out.dtype == np.float64):
        raise TypeError("out must be a contiguous float64 array")
    mod = _lib()
    ffi = mod.ffi
    rc = mod.lib.mpic_moment_fit(
        nc,
        m,
        _ptr(ffi, counts, "int*"),
        _ptr(ffi, QT),
        _ptr(ffi, start, "int64_t*"),
        _ptr(ffi, b),
        _ptr(ffi, scale),
        float(tol),
        int(maxit),
        _ptr(ffi, out),
        _ptr(ffi, status, "int*"),
    )
    if rc != 0:
        raise ValueError(
            f"moment fitting kernel: {int(counts.max())} particles and {m} moments per cell exceed "
            "its limits (512, 128)"
        )
    return status


def voronoi_affine(
    x0: np.ndarray,
    J: np.ndarray,
    detJ: np.ndarray,
    vol: np.ndarray,
    Xs: np.ndarray,
    ws: np.ndarray,
    x: np.ndarray,
    start: np.ndarray,
    c,
    out: np.ndarray,
) -> None:
    """Add the discrete Voronoi volumes of the particles of affine cells to ``out``.

    Sample ``s`` of a cell has the physical volume ``ws_s |det J|``, scaled so that the
    cell's samples sum to its volume, and goes to the nearest of the cell's ``c``
    particles (``|x_p|^2 - 2 x_s . x_p`` minimal, the first on ties).

    Args:
        x0: First node of each cell, (ncells, gdim).
        J: Jacobian of each cell, (ncells, gdim, tdim).
        detJ: ``|det J|`` of each cell, (ncells,).
        vol: Volume of each cell, (ncells,).
        Xs: Reference samples, (S, tdim).
        ws: Reference volume of each sample, (S,).
        x: Positions of every local particle, (num_local, gdim).
        start: First particle of each cell, (ncells,).
        c: Particles per cell (1..512): one int for all cells, or one per cell.
        out: Weights of every local particle, added to in place (float64, contiguous).
    """
    x0, J, detJ, vol, Xs, ws, x = (
        np.ascontiguousarray(a, dtype=np.float64) for a in (x0, J, detJ, vol, Xs, ws, x)
    )
    start = np.ascontiguousarray(start, dtype=np.int64)
    nc = len(start)
    if nc == 0:
        return
    counts = np.ascontiguousarray(np.broadcast_to(np.asarray(c, dtype=np.intc), (nc,)))
    if counts.min() < 1 or counts.max() > 512:
        raise ValueError(
            f"Voronoi kernel: {int(counts.min())}..{int(counts.max())} particles per cell, "
            "outside its limits (1, 512)"
        )
    if not (out.flags.c_contiguous and out.dtype == np.float64):
        raise TypeError("out must be a contiguous float64 array")
    S, tdim = Xs.shape
    gdim = x.shape[1]
    mod = _lib()
    ffi = mod.ffi
    mod.lib.mpic_voronoi_affine(
        nc,
        _ptr(ffi, counts, "int*"),
        S,
        gdim,
        tdim,
        _ptr(ffi, x0),
        _ptr(ffi, J),
        _ptr(ffi, Xs),
        _ptr(ffi, ws),
        _ptr(ffi, detJ),
        _ptr(ffi, vol),
        _ptr(ffi, x),
        _ptr(ffi, start, "int64_t*"),
        _ptr(ffi, out),
    )
