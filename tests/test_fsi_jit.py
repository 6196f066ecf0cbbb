"""The JIT cache survives killed runs (fsi/jit.py): a compile left unfinished by a dead process is redone, a
live one is waited for, and real runs killed mid-compile on a cold cache never break the next run."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SIMULATE = [sys.executable, "-m", "cellmap.cli", "simulate", "--dim", "2", "--mesh", "coarsest", "--cells", "0,0",
            "25,0", "--json"]


def _unfinished(jit_dir: Path) -> list[Path]:
    """The modules being compiled right now, or left unfinished: a ``.c`` without its ``.c.cached`` marker."""
    return [c for c in jit_dir.glob("*.c") if not c.with_suffix(".c.cached").exists()]


def _mass_form(cache_dir: Path):
    import cellmap.fsi.jit  # noqa: F401  (first)
    import ufl
    from dolfinx import fem, mesh
    from mpi4py import MPI

    msh = mesh.create_unit_square(MPI.COMM_SELF, 2, 2)
    V = fem.functionspace(msh, ("Lagrange", 3))  # a degree no other test compiles
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    return fem.form(ufl.inner(u, v) * ufl.dx, jit_options={"cache_dir": str(cache_dir), "timeout": 60})


def test_the_jit_cache_is_cellmaps_own_folder(monkeypatch):
    import cellmap.fsi.jit  # first: it imports dolfinx_solver
    import dolfinx.jit

    assert dolfinx.jit.get_options()["cache_dir"] == cellmap.fsi.jit.jit_cache_dir()
    monkeypatch.setenv(cellmap.fsi.jit.JIT_DIR_ENV_VAR, "/some/where")
    assert cellmap.fsi.jit.jit_cache_dir() == Path("/some/where")


@pytest.mark.slow
def test_a_compile_left_unfinished_by_a_dead_process_is_compiled_again(tmp_path, capfd):
    _mass_form(tmp_path / "learn")
    (c_file,) = (tmp_path / "learn").glob("*.c")
    stale = tmp_path / "stale"
    stale.mkdir()
    (stale / c_file.name).write_text("/* half a file */")  # what a SIGKILL mid-compile leaves
    started = time.monotonic()
    form = _mass_form(stale)
    assert form is not None and time.monotonic() - started < 30  # not the 60 s timeout
    assert (stale / c_file.name).with_suffix(".c.cached").exists()
    assert "removed a JIT compile left unfinished by a killed run" in capfd.readouterr().err


@pytest.mark.slow
def test_a_live_compiler_is_waited_for_and_not_robbed(tmp_path):
    _mass_form(tmp_path / "learn")
    (c_file,) = (tmp_path / "learn").glob("*.c")
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / c_file.name).write_text("")
    lock = busy / c_file.name.replace(".c", ".lock")
    # another process "compiling": it holds the module's lock for 3 s, then dies without finishing
    holder = subprocess.Popen([sys.executable, "-c", "import fcntl, os, sys, time; fd = os.open(sys.argv[1], "
                               "os.O_RDWR | os.O_CREAT); fcntl.flock(fd, fcntl.LOCK_EX); print(1, flush=True); "
                               "time.sleep(3)", str(lock)], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "1"
    started = time.monotonic()
    _mass_form(busy)
    waited = time.monotonic() - started
    holder.communicate(timeout=30)
    assert waited > 2.0, f"took over a live compiler's module after {waited:.2f} s"
    assert (busy / c_file.name).with_suffix(".c.cached").exists()


def _kill_mid_compile(jit_dir: Path, env: dict, sig: signal.Signals) -> bool:
    """Start a cold solver run and kill it while a module is being compiled; True if the kill hit a compile."""
    proc = subprocess.Popen(SIMULATE, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while not _unfinished(jit_dir) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    proc.send_signal(sig)
    proc.wait(timeout=60)
    return bool(_unfinished(jit_dir))


@pytest.mark.slow
def test_real_runs_killed_mid_compile_on_a_cold_cache_never_break_the_next_run(tmp_path):
    jit_dir = tmp_path / "jit"
    env = os.environ | {"CELLMAP_JIT_DIR": str(jit_dir), "CELLMAP_CACHE_DIR": str(tmp_path / "cache")}
    hits = [_kill_mid_compile(jit_dir, env, signal.SIGKILL) for _ in range(3)]
    assert any(hits), "no kill came while a module was being compiled"  # the dangerous moment was hit
    done = subprocess.run(SIMULATE, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert '"psi_mis"' in done.stdout or "psi" in done.stdout
    assert not _unfinished(jit_dir)
    assert "removed a JIT compile left unfinished by a killed run" in done.stderr


@pytest.mark.slow
def test_killing_one_of_two_cold_runs_leaves_the_other_to_finish(tmp_path):
    jit_dir = tmp_path / "jit"
    env = os.environ | {"CELLMAP_JIT_DIR": str(jit_dir), "CELLMAP_CACHE_DIR": str(tmp_path / "cache")}
    victim = subprocess.Popen(SIMULATE, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    survivor = subprocess.Popen(SIMULATE, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
    deadline = time.monotonic() + 120
    while not _unfinished(jit_dir) and victim.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    victim.send_signal(signal.SIGKILL)
    victim.wait(timeout=60)
    out, err = survivor.communicate(timeout=600)
    assert survivor.returncode == 0, err[-2000:]
    assert not _unfinished(jit_dir)
