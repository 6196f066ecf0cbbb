"""Faults lose nothing (issue 10, items 1 and 3), with the real solver on the 2D coarsest mesh.

- kills (SIGINT, SIGTERM, SIGKILL) of ``calibrate --workers 2`` at random moments, then a resume: the final
  map equals an uninterrupted run's, no cache entry is corrupt, no process of the run survives it, and
  Ctrl-C/SIGTERM print one line, no traceback;
- 2 and 4 calibrations over overlapping points against one cache: no corrupt or lost entry, the work
  done twice is counted;
- solver failures inside a sweep: the point is recorded as failed with its reason, the sweep goes on, the map
  says where it has no data, and a rerun tries the point again.

``CELLMAP_FAULT_KILLS=N`` sets the number of kills (default 3, one per signal; 24 by hand, RELIABILITY.md).
"""

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cellmap.cache import ResultCache, cache_key
from cellmap.calibration import CalibrationSpec, calibrate
from cellmap.core.scene import Inflow
from cellmap.models.pair_map import PairMap

ROOT = Path(__file__).resolve().parents[1]
DISTANCES = "21,24,28,34,42"
KILLS = int(os.environ.get("CELLMAP_FAULT_KILLS", "3"))
SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGKILL)


def _spec() -> CalibrationSpec:
    return CalibrationSpec(dim=2, inflow=Inflow("mean", 0.05), fidelity="navier-stokes/linear/one-way",
                           mesh="coarsest")


def _command(cache: Path, out: Path, distances: str = DISTANCES, workers: int = 2) -> list[str]:
    return [sys.executable, "-m", "cellmap.cli", "calibrate", "--dim", "2", "--mesh", "coarsest", "--fidelity",
            "ns/linear/one-way", "--velocity-mean-m-s", "0.05", "--distances-um", distances, "--workers",
            str(workers), "--cache-dir", str(cache), "--no-progress", "--json", "-o", str(out)]


def _session_members(sid: int) -> list[int]:
    """Live processes of session ``sid`` (the run and anything it started: pool workers, resource tracker)."""
    members = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[3]) == sid and fields[0] != "Z":
            members.append(int(entry.name))
    return members


