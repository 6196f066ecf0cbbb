"""Never delete or overwrite what the user did not ask to (issue 10, item 0); no partial output; files get
the umask's permissions."""

import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from cellmap import cli
from cellmap.core.atomicio import write_text_atomic
from cellmap.cache import ResultCache
from cellmap.outdir import OutputFolderError, check_output_folder, remove_stale_temporaries
from cellmap.pipeline import OUTPUT_FILES
from tests.test_reliability_inputs import SYNTHETIC_MAP, assert_one_clean_error, nuclei_image, run

ROOT = Path(__file__).resolve().parents[1]


def _tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_analyze_never_empties_a_folder_holding_the_users_files(tmp_path, capsys):
    d = tmp_path / "d"
    d.mkdir()
    image = nuclei_image(d / "A02_s1.tif")
    (d / "notes.txt").write_text("n\n")
    before = _tree(d)
    code, _, err = run(capsys, "analyze", image, "--no-simulate", "-o", d)
    assert_one_clean_error(code, err, "analyze", "A02_s1.tif, notes.txt", "never deletes them")
    assert _tree(d) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d"], "no temporary folder left"


def test_a_folder_of_earlier_outputs_is_replaced_and_a_foreign_one_refused(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    for name in OUTPUT_FILES:
        (out / name).write_text("old")
    assert check_output_folder(out, OUTPUT_FILES) == out  # a previous run's outputs: may be replaced
    (out / "sub").mkdir()
    with pytest.raises(OutputFolderError, match="sub"):
        check_output_folder(out, OUTPUT_FILES)
    with pytest.raises(OutputFolderError, match="empty path"):
        check_output_folder("", OUTPUT_FILES)
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputFolderError, match="not a folder"):
        check_output_folder(tmp_path / "file", OUTPUT_FILES)


def test_stale_temporaries_of_dead_runs_are_removed_and_nothing_else(tmp_path):
    from cellmap.outdir import _host

    out = tmp_path / "out"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True)
    dead_pid = int(dead.stdout)
    stale = tmp_path / f".out.cellmap-tmp-{_host()}-{dead_pid}-abc"
    live = tmp_path / f".out.cellmap-tmp-{_host()}-{os.getpid()}-def"
    foreign = tmp_path / f".out.cellmap-tmp-{_host()}-{dead_pid}-ghi"  # holds a file cellmap never writes
    other_host = tmp_path / f".out.cellmap-tmp-elsewhere-{dead_pid}-jkl"
    for folder in (stale, live, foreign, other_host):
        folder.mkdir()
        (folder / "cells.csv").write_text("x")
    (foreign / "thesis.docx").write_text("mine")
    removed = remove_stale_temporaries(out, set(OUTPUT_FILES))
    assert removed == [stale]
    assert live.is_dir() and foreign.is_dir() and other_host.is_dir() and not stale.exists()


@pytest.mark.slow
def test_a_killed_analyze_leaves_a_temporary_that_the_next_run_removes(tmp_path):
    """SIGKILL while the outputs are being written; the rerun cleans the dead run's temporary folder."""
    import signal
    import time

    image = nuclei_image(tmp_path / "n.tif", size=512)
    cmd = [sys.executable, "-m", "cellmap.cli", "analyze", str(image), "--no-simulate", "-o", str(tmp_path / "out")]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if list(tmp_path.glob(".out.cellmap-tmp-*")):
            break
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    left = list(tmp_path.glob(".out.cellmap-tmp-*"))
    if not left:
        pytest.skip("the run finished before the kill (no temporary folder to clean)")
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert not list(tmp_path.glob(".out.cellmap-tmp-*"))
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted(OUTPUT_FILES)


def test_psi_into_a_folder_leaves_no_sidecar(tmp_path, capsys):
    (tmp_path / "cells.csv").write_text("x_um,y_um\n0,0\n30,0\n")
    (tmp_path / "out.csv").mkdir()
    code, _, err = run(capsys, "psi", tmp_path / "cells.csv", "--pair-map", SYNTHETIC_MAP, "-o", tmp_path / "out.csv")
    assert_one_clean_error(code, err, "psi", "is a folder")
    assert not (tmp_path / "out.json").exists()
    (tmp_path / "crit.csv").mkdir()
    code, _, err = run(capsys, "psi", tmp_path / "cells.csv", "--pair-map", SYNTHETIC_MAP, "-o", tmp_path / "o2.csv",
                       "--critical-area-out", tmp_path / "crit.csv")
    assert_one_clean_error(code, err, "psi", "crit.csv")
    assert not (tmp_path / "o2.csv").exists() and not (tmp_path / "o2.json").exists()


