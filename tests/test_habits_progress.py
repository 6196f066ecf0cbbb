"""Terminal habits: pipe-safe output and a readable `cache list`."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "cellmap.cli", *map(str, args)], cwd=ROOT, capture_output=True,
                          text=True, **kw)


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """A small real 2D calibration (4 distances on the coarsest mesh) and its cache."""
    folder = tmp_path_factory.mktemp("cal")
    done = _cli("calibrate", "--dim", "2", "--mesh", "coarsest", "--fidelity", "stokes/linear/one-way",
                "--distances-um", "21,30,45,70", "--workers", "1", "--cache-dir", folder / "cache",
                "-o", folder / "map.csv")
    assert done.returncode == 0, done.stderr
    return folder, done.stderr


@pytest.mark.slow
def test_cache_list_is_a_short_table_and_json_the_full_record(calibrated):
    folder, _ = calibrated
    done = _cli("cache", "list", "--cache-dir", folder / "cache")
    lines = done.stdout.splitlines()
    assert done.returncode == 0 and lines[0].split()[:3] == ["KEY", "KIND", "SHAPE"]
    assert len(lines) == 1 + 5 and all(len(line) < 140 for line in lines)
    isolated = [line for line in lines if "isolated-cell" in line]
    assert len(isolated) == 1 and " 2D " in isolated[0] and "hemisphere" in isolated[0]
    assert sorted(float(line.split()[5]) for line in lines[1:] if "pair-point" in line) == [21, 30, 45, 70]
    full = json.loads(_cli("cache", "list", "--json", "--cache-dir", folder / "cache").stdout)
    assert len(full) == 5 and all(len(r["key"]) == 64 and r["parameters"]["dim"] == 2 for r in full)
    prefix = lines[1].split()[0]
    shown = json.loads(_cli("cache", "show", prefix, "--cache-dir", folder / "cache").stdout)
    assert shown["key"].startswith(prefix) and len(shown["key"]) == 64
    bad = _cli("cache", "show", "zz", "--cache-dir", folder / "cache")
    assert bad.returncode == 1 and "6 to 64 hex digits" in bad.stderr


def test_a_closed_pipe_ends_quietly(tmp_path):
    from cellmap.cache import ResultCache

    cache = ResultCache(tmp_path / "cache")
    for k in range(1500):  # a cache list of ~180 kB, more than a pipe holds
        cache.put({"kind": "pair-point", "dim": 3, "d_um": 21.0 + k, "alpha_sim_deg": 0.0}, {"psi_mis": 1.0},
                  schema_version="test-1")
    proc = subprocess.Popen([sys.executable, "-m", "cellmap.cli", "cache", "list", "--cache-dir",
                             str(tmp_path / "cache")], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    first = proc.stdout.readline()  # like `| head -1`: read one line, then go away
    proc.stdout.close()
    err = proc.stderr.read()
    proc.stderr.close()
    code = proc.wait(timeout=120)
    assert first.startswith("KEY ")
    assert "Broken pipe" not in err and "Traceback" not in err and "error" not in err, err
    assert code == 141
