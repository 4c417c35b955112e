"""Unit-cell phase layouts for RVEs: simplified DP and TRIP cells, image maps, gmsh cells.

Phases live on the micro particles (int32 field ``"material"``) and are a function of
the reference particle position only: ``phase(X) -> int32`` with X of shape (n, 3).
Refining the background mesh therefore leaves the phase layout untouched, and one cell
may hold several phases (seed text Fig. 7).  The body-fitted FEM variants of the same
cells (Fig. 9) are meshed by gmsh from the ``.geo`` sources in ``meshes/``
(:func:`mesh_from_geo`); there the phase is a per-cell tag.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from mpi4py import MPI

import dolfinx
import numpy as np

__all__ = [
    "DP_FRACTIONS",
    "MESHES_DIR",
    "TRIP_FRACTIONS",
    "cell_phase_fractions",
    "dp_unit_cell",
    "fill_missing_phases",
    "mesh_from_geo",
    "phase_fractions",
    "phase_from_image",
    "trip_unit_cell",
]

#: Fig. 8a: ferrite, martensite
DP_FRACTIONS = (0.7676, 0.2324)
#: Fig. 8b: ferrite, austenite, martensite
TRIP_FRACTIONS = (0.7712, 0.1475, 0.0813)
#: the gmsh sources of the repository (``meshes/``; may be absent in an installed package)
MESHES_DIR = Path(__file__).resolve().parents[2] / "meshes"


def dp_unit_cell(L: float = 1.0) -> Callable[[np.ndarray], np.ndarray]:
    """Simplified DP unit cell (Fig. 8a).

    Not collective.

    A centred square martensite inclusion (phase 1, area fraction 23.24 %) in ferrite
    (phase 0); in 3D the inclusion is a prism along z.

    Args:
        L: side of the cell [0, L]^2.

    Returns:
        ``phase(X) -> int32`` (the inclusion box is in ``phase.boxes``).
    """
    a = np.sqrt(DP_FRACTIONS[1]) * L
    lo, hi = 0.5 * (L - a), 0.5 * (L + a)

    def phase(X):
        X = np.asarray(X)
        inside = (X[:, 0] >= lo) & (X[:, 0] < hi) & (X[:, 1] >= lo) & (X[:, 1] < hi)
        return inside.astype(np.int32)

    phase.boxes = [(1, lo, lo, hi, hi)]
    return phase


def trip_unit_cell(L: float = 1.0) -> Callable[[np.ndarray], np.ndarray]:
    """Simplified TRIP unit cell (Fig. 8b).

    Not collective.

    Ferrite matrix (0), a square austenite inclusion (1, 14.75 %) centred at
    (0.3, 0.3) L and a square martensite inclusion (2, 8.13 %) centred at (0.7, 0.7) L.

    Args:
        L: side of the cell [0, L]^2.

    Returns:
        ``phase(X) -> int32`` (inclusion boxes in ``phase.boxes``).
    """
    boxes = []
    for ph, frac, c in ((1, TRIP_FRACTIONS[1], 0.3), (2, TRIP_FRACTIONS[2], 0.7)):
        a = np.sqrt(frac) * L
        boxes.append((ph, c * L - a / 2, c * L - a / 2, c * L + a / 2, c * L + a / 2))

    def phase(X):
        X = np.asarray(X)
        out = np.zeros(len(X), dtype=np.int32)
        for ph, x0, y0, x1, y1 in boxes:
            m = (X[:, 0] >= x0) & (X[:, 0] < x1) & (X[:, 1] >= y0) & (X[:, 1] < y1)
            out[m] = ph
        return out

    phase.boxes = boxes
    return phase


def phase_from_image(image: np.ndarray, L: float = 1.0) -> Callable[[np.ndarray], np.ndarray]:
    """Phase map from an integer image (e.g. a segmented micrograph).

    Not collective.

    Args:
        image: 2D integer array of phase indices; rows from the top (y = L) to the
            bottom (y = 0), covering [0, L]^2.
        L: side of the cell.

    Returns:
        ``phase(X) -> int32``, nearest-pixel lookup at the particle positions.

    Raises:
        ValueError: not a non-empty 2D integer array, or a negative phase index.
    """
    img = np.asarray(image)
    if img.ndim != 2 or img.size == 0 or not np.issubdtype(img.dtype, np.integer):
        raise ValueError(
            f"image must be a non-empty 2D integer array, got shape {img.shape}, dtype {img.dtype}"
        )
    if img.min() < 0:
        raise ValueError(f"image holds a negative phase index {int(img.min())}")
    ny, nx = img.shape

    def phase(X):
        X = np.asarray(X)
        col = np.clip(np.floor(X[:, 0] / L * nx).astype(np.int64), 0, nx - 1)
        row = np.clip(np.floor((1.0 - X[:, 1] / L) * ny).astype(np.int64), 0, ny - 1)
        return img[row, col].astype(np.int32)

    return phase


def _disjoint(boxes) -> bool:
    for i, (_, a0, b0, a1, b1) in enumerate(boxes):
        for _, c0, d0, c1, d1 in boxes[i + 1 :]:
            if min(a1, c1) > max(a0, c0) and min(b1, d1) > max(b0, d0):
                return False
    return True


def cell_phase_fractions(
    swarm, phase: Callable, nphases: int, resolution: int | None = None
) -> np.ndarray:
    """Volume fraction of every phase in every owned cell of a swarm's mesh.

    Exact for the box layouts of :func:`dp_unit_cell` / :func:`trip_unit_cell`
    (``phase.boxes``, disjoint, phase 0 around them) on axis-aligned rectangular cells
    (quadrilaterals, or hexahedra for the prisms along z); otherwise the phase map is
    sampled at the centroids of ``resolution**tdim`` equal sub-cells of every cell,
    weighted by their volume.

    Not collective.

    Args:
        swarm: The swarm (its mesh geometry is read).
        phase: ``phase(X) -> int32`` on physical positions.
        nphases: Number of phases.
        resolution: Sub-cells per direction for the sampled path (default 64 in 2D,
            24 in 3D).

    Returns:
        (num_owned_cells, nphases) fractions, rows summing to 1.
    """
    from mpic_fenicsx.quadrature.weights import cell_volumes, voronoi_samples

    geom = swarm.locator.geom
    nown = swarm.locator.num_owned
    msh = swarm.mesh
    out = np.zeros((nown, int(nphases)))
    boxes = getattr(phase, "boxes", None)
    if (
        boxes is not None
        and nown
        and _disjoint(boxes)
        and geom.basix_cell.name in ("quadrilateral", "hexahedron")
    ):
        dm = msh.geometry.dofmaps[0][:nown]
        xs = msh.geometry.x[dm][:, :, : msh.geometry.dim]
        lo, hi = xs.min(axis=1), xs.max(axis=1)
        box_vol = np.prod(hi - lo, axis=1)
        if np.allclose(box_vol, cell_volumes(swarm), rtol=1e-12, atol=0.0):
            for ph, x0, y0, x1, y1 in boxes:
                ox = np.clip(np.minimum(hi[:, 0], x1) - np.maximum(lo[:, 0], x0), 0.0, None)
                oy = np.clip(np.minimum(hi[:, 1], y1) - np.maximum(lo[:, 1], y0), 0.0, None)
                out[:, int(ph)] += ox * oy / ((hi[:, 0] - lo[:, 0]) * (hi[:, 1] - lo[:, 1]))
            out[:, 0] = 1.0 - (out.sum(axis=1) - out[:, 0])
            return out
    if resolution is None:
        resolution = 64 if geom.tdim <= 2 else 24
    Xs, ws = voronoi_samples(geom.basix_cell, int(resolution))
    S = len(Xs)
    step = max(1, 2_000_000 // max(S, 1))
    for c0 in range(0, nown, step):
        cells = np.arange(c0, min(nown, c0 + step), dtype=np.int32)
        crep = np.repeat(cells, S)
        Xrep = np.tile(Xs, (len(cells), 1))
        x = geom.push_forward(crep, Xrep)
        dv = np.tile(ws, len(cells)) * geom.abs_det_jacobian(crep, Xrep)
        ph = np.asarray(phase(x), dtype=np.int64)
        if ph.min(initial=0) < 0 or ph.max(initial=0) >= nphases:
            raise ValueError(f"phase map returned index {int(ph.max())} outside 0..{nphases - 1}")
        acc = np.bincount(
            (crep.astype(np.int64) - c0) * nphases + ph, weights=dv, minlength=len(cells) * nphases
        ).reshape(len(cells), nphases)
        out[cells] = acc / acc.sum(axis=1, keepdims=True)
    return out


def fill_missing_phases(
    swarm, phase: Callable, fractions: np.ndarray, field: str = "material", resolution: int = 16
) -> int:
    """Add a particle of each phase that has volume in a cell but no particle there.

    Weights can give a phase its volume in a cell only through the cell's particles of
    that phase (:mod:`~mpic_fenicsx.quadrature.phase_volumes`). For every such (cell,
    phase) pair, one particle of the phase is added at the centroid of one of
    ``resolution**tdim`` equal sub-cells of the cell that lies in the phase (the one
    nearest to the centroid of all of them), strictly inside the cell.

    Collective (it adds particles).

    Args:
        swarm: The swarm, with the int32 phase field.
        phase: ``phase(X) -> int32`` on physical positions.
        fractions: (num_owned_cells, nphases) phase fractions of the cells.
        field: The phase field.
        resolution: Sub-cells per direction searched for a point of the phase.

    Returns:
        Number of particles added on this rank.
    """
    from mpic_fenicsx.quadrature.weights import voronoi_samples

    geom = swarm.locator.geom
    nown = swarm.locator.num_owned
    nph = fractions.shape[1]
    ph = swarm.fields[field]
    has = np.zeros((nown, nph), dtype=bool)
    n = int(swarm.cell_offsets[nown])
    has[swarm.cells[:n], ph[:n]] = True
    cells, phases = np.nonzero((fractions > 1e-12) & ~has)
    pts = np.zeros((0, geom.gdim))
    if len(cells):
        Xs, _ = voronoi_samples(geom.basix_cell, int(resolution))
        S = len(Xs)
        crep = np.repeat(cells.astype(np.int32), S)
        x = geom.push_forward(crep, np.tile(Xs, (len(cells), 1))).reshape(len(cells), S, -1)
        inph = (
            np.asarray(phase(x.reshape(len(cells) * S, -1))).reshape(len(cells), S)
            == phases[:, None]
        )
        found = inph.any(axis=1)
        # chosen in reference coordinates: cells with the same phase pattern get the same
        # point whatever their position (no tie broken by round-off of x)
        cnt = np.maximum(inph.sum(axis=1), 1)[:, None]
        cen = (inph.astype(np.float64) @ Xs) / cnt
        d = np.where(inph, np.sum((Xs[None, :, :] - cen[:, None, :]) ** 2, axis=2), np.inf)
        best = np.argmin(d, axis=1)
        pts = x[np.arange(len(cells)), best][found]
        phases = phases[found]
    swarm.add_particles(pts, **{field: phases.astype(np.int32)})
    return len(pts)


def phase_fractions(swarm, nphases: int) -> np.ndarray:
    """Weighted (volume) fractions of the phases of a swarm's particles (all ranks).

    Collective.

    Args:
        swarm: a :class:`~mpic_fenicsx.swarm.Swarm` with an int field ``"material"``.
        nphases: number of phases.

    Returns:
        (nphases,) fractions summing to 1.
    """
    w = swarm.weights
    ph = swarm.fields["material"]
    loc = np.array([w[ph == k].sum() for k in range(nphases)])
    tot = swarm.comm.allreduce(loc)
    return tot / tot.sum()


def mesh_from_geo(
    geo: str | Path,
    h: float = 0.1,
    quad: bool = False,
    comm: MPI.Comm = MPI.COMM_SELF,
    **numbers: float,
) -> tuple[dolfinx.mesh.Mesh, np.ndarray]:
    """Mesh a body-fitted unit cell with gmsh and return it with its per-cell phases.

    Collective on ``comm``.

    The ``.geo`` file defines physical surfaces 1, 2, ... (phase index + 1) and its
    parameters with ``DefineConstant`` (``h``, ``quad``, ``L``, ...; see ``meshes/``).

    Args:
        geo: path of the ``.geo`` file, or a bare name looked up in :data:`MESHES_DIR`
            (``"dp_unit_cell"``, ``"trip_unit_cell"``).
        h: target element size.
        quad: quadrilaterals only (the sources recombine and then split every element).
        comm: communicator of the mesh (RVEs use ``MPI.COMM_SELF``).
        **numbers: further ``DefineConstant`` values (e.g. ``L=2.0``).

    Returns:
        (mesh, cell_phase): ``cell_phase[c]`` is the phase of local cell c (int32).

    Raises:
        ValueError: unknown file, non-positive ``h``, surfaces without a physical
            surface, or mixed cell types.
        ImportError: the ``gmsh`` module is missing (``pip install gmsh``, extra ``demos``).
    """
    import gmsh
    from dolfinx.io import gmsh as dgmsh

    path = Path(geo)
    if not path.suffix:
        path = MESHES_DIR / f"{path.name}.geo"
    if not path.is_file():
        raise ValueError(f"no gmsh source at geo={str(path)!r}")
    if not h > 0:
        raise ValueError(f"element size h must be positive, got h={h}")
    owner = gmsh.isInitialized()
    if not owner:
        gmsh.initialize(["-noenv"], readConfigFiles=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.clear()
        gmsh.parser.setNumber("h", [float(h)])
        gmsh.parser.setNumber("quad", [1.0 if quad else 0.0])
        for k, v in numbers.items():
            gmsh.parser.setNumber(k, [float(v)])
        gmsh.merge(str(path))  # (open would reset the parser numbers)
        gmsh.model.mesh.generate(2)
        untagged = [
            t
            for _, t in gmsh.model.getEntities(2)
            if len(gmsh.model.getPhysicalGroupsForEntity(2, t)) == 0
        ]
        if untagged:
            raise ValueError(f"{path.name}: surfaces {untagged} lie in no physical surface (phase)")
        types = gmsh.model.mesh.getElementTypes(2)
        if len(types) != 1:
            names = [gmsh.model.mesh.getElementProperties(t)[0] for t in types]
            raise ValueError(f"{path.name}: mixed cell types {names} (quad={quad}, h={h})")
        data = dgmsh.model_to_mesh(gmsh.model, comm, 0, gdim=2)
    finally:
        gmsh.parser.clear()
        gmsh.clear()
        if not owner:
            gmsh.finalize()
    msh, tags = data.mesh, data.cell_tags
    ncell = msh.topology.index_map(2).size_local + msh.topology.index_map(2).num_ghosts
    phase = np.full(ncell, -1, dtype=np.int32)
    phase[tags.indices] = tags.values - 1
    return msh, phase
