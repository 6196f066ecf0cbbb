"""The plotting process of ``cellmap analyze``: its call runs in a forked child, errors come back, an unused
child is reaped; and analyze's outputs are those of drawing here."""

import os
import threading

import pytest

from cellmap.plotting_process import PlottingProcess

pytestmark = pytest.mark.skipif(not hasattr(os, "fork"), reason="the plotting process forks")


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


def test_call_runs_in_a_child_process_and_returns_when_done(tmp_path):
    with PlottingProcess(_warm_up) as plotter:
        pid = plotter._pid
        assert pid is not None and pid != os.getpid()
        plotter.call(_write_pid, tmp_path / "out.txt", "written")
    child, text = (tmp_path / "out.txt").read_text(encoding="utf-8").split()
    assert int(child) == pid and text == "written"
    _no_zombie(pid)


def test_the_childs_exception_is_raised_here_with_its_message_and_traceback():
    with PlottingProcess(_warm_up) as plotter:
        pid = plotter._pid
        with pytest.raises(ValueError, match="no such column") as info:
            plotter.call(_fail, "no such column")
    assert any("in the plotting process" in note and "_fail" in note for note in info.value.__notes__)
    _no_zombie(pid)


def test_a_child_never_called_ends_when_closed():
    plotter = PlottingProcess(_warm_up)
    pid = plotter._pid
    plotter.close()
    _no_zombie(pid)


def test_with_other_threads_running_it_warms_up_in_a_thread_and_calls_here(tmp_path):
    stop = threading.Event()
    other = threading.Thread(target=stop.wait)
    other.start()
    try:
        with PlottingProcess(_warm_up) as plotter:
            assert plotter._pid is None
            plotter.call(_write_pid, tmp_path / "out.txt", "here")
    finally:
        stop.set()
        other.join()
    assert int((tmp_path / "out.txt").read_text(encoding="utf-8").split()[0]) == os.getpid()


def test_analyze_writes_the_same_overlay_with_or_without_the_process(example, tmp_path):
    """The forked plotting process changes nothing of what analyze writes: same PNG bytes, same table."""
    from cellmap import pipeline

    image, _ = example
    forked = tmp_path / "forked"
    pipeline.analyze(image, forked, no_simulate=True, say=lambda line: None)
    here = tmp_path / "here"
    stop = threading.Event()
    other = threading.Thread(target=stop.wait)  # another thread: analyze draws in this process
    other.start()
    try:
        pipeline.analyze(image, here, no_simulate=True, say=lambda line: None)
    finally:
        stop.set()
        other.join()
    for name in ("cells.csv", "overlay.png"):
        assert (forked / name).read_bytes() == (here / name).read_bytes(), name
    assert (forked / "overlay.svg").stat().st_size > 0
