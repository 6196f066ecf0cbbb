"""The public benchmarks of SPEC §8 at the CI (coarse) meshes, each against the issue's tolerance."""

import json
import subprocess
import sys

import pytest

from cellmap.fsi.validation import BENCHMARKS, MESH_LEVELS, run_benchmark

pytestmark = pytest.mark.slow

GOALS = {
    "dfg-2d1": {"c_D": 1e-3, "c_L": 2e-2, "delta_p": 5e-3},
    "dfg-3d1z": {"c_D": 1e-2},
    "turek-hron-csm1": {"u_y(A)": 1e-2},
    "turek-hron-cfd1": {"drag": 5e-3},
    "turek-hron-fsi1": {"u_y(A)": 3e-2, "drag": 1e-2},
}


@pytest.mark.parametrize("name", BENCHMARKS)
def test_benchmark_meets_the_issue_goal_on_the_ci_mesh(name):
    result = run_benchmark(name, mesh="coarse")
    for quantity, tolerance in GOALS[name].items():
        q = result.quantity(quantity)
        assert q.tolerance_rel == tolerance  # the goal is the issue's, not loosened
        assert abs(q.rel_error) <= tolerance, f"{name} {quantity}: {100 * q.rel_error:.3f} %"
    assert result.passed
    assert result.num_dofs > 1000 and result.wall_time_s > 0
    if name == "turek-hron-fsi1":
        assert result.details["coupling_residuals"][-1] < 1e-5


def test_every_benchmark_has_three_mesh_levels_refining():
    for name in BENCHMARKS:
        sizes = [MESH_LEVELS[name][level]["size_body_m"] for level in ("coarse", "default", "fine")]
        assert sizes[0] > sizes[1] > sizes[2]


def test_validate_command_prints_json():
    completed = subprocess.run([sys.executable, "-m", "cellmap.cli", "validate", "turek-hron-csm1", "--mesh", "coarse",
                                "--json"], capture_output=True, text=True, check=True)
    payload = json.loads(completed.stdout)
    assert payload["benchmark"] == "turek-hron-csm1" and payload["passed"] is True
    (uy,) = [q for q in payload["quantities"] if q["name"] == "u_y(A)"]
    assert uy["reference"] == -66.1029e-3 and abs(uy["rel_error"]) < 1e-2
    assert payload["num_dofs"] > 0 and payload["wall_time_s"] > 0


def test_validate_command_rejects_unknown_names():
    completed = subprocess.run([sys.executable, "-m", "cellmap.cli", "validate", "dfg-9"], capture_output=True,
                               text=True)
    assert completed.returncode == 2 and "invalid choice" in completed.stderr


def test_two_mpi_ranks_reproduce_the_serial_benchmark():
    """The core runs distributed: dfg-2d1 on two ranks gives the serial figures to solver precision."""
    import shutil
    from pathlib import Path

    mpiexec = Path(sys.executable).with_name("mpiexec")
    if not mpiexec.exists() and shutil.which("mpiexec") is None:
        pytest.skip("mpiexec not available")
    script = ("import dolfinx_solver, json\nfrom mpi4py import MPI\nfrom cellmap.fsi.validation import run_benchmark\n"
              "r = run_benchmark('dfg-2d1', 'coarse')\n"
              "print(json.dumps(r.to_dict()) if MPI.COMM_WORLD.rank == 0 else '', end='')\n")
    command = [str(mpiexec if mpiexec.exists() else shutil.which("mpiexec")), "-n", "2", sys.executable, "-c", script]
    completed = subprocess.run(command, capture_output=True, text=True, check=True, timeout=600)
    parallel = json.loads(completed.stdout.strip().splitlines()[-1])
    serial = run_benchmark("dfg-2d1", mesh="coarse").to_dict()
    assert parallel["num_dofs"] == serial["num_dofs"]
    for p, s in zip(parallel["quantities"], serial["quantities"]):
        assert p["value"] == pytest.approx(s["value"], rel=1e-7)
