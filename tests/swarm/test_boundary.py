"""Relocation policies at the boundary: just outside, oblique and curved boundaries.

A particle is in the domain if and only if some cell contains it to ``INSIDE_TOL`` in
reference coordinates; every other particle is outside and goes to the policy. So a
particle is never lost between the two, and every particle is counted: kept + removed
== before, and with ``policy="clamp"`` nothing is removed. Meshes: the unit square, a
rotated unit square (oblique boundaries), a quarter annulus with degree-2 geometry made
by hand and a full annulus with degree-2 geometry made with gmsh (curved boundaries).
"""

from mpi4py import MPI

import basix
import dolfinx
import numpy as np
import pytest

from mpic_fenicsx import Swarm
from mpic_fenicsx.meshes import with_geometry_degree
from mpic_fenicsx.swarm.geometry import inside_reference_cell
from mpic_fenicsx.swarm.locate import INSIDE_TOL

comm = MPI.COMM_WORLD
ANGLE = 0.4
R_IN, R_OUT = 0.5, 1.0
#: Offsets outside the boundary, in units of the cell size h.
OFFSETS = np.array([1e-14, 1e-12, 1e-10, 1e-8, 1e-6])


def _rot(x: np.ndarray, a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.stack([c * x[:, 0] - s * x[:, 1], s * x[:, 0] + c * x[:, 1]], axis=1)


def rotated_square():
    mesh = dolfinx.mesh.create_unit_square(comm, 6, 6)
    x = mesh.geometry.x
    x[:, :2] = _rot(x[:, :2], ANGLE)
    return mesh


def quarter_annulus():
    """Degree-2 quarter annulus: a (r, theta) rectangle mapped to the plane."""
    rect = dolfinx.mesh.create_rectangle(comm, [[R_IN, 0.0], [R_OUT, np.pi / 2]], [4, 8])

    def polar(p):
        return np.stack([p[:, 0] * np.cos(p[:, 1]), p[:, 0] * np.sin(p[:, 1])], axis=1)

    return with_geometry_degree(rect, 2, polar)


_GMSH_CACHE: dict[str, object] = {}


def gmsh_annulus():
    """Degree-2 full annulus meshed by gmsh on rank 0 and distributed."""
    import gmsh
    from dolfinx.io.gmsh import model_to_mesh

    if "annulus" in _GMSH_CACHE:
        return _GMSH_CACHE["annulus"]
    gmsh.initialize()
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        if comm.rank == 0:
            gmsh.model.add("annulus")
            outer = gmsh.model.occ.addDisk(0, 0, 0, R_OUT, R_OUT)
            inner = gmsh.model.occ.addDisk(0, 0, 0, R_IN, R_IN)
            gmsh.model.occ.cut([(2, outer)], [(2, inner)])
            gmsh.model.occ.synchronize()
            gmsh.model.addPhysicalGroup(2, [e[1] for e in gmsh.model.getEntities(2)], 1)
            gmsh.option.setNumber("Mesh.CharacteristicLengthMax", 0.2)
            gmsh.model.mesh.generate(2)
            gmsh.model.mesh.setOrder(2)
        mesh = model_to_mesh(gmsh.model, comm, 0, gdim=2).mesh
    finally:
        gmsh.finalize()
    _GMSH_CACHE["annulus"] = mesh
    return mesh


MESHES = {
    "square": lambda: dolfinx.mesh.create_unit_square(comm, 5, 5),
    "rotated": rotated_square,
    "quarter_annulus": quarter_annulus,
    "annulus": gmsh_annulus,
}


def boundary_points(swarm: Swarm, m: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """m points on this rank's boundary facets (exact, through the coordinate map) and
    the outward unit normals there."""
    mesh = swarm.mesh
    top = mesh.topology
    top.create_connectivity(1, 2)
    top.create_connectivity(2, 1)
    facets = dolfinx.mesh.exterior_facet_indices(top)
    f2c, c2f = top.connectivity(1, 2), top.connectivity(2, 1)
    cells = np.asarray(f2c.array)[np.asarray(f2c.offsets)[facets]]
    own = cells < swarm.locator.num_owned
    facets, cells = facets[own], cells[own]
    if m == 0 or len(facets) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2))
    pick = rng.integers(0, len(facets), m)
    f, c = facets[pick], cells[pick].astype(np.int32)
    local = np.argmax(np.asarray(c2f.array).reshape(-1, 3)[c] == f[:, None], axis=1)
    tri = basix.CellType.triangle
    verts = np.asarray(basix.geometry(tri))
    fv = np.array(basix.topology(tri)[1])[local]  # (m, 2) reference vertices of the facet
    s = rng.uniform(0.05, 0.95, m)[:, None]
    X = verts[fv[:, 0]] * (1 - s) + verts[fv[:, 1]] * s
    n_ref = np.asarray(basix.cell.facet_outward_normals(tri))[local]
    geom = swarm.locator.geom
    xb = geom.push_forward(c, X)
    n = np.einsum("pji,pj->pi", np.linalg.inv(geom.jacobian(c, X)), n_ref)
    return xb, n / np.linalg.norm(n, axis=1, keepdims=True)


