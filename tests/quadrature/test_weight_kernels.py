"""The compiled weight kernels against the Python reference algorithms, cell by cell:
the same feasible cells, the same weights (unique minimisers) and the same Voronoi
owners. Local computations: every rank checks its own cells."""

from mpi4py import MPI

import basix
import dolfinx
import numpy as np
import pytest

from mpic_fenicsx import Swarm
from mpic_fenicsx.quadrature import weight_kernels
from mpic_fenicsx.quadrature import weights as W

comm = MPI.COMM_WORLD


def _reference(V, b, tol):
    w0 = np.full(V.shape[::2], 1.0 / V.shape[2])
    w, good = W._active_set_batched(V, b, w0, tol)
    for i in np.nonzero(~good)[0]:
        wi = W._ldp_cell(V[i], b[i], w0[i], tol)
        if wi is not None:
            w[i], good[i] = wi, True
    return w, good


@pytest.mark.parametrize(
    "make, per_cell, k",
    [
        (lambda: dolfinx.mesh.create_unit_cube(comm, 6, 6, 6), 12, 1),
        (lambda: dolfinx.mesh.create_unit_cube(comm, 4, 4, 4), 24, 2),
        (lambda: dolfinx.mesh.create_unit_square(comm, 16, 16), 7, 2),
        # from 2m particles on, infeasible cells are refused by the NNLS residual first
        (lambda: dolfinx.mesh.create_unit_square(comm, 16, 16), 12, 2),
        (
            lambda: dolfinx.mesh.create_unit_square(
                comm, 8, 8, cell_type=dolfinx.mesh.CellType.quadrilateral
            ),
            9,
            2,
        ),
    ],
)
def test_moment_kernel_matches_python_reference(make, per_cell, k):
    s = Swarm.fill(make(), per_cell, seed=11)
    geom = s.locator.geom
    nown = s.locator.num_owned
    vol = W.cell_volumes(s)
    b = W._cell_moments(s, k)
    QT = np.ascontiguousarray(W.moment_basis(geom.basix_cell, k, s.X).T)
    sel = np.arange(nown, dtype=np.int32)
    out = np.zeros(s.num_local)
    status = weight_kernels.moment_fit(
        QT, s.cell_offsets[sel], per_cell, b, vol, W.MOMENT_TOLERANCE, 12, out
    )
    idx = s.cell_offsets[sel][:, None] + np.arange(per_cell)
    V = np.transpose(QT.T[:, idx], (1, 0, 2))
    w_ref, good = _reference(V, b / vol[:, None], W.MOMENT_TOLERANCE)
    assert np.array_equal(status > 0, good)
    w = out[idx] / vol[:, None]
    assert np.allclose(w[good], w_ref[good], rtol=0, atol=1e-11 / per_cell)
    # accepted weights are non-negative and reproduce the moments
    assert np.all(w[good] >= 0)
    res = np.einsum("cmp,cp->cm", V[good], w[good]) - (b / vol[:, None])[good]
    assert np.abs(res).max(initial=0.0) < 1e-12
    assert np.all(out[idx[~good]] == 0.0)  # untouched where there is no solution
    # both outcomes occur in these layouts (all cells on all ranks together)
    n_bad = comm.allreduce(int((~good).sum()))
    n_good = comm.allreduce(int(good.sum()))
    assert n_good > 0 and n_bad > 0


def _unit_triangle_moments(n: int) -> np.ndarray:
    """The k=1 moments of the reference triangle scaled to unit volume, for n cells."""
    tri = basix.CellType.triangle
    pts, wts = basix.make_quadrature(tri, 2)
    return np.tile((W.moment_basis(tri, 1, pts) @ wts) / 0.5, (n, 1))


def test_moment_kernel_least_distance_path():
    """Cells the active-set iterations leave to the exact solve: a cell whose minimiser
    has a zero weight that the first iterations drop and must free again."""
    rng = np.random.default_rng(5)
    tri = basix.CellType.triangle
    cells, found = [], 0
    for _ in range(4000):
        X = rng.random((6, 2))
        X[X.sum(axis=1) > 1] = 1 - X[X.sum(axis=1) > 1]
        cells.append(X)
    X = np.concatenate(cells)
    Q = W.moment_basis(tri, 1, X)
    n = len(cells)
    b = _unit_triangle_moments(n)
    out = np.zeros(len(X))
    start = np.arange(n, dtype=np.int64) * 6
    for maxit in (1, 12):
        out[:] = 0.0
        status = weight_kernels.moment_fit(
            np.ascontiguousarray(Q.T), start, 6, b, np.ones(n), 1e-12, maxit, out
        )
        V = np.transpose(Q.reshape(3, n, 6), (1, 0, 2))
        w_ref, good = _reference(V, b, 1e-12)
        assert np.array_equal(status > 0, good)
        w = out.reshape(n, 6)
        assert np.allclose(w[good], w_ref[good], rtol=0, atol=1e-12)
        found = int((status == 2).sum())
        if maxit == 1:
            assert (
                found > 10
            )  # one active-set round settles few cells: the exact solve does the rest
    assert 0 < int((status == 0).sum()) < n


