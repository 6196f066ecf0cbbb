"""Bad input anywhere (issue 10, item 2): one line on stderr saying what is wrong and what was expected, a
non-zero exit, no traceback, no partial file; flags are checked before any work."""

import json
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
import tifffile

from cellmap import cli
from cellmap.models.pair_map import PairMap

ROOT = Path(__file__).resolve().parents[1]
DATA = Path("/work/shared/data") if Path("/work/shared/data").is_dir() else ROOT.parent / "shared" / "data"
SYNTHETIC_MAP = ROOT / "examples" / "pair_map_synthetic.csv"


def run(capsys, *argv):
    """``cellmap ARGV`` in this process: (exit code, stdout, stderr lines)."""
    try:
        code = cli.main([str(a) for a in argv])
    except SystemExit as exc:  # argparse usage errors
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, [line for line in err.splitlines() if line.strip()]


def assert_one_clean_error(code, err, command, *fragments):
    assert code not in (0, None), "a bad input must exit non-zero"
    assert len(err) == 1, f"expected one line on stderr, got {err}"
    assert err[0].startswith(f"cellmap {command}: error:"), err[0]
    assert "Traceback" not in err[0]
    for fragment in fragments:
        assert fragment in err[0], (fragment, err[0])


def nuclei_image(path: Path, size=96) -> Path:
    rng = np.random.default_rng(0)
    image = rng.normal(10, 2, (size, size))
    yy, xx = np.mgrid[:size, :size]
    for cy, cx in ((20, 20), (20, 70), (70, 30), (65, 75)):
        image += 200 * (((yy - cy) ** 2 + (xx - cx) ** 2) < 49)
    tifffile.imwrite(path, np.clip(image, 0, 65535).astype(np.uint16), imagej=True, resolution=(1.0, 1.0),
                     metadata={"unit": "um"})
    return path


# ------------------------------------------------------------------------------------------------
# flags: checked before any work
# ------------------------------------------------------------------------------------------------

CAL = ["calibrate", "--dim", "2", "--mesh", "coarsest", "--fidelity", "ns/linear/one-way", "--no-progress"]


@pytest.mark.parametrize("extra, fragments", [
    (["--distances-um", "21,21,24"], ["21 µm twice", "distinct"]),
    (["--distances-um", "21"], ["at least two"]),
    (["--mesh", "bogus"], ["--mesh 'bogus'", "coarsest"]),
    (["--fidelity", "bogus"], ["--fidelity 'bogus'", "FLOW/SOLID/COUPLING"]),
    (["--fidelity", "ns/linear/sideways"], ["--fidelity", "one-way"]),
    (["--tolerance", "5"], ["--tolerance must lie in (0, 0.5)"]),
    (["--cache-dir", ""], ["empty path", "--cache-dir"]),
])
def test_calibrate_flags_are_refused_before_any_solve(tmp_path, capsys, extra, fragments):
    code, _, err = run(capsys, *CAL, *extra, "--cache-dir", tmp_path / "cache", "-o", tmp_path / "m.csv") \
        if "--cache-dir" not in extra else run(capsys, *CAL, *extra, "-o", tmp_path / "m.csv")
    assert_one_clean_error(code, err, "calibrate", *fragments)
    assert not any(p.name.startswith("rung") for p in tmp_path.iterdir())
    assert sorted(p.name for p in tmp_path.iterdir()) == [], "nothing may be written, not even the cache folder"


def test_workers_must_be_a_positive_count(tmp_path, capsys):
    code, _, err = run(capsys, *CAL, "--workers", "0", "-o", tmp_path / "m.csv")
    assert code == 2 and "must be >= 1" in err[-1]


