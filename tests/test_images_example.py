"""The project's own example image: calibrated, reproducible, with the layout the README demo relies on,
and the real-image path end to end (BBBC039 through `cellmap segment`)."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from cellmap import cli
from cellmap.imageio import file_sha256, read_image
from cellmap.importers import import_labels
from cellmap.measure import measure_cells

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "make_example_image.py"


def _module():
    spec = importlib.util.spec_from_file_location("make_example_image", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def example(tmp_path_factory):
    folder = tmp_path_factory.mktemp("example")
    image_path, labels_path = _module().make_example_image(folder / "nuclei.tif", seed=0)
    return image_path, labels_path


def test_example_is_calibrated_and_its_labels_fit(example):
    image_path, labels_path = example
    image = read_image(image_path)
    assert image.pixel_size_um == pytest.approx(0.65) and image.pixel_size_source == "imagej"
    assert image.data.dtype == np.uint16 and image.data.max() <= 4095
    labels = import_labels(labels_path, shape=image.data.shape)
    inside, outside = image.data[labels > 0].astype(float), image.data[labels == 0].astype(float)
    assert inside.mean() > outside.mean() + 5 * outside.std()  # nuclei stand out of the noise


def test_example_layout_is_a_sparse_layer_with_pairs_rows_and_two_overlapping_pairs(example):
    image_path, labels_path = example
    cells = measure_cells(import_labels(labels_path), pixel_size_um=0.65)
    inner = cells[~cells["touches_border"]]
    assert 50 <= len(cells) <= 90 and cells["touches_border"].sum() >= 2
    assert inner["radius_um"].between(3.5, 7.0).all()
    xy = cells[["x_um", "y_um"]].to_numpy()
    tree = cKDTree(xy)
    distance = np.linalg.norm(xy[:, None] - xy[None], axis=-1)[np.triu_indices(len(xy), 1)]
    # two pairs of nearly touching nuclei (their 10 µm cells would overlap); every other pair clears 20 µm
    assert (distance < 20.0).sum() == 2
    assert ((distance >= 20.0) & (distance < 27.5)).sum() >= 8  # shielding pairs and row neighbours
    # rows along the flow (+x): chains of >= 4 cells, neighbours within 2 µm in y and 22-32 µm in x
    pairs = np.array(sorted(tree.query_pairs(r=33.0)))
    along = [(i, j) for i, j in pairs if abs(xy[i, 1] - xy[j, 1]) < 2.0 and 21.0 < abs(xy[i, 0] - xy[j, 0]) < 33.0]
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    graph = coo_matrix((np.ones(len(along)), tuple(np.array(along).T)), shape=(len(xy), len(xy)))
    _, component = connected_components(graph, directed=False)
    assert (np.bincount(component) >= 4).sum() >= 3


def test_example_is_reproducible_and_seeded(tmp_path, example):
    module = _module()
    again, _ = module.make_example_image(tmp_path / "a.tif", seed=0)
    other, _ = module.make_example_image(tmp_path / "b.tif", seed=1)
    assert file_sha256(again) == file_sha256(example[0])
    assert file_sha256(other) != file_sha256(example[0])


def test_example_segments_end_to_end(example, tmp_path, capsys):
    image_path, labels_path = example
    code = cli.main(["segment", str(image_path), "-o", str(tmp_path / "cells.csv"),
                     "--evaluate", str(labels_path), "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert code == 0 and summary["method"] == "nuclei"
    assert summary["pixel_size_source"] == "imagej"
    assert summary["evaluation"]["centroid_f1"] > 0.9


@pytest.mark.data
def test_bbbc039_through_segment_keeps_metamorph_calibration(shared_data, tmp_path, capsys):
    image = shared_data / "bbbc039" / "images" / "A02_s1.tif"
    mask = shared_data / "bbbc039" / "masks" / "A02_s1.png"
    code = cli.main(["segment", str(image), "-o", str(tmp_path / "cells.csv"), "--labels-out",
                     str(tmp_path / "labels.tif"), "--evaluate", str(mask), "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert code == 0
    assert summary["pixel_size_um"] == pytest.approx(0.645) and summary["pixel_size_source"] == "metamorph"
    meta = json.loads((tmp_path / "cells.csv.json").read_text())
    assert meta["image_sha256"] == file_sha256(image) and meta["image_shape"] == [520, 696]
    assert summary["n_cells"] > 0 and 0 <= summary["evaluation"]["ap50"] <= 1
