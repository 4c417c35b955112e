"""Thick-walled cylinder under internal pressure (plane strain): quarter-annulus mesh
with curved P2 edges and facet tags, and Lame's elastic solution (used by the tests and
by benchmarks/solid.py)."""

import numpy as np
from dolfinx import mesh

from mpic_fenicsx.meshes import box_mesh

INNER, OUTER, LEFT, BOTTOM = 1, 2, 3, 4  # facet tags: r = a, r = b, x = 0, y = 0


def quarter_annulus(comm, a: float, b: float, nr: int, nt: int):
    """(mesh, facet tags) of a <= r <= b, 0 <= theta <= pi/2, P2 geometry on the circles."""

    def to_annulus(x):
        r = a + (b - a) * x[:, 0]
        th = 0.5 * np.pi * x[:, 1]
        out = np.stack([r * np.cos(th), r * np.sin(th)], axis=1)
        out[np.isclose(x[:, 1], 1.0), 0] = 0.0
        out[np.isclose(x[:, 1], 0.0), 1] = 0.0
        return out

    msh = box_mesh(comm, "triangle", (nr, nt), degree=2, transform=to_annulus)
    fdim = msh.topology.dim - 1
    tol = 1e-10 * b
    marks = [
        (INNER, lambda x: np.isclose(np.hypot(x[0], x[1]), a, atol=tol)),
        (OUTER, lambda x: np.isclose(np.hypot(x[0], x[1]), b, atol=tol)),
        (LEFT, lambda x: np.abs(x[0]) < tol),
        (BOTTOM, lambda x: np.abs(x[1]) < tol),
    ]
    facets, values = [], []
    for tag, m in marks:
        f = mesh.locate_entities_boundary(msh, fdim, m)
        facets.append(f)
        values.append(np.full(len(f), tag, dtype=np.int32))
    facets = np.concatenate(facets)
    values = np.concatenate(values)
    order = np.argsort(facets)
    tags = mesh.meshtags(msh, fdim, facets[order].astype(np.int32), values[order])
    return msh, tags


def lame_radial_displacement(r, a, b, p, E, nu):
    """u_r(r) of the plane-strain thick cylinder under internal pressure p."""
    return (1 + nu) * p * a**2 / (E * (b**2 - a**2)) * ((1 - 2 * nu) * r + b**2 / r)


def lame_first_yield(a, b, sigma_y, nu):
    """Internal pressure at which the von Mises stress reaches sigma_y at r = a (plane strain)."""
    k = a**2 / (b**2 - a**2)
    # stresses at r = a per unit pressure: rr, tt, zz
    srr, stt = -1.0, k * (1 + b**2 / a**2)
    szz = nu * (srr + stt)
    q = np.sqrt(0.5 * ((srr - stt) ** 2 + (stt - szz) ** 2 + (szz - srr) ** 2))
    return sigma_y / q