@pytest.mark.parametrize("extra, fragments", [
    (["--mesh", "bogus"], ["--mesh 'bogus'"]),
    (["--fidelity", "bogus"], ["--fidelity 'bogus'"]),
    (["--tolerance", "5"], ["--tolerance"]),
    (["--threshold", "7"], ["--threshold must lie in (0, 1]"]),
    (["--cache-dir", ""], ["empty path"]),
])
def test_analyze_flags_are_refused_before_the_image_is_read(tmp_path, capsys, extra, fragments):
    # the image does not even exist: the flags are refused first
    code, _, err = run(capsys, "analyze", tmp_path / "absent.tif", "--no-simulate", *extra, "-o", tmp_path / "out")
    assert_one_clean_error(code, err, "analyze", *fragments)
    assert list(tmp_path.iterdir()) == []


def test_analyze_into_the_current_folder_is_refused_before_work(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "keep.txt").write_text("mine")
    for target in (".", str(tmp_path), ".."):
        code, _, err = run(capsys, "analyze", tmp_path / "absent.tif", "--no-simulate", "-o", target)
        assert_one_clean_error(code, err, "analyze", "current folder")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.txt"]


def test_absurd_numbers_get_a_clear_message(tmp_path, capsys):
    image = nuclei_image(tmp_path / "n.tif")
    code, _, err = run(capsys, "segment", image, "--pixel-size-um", "1e-6", "-o", tmp_path / "c.csv")
    assert_one_clean_error(code, err, "segment", "1e-06 µm", "expected 0.01 to 1000 µm")
    (tmp_path / "far.csv").write_text("x_um,y_um\n0,0\n1e300,0\n30,0\n")
    code, _, err = run(capsys, "psi", tmp_path / "far.csv", "--pair-map", SYNTHETIC_MAP)
    assert_one_clean_error(code, err, "psi", "beyond", "expected positions in µm")
    for bad in ("nan", "inf", "1e300"):
        code, _, err = run(capsys, "density", "--densities-per-mm2", bad)
        assert_one_clean_error(code, err, "density", "not a finite number")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["far.csv", "n.tif"]


# ------------------------------------------------------------------------------------------------
# images
# ------------------------------------------------------------------------------------------------


def test_a_truncated_tiff_is_one_line_naming_the_damage(tmp_path, capsys):
    source = nuclei_image(tmp_path / "whole.tif")
    data = source.read_bytes()
    for n, cut in enumerate((len(data) - 10, len(data) // 2, 200, 12)):
        bad = tmp_path / f"cut{n}.tif"
        bad.write_bytes(data[:cut])
        code, _, err = run(capsys, "segment", bad, "-o", tmp_path / "c.csv")
        assert_one_clean_error(code, err, "segment", f"cut{n}.tif")
        assert "list index out of range" not in err[0]
    assert not (tmp_path / "c.csv").exists()


@pytest.mark.data
@pytest.mark.skipif(not (DATA / "bbbc039").is_dir(), reason="the real images (../shared/data) are absent")
def test_a_truncated_real_tiff_is_one_clean_line(tmp_path, capsys):
    real = sorted((DATA / "bbbc039" / "images").glob("*.tif"))[0]
    (tmp_path / "t.tif").write_bytes(real.read_bytes()[:20000])
    code, _, err = run(capsys, "segment", tmp_path / "t.tif", "--pixel-size-um", "0.5", "-o", tmp_path / "c.csv")
    assert_one_clean_error(code, err, "segment", "t.tif", "truncated or damaged")


def _png_header_only(path: Path, width: int, height: int) -> Path:
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64))
                     + chunk(b"IEND", b""))
    return path


def test_png_size_limit_is_cellmaps_not_pillows(tmp_path, capsys):
    # 20000 x 20000 = 400 Mpx: beyond the promised 16384 x 16384, refused by cellmap with its own line
    big = _png_header_only(tmp_path / "big.png", 20000, 20000)
    code, _, err = run(capsys, "segment", big, "--pixel-size-um", "1", "-o", tmp_path / "c.csv")
    assert_one_clean_error(code, err, "segment", "16384 x 16384")
    # 190 Mpx (above Pillow's own 179 Mpx refusal, below the promise): read, no Pillow warning; the damaged
    # pixel data then gives cellmap's own message
    mid = _png_header_only(tmp_path / "mid.png", 13800, 13800)
    code, _, err = run(capsys, "segment", mid, "--pixel-size-um", "1", "-o", tmp_path / "c.csv")
    assert_one_clean_error(code, err, "segment", "mid.png")
    assert "DecompressionBomb" not in err[0] and "16384" not in err[0]


