"""Integration weights of the particles: volume, discrete Voronoi, moment fitting, Gauss.

A particle ``p`` in cell ``K`` carries a physical weight ``w_p`` such that

    ∫_K f dx ≈ Σ_{p in K} w_p f(x_p).

Schemes (selected per swarm with :func:`set_weights`, stored in
``swarm._attached["weight_scheme"]``):

``"volume"``
    ``w_p = |K| / n_K`` (``n_K`` particles in the cell). ``|K|`` is exact for affine
    cells and computed by a Gauss rule of ``|det J|`` otherwise.
``"voronoi"`` / ``"voronoi:n"``
    Discrete Voronoi cells (as Underworld's DVC): a regular sub-grid of ``n**tdim``
    equal-volume reference sub-cells (default ``n = 10``) is sampled at their centroids;
    each sample belongs to the nearest particle of the same cell in *physical* distance,
    and carries the physical volume ``|ΔK_ref| |det J(X_s)|``. The sample volumes of a
    cell are scaled to its exact volume, so the weights of a cell sum to ``|K|``.
``"moment:k"``
    Non-negative weights reproducing the moments of the cell up to total degree ``k``
    of polynomials in reference coordinates, ``Σ_p w_p q_j(X_p) = ∫_K q_j(X(x)) dx``
    for an orthonormal basis ``q_j`` of ``P_k`` on the reference cell, closest in the
    Euclidean norm to the volume weights. On affine cells these are exactly the
    physical polynomials of degree ``k``. ``k >= 1`` (``moment:0`` would be the volume
    weights), and some cell must hold at least ``dim P_k`` particles when the scheme
    is set. Cells where no such weights exist (fewer particles than moments, or a
    layout that forces a negative weight) fall back to Voronoi weights; they are
    counted (:func:`weight_report`) and announced by a ``RuntimeWarning`` on rank 0
    (see "Fallback warnings" below).
``"gauss"``
    Only for swarms made by :meth:`Swarm.gauss`: ``w_p = ŵ_p |det J(X_p)|`` with the
    basix reference weights ``ŵ_p`` of field ``"gauss_weight"``.

The weights are *not* a swarm field: they are derived data, cached on the swarm per
``(swarm.version, scheme)`` and recomputed automatically after any change of the swarm
(relocation, population control, moved mesh). Read them with ``swarm.weights``
(:func:`physical_weights`) or :func:`reference_weights` (``w_p / |det J(X_p)|``, the
weights FFCx kernels need since they multiply by ``|det J|`` themselves). The returned
arrays are read-only views of the cache.

Everything here is local to a rank (each cell's particles live on the rank owning the
cell) except :func:`set_weights`, :func:`weight_report` and :func:`agree_fallbacks`,
which are collective.

Fallback warnings: the number of ``moment:k`` cells that fell back is a global count,
so it can only be known inside a collective operation, and the lazy rebuild of the
weights (before an assembly, after any change of the swarm) is local and must not
communicate. The count is therefore agreed where the ranks communicate anyway about
the particle layout: in :func:`set_weights`, and in the agreement on empty cells
that ends every relocation (after population control) and every form creation. There,
for a ``moment:k`` scheme, the weights of the new layout are computed right away (they
are needed by the next assembly; it is the same work done earlier, once per swarm
version), the local fallback count travels in the same reduction as the empty-cell
count, and rank 0 issues one ``RuntimeWarning`` with the global count if any cell fell
back and any rank has rebuilt its weights since the last warning. A rebuild after a
local change (``remove``, a field added, a restored snapshot,
``geometry_changed(follow=True)``) is counted on its rank only: it shows in the next
:func:`weight_report` (collective) and in the next agreement.
"""

from __future__ import annotations

import itertools
import math
import os
import warnings
from typing import Any

from mpi4py import MPI

import basix
import numpy as np
import numpy.typing as npt

from mpic_fenicsx.parallel import agree, agreed
from mpic_fenicsx.quadrature import weight_kernels
from mpic_fenicsx.quadrature.moment_fit import (
    _ACTIVE_SET_ITERATIONS,
    _active_set_batched,
    _ldp_cell,
    moment_basis,
    moment_basis_rows,
)
from mpic_fenicsx.quadrature.phase_volumes import apply_phase_fractions

