"""Run every demo at --size tiny, in-process on all ranks, and check its summary."""

from mpi4py import MPI

import importlib.util
import math
from pathlib import Path

import pytest

DEMOS = sorted((Path(__file__).resolve().parents[2] / "demos").glob("*.py"))
comm = MPI.COMM_WORLD


def _swarm_flow(s: dict) -> None:
    assert s["count_balanced"]
    assert s["removed_outside"] == 0
    assert s["count_out"] == s["count_in"] + s["population"]["split"] + s["population"]["injected"] - s["population"]["deleted"]
    assert s["count_in"] == 10 * 10 * 2 * 6
    assert s["min_per_cell"] >= s["parameters"]["min_per_cell"]
    assert s["max_per_cell"] <= s["parameters"]["max_per_cell"]
    assert s["compared_particles"] > 0.9 * s["count_in"]
    # Measured 4.9e-5 (max) and 1.6e-5 (rms) with RK4, T = 4, 60 steps, the same on
    # 1, 2 and 3 ranks; a first-order or broken integrator is off by > 1e-2.
    assert 0 < s["return_error_max"] < 1e-4
    assert 0 < s["return_error_rms"] < 4e-5
    if s["ranks"] > 1:
        assert s["migrated"] > 0


#: Per-demo checks of the summary, by demo name; demos without an entry get the
#: generic checks only.
CHECKS = {"swarm_flow": _swarm_flow}


def _load(path: Path):
    spec = importlib.util.spec_from_file_location(f"demo_{path.stem}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("path", DEMOS, ids=[p.stem for p in DEMOS])
def test_demo_tiny(path, tmp_path):
    out = comm.bcast(tmp_path, root=0) / path.stem
    mod = _load(path)
    assert hasattr(mod, "main"), f"demo {path.name} must define main(argv=None) -> dict"
    summary = mod.main(["--size", "tiny", "--output", str(out)])
    assert isinstance(summary, dict)
    for key in ("versions", "parameters", "ranks"):
        assert key in summary, f"summary of {path.stem} lacks {key!r}"
    assert summary["ranks"] == comm.size
    assert "dolfinx" in summary["versions"]
    for v in summary.values():
        if isinstance(v, float):
            assert math.isfinite(v)
    if comm.rank == 0:
        assert (out / "summary.json").exists()
    CHECKS.get(path.stem, lambda s: None)(summary)


def test_demos_found():
    assert any(p.stem == "swarm_flow" for p in DEMOS)
