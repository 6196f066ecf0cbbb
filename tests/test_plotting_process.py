"""The plotting process of ``cellmap analyze``: its call runs in a forked child, errors come back, an unused
child is reaped; and analyze's outputs are those of drawing here.

The fork is taken only when no other thread runs; a test session may have some left (tqdm's monitor), so the
checks of the forked path run in a fresh interpreter."""

import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from cellmap.plotting_process import PlottingProcess

pytestmark = pytest.mark.skipif(not hasattr(os, "fork"), reason="the plotting process forks")
ROOT = Path(__file__).resolve().parents[1]


def _write_pid(path, text):
    with open(path, "w", encoding="utf-8") as f:
        f.write(f"{os.getpid()} {text}")


def _fail(message):
    raise ValueError(message)


def _warm_up():
    pass


def _no_zombie(pid):
    with pytest.raises(ChildProcessError):
        os.waitpid(pid, os.WNOHANG)


def _fresh(code: str, *args: str) -> list[str]:
    """Run ``code`` (with this module's helpers imported) in a new interpreter; its stdout lines."""
    prelude = ("import os, sys\nsys.path.insert(0, sys.argv[1])\n"
               "from tests.test_plotting_process import _write_pid, _fail, _warm_up\n"
               "from cellmap.plotting_process import PlottingProcess\n")
    done = subprocess.run([sys.executable, "-c", prelude + code, str(ROOT), *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    return done.stdout.split()


def test_call_runs_in_a_child_process_and_returns_when_done(tmp_path):
    out = tmp_path / "out.txt"
    parent, child, reaped = _fresh(
        "with PlottingProcess(_warm_up) as plotter:\n"
        "    pid = plotter._pid\n"
        "    assert pid is not None and pid != os.getpid()\n"
        "    plotter.call(_write_pid, sys.argv[2], 'written')\n"
        "try:\n"
        "    os.waitpid(pid, os.WNOHANG); reaped = 'no'\n"
        "except ChildProcessError:\n"
        "    reaped = 'yes'\n"
        "print(os.getpid(), pid, reaped)\n", str(out))
    writer, text = out.read_text(encoding="utf-8").split()
    assert writer == child != parent and text == "written" and reaped == "yes"


def test_the_childs_exception_is_raised_here_with_its_message_and_traceback():
    forked, caught = _fresh(
        "with PlottingProcess(_warm_up) as plotter:\n"
        "    forked = plotter._pid is not None\n"
        "    try:\n"
        "        plotter.call(_fail, 'no such column')\n"
        "    except ValueError as exc:\n"
        "        caught = str(exc) == 'no such column' and any('in the plotting process' in n and '_fail' in n\n"
        "                                                        for n in exc.__notes__)\n"
        "print(forked, caught)\n")
    assert forked == "True" and caught == "True"


def test_a_child_never_called_ends_when_closed():
    forked, reaped = _fresh(
        "plotter = PlottingProcess(_warm_up)\n"
        "pid = plotter._pid\n"
        "plotter.close()\n"
        "try:\n"
        "    os.waitpid(pid, os.WNOHANG); reaped = 'no'\n"
        "except ChildProcessError:\n"
        "    reaped = 'yes'\n"
        "print(pid is not None, reaped)\n")
    assert forked == "True" and reaped == "yes"


def _with_another_thread(function, *args):
    stop = threading.Event()
    other = threading.Thread(target=stop.wait)
    other.start()
    try:
        return function(*args)
    finally:
        stop.set()
        other.join()


def test_with_other_threads_running_it_warms_up_in_a_thread_and_calls_here(tmp_path):
    def run():
        with PlottingProcess(_warm_up) as plotter:
            assert plotter._pid is None
            plotter.call(_write_pid, tmp_path / "out.txt", "here")

    _with_another_thread(run)
    assert int((tmp_path / "out.txt").read_text(encoding="utf-8").split()[0]) == os.getpid()


def test_an_error_in_the_thread_fallback_is_raised_as_is():
    def run():
        with PlottingProcess(_warm_up) as plotter:
            plotter.call(_fail, "bad figure")

    with pytest.raises(ValueError, match="bad figure"):
        _with_another_thread(run)


def test_analyze_writes_the_same_overlay_with_or_without_the_process(example, tmp_path):
    """The forked plotting process changes nothing of what analyze writes: same PNG bytes, same table."""
    from cellmap import pipeline

    image, _ = example
    forked = tmp_path / "forked"
    _fresh("from cellmap import pipeline\n"
           "pipeline.analyze(sys.argv[2], sys.argv[3], no_simulate=True, say=lambda line: None)\n",
           str(image), str(forked))
    here = tmp_path / "here"
    _with_another_thread(lambda: pipeline.analyze(image, here, no_simulate=True, say=lambda line: None))
    for name in ("cells.csv", "overlay.png"):
        assert (forked / name).read_bytes() == (here / name).read_bytes(), name
    assert (forked / "overlay.svg").stat().st_size > 0
