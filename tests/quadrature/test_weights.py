"""Particle integration weights: volume, discrete Voronoi, moment fitting, Gauss."""

import contextlib
import warnings
from itertools import product

from mpi4py import MPI

import basix
import dolfinx
import numpy as np
import pytest

from mpic_fenicsx.quadrature.weights import (
    cell_volumes,
    physical_weights,
    reference_weights,
    set_weights,
    voronoi_samples,
    weight_report,
    weight_scheme,
)
from mpic_fenicsx.swarm import Swarm

comm = MPI.COMM_WORLD
CT = dolfinx.mesh.CellType


def make_mesh(cell):
    if cell == "triangle":
        return dolfinx.mesh.create_unit_square(comm, 4, 4, CT.triangle)
    if cell == "quadrilateral":
        return dolfinx.mesh.create_unit_square(comm, 4, 4, CT.quadrilateral)
    if cell == "tetrahedron":
        return dolfinx.mesh.create_unit_cube(comm, 2, 2, 2, CT.tetrahedron)
    if cell == "hexahedron":
        return dolfinx.mesh.create_unit_cube(comm, 2, 2, 2, CT.hexahedron)
    raise ValueError(cell)


def distorted_quad_mesh():
    """Unit square of non-affine quadrilaterals (boundary kept, so the area stays 1)."""
    mesh = dolfinx.mesh.create_unit_square(comm, 4, 4, CT.quadrilateral)
    x = mesh.geometry.x
    x[:, 0] += 0.06 * np.sin(2 * np.pi * x[:, 0]) * np.sin(2 * np.pi * x[:, 1])
    x[:, 1] += 0.04 * np.sin(2 * np.pi * x[:, 0]) * np.sin(np.pi * x[:, 1])
    return mesh


def integral(w, f):
    return comm.allreduce(float(np.sum(w * f)), op=MPI.SUM)


def check_monomials(swarm, w, k, tol=1e-12):
    """Σ w_p x^a (unit square / cube) against the exact integral for all |a| <= k."""
    x = swarm.x
    gdim = x.shape[1]
    worst = 0.0
    for a in product(range(k + 1), repeat=gdim):
        if sum(a) > k:
            continue
        f = np.prod([x[:, i] ** a[i] for i in range(gdim)], axis=0)
        exact = np.prod([1.0 / (ai + 1) for ai in a])
        worst = max(worst, abs(integral(w, f) - exact) / exact)
    assert worst <= tol, f"degree {k}: worst relative monomial error {worst:.3e}"


# Particle counts chosen so every cell admits non-negative degree-k weights (no fallback).
@pytest.mark.parametrize(
    "cell,k,per_cell",
    [
        ("triangle", 1, 12),
        ("triangle", 2, 30),
        ("triangle", 3, 60),
        ("quadrilateral", 1, 12),
        ("quadrilateral", 2, 30),
        ("quadrilateral", 3, 60),
        ("tetrahedron", 1, 20),
        ("tetrahedron", 2, 60),
    ],
)
def test_moment_weights_integrate_monomials_exactly(cell, k, per_cell):
    mesh = make_mesh(cell)
    s = Swarm.fill(mesh, per_cell, layout="random", seed=7)
    set_weights(s, f"moment:{k}")
    w = s.weights
    rep = weight_report(s)
    assert rep["fallbacks"] == 0
    assert rep["scheme"] == f"moment:{k}"
    assert rep["min"] >= 0.0
    check_monomials(s, w, k)
    # Degree k + 1 is not reproduced in general (the test above is not vacuous).
    x = s.x
    f = x[:, 0] ** (k + 1)
    assert abs(integral(w, f) - 1.0 / (k + 2)) > 1e-10


def test_moment_weights_closest_to_volume_weights_when_already_exact():
    # A symmetric regular layout in squares: volume weights reproduce degree 1 already,
    # and the minimum-distance solution is the volume weights themselves.
    mesh = make_mesh("quadrilateral")
    s = Swarm.fill(mesh, 9, layout="regular")
    set_weights(s, "moment:1")
    wm = s.weights.copy()
    set_weights(s, "volume")
    assert np.allclose(wm, s.weights, rtol=0, atol=1e-15)


def test_moment_12_per_cell_counts_fallbacks():
    # 12 random particles in a triangle often cannot carry non-negative degree-2 weights.
    mesh = make_mesh("triangle")
    s = Swarm.fill(mesh, 12, layout="random", seed=7)
    set_weights(s, "moment:2")
    w = s.weights
    rep = weight_report(s)
    assert 0 < rep["fallbacks"] < 32
    assert rep["min"] >= 0.0
    # Fallback cells use Voronoi weights: constants are still exact everywhere.
    assert abs(integral(w, 1.0) - 1.0) < 1e-13
    # Every cell, fitted or not, still sums to its volume.
    vol = cell_volumes(s)
    assert np.allclose(np.add.reduceat(w, s.cell_offsets[:-1]), vol, rtol=1e-13, atol=0)


