"""Scene tests of demos/shear_bands.py (paper §5.1): checkpoint and restart."""

import importlib.util
import math
from pathlib import Path

from mpi4py import MPI

import pytest

comm = MPI.COMM_WORLD
DEMO = Path(__file__).resolve().parents[2] / "demos" / "shear_bands.py"


def _demo():
    spec = importlib.util.spec_from_file_location("demo_shear_bands_scene", DEMO)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


sb = _demo()
# the uninterrupted tiny run's largest plastic strain at 0.6 % (tests/demos/test_demos.py)
EPS_TINY_0006 = 1.007641952478


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_restart_continues_the_run(tmp_path):
    """One step, checkpoint, then the second step on a rebuilt scene: the 0.6 % snapshot of
    the uninterrupted run (its plastic strain to 1e-8, both steps in the records)."""
    base = comm.bcast(tmp_path, root=0)
    opts = ["--size", "tiny", "--no-progress"]
    first = sb.main(
        [*opts, "--strain", "0.003", "--checkpoint-every", "1", "--output", str(base / "a")]
    )
    assert first["steps"] == 1 and first["snapshots"] == []
    ck = base / "a" / "checkpoint"
    got = sb.main([*opts, "--strain", "0.006", "--restart", str(ck), "--output", str(base / "b")])
    assert got["steps"] == 2 and abs(got["strain_end"] - 0.006) < 1e-12
    assert got["particles_initial"] == 32 * 8 * 4 * 16
    assert got["loop"]["steps"] == 2  # the restored record of step 1 and step 2
    assert [s["strain"] for s in got["snapshots"]] == [0.006]
    eps = got["snapshots"][0]["max_plastic_strain"]
    assert math.isclose(eps, EPS_TINY_0006, rel_tol=1e-8), eps
    assert got["nonlinear_unconverged_steps"] == []


def test_bad_options():
    """Negative checkpoint cadence, viscosity floor and snapshot strains are refused."""
    with pytest.raises(ValueError, match="checkpoint-every=-1"):
        sb.parse(["--checkpoint-every", "-1"])
    with pytest.raises(ValueError, match="eta-min=-1"):
        sb.parse(["--eta-min", "-1"])
    with pytest.raises(ValueError, match="snapshots"):
        sb.parse(["--snapshots", "0.1,-0.2"])
