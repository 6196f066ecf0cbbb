"""`cellmap analyze --method labels|points --import FILE`: ψ for the cells of another tool (Cellpose, StarDist)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import tifffile

from cellmap.pipeline import AnalysisSettings, AnalyzeError, analyze

ROOT = Path(__file__).resolve().parents[1]


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "cellmap.cli", *map(str, args)], cwd=ROOT, capture_output=True,
                          text=True)


def test_analyze_takes_imported_labels_and_records_the_file(example, tmp_path):
    image, labels = example
    out = tmp_path / "labels"
    done = _cli("analyze", image, "--method", "labels", "--import", labels, "--no-simulate", "--json", "-o", out)
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    truth = tifffile.imread(labels)
    cells = pd.read_csv(out / "cells.csv")
    assert summary["method"] == "labels" and len(cells) == len(np.unique(truth[truth > 0]))
    assert cells["psi"].notna().all()
    run = json.loads((out / "run.json").read_text())
    import hashlib

    assert run["segmentation"]["settings"]["import_sha256"] == hashlib.sha256(labels.read_bytes()).hexdigest()


def test_imported_points_at_the_label_centroids_get_the_same_psi(example, tmp_path):
    image, labels = example
    by_labels = analyze(image, tmp_path / "a", no_simulate=True, method="labels", import_path=str(labels),
                        say=lambda s: None)
    table = pd.read_csv(tmp_path / "a" / "cells.csv")
    points = tmp_path / "points.csv"
    table[["id", "x_um", "y_um"]].to_csv(points, index=False)
    by_points = analyze(image, tmp_path / "b", no_simulate=True, method="points", import_path=str(points),
                        say=lambda s: None)
    got = pd.read_csv(tmp_path / "b" / "cells.csv")
    assert by_points["method"] == "points" and by_points["n_cells"] == by_labels["n_cells"]
    np.testing.assert_allclose(got["psi"], table["psi"], rtol=1e-6)  # cells.csv keeps 6-7 digits
    assert (tmp_path / "b" / "overlay.png").stat().st_size > 0  # no labels: cells drawn as dots


def test_method_and_import_must_go_together(example, tmp_path):
    image, labels = example
    done = _cli("analyze", image, "--method", "labels", "--no-simulate", "-o", tmp_path / "x")
    assert done.returncode == 1 and done.stderr.count("\n") == 1 and "--import" in done.stderr
    done = _cli("analyze", image, "--method", "nuclei", "--import", labels, "--no-simulate", "-o", tmp_path / "x")
    assert done.returncode == 1 and "--import" in done.stderr
    assert not (tmp_path / "x").exists()
    with pytest.raises(AnalyzeError) as caught:
        AnalysisSettings(method="points")
    assert caught.value.parameters == ("method", "import_path")


def test_points_without_radius_have_no_outline_footprints(example, tmp_path):
    image, _ = example
    points = tmp_path / "p.csv"
    pd.DataFrame({"x_um": [20.0, 60.0], "y_um": [20.0, 20.0]}).to_csv(points, index=False)
    with pytest.raises(AnalyzeError, match="no.*radi|radii"):
        analyze(image, tmp_path / "o", no_simulate=True, method="points", import_path=str(points), shape="auto",
                say=lambda s: None)
    assert not (tmp_path / "o").exists()


def test_cells_left_without_psi_are_said_everywhere_and_a_run_with_none_fails(example, tmp_path):
    """Issue 12: a run that leaves cells without ψ says so on stderr, in cells.csv (psi_model) and in run.json;
    a run where no cell gets one exits non-zero with one line and writes nothing."""
    image, _ = example
    points = tmp_path / "p.csv"
    # two nuclei 1 µm apart (an overlap beyond the physical limit) and a lone cell
    pd.DataFrame({"x_um": [20.0, 21.0, 80.0], "y_um": [20.0, 20.0, 60.0]}).to_csv(points, index=False)
    out = tmp_path / "some"
    done = _cli("analyze", image, "--method", "points", "--import", points, "--no-simulate", "-o", out)
    assert done.returncode == 0, done.stderr
    assert "2 of 3 cells have no ψ" in done.stderr
    cells = pd.read_csv(out / "cells.csv")
    assert cells["psi"].isna().sum() == 2 and np.isfinite(cells["psi"]).sum() == 1
    assert cells["psi_model"].str.startswith("none: overlaps a cell 1 µm away").sum() == 2
    run = json.loads((out / "run.json").read_text())
    assert run["summary"]["n_without_psi"] == 2
    pd.DataFrame({"x_um": [20.0, 21.0], "y_um": [20.0, 20.0]}).to_csv(points, index=False)
    done = _cli("analyze", image, "--method", "points", "--import", points, "--no-simulate", "-o", tmp_path / "none")
    assert done.returncode == 1 and done.stderr.count("\n") == 1 and "no cell got a ψ" in done.stderr
    assert not (tmp_path / "none").exists()