def test_infeasible_moment_cells_fall_back_and_are_counted():
    mesh = make_mesh("triangle")
    s = Swarm.fill(mesh, 1, layout="random", seed=1)
    # one cell gets 8 more particles (6 moments of degree 2): the scheme can be set
    s.add_particles(
        np.array([[0.03 + 0.01 * i, 0.02] for i in range(8)])
        if comm.rank == 0
        else np.zeros((0, 2))
    )
    with pytest.warns(RuntimeWarning) if comm.rank == 0 else contextlib.nullcontext():
        set_weights(s, "moment:2")
    w = s.weights
    ncells = mesh.topology.index_map(2).size_global
    one = s.particles_per_cell == 1
    rep = weight_report(s)
    assert rep["fallbacks"] >= ncells - 1
    assert comm.allreduce(int(s._attached["weight_fallbacks"])) == rep["fallbacks"]
    # One particle in a cell: its Voronoi region is the whole cell.
    assert np.allclose(w[one[s.cells]], cell_volumes(s)[s.cells][one[s.cells]], rtol=1e-14, atol=0)


class _Tripwire:
    """Stands in for a communicator: any use fails the test."""

    def __getattr__(self, name):
        raise AssertionError(f"communicator used: {name}")


def fallback_warnings(record):
    return [
        str(r.message)
        for r in record
        if issubclass(r.category, RuntimeWarning) and "Voronoi" in str(r.message)
    ]


def test_fallback_warning_on_rank_0_once_per_set_weights_and_relocation():
    mesh = make_mesh("triangle")
    s = Swarm.fill(mesh, 12, layout="random", seed=7)
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        set_weights(s, "moment:2")
        fb = weight_report(s)["fallbacks"]
        first = fallback_warnings(rec)
        assert 0 < fb < 32
        # the same layout again (assembly, a report, the same scheme): no new warning
        s.weights
        set_weights(s, "moment:2")
        weight_report(s)
        assert len(fallback_warnings(rec)) == len(first)
        # a relocation (collective) rebuilds the weights: one warning, the new count
        s.x = np.clip(s.x + 0.01, 0.0, 1.0)
        s.relocate()
        fb2 = weight_report(s)["fallbacks"]
        after = fallback_warnings(rec)
    if comm.rank == 0:
        assert len(first) == 1 and f"{fb} of 32 cells" in first[0] and "moment:2" in first[0]
        assert len(after) == 2 and f"{fb2} of 32 cells" in after[1]
    else:
        assert after == []  # rank 0 speaks for all


def test_no_warning_without_fallback_and_none_from_local_rebuilds():
    s = Swarm.fill(make_mesh("triangle"), 30, layout="random", seed=7)
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        set_weights(s, "moment:1")
        assert weight_report(s)["fallbacks"] == 0
        # a local change on one rank: the lazy rebuild neither warns nor communicates
        # (rank 0 alone empties one cell down to 2 particles: 3 moments, so it falls back)
        if comm.rank == 0 and s.num_local:
            lo, hi = s.cell_offsets[0], s.cell_offsets[1]
            mask = np.zeros(s.num_local, dtype=bool)
            mask[lo + 2 : hi] = True
            s.remove(mask)
            saved, s.comm = s.comm, _Tripwire()  # the lazy rebuild must not touch the communicator
            try:
                s.weights
            finally:
                s.comm = saved
            assert s._attached["weight_fallbacks"] == 1
        assert fallback_warnings(rec) == []
        # the next collective report counts it
        assert weight_report(s)["fallbacks"] == 1
    assert fallback_warnings(rec) == []


@pytest.mark.parametrize(
    "scheme,fragment", [("moment:0", "k=0"), ("moment:30", "k=30"), ("moment:3", "k=3")]
)
def test_moment_degrees_the_particles_cannot_carry_raise(scheme, fragment):
    # 9 particles per triangle: dim P_2 = 6 fits, dim P_3 = 10 does not, in any cell
    s = Swarm.fill(make_mesh("triangle"), 9, layout="random", seed=1)
    v = s.version
    with pytest.raises(ValueError, match=fragment) as e:
        set_weights(s, scheme)
    assert scheme in str(e.value)
    if scheme != "moment:0":
        assert "fullest cell holds 9 particle(s)" in str(e.value) and "k <= 2" in str(e.value)
    assert s.version == v and weight_scheme(s) == "volume"