__all__ = [
    "DEFAULT_VORONOI_RESOLUTION",
    "MOMENT_TOLERANCE",
    "SCHEMES",
    "agree_fallbacks",
    "cell_volumes",
    "moment_basis",
    "moment_dimension",
    "moment_weights",
    "physical_weights",
    "reference_weights",
    "set_weights",
    "volume_weights",
    "voronoi_samples",
    "voronoi_weights",
    "weight_report",
    "weight_scheme",
]

#: Valid scheme spellings (``n`` and ``k`` are integers).
SCHEMES = ("volume", "voronoi", "voronoi:n", "moment:k", "gauss")
#: Sub-cells per direction of the discrete Voronoi sub-grid.
DEFAULT_VORONOI_RESOLUTION = 10
#: Relative moment residual ||M w - b|| / ||b|| above which a cell falls back.
MOMENT_TOLERANCE = 1e-12

_PACKAGE_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_SIMPLICES = (basix.CellType.interval, basix.CellType.triangle, basix.CellType.tetrahedron)
# Float budget of one vectorised block (samples x particles x gdim); keeps memory small.
_BLOCK = 2_000_000


# ----------------------------------------------------------------- scheme handling
def _parse(scheme: Any) -> tuple[str, int | None]:
    """Split a scheme string into (name, integer parameter) and validate it."""
    valid = f"valid schemes are {', '.join(repr(s) for s in SCHEMES)}"
    if not isinstance(scheme, str):
        raise ValueError(f"unknown weight scheme {scheme!r}; {valid}")
    name, _, arg = scheme.strip().partition(":")
    if name in ("volume", "gauss") and not arg:
        return name, None
    if name == "voronoi" and not arg:
        return name, DEFAULT_VORONOI_RESOLUTION
    if name in ("voronoi", "moment") and arg:
        try:
            val = int(arg)
        except ValueError:
            val = None
        if val == 0 and name == "moment":
            raise ValueError(
                f"weight scheme {scheme!r}: k=0 only asks that the weights of a cell sum to its "
                "volume, which the 'volume' scheme already does; use 'volume', or 'moment:k' with "
                "k >= 1"
            )
        if val is None or val < 1:
            what = "n" if name == "voronoi" else "k"
            raise ValueError(f"weight scheme {scheme!r}: {what} must be an integer >= 1; {valid}")
        return name, val
    if name == "moment":
        raise ValueError(f"weight scheme {scheme!r} needs a degree, e.g. 'moment:2'; {valid}")
    raise ValueError(f"unknown weight scheme {scheme!r}; {valid}")


def _canonical(name: str, arg: int | None) -> str:
    return name if arg is None else f"{name}:{arg}"


def moment_dimension(cell_type: basix.CellType, k: int) -> int:
    """``dim P_k`` (total degree ``k``) on a reference cell: the moments ``moment:k`` fits.

    Not collective. A cell needs at least this many particles for ``moment:k`` weights.
    """
    tdim = len(basix.topology(cell_type)) - 1
    return math.comb(int(k) + tdim, tdim)


