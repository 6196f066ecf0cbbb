"""Honest output files: the format their name says (CSV or Parquet, figures), modes from the umask."""

import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _cli(*args, umask: int | None = None, prelude: str = ""):
    code = ("import os, sys\n" + (prelude + "\n" if prelude else "")
            + ("" if umask is None else f"os.umask({umask})\n")
            + f"from cellmap.cli import main\nsys.exit(main({[str(a) for a in args]!r}))")
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_segment_writes_real_parquet_with_the_same_rows_as_csv(example, tmp_path):
    pytest.importorskip("pyarrow")
    image, _ = example
    assert _cli("segment", image, "-o", tmp_path / "c.parquet").returncode == 0
    assert _cli("segment", image, "-o", tmp_path / "c.csv").returncode == 0
    assert (tmp_path / "c.parquet").read_bytes()[:4] == b"PAR1"  # the Parquet magic, not CSV text
    from_parquet = pd.read_parquet(tmp_path / "c.parquet")
    from_csv = pd.read_csv(tmp_path / "c.csv")
    assert list(from_parquet.columns) == list(from_csv.columns) and len(from_parquet) == len(from_csv) > 10
    np.testing.assert_allclose(from_parquet["x_um"], from_csv["x_um"], rtol=1e-7)
    meta = json.loads((tmp_path / "c.parquet.json").read_text())
    assert meta["method"] == "nuclei" and meta["pixel_size_um"] == pytest.approx(0.65)
    # overlay reads the Parquet table like the CSV one
    done = _cli("overlay", tmp_path / "c.parquet", image, "--column", "area_um2", "-o", tmp_path / "f.png")
    assert done.returncode == 0, done.stderr


def test_an_unknown_table_suffix_or_a_missing_pyarrow_is_one_line_and_no_work(example, tmp_path):
    image, _ = example
    done = _cli("segment", image, "-o", tmp_path / "cells.xlsx")
    assert done.returncode == 1 and done.stderr.count("\n") == 1 and ".csv, .parquet" in done.stderr
    blocked = "sys.modules['pyarrow'] = None; import importlib.util; importlib.util.find_spec = " \
              "(lambda f: lambda name, *a: None if name == 'pyarrow' else f(name, *a))(importlib.util.find_spec)"
    done = _cli("segment", image, "-o", tmp_path / "cells.parquet", prelude=blocked)
    assert done.returncode == 1 and done.stderr.count("\n") == 1
    assert "pyarrow" in done.stderr and "cellmap[parquet]" in done.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_overlay_refuses_a_figure_name_of_another_format(example, tmp_path):
    image, _ = example
    assert _cli("segment", image, "-o", tmp_path / "c.csv").returncode == 0
    done = _cli("overlay", tmp_path / "c.csv", image, "--column", "area_um2", "-o", tmp_path / "x.tiff")
    assert done.returncode == 1 and "x.png, x.svg, x.pdf" in done.stderr and "x.tiff" in done.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.csv", "c.csv.json"]


@pytest.mark.parametrize("umask, expected", [(0o022, 0o644), (0o077, 0o600)])
def test_output_files_get_the_modes_of_the_umask(example, tmp_path, umask, expected):
    image, _ = example
    out = tmp_path / "a"
    assert _cli("segment", image, "-o", tmp_path / "c.csv", "--labels-out", tmp_path / "l.tif",
                umask=umask).returncode == 0
    assert _cli("overlay", tmp_path / "c.csv", image, "--column", "area_um2", "-o", tmp_path / "f.png",
                umask=umask).returncode == 0
    assert _cli("analyze", image, "--no-simulate", "-o", out, umask=umask).returncode == 0
    files = [tmp_path / n for n in ("c.csv", "c.csv.json", "l.tif", "f.png", "f.svg", "f.pdf")]
    files += sorted(out.iterdir())
    assert {f.name: oct(_mode(f)) for f in files} == {f.name: oct(expected) for f in files}
    assert _mode(out) == 0o777 & ~umask