def test_volume_weights_integrate_constants():
    for cell in ("triangle", "quadrilateral", "tetrahedron", "hexahedron"):
        s = Swarm.fill(make_mesh(cell), 5, layout="random", seed=3)
        assert weight_scheme(s) == "volume"  # the default
        w = s.weights
        assert abs(integral(w, 1.0) - 1.0) < 1e-13
        per_cell = np.add.reduceat(w, s.cell_offsets[:-1])
        assert np.allclose(per_cell, cell_volumes(s), rtol=1e-14, atol=0)


@pytest.mark.parametrize("scheme", ["volume", "voronoi", "moment:1"])
def test_non_affine_quadrilaterals_sum_to_area(scheme):
    mesh = distorted_quad_mesh()
    s = Swarm.fill(mesh, 12, layout="random", seed=2)
    set_weights(s, scheme)
    assert abs(integral(s.weights, 1.0) - 1.0) < 1e-13
    assert weight_report(s)["fallbacks"] == 0


@pytest.mark.parametrize("cell", ["triangle", "quadrilateral", "tetrahedron", "hexahedron"])
def test_voronoi_weights_sum_to_cell_volumes(cell):
    s = Swarm.fill(make_mesh(cell), 6, layout="random", seed=11)
    set_weights(s, "voronoi:6")
    w = s.weights
    assert np.all(w > 0)
    per_cell = np.add.reduceat(w, s.cell_offsets[:-1])
    assert np.allclose(per_cell, cell_volumes(s), rtol=1e-13, atol=0)
    assert abs(integral(w, 1.0) - 1.0) < 1e-13


def test_voronoi_regular_layout_splits_cells_evenly():
    # 2 x 2 particles at the quarter centres of each square: each owns a quarter.
    s = Swarm.fill(make_mesh("quadrilateral"), 4, layout="regular")
    set_weights(s, "voronoi")
    assert np.allclose(s.weights, 1.0 / 64, rtol=1e-14, atol=0)


def test_voronoi_nearest_particle_brute_force():
    # Compare one cell against a direct nearest-particle assignment.
    s = Swarm.fill(make_mesh("triangle"), 7, layout="random", seed=5)
    set_weights(s, "voronoi:8")
    w = s.weights
    geom = s.locator.geom
    Xs, ws = voronoi_samples(geom.basix_cell, 8)
    c = 0
    lo, hi = s.cell_offsets[c], s.cell_offsets[c + 1]
    xs = geom.push_forward(np.zeros(len(Xs), np.int32), Xs)
    d = np.linalg.norm(xs[:, None, :] - s.x[None, lo:hi, :], axis=2)
    expect = np.bincount(
        np.argmin(d, axis=1),
        weights=ws * geom.abs_det_jacobian(np.zeros(len(Xs), np.int32), Xs),
        minlength=hi - lo,
    )
    assert np.allclose(w[lo:hi], expect, rtol=1e-13, atol=0)


@pytest.mark.parametrize("cell", ["triangle", "quadrilateral", "tetrahedron"])
def test_voronoi_subgrid_is_a_regular_subdivision(cell):
    ct = basix.CellType[cell]
    X, w = voronoi_samples(ct, 5)
    tdim = X.shape[1]
    assert len(X) == 5**tdim
    assert abs(w.sum() - basix.cell.volume(ct)) < 1e-15
    # The centroids of an equal-volume subdivision average to the cell centroid.
    centroid = basix.geometry(ct).mean(axis=0)
    assert np.allclose(X.mean(axis=0), centroid, atol=1e-14)


def test_gauss_weights_match_basix():
    mesh = make_mesh("quadrilateral")
    s = Swarm.gauss(mesh, 3)
    assert weight_scheme(s) == "gauss"
    _pts, wts = basix.make_quadrature(basix.CellType.quadrilateral, 3)
    nown = mesh.topology.index_map(2).size_local
    assert np.allclose(reference_weights(s), np.tile(wts, nown), rtol=1e-14, atol=0)
    assert np.allclose(s.weights, np.tile(wts, nown) / 16, rtol=1e-13, atol=0)
    check_monomials(s, s.weights, 3, tol=1e-13)


def test_gauss_on_non_affine_cells():
    mesh = distorted_quad_mesh()
    s = Swarm.gauss(mesh, 4)
    geom = s.locator.geom
    assert np.allclose(
        s.weights, s.fields["gauss_weight"] * geom.abs_det_jacobian(s.cells, s.X), rtol=1e-15
    )
    assert abs(integral(s.weights, 1.0) - 1.0) < 1e-13