def gather(a):
    return np.concatenate(comm.allgather(a))


def check_consistent(s: Swarm) -> None:
    geom = s.locator.geom
    assert np.allclose(geom.push_forward(s.cells, s.X), s.x, atol=1e-12, rtol=0)
    assert np.all(inside_reference_cell(geom.basix_cell, s.X, INSIDE_TOL))
    assert np.all(s.cells < s.locator.num_owned)


@pytest.mark.parametrize("kind", list(MESHES))
@pytest.mark.parametrize("policy", ["remove", "clamp"])
def test_just_outside(kind, policy):
    """Particles 1e-14 .. 1e-6 h outside: the closest ones count as inside, the farthest
    as outside, none is lost, every one is counted."""
    mesh = MESHES[kind]()
    s = Swarm.fill(mesh, 2, seed=1)
    s.add_field("tag", dtype=np.int32)[:] = (s.ids % 13).astype(np.int32)
    h = comm.allreduce(s.locator.geom.h, op=MPI.MAX)
    rng = np.random.default_rng(40 + comm.rank)
    m = min(s.num_local, 4 * len(OFFSETS))
    xb, nrm = boundary_points(s, m, rng)
    m = len(xb)
    off = np.resize(OFFSETS, m)
    x = s.x.copy()
    x[:m] = xb + (off * h)[:, None] * nrm
    s.x[:] = x
    ids0, x0 = gather(s.ids), gather(s.x)
    dd = gather(np.concatenate([off, np.zeros(s.num_local - m)]))
    n0 = len(ids0)
    assert comm.allreduce(m) > 0
    near, far = ids0[(dd > 0) & (dd <= 1e-12)], ids0[dd >= 1e-8]
    grey = int(np.sum(dd == 1e-10))
    c = s.relocate(policy=policy)
    ids1 = gather(s.ids)
    assert len(np.unique(ids1)) == len(ids1)
    assert np.isin(near, ids1).all()  # within the tolerance: inside, kept where it was
    if policy == "remove":
        assert c.clamped == 0
        assert len(ids1) + c.removed == n0
        assert not np.isin(far, ids1).any()
        assert len(far) <= c.removed <= len(far) + grey
    else:
        assert c.removed == 0 and len(ids1) == n0
        assert len(far) <= c.clamped <= len(far) + grey
        # Clamped onto the boundary: moved by about their offset, no more.
        x1 = gather(s.x)[np.argsort(ids1)]
        order0 = np.argsort(ids0)
        moved = np.linalg.norm(x1 - x0[order0], axis=1)
        assert np.all(moved <= 3 * dd[order0] * h + 1e-15)
    # Particles inside are untouched, and their fields travelled with them.
    tag = gather(s.fields["tag"])
    assert np.array_equal(tag, (ids1 % 13).astype(np.int32))
    check_consistent(s)


def _radial_truth(x: np.ndarray, band: float):
    r = np.linalg.norm(x, axis=1)
    inside = (r > R_IN + band) & (r < R_OUT - band)
    grey = (np.abs(r - R_IN) <= band) | (np.abs(r - R_OUT) <= band)
    return inside, grey


def _p2_deviation(s: Swarm) -> float:
    """Largest distance between the degree-2 boundary and the exact circles."""
    xb, _ = boundary_points(s, 400, np.random.default_rng(comm.rank))
    r = np.linalg.norm(xb, axis=1)
    dev = np.minimum(np.abs(r - R_IN), np.abs(r - R_OUT))
    dev = np.minimum(dev, np.abs(xb).min(axis=1))  # the straight edges of a quarter
    return comm.allreduce(float(dev.max()) if len(dev) else 0.0, op=MPI.MAX)


def moved_case(kind: str, s: Swarm):
    """New positions that leave through the oblique / curved boundaries, the truth
    (inside) and an ambiguity band (grey) that the test keeps out."""
    x = s.x
    if kind == "rotated":
        c = _rot(np.array([[0.5, 0.5]]), ANGLE)
        y = c + 1.35 * _rot(x - c, 0.3)
        u = _rot(y, -ANGLE)  # back in the unit square
        band = 1e-9
        inside = np.all((u > band) & (u < 1 - band), axis=1)
        grey = np.any(np.abs(u) <= band, axis=1) | np.any(np.abs(u - 1) <= band, axis=1)
        return y, inside, grey, band
    band = 20 * _p2_deviation(s) + 1e-9
    r = np.linalg.norm(x, axis=1)
    th = np.arctan2(x[:, 1], x[:, 0])
    r1 = 0.75 + 1.6 * (r - 0.75)
    th1 = th + 0.2 if kind == "annulus" else -0.15 + 1.2 * th
    y = np.stack([r1 * np.cos(th1), r1 * np.sin(th1)], axis=1)
    inside, grey = _radial_truth(y, band)
    if kind == "quarter_annulus":
        inside &= (y[:, 0] > band) & (y[:, 1] > band)
        grey |= (np.abs(y[:, 0]) <= band) | (np.abs(y[:, 1]) <= band)
    return y, inside, grey, band