def test_segment_leaves_neither_labels_nor_table_when_one_output_cannot_be_written(tmp_path, capsys):
    image = nuclei_image(tmp_path / "n.tif")
    (tmp_path / "cells.csv").mkdir()
    code, _, err = run(capsys, "segment", image, "-o", tmp_path / "cells.csv", "--labels-out", tmp_path / "l.tif")
    assert_one_clean_error(code, err, "segment", "is a folder")
    assert not (tmp_path / "l.tif").exists()
    (tmp_path / "c2.csv.json").mkdir()  # the sidecar's place is taken
    code, _, err = run(capsys, "segment", image, "-o", tmp_path / "c2.csv", "--labels-out", tmp_path / "l.tif")
    assert_one_clean_error(code, err, "segment", "c2.csv.json")
    assert not (tmp_path / "l.tif").exists() and not (tmp_path / "c2.csv").exists()


def test_overlay_writes_every_format_or_none(tmp_path, capsys):
    image = nuclei_image(tmp_path / "n.tif")
    assert run(capsys, "segment", image, "-o", tmp_path / "cells.csv")[0] == 0
    (tmp_path / "fig.svg").mkdir()
    code, _, err = run(capsys, "overlay", tmp_path / "cells.csv", image, "--column", "area_um2", "-o",
                       tmp_path / "fig.png")
    assert_one_clean_error(code, err, "overlay", "fig.svg")
    assert not (tmp_path / "fig.png").exists() and not (tmp_path / "fig.pdf").exists()


def test_calibrate_checks_all_three_outputs_before_any_work(tmp_path, capsys):
    (tmp_path / "m.calibration.json").mkdir()
    code, _, err = run(capsys, "calibrate", "--dim", "2", "--mesh", "coarsest", "--cache-dir", tmp_path / "c",
                       "-o", tmp_path / "m.csv")
    assert_one_clean_error(code, err, "calibrate", "m.calibration.json")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.calibration.json"]


@pytest.mark.parametrize("argv", [["cache", "clear", "--cache-dir", ""], ["cache", "list", "--cache-dir", ""]])
def test_an_empty_cache_path_is_an_error_not_the_current_folder(tmp_path, capsys, monkeypatch, argv):
    monkeypatch.chdir(tmp_path)
    entry = ResultCache(tmp_path).put({"d_um": 1.0}, {"psi_mis": 0.9}, schema_version="1")
    code, _, err = run(capsys, *argv)
    assert_one_clean_error(code, err, "cache", "empty path")
    assert entry.path.exists()


@pytest.mark.parametrize("umask", [0o022, 0o002, 0o077])
def test_files_follow_the_umask(tmp_path, umask):
    old = os.umask(umask)
    try:
        write_text_atomic(tmp_path / "a.txt", "x")
        entry = ResultCache(tmp_path / "c").put({"d_um": 2.0}, {"psi_mis": 0.9}, schema_version="1")
        code = cli.main(["psi", str(_cells(tmp_path)), "--pair-map", str(SYNTHETIC_MAP), "-o", str(tmp_path / "o.csv")])
    finally:
        os.umask(old)
    assert code == 0
    expected = 0o666 & ~umask
    for path in (tmp_path / "a.txt", entry.path, tmp_path / "o.csv", tmp_path / "o.json"):
        assert stat.S_IMODE(path.stat().st_mode) == expected, path


def _cells(tmp_path: Path) -> Path:
    path = tmp_path / "cells.csv"
    path.write_text("x_um,y_um\n0,0\n30,0\n")
    return path


@pytest.mark.slow
def test_render_without_a_display_prints_no_vtk_line(tmp_path):
    """Off-screen rendering where there is no X server: the PNG, and nothing from VTK on stderr."""
    env = dict(os.environ)
    env.pop("DISPLAY", None)
    done = subprocess.run([sys.executable, "-m", "cellmap.cli", "simulate", "--dim", "2", "--mesh", "coarsest",
                           "--cells", "0,0", "25,0", "--render", str(tmp_path / "r.png")], cwd=ROOT,
                          capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "r.png").stat().st_size > 1000
    assert "X server" not in done.stderr and "vtk" not in done.stderr.lower()