@pytest.mark.parametrize("cell", ["triangle", "tetrahedron"])
def test_voronoi_kernel_owners_by_brute_force(cell):
    mesh = (
        dolfinx.mesh.create_unit_square(comm, 5, 5)
        if cell == "triangle"
        else dolfinx.mesh.create_unit_cube(comm, 3, 3, 3)
    )
    s = Swarm.fill(mesh, 7, seed=2)
    geom = s.locator.geom
    w = W.voronoi_weights(s, 6)
    Xs, ws = W.voronoi_samples(geom.basix_cell, 6)
    vol = W.cell_volumes(s)
    for c in range(s.locator.num_owned):
        lo, hi = s.cell_offsets[c], s.cell_offsets[c + 1]
        xs = geom.push_forward(np.full(len(Xs), c, np.int32), Xs)
        d = np.linalg.norm(xs[:, None, :] - s.x[None, lo:hi, :], axis=2)
        own = np.argmin(d, axis=1)
        expect = np.bincount(own, weights=ws, minlength=hi - lo) * vol[c] / ws.sum()
        assert np.allclose(w[lo:hi], expect, rtol=1e-13, atol=0)


def test_cells_beyond_the_kernel_sizes_use_the_numpy_algorithms():
    """More particles per cell than the kernels take: the same weights by the NumPy path."""
    mesh = dolfinx.mesh.create_unit_square(comm, 1, 1)
    per = weight_kernels.MAX_PARTICLES + 8
    s = Swarm.fill(mesh, per, seed=3)
    w, fallbacks = W.moment_weights(s, 2)
    assert fallbacks == 0
    x, y = s.x[:, 0], s.x[:, 1]
    exact = {(0, 0): 1.0, (1, 0): 0.5, (0, 1): 0.5, (2, 0): 1 / 3, (1, 1): 0.25, (0, 2): 1 / 3}
    for (i, j), val in exact.items():
        got = comm.allreduce(float(np.sum(w * x**i * y**j)))
        assert abs(got - val) < 1e-13, (i, j)
    v = W.voronoi_weights(s, 4)
    sums = np.add.reduceat(v, s.cell_offsets[:-1]) if s.num_local else np.zeros(0)
    assert np.allclose(sums, W.cell_volumes(s), rtol=1e-13, atol=0)
    # 4**2 samples per cell: at most 16 particles of a cell own one
    nz = (
        np.add.reduceat((v > 0).astype(int), s.cell_offsets[:-1])
        if s.num_local
        else np.zeros(0, int)
    )
    assert np.all((nz >= 1) & (nz <= 16))


@pytest.mark.parametrize(
    "cell", ["interval", "triangle", "tetrahedron", "quadrilateral", "hexahedron"]
)
@pytest.mark.parametrize("k", [0, 1, 2, 3, 4])
def test_compiled_moment_basis_equals_basix(cell, k):
    from mpic_fenicsx.quadrature.moment_fit import moment_basis, moment_basis_rows

    ct = getattr(basix.CellType, cell)
    tdim = len(basix.topology(ct)) - 1
    X = np.random.default_rng(k).random((700, tdim))
    if cell in ("triangle", "tetrahedron"):
        X = X / (1.0 + X.sum(axis=1, keepdims=True))
    want = moment_basis(ct, k, X).T
    got = moment_basis_rows(ct, k, X)
    assert got.shape == want.shape and got.flags.c_contiguous
    assert np.abs(got - want).max() <= 1e-12 * max(1.0, np.abs(want).max())
    assert np.array_equal(
        moment_basis_rows(ct, k, X[:10]), np.ascontiguousarray(want[:10])
    )  # few points: basix


def test_moment_kernel_degenerate_layouts_match_reference():
    """Cells of 8-12 particles (k=1, so the NNLS refusal applies) whose layouts make the
    moment matrix rank deficient or nearly so: particles on a segment, repeated points,
    clusters near a vertex, and some regular cells. The kernel refuses and accepts
    exactly the cells the reference algorithms do."""
    rng = np.random.default_rng(12)
    tri = basix.CellType.triangle
    cells = []
    for i in range(600):
        c = 8 + i % 5
        kind = i % 4
        if kind == 0:  # on a segment through the cell
            a, b = rng.random(2), rng.random(2)
            t = rng.random((c, 1))
            X = a + t * (b - a)
        elif kind == 1:  # few distinct points, repeated
            base = rng.random((3, 2))
            X = base[rng.integers(0, 3, c)]
        elif kind == 2:  # clustered near a vertex
            X = 0.05 * rng.random((c, 2))
        else:
            X = rng.random((c, 2))
        X[X.sum(axis=1) > 1] = 1 - X[X.sum(axis=1) > 1]
        cells.append(X)
    counts = np.array([len(X) for X in cells])
    X = np.concatenate(cells)
    Q = W.moment_basis(tri, 1, X)
    n = len(cells)
    b = _unit_triangle_moments(n)
    out = np.zeros(len(X))
    start = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    status = weight_kernels.moment_fit(
        np.ascontiguousarray(Q.T), start, counts, b, np.ones(n), 1e-12, 12, out
    )
    good = np.zeros(n, dtype=bool)
    for i in range(n):
        V = Q[:, start[i] : start[i] + counts[i]][None]
        w_ref, g = _reference(V, b[i : i + 1], 1e-12)
        good[i] = g[0]
        if g[0]:
            w = out[start[i] : start[i] + counts[i]]
            assert np.allclose(w, w_ref[0], rtol=0, atol=1e-11)
    assert np.array_equal(status > 0, good)
    assert 50 < int((~good).sum()) < n - 50  # both outcomes, many times