def test_a_label_id_on_two_blobs_is_refused(tmp_path, capsys):
    image = nuclei_image(tmp_path / "n.tif")
    labels = np.zeros((96, 96), np.uint16)
    labels[15:25, 15:25] = 3
    labels[60:70, 60:70] = 3  # the same id far away: its centroid would lie in empty space
    labels[15:25, 65:75] = 4
    tifffile.imwrite(tmp_path / "labels.tif", labels)
    code, _, err = run(capsys, "segment", image, "--method", "labels", "--import", tmp_path / "labels.tif",
                       "-o", tmp_path / "c.csv")
    assert_one_clean_error(code, err, "segment", "label 3 covers 2 separate regions")
    assert not (tmp_path / "c.csv").exists()


# ------------------------------------------------------------------------------------------------
# pair maps and their sidecars
# ------------------------------------------------------------------------------------------------


def _map_copy(tmp_path: Path, csv_edit=None, meta_edit=None) -> Path:
    csv_text = SYNTHETIC_MAP.read_text()
    meta = json.loads(SYNTHETIC_MAP.with_suffix(".json").read_text())
    if csv_edit:
        csv_text = csv_edit(csv_text)
    if meta_edit:
        meta_edit(meta)
    (tmp_path / "m.csv").write_text(csv_text)
    (tmp_path / "m.json").write_text(json.dumps(meta))
    return tmp_path / "m.csv"


def _first_psi_to(value: str):
    def edit(text: str) -> str:
        lines = text.splitlines()
        cols = lines[1].split(",")
        cols[2] = value
        lines[1] = ",".join(cols)
        return "\n".join(lines) + "\n"
    return edit


@pytest.mark.parametrize("csv_edit, meta_edit, fragment", [
    (_first_psi_to("1.6"), None, "expected at most 1.5"),
    (_first_psi_to("1e6"), None, "expected at most 1.5"),
    (None, lambda m: m.update(psi_reaches_one=["false"] * 99), "JSON booleans"),
    (None, lambda m: m.update(psi_reaches_one="false"), "JSON booleans"),
    (None, lambda m: m.update(version=True), "a whole number"),
    (None, lambda m: m.update(version="1"), "a whole number"),
    (None, lambda m: m.update(version=1.0), "a whole number"),
    (None, lambda m: m.pop("version"), "\"version\": 1"),
    (None, lambda m: m.pop("format"), "\"format\": 'cellmap-pair-map'"),
    (None, lambda m: m.update(stiffness_pa="10 kPa"), "a positive number or null"),
    (None, lambda m: m.update(produced_by=7), "expected text"),
    (None, lambda m: m.update(flow=[1, 2]), "an object of numbers and text"),
])
def test_bad_pair_maps_are_refused_with_one_line(tmp_path, capsys, csv_edit, meta_edit, fragment):
    path = _map_copy(tmp_path, csv_edit, meta_edit)
    (tmp_path / "cells.csv").write_text("x_um,y_um\n0,0\n30,0\n")
    code, _, err = run(capsys, "psi", tmp_path / "cells.csv", "--pair-map", path, "-o", tmp_path / "out.csv")
    assert_one_clean_error(code, err, "psi", fragment)
    assert not (tmp_path / "out.csv").exists() and not (tmp_path / "out.json").exists()


def test_the_shipped_maps_still_load():
    for path in [SYNTHETIC_MAP, *sorted((ROOT / "cellmap" / "data").glob("pair_map_*.csv"))]:
        assert PairMap.load(path).d_um.size >= 2
