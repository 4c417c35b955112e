"""Weights corrected to each phase's volume in every cell; exact cell phase fractions."""

import warnings

from mpi4py import MPI

import dolfinx
import numpy as np
import pytest

from mpic_fenicsx.multiscale.cells import (
    DP_FRACTIONS,
    cell_phase_fractions,
    dp_unit_cell,
    fill_missing_phases,
    trip_unit_cell,
)
from mpic_fenicsx.quadrature import weights as W
from mpic_fenicsx.quadrature.phase_volumes import clear_phase_fractions, set_phase_fractions
from mpic_fenicsx.swarm import Swarm

comm = MPI.COMM_WORLD


def square(c, n=6, cell=dolfinx.mesh.CellType.quadrilateral, per_cell=9, scheme="voronoi"):
    msh = dolfinx.mesh.create_rectangle(c, [[0.0, 0.0], [1.0, 1.0]], [n, n], cell)
    s = Swarm.fill(msh, per_cell, seed=4)
    s.add_field("material", dtype=np.int32, value=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        s.set_weights(scheme)
    return s


def per_cell_phase_weights(s, nph):
    nown = s.locator.num_owned
    n = int(s.cell_offsets[nown])
    key = s.cells[:n].astype(np.int64) * nph + s.fields["material"][:n]
    return np.bincount(key, weights=s.weights[:n], minlength=nown * nph).reshape(nown, nph)


@pytest.mark.parametrize("scheme", ["volume", "voronoi", "moment:1"])
def test_each_cell_carries_each_phase_volume(scheme):
    s = square(comm, scheme=scheme)
    dp = dp_unit_cell()
    s.fields["material"][:] = dp(s.x)
    phi = cell_phase_fractions(s, dp, 2)
    fill_missing_phases(s, dp, phi)
    w_before = s.weights.copy()
    vol = W.cell_volumes(s)
    set_phase_fractions(s, "material", phi)
    got = per_cell_phase_weights(s, 2)
    assert np.allclose(got, phi * vol[:, None], rtol=0, atol=1e-14)
    # the total of every cell is unchanged, and cells of one phase keep their weights
    assert np.allclose(got.sum(axis=1), vol, rtol=1e-13)
    pure = np.flatnonzero(phi.max(axis=1) == 1.0)
    inpure = np.isin(s.cells, pure)
    assert np.allclose(s.weights[inpure], w_before[inpure], rtol=1e-13, atol=0)
    assert np.all(s.weights >= 0)
    # global fractions exact
    tot = comm.allreduce(got.sum(axis=0))
    assert np.allclose(tot / tot.sum(), DP_FRACTIONS, atol=1e-13)
    clear_phase_fractions(s)
    assert np.allclose(s.weights, w_before, rtol=1e-14, atol=0)


def test_missing_phase_goes_to_the_others_and_is_counted():
    s = square(MPI.COMM_SELF, n=2, per_cell=4)
    s.fields["material"][:] = 0  # every particle ferrite
    phi = np.tile([0.6, 0.4], (s.locator.num_owned, 1))
    set_phase_fractions(s, "material", phi)
    w = s.weights
    assert s._attached["phase_misses"] == s.locator.num_owned
    assert np.allclose(np.bincount(s.cells, weights=w), W.cell_volumes(s), rtol=1e-13)


def test_phase_of_zero_weight_particles_shares_its_volume_equally():
    """A moment fit may put a particle at weight 0; a phase whose particles in a cell all
    carry 0 still gets its volume there (equal shares), not a miss."""
    from mpic_fenicsx.quadrature.phase_volumes import apply_phase_fractions

    s = square(MPI.COMM_SELF, n=2, per_cell=4)
    nown = s.locator.num_owned
    s.fields["material"][:] = 0
    first = np.flatnonzero(s.cells == 0)[:2]
    s.fields["material"][first] = 1  # two martensite particles in cell 0
    phi = np.tile([1.0, 0.0], (nown, 1))
    phi[0] = [0.7, 0.3]
    w = s.weights.copy()
    set_phase_fractions(s, "material", phi)
    w[first] = 0.0
    out, misses = apply_phase_fractions(s, w)
    total = np.bincount(s.cells, weights=w)  # what each cell's weights sum to
    assert misses == 0
    assert np.allclose(out[first], 0.5 * 0.3 * total[0], rtol=1e-13)
    assert np.allclose(np.bincount(s.cells, weights=out), total, rtol=1e-13)
    assert np.all(out >= 0)


def test_fractions_of_another_layout_are_dropped_with_a_warning():
    s = square(comm)
    s.fields["material"][:] = dp_unit_cell()(s.x)
    set_phase_fractions(s, "material", cell_phase_fractions(s, dp_unit_cell(), 2))
    _ = s.weights
    # a rotation about the centre: particles change cells (those leaving at the corners go)
    s.advect(lambda x, t: np.stack([-(x[:, 1] - 0.5), x[:, 0] - 0.5], axis=1), 0.3, order=2)
    with pytest.warns(RuntimeWarning, match="earlier particle layout"):
        _ = s.weights
    assert "phase_fractions" not in s._attached


def test_bad_phase_fractions():
    s = square(MPI.COMM_SELF, n=2)
    nown = s.locator.num_owned
    with pytest.raises(ValueError, match="int32"):
        set_phase_fractions(s, "nope", np.ones((nown, 1)))
    with pytest.raises(ValueError, match="shape"):
        set_phase_fractions(s, "material", np.ones((nown + 1, 2)) / 2)
    with pytest.raises(ValueError, match="sum to"):
        set_phase_fractions(s, "material", np.ones((nown, 2)))
    with pytest.raises(ValueError, match="non-negative"):
        set_phase_fractions(s, "material", np.tile([1.5, -0.5], (nown, 1)))
    s.fields["material"][:] = 3
    with pytest.raises(ValueError, match="outside"):
        set_phase_fractions(s, "material", np.tile([0.5, 0.5], (nown, 1)))


@pytest.mark.parametrize("make,nph", [(dp_unit_cell, 2), (trip_unit_cell, 3)])
def test_cell_phase_fractions_exact_boxes_and_sampling(make, nph):
    s = square(comm, n=8)
    ph = make()
    exact = cell_phase_fractions(s, ph, nph)
    tot = comm.allreduce(exact.sum(axis=0) / 64.0)
    want = DP_FRACTIONS if nph == 2 else (0.7712, 0.1475, 0.0813)
    assert np.allclose(tot, want, atol=1e-12)  # the box areas, exactly
    sampled = cell_phase_fractions(s, lambda x: ph(x), nph, resolution=128)  # no boxes: sampled
    assert np.abs(sampled - exact).max() < 1e-2
    # triangles: sampled only, converging to the same global fractions
    t = square(comm, n=8, cell=dolfinx.mesh.CellType.triangle, per_cell=6)
    tri = cell_phase_fractions(t, ph, nph, resolution=64)
    ttot = comm.allreduce(tri.sum(axis=0) / 128.0)
    assert np.allclose(ttot, want, atol=2e-3)


@pytest.mark.parametrize("phase_volumes", [False, True])
def test_rve_realises_the_exact_phase_fractions(phase_volumes):
    from mpic_fenicsx.materials.j2 import J2Material, J2Phase, SwiftHardening
    from mpic_fenicsx.multiscale.rve import RVE

    ferrite = J2Phase(210.0, 0.3, SwiftHardening(0.500, 93.0, 0.21))
    martensite = J2Phase(210.0, 0.3, SwiftHardening(2.550, 800.0, 0.20))
    rve = RVE(
        J2Material([ferrite, martensite]),
        phase=dp_unit_cell(),
        n=8,
        per_cell=9,
        seed=2,
        phase_volumes=phase_volumes,
    )
    err = np.abs(rve.fractions - DP_FRACTIONS).max()
    if phase_volumes:
        assert err < 1e-12 and rve.phase_misses == 0 and rve.phase_particles_added > 0
    else:
        assert err > 1e-3  # what the random particles alone realise (23.87 % martensite)
