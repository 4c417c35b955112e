"""Scene test of demos/plate_with_hole.py: moment completion through a moving mesh."""

import importlib.util
import warnings
from pathlib import Path

from mpi4py import MPI

DEMO = Path(__file__).resolve().parents[2] / "demos" / "plate_with_hole.py"


def _demo():
    spec = importlib.util.spec_from_file_location("demo_plate_with_hole_scene", DEMO)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_completion_keeps_every_cell_exact_while_the_mesh_follows():
    """3 random particles per triangle, moment:1 with completion: a cell whose fit was
    barely feasible at the start (3 particles, 3 moments) loses it when the mesh moves
    (serially, cell 69 at the second increment); completing after every increment keeps
    0 fallbacks to the end, and the reaction matches Gauss FEM (2.8e-4 measured)."""
    demo = _demo()
    p = {"nr": 6, "nt": 8, "steps": 10}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the fallbacks before completion
        fem = demo.run("fem", {**p, "per_cell": 0}, 0.02, comm=MPI.COMM_WORLD)
        pic = demo.run(
            "pic",
            {**p, "per_cell": 3},
            0.02,
            weights="moment:1",
            seed=1,
            comm=MPI.COMM_WORLD,
            complete_moments=True,
        )
    assert pic["swarm"].weight_report()["fallbacks"] == 0
    assert abs(pic["force"][-1] / fem["force"][-1] - 1) < 1e-3