@pytest.mark.parametrize("kind", ["rotated", "quarter_annulus", "annulus"])
@pytest.mark.parametrize("policy", ["remove", "clamp"])
def test_leaving_through_oblique_and_curved_boundaries(kind, policy):
    mesh = MESHES[kind]()
    s = Swarm.fill(mesh, 6, seed=3)
    s.add_field("tag", dtype=np.int32)[:] = (s.ids % 11).astype(np.int32)
    y, inside, grey, band = moved_case(kind, s)
    # Keep the ambiguous few (within the band of the boundary) out of the count.
    s.remove(grey)
    y, inside = y[~grey], inside[~grey]
    n0 = s.num_global
    nin = comm.allreduce(int(inside.sum()))
    nout = n0 - nin
    assert nout > n0 // 10 and nin > n0 // 3  # many leave, many stay
    ids_in = gather(s.ids[inside])
    ids_out, y_out = gather(s.ids[~inside]), gather(y[~inside])
    s.x[:] = y
    c = s.relocate(policy=policy)
    ids1 = gather(s.ids)
    if policy == "remove":
        assert c.removed == nout and c.clamped == 0
        assert len(ids1) == nin
        assert np.array_equal(np.sort(ids1), np.sort(ids_in))
    else:
        assert c.clamped == nout and c.removed == 0
        assert len(ids1) == n0
        # The clamped particles lie on (or, within the band, at) the boundary.
        clamped = ~np.isin(s.ids, ids_in)
        assert comm.allreduce(int(clamped.sum())) == nout
        xc = s.x[clamped]
        if kind == "rotated":
            u = _rot(xc, -ANGLE)
            assert np.all((u >= -1e-12) & (u <= 1 + 1e-12))
            dist = np.minimum(np.abs(u), np.abs(u - 1)).min(axis=1)
            assert np.all(dist <= 1e-12)
        else:
            r = np.linalg.norm(xc, axis=1)
            dist = np.minimum(np.abs(r - R_IN), np.abs(r - R_OUT))
            if kind == "quarter_annulus":
                dist = np.minimum(dist, np.minimum(np.abs(xc[:, 0]), np.abs(xc[:, 1])))
            assert np.all(dist <= band)
        # At the closest boundary point (to the band, for the degree-2 circles).
        ids1_, x1_ = gather(s.ids), gather(s.x)
        xo = x1_[np.argsort(ids1_)][np.searchsorted(np.sort(ids1_), ids_out)]
        if kind == "rotated":
            want = _rot(np.clip(_rot(y_out, -ANGLE), 0.0, 1.0), ANGLE)
            assert np.abs(xo - want).max() <= 1e-12
        elif kind == "annulus":
            r = np.linalg.norm(y_out, axis=1, keepdims=True)
            want = y_out / r * np.where(r > R_OUT, R_OUT, R_IN)
            assert np.abs(xo - want).max() <= band
    assert s.removed_total == (nout if policy == "remove" else 0) + comm.allreduce(int(grey.sum()))
    tag = gather(s.fields["tag"])
    assert np.array_equal(tag, (ids1 % 11).astype(np.int32))
    check_consistent(s)


@pytest.mark.parametrize("cell", ["tetrahedron", "hexahedron"])
def test_clamp_in_3d_lands_on_the_boundary_faces(cell):
    """Beyond a face, an edge or a corner of the unit cube: clamped to the closest point."""
    ct = (
        dolfinx.mesh.CellType.tetrahedron
        if cell == "tetrahedron"
        else dolfinx.mesh.CellType.hexahedron
    )
    mesh = dolfinx.mesh.create_unit_cube(comm, 3, 3, 3, cell_type=ct)
    s = Swarm.fill(mesh, 3, seed=4)
    c = np.array([0.5, 0.5, 0.5])
    y = c + 1.4 * (s.x - c)  # leaves through faces, edges and corners
    out = np.any((y < 0) | (y > 1), axis=1)
    nout = comm.allreduce(int(out.sum()))
    n0 = s.num_global
    assert 0 < nout < n0
    ids_out = gather(s.ids[out])
    closest = gather(np.clip(y[out], 0.0, 1.0))  # the closest point of the cube
    s.x[:] = y
    counts = s.relocate(policy="clamp")
    assert counts.clamped == nout and counts.removed == 0 and s.num_global == n0
    ids1, x1 = gather(s.ids), gather(s.x)
    xo = x1[np.argsort(ids1)][np.searchsorted(np.sort(ids1), ids_out)]
    assert np.all((xo >= -1e-12) & (xo <= 1 + 1e-12))
    assert np.all(np.minimum(np.abs(xo), np.abs(xo - 1)).min(axis=1) <= 1e-12)  # on the surface
    assert (
        np.abs(xo - closest).max() <= 1e-12
    )  # at the closest point, also beyond edges and corners
    check_consistent(s)