def _assert_cache_intact(root: Path) -> int:
    cache = ResultCache(root)
    entries = list(cache.entries())
    assert cache.problems == [], cache.problems
    for e in entries:
        assert cache_key(e.parameters, schema_version=e.schema_version) == e.key
    assert not list(root.glob("??/*.corrupt-*"))
    return len(entries)


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc to find the run's processes")
def test_kills_at_random_moments_then_a_resume_give_the_uninterrupted_map(tmp_path):
    reference = calibrate(_spec(), distances_um=[float(d) for d in DISTANCES.split(",")], workers=1,
                          cache=ResultCache(tmp_path / "reference"), progress=False)
    cache, out = tmp_path / "cache", tmp_path / "map.csv"
    rng = random.Random(20261216)
    interrupted = 0
    for n in range(KILLS):
        sig = SIGNALS[n % len(SIGNALS)]
        proc = subprocess.Popen(_command(cache, out), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, start_new_session=True)
        time.sleep(rng.uniform(2.0, 12.0))
        finished = proc.poll() is not None
        if not finished:
            proc.send_signal(sig)
        _, err = proc.communicate(timeout=120)
        deadline = time.monotonic() + 10
        while _session_members(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert _session_members(proc.pid) == [], f"processes of the killed run survive ({sig.name})"
        _assert_cache_intact(cache)
        if finished:  # it ended before the signal
            assert proc.returncode == 0, err
        elif out.exists():  # the signal came after the run's last write, while it was ending: the whole map
            _assert_same_map(out, reference.pair_map)
            finished = True
        if finished:
            out.unlink()  # each later run must show its own output, or none
            continue
        interrupted += 1
        assert not out.exists(), "a killed calibration writes no map"
        assert "Traceback" not in err and "Exception ignored" not in err and "PETSC ERROR" not in err, err
        if sig == signal.SIGINT:
            assert proc.returncode == 130 and err.strip().splitlines()[-1] == "cellmap: interrupted"
        elif sig == signal.SIGTERM:
            assert proc.returncode == 143 and err.strip().splitlines()[-1] == "cellmap: terminated"
        else:
            assert proc.returncode == -signal.SIGKILL
        for tmp in cache.glob("??/.*"):  # only a SIGKILLed writer can leave its temporary file
            assert sig == signal.SIGKILL, tmp
    print(f"kills: {KILLS} sent, {interrupted} interrupted a run; cache entries intact after each kill")
    assert interrupted >= 1, "every run finished before its kill: the moments are too late"
    stored = _assert_cache_intact(cache)
    done = subprocess.run(_command(cache, out), cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    assert summary["from_cache"] == stored and summary["computed"] == 6 - stored
    _assert_same_map(out, reference.pair_map)
    assert _assert_cache_intact(cache) == 6


def _assert_same_map(path: Path, reference: PairMap) -> None:
    """The map at ``path`` has every point of ``reference``, with its values."""
    resumed = PairMap.load(path)
    np.testing.assert_array_equal(resumed.d_um, reference.d_um)
    for m in reference.psi:
        np.testing.assert_allclose(resumed.psi[m], reference.psi[m], rtol=1e-12, atol=0)


@pytest.mark.slow
@pytest.mark.parametrize("runs", [2, 4])
def test_concurrent_calibrations_over_overlapping_points_lose_and_corrupt_nothing(tmp_path, runs):
    sets = ["21,28,34", "24,28,42", "21,24,34", "28,34,42"][:runs]
    cache = tmp_path / "cache"
    procs = [subprocess.Popen(_command(cache, tmp_path / f"m{i}.csv", d, workers=1), cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i, d in enumerate(sets)]
    results = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0] * runs, [r[1] for r in results]
    summaries = [json.loads(r[0]) for r in results]
    wanted = {0.0} | {float(d) for s in sets for d in s.split(",")}
    assert _assert_cache_intact(cache) == len(wanted)  # no point lost, none corrupt
    computed = sum(s["computed"] for s in summaries)
    duplicated = sum(s["duplicated"] for s in summaries)
    assert computed - duplicated == len(wanted)  # every point stored once; the rest is counted work done twice
    assert sum(s["computed"] + s["from_cache"] for s in summaries) == sum(len(s.split(",")) + 1 for s in sets)
    maps = [PairMap.load(tmp_path / f"m{i}.csv") for i in range(runs)]
    for d in wanted - {0.0}:  # every map that has a distance holds the same stored value there
        values = {tuple(m.psi["psi_mis"][list(m.d_um).index(d)]) for m in maps if d in m.d_um}
        assert len(values) == 1, (d, values)


@pytest.mark.slow
def test_solver_failures_inside_a_sweep_are_recorded_and_the_sweep_goes_on(tmp_path, monkeypatch):
    """Fault injection at the solver's boundary: the real solver everywhere except at two distances, where
    it raises the solver's own named errors (a divergence with its PETSc reason, a meshing failure)."""
    import cellmap.fsi.scene
    from cellmap.fsi.errors import MeshError, SolverDivergedError

    real = cellmap.fsi.scene.simulate

    def faulty(scene, **kw):
        d = max(abs(c.x_um - scene.cells[0].x_um) for c in scene.cells)
        if abs(d - 28.0) < 1e-9:
            raise SolverDivergedError("Newton did not converge for the flow", reason=-6, iteration=25, step=3)
        if abs(d - 42.0) < 1e-9:
            raise MeshError("gmsh could not mesh the gap between the cells")
        return real(scene, **kw)

    monkeypatch.setattr(cellmap.fsi.scene, "simulate", faulty)
    lines = []
    cache = ResultCache(tmp_path / "cache")
    result = calibrate(_spec(), distances_um=[21.0, 24.0, 28.0, 34.0, 42.0], workers=1, cache=cache,
                       progress=False, log=lines.append)
    failed = result.record["failed_points"]
    assert [(f["d_um"], f["alpha_sim_deg"]) for f in failed] == [(28.0, 0.0), (42.0, 0.0)]
    assert "SolverDivergedError" in failed[0]["reason"] and "reason -6, iteration 25, step 3" in failed[0]["reason"]
    assert "MeshError" in failed[1]["reason"]
    assert result.pair_map.d_um.tolist() == [21.0, 24.0, 34.0]  # the sweep went on past 28 µm
    assert "NO DATA at d = 28 um" in result.pair_map.notes and "d = 42 um" in result.pair_map.notes
    assert sum("warning: point d = 28" in line for line in lines) == 1
    result.save(tmp_path / "m.csv")
    assert "NO DATA at d = 28 um" in PairMap.load(tmp_path / "m.csv").notes
    assert _assert_cache_intact(tmp_path / "cache") == 4  # failures are not cached
    monkeypatch.setattr(cellmap.fsi.scene, "simulate", real)
    again = calibrate(_spec(), distances_um=[21.0, 24.0, 28.0, 34.0, 42.0], workers=1, cache=cache, progress=False)
    assert again.record["computed"] == 2 and again.record["failed_points"] == []
    assert again.pair_map.d_um.tolist() == [21.0, 24.0, 28.0, 34.0, 42.0]


@pytest.mark.slow
def test_a_failed_isolated_reference_is_one_clear_error(tmp_path, monkeypatch):
    import cellmap.fsi.scene
    from cellmap.fsi.errors import SolverDivergedError
    from cellmap.calibration import CalibrationError

    def diverge(scene, **kw):
        raise SolverDivergedError("Newton did not converge", reason=-3, iteration=50)

    monkeypatch.setattr(cellmap.fsi.scene, "simulate", diverge)
    with pytest.raises(CalibrationError, match="isolated-cell reference run failed.*reason -3"):
        calibrate(_spec(), distances_um=[21.0, 30.0], workers=1, cache=ResultCache(tmp_path), progress=False)


@pytest.mark.slow
def test_a_real_divergence_of_the_reference_run_ends_the_calibration_cleanly(tmp_path):
    """No injection: a 1 Pa Neo-Hookean cell in two-way coupling really diverges (2D coarsest, ~10 s)."""
    done = subprocess.run([sys.executable, "-m", "cellmap.cli", "calibrate", "--dim", "2", "--mesh", "coarsest",
                           "--fidelity", "ns/nh/two-way", "--young-pa", "1", "--distances-um", "21,30",
                           "--workers", "1", "--no-progress", "--cache-dir", str(tmp_path / "cache"),
                           "-o", str(tmp_path / "m.csv")], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 1
    last = done.stderr.strip().splitlines()[-1]
    assert last.startswith("cellmap calibrate: error: the isolated-cell reference run failed")
    assert "SolverDivergedError" in last and "did not converge (reason" in last
    assert "Traceback" not in done.stderr
    assert not (tmp_path / "m.csv").exists() and not (tmp_path / "m.json").exists()
    assert _assert_cache_intact(tmp_path / "cache") == 0


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_an_interrupt_during_an_in_process_solve_prints_one_line(tmp_path, sig):
    """Ctrl-C (or SIGTERM) in the middle of a solve (--workers 1: in this process): no PETSc or __del__ noise."""
    cache = tmp_path / "cache"
    proc = subprocess.Popen(_command(cache, tmp_path / "m.csv", workers=1), cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not list(cache.glob("??/*.json")) and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    time.sleep(0.7)  # inside the next point's solve (a coarsest point takes about 2 s)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == (130 if sig == signal.SIGINT else 143), err
    lines = err.strip().splitlines()
    assert lines[0].startswith("rung ") and lines[-1] in ("cellmap: interrupted", "cellmap: terminated")
    assert len(lines) == 2, err
    _assert_cache_intact(cache)


@pytest.mark.parametrize("sig, code, line", [(signal.SIGTERM, 143, "cellmap: terminated"),
                                             (signal.SIGINT, 130, "cellmap: interrupted")])
def test_an_interrupt_wrapped_by_a_c_callback_still_reads_as_an_interrupt(tmp_path, capsys, monkeypatch, sig, code,
                                                                          line):
    """petsc4py turns a Python exception raised inside a solver callback into its "error code 101": the
    signal must still end the command as an interrupt, not as an error (seen once under load)."""
    from cellmap import cli
    from cellmap.cache import ResultCache as Cache

    def entries_interrupted_inside_c(self):
        try:
            os.kill(os.getpid(), sig)
            time.sleep(5)  # the handler raises here
        except KeyboardInterrupt:
            raise RuntimeError("error code 101") from None  # what the C layer hands back
        yield from ()

    monkeypatch.setattr(Cache, "entries", entries_interrupted_inside_c)
    assert cli.main(["cache", "list", "--cache-dir", str(tmp_path)]) == code
    assert capsys.readouterr().err.strip().splitlines() == [line]
    assert signal.getsignal(signal.SIGTERM) is not cli._on_signal  # handlers restored after the command


@pytest.mark.parametrize("sig, code, line", [(signal.SIGTERM, 143, "cellmap: terminated"),
                                             (signal.SIGINT, 130, "cellmap: interrupted")])
def test_an_interrupt_that_lands_in_a_finalizer_is_not_lost(tmp_path, capsys, monkeypatch, sig, code, line):
    """Python drops an exception raised inside __del__ (PETSc objects collected mid-solve): the signal is kept
    and raised again once the finalizer has returned, so the command still ends as interrupted, at once."""
    from cellmap import cli
    from cellmap.cache import ResultCache as Cache

    class Finalized:
        def __del__(self):
            os.kill(os.getpid(), sig)
            time.sleep(0.01)  # the handler runs here, inside the finalizer

    def entries_collecting_garbage(self):
        obj = Finalized()
        del obj
        time.sleep(5)  # the kept signal is raised here, from its retry timer
        yield from ()

    monkeypatch.setattr(Cache, "entries", entries_collecting_garbage)
    started = time.monotonic()
    assert cli.main(["cache", "list", "--cache-dir", str(tmp_path)]) == code
    assert time.monotonic() - started < 4
    assert capsys.readouterr().err.strip().splitlines() == [line]
    assert signal.getsignal(signal.SIGALRM) is not cli._on_signal