def set_weights(swarm, scheme: str) -> None:
    """Select the integration weight scheme of a swarm.

    Collective (every rank passes the same scheme). If the scheme differs from the
    current one, the swarm's ``version`` is advanced so that data bound to the old
    weights is refreshed. For ``moment:k`` the weights are computed at once and, if
    cells fell back to Voronoi weights, rank 0 issues a ``RuntimeWarning`` with their
    global number.

    Args:
        swarm: The :class:`~mpic_fenicsx.swarm.swarm.Swarm`.
        scheme: ``"volume"``, ``"voronoi"`` (``"voronoi:n"`` for an ``n**tdim``
            sub-grid, ``n >= 1``), ``"moment:k"`` (``k >= 1``) or ``"gauss"`` (swarms
            from :meth:`Swarm.gauss` only).

    Raises:
        ValueError: unknown or malformed scheme (``moment:0`` included);
            ``"gauss"`` on a swarm without the ``"gauss_weight"`` field;
            ``moment:k`` when no cell of the swarm holds ``dim P_k`` particles (every
            cell would fall back). On every rank, nothing changed.
    """
    comm = swarm.comm
    with agreed(comm, "set_weights"):
        name, arg = _parse(scheme)
        if name == "gauss" and "gauss_weight" not in swarm.fields:
            raise ValueError(
                "weight scheme 'gauss' needs the 'gauss_weight' field of a swarm made by "
                "Swarm.gauss(mesh, degree); use 'volume', 'voronoi' or 'moment:k' for this swarm"
            )
    if name == "moment":
        cell = swarm.locator.geom.basix_cell
        m = moment_dimension(cell, arg)
        counts = swarm.particles_per_cell
        most = int(counts.max()) if len(counts) else 0
        most = int(comm.allreduce(most, op=MPI.MAX)) if comm.size > 1 else most
        if most < m:
            kmax = 0
            while moment_dimension(cell, kmax + 1) <= most:
                kmax += 1
            hint = (
                f"use k <= {kmax} for this swarm, or "
                if kmax >= 1
                else "use 'volume' or 'voronoi', or "
            )
            raise ValueError(
                f"weight scheme {scheme!r}: k={arg} fits dim P_{arg} = {m} moments per "
                f"{cell.name}, "
                f"but the fullest cell holds {most} particle(s), so every cell would fall back to "
                f"Voronoi weights; {hint}more particles per cell"
            )
    new = _canonical(name, arg)
    old = weight_scheme(swarm)
    swarm._attached["weight_scheme"] = new
    if old != new:
        swarm._changed()
    if name == "moment":
        agree_fallbacks(swarm, what="set_weights")


def _local_fallbacks(swarm) -> tuple[int, int, BaseException | None]:
    """(local fallback cells, 1 if rebuilt since the last warning, error) (local).

    For ``moment:k`` the weights of the current version are computed now.
    """
    if not weight_scheme(swarm).startswith("moment"):
        return 0, 0, None
    try:
        c = _cache(swarm)
    except Exception as e:
        return 0, 0, e
    new = 0 if swarm._attached.get("weight_warned") is c else 1
    return int(swarm._attached.get("weight_fallbacks", 0)), new, None


def _warn_fallbacks(swarm, total: int, new: int, what: str) -> None:
    """Warn on rank 0 with the agreed global count (local; the count is agreed)."""
    c = swarm._attached.get("weight_cache")
    if new and c is not None:
        swarm._attached["weight_warned"] = c
    if not (new and total):
        return
    if swarm.comm.rank == 0:
        tdim = swarm.mesh.topology.dim
        ncells = int(swarm.mesh.topology.index_map(tdim).size_global)
        warnings.warn(
            f"{what}: {total} of {ncells} cells ({100.0 * total / max(ncells, 1):.1f} %) cannot "
            f"carry non-negative {weight_scheme(swarm)} weights (too few particles, or a layout "
            "that forces a negative weight) and use Voronoi weights, which integrate only "
            "constants exactly; add particles (population control) or lower k. "
            "swarm.weight_report() counts them.",
            RuntimeWarning,
            skip_file_prefixes=(_PACKAGE_DIR,),  # point at the caller's line
        )


def agree_fallbacks(swarm, what: str = "weights", extra: npt.ArrayLike | None = None) -> np.ndarray:
    """Agree on the fallback count of the current weights and warn (collective).

    One sum reduction, which can carry the caller's own counts (``extra``, summed
    too), so that a collective operation that already reduces something about the
    particle layout agrees on the weights in the same message. For ``moment:k`` the
    weights of the current layout are computed now (see the module docstring).

    Args:
        swarm: The swarm.
        what: Name of the operation, for the warning and the error message.
        extra: Integers to sum over the ranks with the counts.

    Returns:
        The summed ``extra`` (an empty array if none).

    Raises:
        The weight computation's error on any rank, on every rank.
    """
    ext = np.zeros(0, np.int64) if extra is None else np.asarray(extra, dtype=np.int64).ravel()
    fb, new, err = _local_fallbacks(swarm)
    local = np.concatenate([[fb, new, err is not None], ext]).astype(np.int64)
    tot = swarm.comm.allreduce(local, op=MPI.SUM) if swarm.comm.size > 1 else local
    if tot[2]:
        agree(swarm.comm, err, what)
    _warn_fallbacks(swarm, int(tot[0]), int(tot[1]), what)
    return tot[3:]


