"""Bad input gets a ValueError or TypeError naming the offending value, on every rank.

One row per kind of bad input: what is called, the exception type, and a fragment of
the message that names the value. Inside collective operations the error is raised on
every rank, including the rows where only rank 0 passes the bad value.
"""

from mpi4py import MPI

import dolfinx
import numpy as np
import pytest
import ufl

import mpic_fenicsx
from mpic_fenicsx import PopulationControl, Swarm
from mpic_fenicsx.solvers.stokes import StokesSolver

comm = MPI.COMM_WORLD
CT = dolfinx.mesh.CellType


def square(n=4, cell=CT.triangle):
    return dolfinx.mesh.create_unit_square(comm, n, n, cell)


def swarm(per_cell=6, **fields):
    s = Swarm.fill(square(), per_cell, seed=1)
    for k, v in fields.items():
        s.add_field(k, value=v)
    return s


def on_rank0(bad, good):
    return bad if comm.rank == 0 else good


# ------------------------------------------------------------------ the cases
def add_field_wrong_shape():
    swarm().add_field("a", shape=(2,), value=[1.0, 2.0, 3.0])


def add_field_int32_fraction():
    swarm().add_field("phase", dtype=np.int32, value=1.7)


def seed(value):
    return lambda: Swarm.fill(square(), 3, seed=value)


def population_seed():
    PopulationControl(2, 8, seed=-3)


def points(array):
    return lambda: Swarm(square(), array)


def dolfinx_style_points_on_rank0():
    # three points in DOLFINx's layout (one coordinate per row) on rank 0 only
    xs = np.array([[0.1, 0.5, 0.9], [0.2, 0.4, 0.6]])
    Swarm(square(), on_rank0(xs, np.zeros((0, 2))))


def too_many_per_cell():
    Swarm.fill(square(), 10**7)


def prism_mesh():
    Swarm.fill(dolfinx.mesh.create_unit_cube(comm, 1, 1, 1, CT.prism), 4)


def gauss_without_degree():
    Swarm.gauss(square())


def gauss_negative_degree():
    Swarm.gauss(square(), -2)


def moment(k):
    return lambda: swarm(9).set_weights(f"moment:{k}")


def weight_scheme_typo():
    swarm().set_weights("voronio")


def form_on_another_mesh():
    s = swarm()
    V = dolfinx.fem.functionspace(square(), ("Lagrange", 1))  # a second mesh, same shape
    mpic_fenicsx.form(ufl.TestFunction(V) * s.dx)


def particle_field_on_ds():
    s = swarm(k=1.0)
    V = dolfinx.fem.functionspace(s.mesh, ("Lagrange", 1))
    v = ufl.TestFunction(V)
    mpic_fenicsx.form(s.ufl_field("k") * v * s.dx + s.ufl_field("k") * v * ufl.ds)


def stokes(elements, mesh_cell=CT.triangle):
    def run():
        s = Swarm.fill(square(2, mesh_cell), 6, seed=1)
        s.add_field("eta_eff", value=1.0)
        StokesSolver(s, elements=elements)

    return run


def negative_viscosity_on_rank0():
    s = Swarm.fill(square(2), 6, seed=1)
    s.add_field("eta_eff", value=1.0)
    if comm.rank == 0 and s.num_local:
        s.fields["eta_eff"][0] = -1.0
    StokesSolver(s, elements="P2-P1").assemble()


CASES = [
    # id, call, exception, fragment naming the value
    (
        "add_field shape", add_field_wrong_shape,
        ValueError, "value of shape (3,) does not fit the per-particle shape (2,)",
    ),
    ("add_field int32 1.7", add_field_int32_fraction, ValueError, "value=1.7"),
    ("seed -1", seed(-1), ValueError, "seed=-1"),
    ("seed 2**70", seed(2**70), ValueError, f"seed={2**70}"),
    ("seed 1.5", seed(1.5), TypeError, "seed=1.5"),
    ("seed '7'", seed("7"), TypeError, "seed='7'"),
    ("population seed", population_seed, ValueError, "seed=-3"),
    (
        "points (2, 3) off the plane", points(np.array([[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]])),
        ValueError, "points.T",
    ),
    (
        "points (2, 5), DOLFINx layout", points(np.full((2, 5), 0.5)),
        ValueError, "got (2, 5); it looks like one coordinate per row",
    ),
    (
        "points z != 0",
        points(np.array([[0.1, 0.2, 0.5], [0.3, 0.3, 0.0], [0.4, 0.1, 0.0], [0.2, 0.2, 0.0]])),
        ValueError, "points[0] = [0.1, 0.2, 0.5]",
    ),
    (
        "points on rank 0 only, DOLFINx layout", dolfinx_style_points_on_rank0,
        ValueError, "points.T",
    ),
    ("points NaN", points(np.array([[0.1, np.nan]])), ValueError, "points[0] = [0.1, nan]"),
    ("per_cell 10**7", too_many_per_cell, ValueError, "per_cell=10000000"),
    ("prism mesh", prism_mesh, ValueError, "got a mesh of prism cells"),
    ("Swarm.gauss without a degree", gauss_without_degree, ValueError, "degree=None and form=None"),
    ("Swarm.gauss degree -2", gauss_negative_degree, ValueError, "degree=-2"),
    ("moment:0", moment(0), ValueError, "'moment:0': k=0"),
    ("moment:30", moment(30), ValueError, "'moment:30': k=30 fits dim P_30 = 496 moments"),
    ("weight scheme typo", weight_scheme_typo, ValueError, "'voronio'"),
    (
        "swarm of mesh A in a form on mesh B", form_on_another_mesh,
        ValueError, "test function (argument 0) of the form live(s) on another mesh",
    ),
    (
        "particle field on ds", particle_field_on_ds,
        ValueError, "particle field 'k' is used in an integral of type 'exterior_facet'",
    ),
    (
        "Stokes Q2-P1disc on triangles", stokes("Q2-P1disc"),
        ValueError,
        "('DPC', 1)): DPC pressures exist on quadrilaterals/hexahedra only, not on triangle",
    ),
    ("Stokes N1curl velocity", stokes((("N1curl", 2), ("DG", 0))), ValueError, "got 'N1curl'"),
    (
        "Stokes P1-P1", stokes((("Lagrange", 1), ("Lagrange", 1))),
        ValueError, "(('Lagrange', 1), ('Lagrange', 1)): equal-order",
    ),
    (
        "Stokes degree 'two'", stokes((("Lagrange", "two"), ("Lagrange", 1))),
        ValueError, "elements=(('Lagrange', 'two'), ('Lagrange', 1))",
    ),
    ("Stokes unknown pair name", stokes("P2P1"), ValueError, "elements='P2P1'"),
    ("Stokes negative viscosity on rank 0", negative_viscosity_on_rank0, ValueError, "e.g. [-1.0]"),
]  # fmt: skip


@pytest.mark.filterwarnings(
    "ignore::pytest.PytestUnraisableExceptionWarning"
)  # DOLFINx __del__ after a failed __init__
@pytest.mark.parametrize("call,exc,fragment", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_names_the_value(call, exc, fragment):
    with pytest.raises(exc) as e:
        call()
    assert fragment in str(e.value), str(e.value)
    comm.barrier()  # every rank raised (a rank left behind in a collective would hang here)
