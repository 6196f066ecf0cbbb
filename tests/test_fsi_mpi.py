"""A cell scene under `mpiexec -n 2` gives the serial answer (free-slip walls, point evaluation, output)."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

MPIEXEC = shutil.which("mpiexec", path=str(Path(sys.executable).parent)) or shutil.which("mpiexec")
SCENE = ["-m", "cli", "simulate", "--dim", "2", "--mesh", "coarse", "--cells", "0,0", "25,0",
         "--velocity-at-height-m-s", "0.2", "--height-um", "10", "--json"]


def _psi(cmd):
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300,
                          cwd=Path(__file__).resolve().parents[1])
    assert proc.returncode == 0, proc.stderr[-2000:]
    return [cell["psi_mis"] for cell in json.loads(proc.stdout)["cells"]]


@pytest.mark.slow
@pytest.mark.skipif(MPIEXEC is None, reason="mpiexec not found next to the Python interpreter")
def test_two_ranks_reproduce_the_serial_scene():
    serial = _psi([sys.executable, *SCENE])
    parallel = _psi([MPIEXEC, "-n", "2", sys.executable, *SCENE])
    assert parallel == pytest.approx(serial, rel=1e-4)
    assert serial[1] < serial[0] < 1.0  # posterior more shielded with inertia