def weight_scheme(swarm) -> str:
    """The swarm's weight scheme (default ``"volume"``; ``"gauss"`` for Gauss swarms)."""
    s = swarm._attached.get("weight_scheme")
    if s is None:
        s = "gauss" if "gauss_weight" in swarm.fields else "volume"
    return s


def _cache(swarm) -> dict:
    scheme = weight_scheme(swarm)
    c = swarm._attached.get("weight_cache")
    if c is not None and c["version"] == swarm.version and c["scheme"] == scheme:
        return c
    name, arg = _parse(scheme)
    fallbacks = 0
    detj = None
    if name == "volume":
        w = volume_weights(swarm)
    elif name == "voronoi":
        w = voronoi_weights(swarm, arg)
    elif name == "moment":
        w, fallbacks = moment_weights(swarm, arg)
    else:
        if "gauss_weight" not in swarm.fields:
            raise ValueError("weight scheme 'gauss' set but the swarm has no 'gauss_weight' field")
        geom = swarm.locator.geom
        detj = geom.abs_det_jacobian(swarm.cells, swarm.X)
        w = swarm.fields["gauss_weight"] * detj
    w, phase_misses = apply_phase_fractions(swarm, w)
    w = np.ascontiguousarray(w, dtype=np.float64)
    w.flags.writeable = False
    c = {"version": swarm.version, "scheme": scheme, "physical": w, "reference": None}
    if detj is not None:
        c["detj"] = detj  # the reference weights divide by the same |det J|
    swarm._attached["weight_cache"] = c
    swarm._attached["weight_fallbacks"] = int(fallbacks)
    swarm._attached["phase_misses"] = int(phase_misses)
    return c


def physical_weights(swarm) -> np.ndarray:
    """Physical integration weight of every local particle (also ``swarm.weights``).

    ``∫_K f dx ≈ Σ_p w_p f(x_p)``. Cached per swarm version and scheme.

    Returns:
        Read-only float64 array, shape (num_local,).
    """
    return _cache(swarm)["physical"]


def reference_weights(swarm) -> np.ndarray:
    """Reference weights ``w_p / |det J(X_p)|`` (what FFCx kernels multiply by ``|det J|``).

    Returns:
        Read-only float64 array, shape (num_local,).
    """
    c = _cache(swarm)
    if c["reference"] is None:
        detj = c.get("detj")
        if detj is None:
            detj = swarm.locator.geom.abs_det_jacobian(swarm.cells, swarm.X)
        r = c["physical"] / detj
        r.flags.writeable = False
        c["reference"] = r
    return c["reference"]


def weight_report(swarm) -> dict[str, Any]:
    """Summary of the current weights (also ``swarm.weight_report()``).

    Collective.

    Returns:
        dict with ``scheme``, ``fallbacks`` (cells where ``moment:k`` fell back to
        Voronoi, all ranks), ``empty_cells`` (cells without particles, whose integral
        is lost), ``num_particles``, ``min`` / ``max`` weight, ``total`` (sum of all
        weights) and ``volume`` (mesh volume).
    """
    w = physical_weights(swarm)
    comm = swarm.comm
    empty = int(np.count_nonzero(swarm.particles_per_cell == 0))
    ints = comm.allreduce(
        np.array([swarm._attached.get("weight_fallbacks", 0), empty, len(w)], np.int64), op=MPI.SUM
    )
    sums = comm.allreduce(np.array([w.sum(), cell_volumes(swarm).sum()]), op=MPI.SUM)
    wmin = comm.allreduce(float(w.min()) if len(w) else np.inf, op=MPI.MIN)
    wmax = comm.allreduce(float(w.max()) if len(w) else -np.inf, op=MPI.MAX)
    return {
        "scheme": weight_scheme(swarm),
        "fallbacks": int(ints[0]),
        "empty_cells": int(ints[1]),
        "num_particles": int(ints[2]),
        "min": wmin,
        "max": wmax,
        "total": float(sums[0]),
        "volume": float(sums[1]),
    }


# ------------------------------------------------------------------ cell volumes
def _geometry_degree_rule(geom, extra: int = 0):
    """A basix rule exact for |det J| times a polynomial of degree ``extra``."""
    p = geom.degree
    d = (
        0
        if geom.affine
        else (geom.tdim * p if geom.basix_cell not in _SIMPLICES else geom.tdim * (p - 1))
    )
    return basix.make_quadrature(geom.basix_cell, int(d + extra))


