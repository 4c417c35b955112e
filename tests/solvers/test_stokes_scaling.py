"""The counting, fitting and measuring helpers of benchmarks/stokes_scaling.py.

The projection of the paper sizes rests on :func:`dof_count` (checked here against the
DOLFINx spaces of the same meshes) and :func:`power_fit`; :func:`measure` is one solve
with its memory and time records, run here at a tiny size on the test's ranks.
"""

import importlib.util
import sys
from pathlib import Path

from mpi4py import MPI

import basix.ufl
import dolfinx
import pytest

PATH = Path(__file__).resolve().parents[2] / "benchmarks" / "stokes_scaling.py"


def _bench():
    spec = importlib.util.spec_from_file_location("bench_stokes_scaling", PATH)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["bench_stokes_scaling"] = mod
    spec.loader.exec_module(mod)
    return mod


def _dolfinx_count(msh, pair: str) -> int:
    cell, gdim = msh.basix_cell(), msh.geometry.dim
    V = dolfinx.fem.functionspace(msh, basix.ufl.element("P", cell, 2, shape=(gdim,)))
    qe = basix.ufl.element("P", cell, 1) if pair == "P2-P1" else basix.ufl.element("DG", cell, 0)
    Q = dolfinx.fem.functionspace(msh, qe)
    return V.dofmap.index_map.size_global * gdim + Q.dofmap.index_map.size_global


@pytest.mark.parametrize("pair", ["P2-P1", "P2-P0"])
def test_dof_count_matches_dolfinx(pair):
    S = _bench()
    comm = MPI.COMM_WORLD
    sq = dolfinx.mesh.create_unit_square(comm, 5, 3)
    assert S.dof_count((5, 3), "right", pair) == _dolfinx_count(sq, pair)
    crossed = dolfinx.mesh.create_rectangle(
        comm, [[0, 0], [4, 1]], [6, 2], diagonal=dolfinx.mesh.DiagonalType.crossed
    )
    assert S.dof_count((6, 2), "crossed", pair) == _dolfinx_count(crossed, pair)
    box = dolfinx.mesh.create_box(comm, [[0, 0, 0], [3, 1, 1]], [4, 2, 3])
    assert S.dof_count((4, 2, 3), "box6", pair) == _dolfinx_count(box, pair)


def test_dof_count_rejects_bad_input():
    S = _bench()
    with pytest.raises(ValueError, match="P2-P2"):
        S.dof_count((2, 2), "right", "P2-P2")
    with pytest.raises(ValueError, match="hex"):
        S.dof_count((2, 2), "hex", "P2-P1")
    with pytest.raises(ValueError, match=r"\(2, 2\)"):
        S.dof_count((2, 2), "box6", "P2-P1")


def test_power_fit_recovers_a_power_law():
    S = _bench()
    n = [1e3, 4e3, 1.6e4]
    f = S.power_fit(n, [3.0 * v**1.5 for v in n])
    assert f["exponent"] == pytest.approx(1.5, rel=1e-12)
    assert f["prefactor"] == pytest.approx(3.0, rel=1e-9)
    assert f["max_log_misfit"] < 1e-12
    g = S.power_fit(n, [1.0, 2.0, 1.0])  # not a power law: the misfit says so
    assert g["max_log_misfit"] > 0.1
    with pytest.raises(ValueError, match="two distinct"):
        S.power_fit([5, 5], [1, 2])
    with pytest.raises(ValueError, match="positive"):
        S.power_fit([1, 2], [0.0, 1.0])


def test_measure_one_solve_and_its_projection():
    S = _bench()
    comm = MPI.COMM_WORLD
    out = [S.measure({"config": "al_p2p0", "dim": 2, "n": n, "contrast": 1e2}) for n in (4, 6)]
    if comm.rank:
        assert out == [None, None]
        return
    for r, n in zip(out, (4, 6)):
        assert r["converged"], r["error"]
        assert r["dofs"] == S.dof_count((n, n), "right", "P2-P0")
        assert len(r["mem_total_b"]) == comm.size
        # memory beyond the RSS after the imports: a process that already holds freed
        # pages (earlier tests) may need no new ones, so only the sign is certain here
        assert min(r["mem_total_b"]) >= 0
        assert r["true_residual"] < 1e-6
        assert len(r["iterations"]) == 2 and min(r["iterations"]) >= 1
    fit = S.fits(out)["al_p2p0/2d"][str(comm.size)]
    # projected onto the largest measured size the projection returns the measurement
    p = S.project(fit, out[1]["dofs"], cores=1, node_gib=1e6, eff2=1.0)
    assert p["time_1core_s"] == pytest.approx(out[1]["cpu_s"][-1], rel=1e-12)
    mem = max(sum(out[1]["mem_total_b"]), 1)  # the benchmark's floor of one byte
    assert p["memory_gib"] * 2**30 == pytest.approx(mem, rel=1e-12)
    assert p["nodes_by_memory"] == 1
