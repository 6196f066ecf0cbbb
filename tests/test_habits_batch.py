"""`cellmap analyze` on many images: folders, globs, time-lapse frames, parallel, resumable, one pooled table."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import tifffile

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "examples"))


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "cellmap.cli", *map(str, args)], cwd=ROOT, capture_output=True,
                          text=True)


@pytest.fixture(scope="module")
def images(tmp_path_factory) -> Path:
    """Two different synthetic images in a folder and a three-frame ImageJ time-lapse beside it."""
    from make_example_image import PIXEL_SIZE_UM, synthesise_nuclei

    folder = tmp_path_factory.mktemp("batch")
    (folder / "imgs").mkdir()
    calibration = {"resolution": (1 / PIXEL_SIZE_UM, 1 / PIXEL_SIZE_UM), "imagej": True}
    frames = []
    for seed in (1, 2, 3):
        image, _ = synthesise_nuclei(seed=seed)
        frames.append(image)
        if seed < 3:
            tifffile.imwrite(folder / "imgs" / f"well_{seed}.tif", image, metadata={"unit": "um"}, **calibration)
    tifffile.imwrite(folder / "movie.tif", np.stack(frames), metadata={"unit": "um", "axes": "TYX"}, **calibration)
    return folder


@pytest.fixture(scope="module")
def folder_batch(images):
    out = images / "out"
    done = _cli("analyze", images / "imgs", "--no-simulate", "--workers", "2", "-o", out, "--json")
    assert done.returncode == 0, done.stderr
    return out, json.loads(done.stdout)


def test_a_folder_gives_per_image_outputs_and_one_pooled_table(images, folder_batch):
    out, summary = folder_batch
    assert summary["n_images"] == 2 and summary["n_done_now"] == 2 and summary["n_failed"] == 0
    assert sorted(p.name for p in out.iterdir()) == ["batch.json", "cells.csv", "summary.csv", "well_1", "well_2"]
    pooled = pd.read_csv(out / "cells.csv")
    assert list(pooled.columns[:3]) == ["image", "frame", "id"] and pooled["frame"].isna().all()
    per_image = {name: pd.read_csv(out / name / "cells.csv") for name in ("well_1", "well_2")}
    assert len(pooled) == sum(len(t) for t in per_image.values()) == summary["n_cells"]
    for name, table in per_image.items():
        rows = pooled[pooled["image"].str.endswith(f"{name}.tif")].drop(columns=["image", "frame"])
        pd.testing.assert_frame_equal(rows.reset_index(drop=True), table)
    # each subfolder is exactly what `analyze` writes for that image alone
    alone = images / "alone"
    assert _cli("analyze", images / "imgs" / "well_2.tif", "--no-simulate", "-o", alone).returncode == 0
    pd.testing.assert_frame_equal(pd.read_csv(alone / "cells.csv"), per_image["well_2"])
    table = pd.read_csv(out / "summary.csv")
    assert table["status"].tolist() == ["done", "done"]
    assert table["n_cells"].tolist() == [len(per_image["well_1"]), len(per_image["well_2"])]
    np.testing.assert_allclose(table["psi_median"], [per_image[n]["psi"].median() for n in ("well_1", "well_2")],
                               rtol=1e-5)


def test_a_rerun_redoes_nothing_done_with_the_same_settings(images, folder_batch):
    from cellmap.batch import is_done, plan_batch
    from cellmap.pipeline import AnalysisSettings

    out, _ = folder_batch
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("*/run.json")}
    done = _cli("analyze", images / "imgs", "--no-simulate", "-o", out, "--json")
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    assert summary["n_done_before"] == 2 and summary["n_done_now"] == 0
    assert {p: p.stat().st_mtime_ns for p in out.glob("*/run.json")} == stamps
    assert len(pd.read_csv(out / "cells.csv")) == summary["n_cells"] > 0
    item = plan_batch([str(images / "imgs")], frame=None)[0]
    assert is_done(item, out, AnalysisSettings(no_simulate=True, workers=4))  # processes do not change results
    assert not is_done(item, out, AnalysisSettings(no_simulate=True, threshold=0.9))


def test_every_frame_of_a_time_lapse(images):
    out = images / "movie-out"
    done = _cli("analyze", images / "movie.tif", "--frame", "all", "--no-simulate", "-o", out, "--no-progress")
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == ["movie_t0000", "movie_t0001", "movie_t0002"]
    pooled = pd.read_csv(out / "cells.csv")
    assert sorted(pooled["frame"].unique()) == [0, 1, 2]
    for t in range(3):
        run = json.loads((out / f"movie_t{t:04d}" / "run.json").read_text())
        assert run["settings"]["frame"] == t
    # the frames are different images: frame 1 is the same cells as well_2
    well_2 = pd.read_csv(images / "out" / "well_2" / "cells.csv") if (images / "out").exists() else None
    if well_2 is not None:
        assert (pooled["frame"] == 1).sum() == len(well_2)


def test_a_bad_image_fails_alone_and_is_retried(images, tmp_path):
    for name in ("a.tif", "b.tif"):
        (tmp_path / name).write_bytes((images / "imgs" / "well_1.tif").read_bytes())
    (tmp_path / "c.tif").write_bytes(b"not an image")
    out = tmp_path / "out"
    done = _cli("analyze", str(tmp_path / "*.tif"), "--no-simulate", "-o", out, "--no-progress")
    assert done.returncode == 1
    assert "c.tif: error: not a TIFF" in done.stderr or "c.tif: error:" in done.stderr
    assert done.stderr.strip().splitlines()[-1].startswith("cellmap analyze: error: 1 of 3 images failed")
    table = pd.read_csv(out / "summary.csv")
    assert table["status"].tolist() == ["done", "done", "failed"] and table["error"].iloc[2]
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == ["a", "b"]
    (tmp_path / "c.tif").write_bytes((images / "imgs" / "well_2.tif").read_bytes())
    done = _cli("analyze", str(tmp_path / "*.tif"), "--no-simulate", "-o", out, "--no-progress", "--json")
    summary = json.loads(done.stdout)
    assert done.returncode == 0 and summary["n_done_before"] == 2 and summary["n_done_now"] == 1


def test_a_batch_folder_with_foreign_files_is_refused_before_work(images, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    done = _cli("analyze", images / "imgs", "--no-simulate", "-o", out)
    assert done.returncode == 1 and "notes.txt" in done.stderr and done.stderr.count("\n") == 1
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    done = _cli("analyze", images / "imgs" / "well_1.tif", tmp_path / "nothing-here", "--no-simulate", "-o",
                tmp_path / "o2")
    assert done.returncode == 1 and "no such image, folder or pattern" in done.stderr
    assert not (tmp_path / "o2").exists()