def cell_volumes(swarm) -> np.ndarray:
    """Volume of every owned cell, shape (num_owned_cells,).

    Exact for affine cells; a Gauss rule exact for polynomial ``|det J|`` otherwise.
    Cached until the mesh geometry changes.
    """
    geom = swarm.locator.geom
    nown = swarm.locator.num_owned
    c = swarm._attached.get("cell_volume_cache")
    if c is not None and c[0] is geom.nodes:
        return c[1]
    ref = basix.cell.volume(geom.basix_cell)
    if geom.affine:
        vol = geom.detJ[:nown] * ref
    else:
        pts, wts = _geometry_degree_rule(geom)
        nq = len(wts)
        cells = np.repeat(np.arange(nown, dtype=np.int32), nq)
        dj = geom.abs_det_jacobian(cells, np.tile(pts, (nown, 1))).reshape(nown, nq)
        vol = dj @ wts
    vol = np.ascontiguousarray(vol, dtype=np.float64)
    swarm._attached["cell_volume_cache"] = (geom.nodes, vol)
    return vol


def volume_weights(swarm) -> np.ndarray:
    """``|K| / n_K`` for every particle."""
    n = swarm.particles_per_cell
    vol = cell_volumes(swarm)
    per = np.divide(vol, n, out=np.zeros_like(vol), where=n > 0)
    return per[swarm.cells]


# ----------------------------------------------------------------------- grouping
def _count_groups(swarm, cells: np.ndarray):
    """Yield (count, cells) for the given cells grouped by particle count (count > 0)."""
    counts = np.diff(swarm.cell_offsets)[cells]
    if len(counts) and counts.min() == counts.max():
        if counts[0] > 0:
            yield int(counts[0]), cells
        return
    for c in np.unique(counts):
        if c > 0:
            yield int(c), cells[counts == c]


def _groups(swarm, cells: np.ndarray):
    """Yield (count, cells, particle index (ncells, count)) for cells grouped by count."""
    off = swarm.cell_offsets
    counts = np.diff(off)[cells]
    for c in np.unique(counts):
        if c == 0:
            continue
        sel = cells[counts == c]
        yield int(c), sel, off[sel][:, None] + np.arange(c)


