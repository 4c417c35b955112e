"""The yielding shear box of the time-loop tests: a Drucker-Prager sample, a weak disc."""

from mpi4py import MPI

import numpy as np
from dolfinx import mesh

from mpic_fenicsx import Swarm
from mpic_fenicsx.materials import Material, Rheology
from mpic_fenicsx.solvers import StokesSolver, bcs
from mpic_fenicsx.solvers.timestepping import TimeLoop


def shear_box_solver(materials: list) -> tuple:
    """Swarm, rheology and direct Stokes solver of the periodic shear box, 16 x 4 squares.

    ``materials``: the sample's and the seed's :class:`Material` (the seed is the disc of
    radius 0.15 at the centre). Collective.
    """
    msh = mesh.create_rectangle(
        MPI.COMM_WORLD,
        [[0, 0], [4, 1]],
        [16, 4],
        mesh.CellType.triangle,
        diagonal=mesh.DiagonalType.crossed,
    )
    sw = Swarm.fill(msh, 12, seed=5)
    sw.set_weights("moment:1")
    rh = Rheology(materials)
    sw.add_field("material", dtype=np.int32)
    x = sw.x
    sw.fields["material"][:] = ((x[:, 0] - 2.0) ** 2 + (x[:, 1] - 0.5) ** 2 < 0.15**2).astype(
        np.int32
    )
    rh.allocate(sw)
    st = StokesSolver(sw, [bcs.simple_shear(0.5), bcs.periodic_x()], solver="direct")
    return sw, rh, st


def shear_box_loop(eta_vp: float = 0.0, **kw) -> TimeLoop:
    """Viscoelastic-plastic (softening) shear box (:func:`shear_box_solver`) in a TimeLoop.

    ``eta_vp`` is the viscoplastic regularisation; ``kw`` go to :class:`TimeLoop`.
    Collective.
    """
    vep = dict(
        eta=100.0,
        rho=20.0,
        mu=2e4,
        friction=0.3,
        softening=0.2,
        eps_0=0.0,
        eps_1=1.0,
        eta_vp=eta_vp,
    )
    _, rh, st = shear_box_solver(
        [Material("sample", cohesion=90.0, **vep), Material("seed", cohesion=36.0, **vep)]
    )
    opts = dict(courant=0.25, dt_max=0.01, dt_e=0.01, relocate_policy="clamp", progress=False)
    opts.update(kw)
    return TimeLoop(st, rh, **opts)
