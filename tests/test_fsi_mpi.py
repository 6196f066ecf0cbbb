"""A cell scene under `mpiexec -n 2` gives the serial answer (free-slip walls, point evaluation, output)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from cellmap.fsi.parallel import find_mpiexec

MPIEXEC = find_mpiexec()
SCENE = ["-m", "cellmap.cli", "simulate", "--dim", "2", "--mesh", "coarse", "--cells", "0,0", "25,0",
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


_ONE_RANK_FAILS = """
from mpi4py import MPI
from cellmap.fsi.parallel import abort_all_ranks, rank_label
if MPI.COMM_WORLD.rank == 1:
    try:
        raise RuntimeError("only rank 1 fails")
    except RuntimeError as exc:
        print(f"error: {exc}{rank_label()}", flush=True)
        abort_all_ranks(3)
MPI.COMM_WORLD.barrier()  # rank 0 waits here: without the abort it would wait for ever
"""


@pytest.mark.skipif(MPIEXEC is None, reason="mpiexec not found next to the Python interpreter")
def test_an_error_on_one_rank_ends_every_rank():
    proc = subprocess.run([MPIEXEC, "-n", "2", sys.executable, "-c", _ONE_RANK_FAILS], capture_output=True,
                          text=True, timeout=120, cwd=Path(__file__).resolve().parents[1])
    assert proc.returncode != 0
    assert "only rank 1 fails (rank 1 of 2)" in proc.stdout


@pytest.mark.skipif(MPIEXEC is None, reason="mpiexec not found next to the Python interpreter")
def test_a_bad_scene_under_mpiexec_gives_one_line_and_a_non_zero_exit():
    bad = [a if a != "25,0" else "5,0" for a in SCENE]  # overlapping cells
    proc = subprocess.run([MPIEXEC, "-n", "2", sys.executable, *bad], capture_output=True, text=True, timeout=120,
                          cwd=Path(__file__).resolve().parents[1])
    assert proc.returncode != 0
    assert "cellmap simulate: error:" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert proc.stdout == ""