# ---------------------------------------------------------------------- Voronoi
def voronoi_samples(cell_type: basix.CellType, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Centroids and volumes of a regular subdivision of the reference cell.

    Quadrilaterals/hexahedra: the ``n**tdim`` sub-squares/cubes. Simplices: the
    Freudenthal (Kuhn) subdivision into ``n**tdim`` congruent-volume sub-simplices.
    Computed once per (cell type, n); the arrays returned are read-only.

    Returns:
        (points (n**tdim, tdim), reference volumes (n**tdim,), summing to the
        reference cell volume).
    """
    key = (cell_type, int(n))
    hit = _SAMPLES.get(key)
    if hit is None:
        X, w = _voronoi_samples(cell_type, int(n))
        X.flags.writeable = False
        w.flags.writeable = False
        hit = _SAMPLES[key] = (X, w)
    return hit


_SAMPLES: dict = {}


def _voronoi_samples(cell_type: basix.CellType, n: int) -> tuple[np.ndarray, np.ndarray]:
    tdim = len(basix.topology(cell_type)) - 1
    g = (
        np.stack(np.meshgrid(*[np.arange(n)] * tdim, indexing="ij"), axis=-1)
        .reshape(-1, tdim)
        .astype(float)
    )
    if cell_type not in _SIMPLICES or tdim == 1:
        X = (g + 0.5) / n
    else:
        # A Kuhn simplex of a sub-cube has centroid corner + (tdim - rank)/(tdim+1) per
        # axis; those ordered a_0 < a_1 < ... lie in {0 <= a_0 <= ... <= 1}, which the
        # unimodular map X_i = a_i - a_{i-1} sends onto the reference simplex (reversed).
        cents = []
        for perm in itertools.permutations(range(tdim)):
            off = np.empty(tdim)
            off[list(perm)] = np.arange(tdim, 0, -1) / (tdim + 1)
            a = (g + off) / n
            keep = np.all(np.diff(a, axis=1) > 0, axis=1)
            cents.append(a[keep])
        a = np.concatenate(cents)
        X = np.diff(np.concatenate([np.zeros((len(a), 1)), a], axis=1), axis=1)[:, ::-1]
        X = np.ascontiguousarray(X)
    w = np.full(len(X), basix.cell.volume(cell_type) / len(X))
    return X, w


def voronoi_weights(
    swarm, n: int = DEFAULT_VORONOI_RESOLUTION, cells: npt.ArrayLike | None = None
) -> np.ndarray:
    """Discrete Voronoi weights.

    Affine cells in one compiled call; others vectorised over the cells with the same
    particle count.

    Args:
        swarm: The swarm.
        n: Sub-cells per direction of the sample grid (``n**tdim`` samples per cell).
        cells: Owned cells to compute (default all); particles of other cells get 0.

    Returns:
        Physical weights, shape (num_local,).
    """
    geom = swarm.locator.geom
    nown = swarm.locator.num_owned
    cells = np.arange(nown, dtype=np.int32) if cells is None else np.asarray(cells, dtype=np.int32)
    Xs, ws = voronoi_samples(geom.basix_cell, int(n))
    S = len(Xs)
    vol = cell_volumes(swarm)
    x = swarm.x
    out = np.zeros(swarm.num_local)
    off = swarm.cell_offsets
    ws_c = np.ascontiguousarray(ws)
    if geom.affine:
        # Per cell, in C: the same samples, volumes and nearest-particle rule, every
        # cell the kernel takes in one call whatever its particle count.
        counts = np.diff(off)[cells]
        one = cells[counts == 1]
        out[off[one]] = vol[one]
        sel = cells[(counts > 1) & (counts <= weight_kernels.MAX_PARTICLES)]
        weight_kernels.voronoi_affine(
            geom.x0[sel],
            geom.J[sel],
            geom.detJ[sel],
            vol[sel],
            Xs,
            ws_c,
            x,
            off[sel],
            np.diff(off)[sel],
            out,
        )
        cells = cells[counts > weight_kernels.MAX_PARTICLES]
    for c, sel in _count_groups(swarm, cells):
        idx = off[sel][:, None] + np.arange(c)
        if c == 1:
            out[idx[:, 0]] = vol[sel]
            continue
        step = max(1, _BLOCK // (S * c * geom.gdim))
        for s in range(0, len(sel), step):
            cs, ids = sel[s : s + step], idx[s : s + step]
            m = len(cs)
            crep = np.repeat(cs, S)
            Xrep = np.tile(Xs, (m, 1))
            xs = geom.push_forward(crep, Xrep).reshape(m, S, -1)
            dv = (np.tile(ws, m) * geom.abs_det_jacobian(crep, Xrep)).reshape(m, S)
            dv *= (vol[cs] / dv.sum(axis=1))[:, None]
            xp = x[ids]  # (m, c, gdim)
            # |x_s - x_p|^2 - |x_s|^2: the same argmin over p, one batched matmul.
            d2 = np.einsum("mpd,mpd->mp", xp, xp)[:, None, :] - 2.0 * (xs @ np.swapaxes(xp, 1, 2))
            owner = np.take_along_axis(ids, np.argmin(d2, axis=2), axis=1)  # (m, S)
            out += np.bincount(owner.ravel(), weights=dv.ravel(), minlength=len(out))
    return out


# ---------------------------------------------------------------- moment fitting
def _cell_moments(swarm, k: int) -> np.ndarray:
    """∫_K q_j(X(x)) dx for every owned cell, shape (num_owned, dim P_k)."""
    geom = swarm.locator.geom
    nown = swarm.locator.num_owned
    pts, wts = _geometry_degree_rule(geom, extra=k)
    Q = moment_basis(geom.basix_cell, k, pts)  # (m, nq)
    if geom.affine:
        return geom.detJ[:nown, None] * (Q @ wts)[None, :]
    nq = len(wts)
    cells = np.repeat(np.arange(nown, dtype=np.int32), nq)
    dj = geom.abs_det_jacobian(cells, np.tile(pts, (nown, 1))).reshape(nown, nq)
    return (dj * wts) @ Q.T


def moment_weights(
    swarm, k: int, tol: float = MOMENT_TOLERANCE, return_cells: bool = False
) -> tuple[np.ndarray, Any]:
    """Non-negative moment-fitted weights of degree k, closest to the volume weights.

    Per cell with ``n`` particles and ``m = dim P_k`` moments, ``V[j, p] = q_j(X_p)``
    and ``b_j = ∫_K q_j dx``: minimise ``||w - w0||`` (``w0 = |K|/n``) subject to
    ``V w = b`` and ``w >= 0``. First, for all cells with the same ``n`` at once, the
    unconstrained minimiser ``w = w0 + V^T (V V^T)^{-1} (b - V w0)`` (batched
    ``np.linalg.solve``); cells where it is non-negative are done. The others go to an
    exact per-cell least-distance solve (:func:`_ldp_cell`, SciPy NNLS); cells where
    no non-negative solution exists fall back to Voronoi weights.

    Args:
        swarm: The swarm.
        k: Polynomial degree (>= 1).
        tol: Relative moment residual accepted.
        return_cells: Return the local fallback cells instead of their number.

    Returns:
        (physical weights (num_local,), number of local fallback cells, or with
        ``return_cells`` their sorted local indices).

    Raises:
        ValueError: ``k`` is not an integer >= 1.
    """
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"moment weights need an integer degree k >= 1, got k={k!r}")
    geom = swarm.locator.geom
    nown = swarm.locator.num_owned
    vol = cell_volumes(swarm)
    b_all = _cell_moments(swarm, k)  # (nown, m)
    m = b_all.shape[1]
    QT = moment_basis_rows(geom.basix_cell, k, swarm.X)  # (num_local, m)
    out = np.zeros(swarm.num_local)
    failed: list[np.ndarray] = []
    off = swarm.cell_offsets
    counts = np.diff(off)[:nown]
    if m <= weight_kernels.MAX_MOMENTS:
        # every cell the C kernel takes, whatever its particle count, in one call
        sel = np.flatnonzero((counts >= m) & (counts <= weight_kernels.MAX_PARTICLES)).astype(
            np.int32
        )
        status = weight_kernels.moment_fit(
            QT, off[sel], counts[sel], b_all[sel], vol[sel], tol, _ACTIVE_SET_ITERATIONS, out
        )
        failed.append(sel[status == 0])
        failed.append(np.flatnonzero((counts > 0) & (counts < m)).astype(np.int32))
        rest = np.flatnonzero(counts > weight_kernels.MAX_PARTICLES).astype(np.int32)
    else:
        rest = np.arange(nown, dtype=np.int32)
    for c, sel in _count_groups(swarm, rest):
        if c < m:
            failed.append(sel)
            continue
        if c <= weight_kernels.MAX_PARTICLES and m <= weight_kernels.MAX_MOMENTS:
            # Per cell, in C (weight_kernels.moment_fit): scaled to unit volume, the
            # active-set iterations of _active_set_batched, then for the cells they
            # leave the exact least-distance solve of _ldp_cell.
            status = weight_kernels.moment_fit(
                QT, off[sel], c, b_all[sel], vol[sel], tol, _ACTIVE_SET_ITERATIONS, out
            )
            good = status > 0
        else:  # beyond the kernel's fixed sizes: the same algorithms in NumPy/SciPy
            scale = vol[sel]
            b = b_all[sel] / scale[:, None]
            idx = off[sel][:, None] + np.arange(c)
            V = np.transpose(QT.T[:, idx], (1, 0, 2))  # (nc, m, c)
            w0 = np.full((len(sel), c), 1.0 / c)
            w, good = _active_set_batched(V, b, w0, tol)
            for i in np.nonzero(~good)[0]:
                wi = _ldp_cell(V[i], b[i], w0[i], tol)
                if wi is not None:
                    w[i], good[i] = wi, True
            out[idx[good]] = w[good] * scale[good, None]
        if not good.all():
            failed.append(sel[~good])
    fb = np.sort(np.concatenate(failed)) if failed else np.zeros(0, np.int32)
    if len(fb):
        vw = voronoi_weights(swarm, DEFAULT_VORONOI_RESOLUTION, cells=fb)
        bad = np.zeros(swarm.locator.num_owned, dtype=bool)
        bad[fb] = True
        mask = bad[swarm.cells]
        out[mask] = vw[mask]
    return out, (fb.astype(np.int32) if return_cells else len(fb))