def test_gauss_scheme_needs_gauss_swarm():
    s = Swarm.fill(make_mesh("triangle"), 3)
    with pytest.raises(ValueError, match="gauss_weight"):
        set_weights(s, "gauss")


def test_reference_weights_are_physical_over_detj():
    s = Swarm.fill(make_mesh("tetrahedron"), 4, seed=2)
    set_weights(s, "voronoi:4")
    detj = s.locator.geom.abs_det_jacobian(s.cells, s.X)
    assert np.allclose(reference_weights(s) * detj, physical_weights(s), rtol=1e-15, atol=0)


def test_weights_recompute_after_particles_move():
    mesh = make_mesh("triangle")
    s = Swarm.fill(mesh, 8, layout="random", seed=4)
    set_weights(s, "moment:1")
    w1 = s.weights
    assert s.weights is w1  # cached while nothing changed
    assert not w1.flags.writeable
    v = s.version
    s.x = 0.5 + 0.8 * (s.x - 0.5)  # shrink towards the centre: cells change, some empty
    s.relocate()
    assert s.version != v
    w2 = s.weights
    assert w2 is not w1 and len(w2) == s.num_local
    assert np.all(w2 >= 0)
    rep = weight_report(s)
    # Constants are exact over the cells that still hold particles.
    held = comm.allreduce(float(cell_volumes(s)[s.particles_per_cell > 0].sum()))
    assert abs(integral(w2, 1.0) - held) < 1e-13
    assert rep["empty_cells"] == comm.allreduce(int(np.sum(s.particles_per_cell == 0)))


def test_set_weights_changes_version_and_bound_forms_follow():
    import ufl

    from mpic_fenicsx import form

    s = Swarm.fill(make_mesh("triangle"), 16, layout="regular")
    x = ufl.SpatialCoordinate(s.mesh)
    m = form(x[0] ** 2 * s.dx)
    v = s.version
    set_weights(s, "volume")  # the default already: nothing changes
    assert s.version == v
    before = s.mesh.comm.allreduce(dolfinx.fem.assemble_scalar(m))
    set_weights(s, "moment:2")
    assert s.version == v + 1
    assert s._attached["weight_scheme"] == "moment:2"
    # the compiled form reads the new weights without being compiled or bound again:
    # moment:2 integrates x^2 exactly where the fit is feasible, volume weights do not
    after = s.mesh.comm.allreduce(dolfinx.fem.assemble_scalar(m))
    exact = s.mesh.comm.allreduce(
        dolfinx.fem.assemble_scalar(dolfinx.fem.form(x[0] ** 2 * ufl.dx(degree=2)))
    )
    assert abs(before - exact) > 1e-5
    assert abs(after - exact) < 1e-13
    # A first explicit choice that differs from the default also counts as a change.
    t = Swarm.fill(make_mesh("triangle"), 3)
    v = t.version
    set_weights(t, "voronoi")
    assert t.version == v + 1


@pytest.mark.parametrize(
    "bad", ["volumes", "moment", "moment:x", "moment:-1", "voronoi:0", "gauss:2", "", 3, "moment:0"]
)
def test_unknown_scheme_raises(bad):
    s = Swarm.fill(make_mesh("triangle"), 2)
    with pytest.raises(ValueError, match="weight scheme") as e:
        set_weights(s, bad)
    assert "'volume'" in str(e.value) and "'moment:k'" in str(e.value)


def test_swarm_delegation():
    s = Swarm.fill(make_mesh("quadrilateral"), 4, seed=1)
    s.set_weights("moment:1")
    assert s._attached["weight_scheme"] == "moment:1"
    assert s.weights is physical_weights(s)
    rep = weight_report(s)
    assert (
        rep["num_particles"] == 64
        and abs(rep["total"] - 1.0) < 1e-13
        and abs(rep["volume"] - 1.0) < 1e-13
    )
    assert s.weight_report() == rep


@pytest.mark.parametrize("scheme", ["voronoi:5", "moment:2"])
def test_weights_do_not_depend_on_the_partition(scheme):
    def by_id(s, c):
        ids = np.concatenate(c.allgather(s.ids))
        w = np.concatenate(c.allgather(np.asarray(s.weights)))
        return w[np.argsort(ids)]

    out = []
    for c in (comm, MPI.COMM_SELF):
        s = Swarm.fill(dolfinx.mesh.create_unit_square(c, 4, 4, CT.triangle), 20, seed=9)
        set_weights(s, scheme)
        out.append(by_id(s, c))
    assert np.allclose(out[0], out[1], rtol=1e-12, atol=1e-16)
