"""The Spiegelman, May & Wilson (2016) brick of benchmarks/spiegelman.py at its quick size.

Background viscosity 1e24 Pa s, 32 x 8 squares of four P2-P1 triangles, 6 particles per
triangle: Newton (consistent tangent with d eta/dp, line search) reaches a relative
residual of 1e-8 in <= 12 iterations; Picard does not reach 1e-4 in 20.
"""

import importlib.util
import sys
from pathlib import Path

from mpi4py import MPI

import numpy as np

PATH = Path(__file__).resolve().parents[2] / "benchmarks" / "spiegelman.py"


def _bench():
    spec = importlib.util.spec_from_file_location("bench_spiegelman", PATH)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["bench_spiegelman"] = mod
    spec.loader.exec_module(mod)
    return mod


def test_seed_geometry():
    S = _bench()
    x = np.array(
        [
            [60.0, 9.9],
            [60.0, 10.1],
            [57.6, 9.9],
            [57.45, 7.55],
            [57.0, 7.55],
            [10.0, 7.4],
            [10.0, 7.6],
            [62.4, 9.9],
            [62.55, 7.55],
        ]
    )
    # the block's top, above it, a rounded top corner (outside), the fillet (inside), beside
    # the fillet, the layer, above it, the other corner, the other fillet
    assert S.in_viscous(x).tolist() == [True, False, False, True, False, True, False, False, True]


def test_newton_converges_where_picard_does_not():
    S = _bench()
    newton = S.run_case(32, 8, 6, 1e24, "newton", 30)
    # measured (serial): 8 iterations, 8.3e-9; Picard after 20: 1.6e-3
    assert newton["converged"] and newton["iterations"] <= 12
    assert newton["final_relative_residual"] <= 1e-8
    assert newton["weakened_fraction_upper"] > 0.5  # most of the plastic layer has yielded
    picard = S.run_case(32, 8, 6, 1e24, "picard", 20)
    assert picard["hit_cap"] and not picard["converged"]
    assert picard["final_relative_residual"] > 1e-4
    assert MPI.COMM_WORLD.allreduce(newton["iterations"], op=MPI.MAX) == newton["iterations"]
