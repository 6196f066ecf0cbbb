"""The flow network: its target (heat flows), how the flow turns with the image, instances from flows, and
(where torch is installed) reproducible training and `cellmap train --kind flows`."""

import json

import numpy as np
import pytest
import tifffile

from cellmap import cli
from cellmap.metrics import evaluate, read_ground_truth
from cellmap.segmentation import SegmentationError
from cellmap.segmentation_flows import (FlowModel, follow_flows, labels_from_flows, resolve_flow_settings,
                                        transform_maps)
from cellmap.segmentation import segment
from cellmap.segmentation_learned import (DEFAULT_MODEL_PATH, ModelError, load_model, resample_labels, segment_learned,
                                          sidecar_path)
from cellmap.segmentation_synthetic import phase_scene
from cellmap.training_flows import heat_flows

PX = 0.87
TINY = {"steps": 30, "batch_size": 2, "crop_px": 64, "base_channels": 4}


def _thin_touching_cells() -> np.ndarray:
    """Three long cells 4 px wide lying side by side, touching along their length, and a round one."""
    labels = np.zeros((80, 120), np.int32)
    for k in range(3):
        labels[10 + 4 * k:14 + 4 * k, 10:100] = k + 1
    rows, cols = np.ogrid[:80, :120]
    labels[(rows - 55) ** 2 + (cols - 60) ** 2 < 12 ** 2] = 4
    return labels


def _perfect_maps(labels: np.ndarray) -> np.ndarray:
    return np.concatenate([(labels > 0).astype(np.float32)[None], heat_flows(labels)])


def test_heat_flows_are_unit_vectors_inside_cells_and_zero_outside():
    labels = _thin_touching_cells()
    flow = heat_flows(labels)
    norm = np.hypot(flow[0], flow[1])
    # unit vectors, but for the odd pixel (the medoid) where the gradient is a rounding error
    assert norm.max() <= 1 + 1e-6 and (np.abs(norm[labels > 0] - 1) < 1e-5).sum() >= (labels > 0).sum() - 4
    assert (flow[:, labels == 0] == 0).all()
    # across the shared outline of two touching cells the flows point away from each other (each to its own
    # cell's middle): row 13 is cell 1's last row, row 14 cell 2's first
    assert (flow[0, 13, 20:90] < 0).all() and (flow[0, 14, 20:90] > 0).all()


def test_following_perfect_flows_recovers_thin_touching_cells():
    # The end points of the 4 px wide cells fill two rows each, 2 rows apart: clusters not dilated keep them
    # apart, a radius of 1 joins them (which is why the radius is chosen on the training images, where cells
    # are wider on the working grid).
    labels = _thin_touching_cells()
    found = labels_from_flows(_perfect_maps(labels), THIN)
    score = evaluate(found, labels)
    assert score["centroid_f1"] == 1.0 and score["ap50"] == 1.0
    assert labels_from_flows(_perfect_maps(labels), {**THIN, "cluster_radius_px": 1}).max() == 2


THIN = {"working_pixel_um": 1.0, "min_area_um2": 10, "cluster_radius_px": 0}


@pytest.mark.data
def test_following_the_true_flows_of_a_real_training_mask_recovers_it(shared_data):
    # usiigaci-train set2 (cells of every shape, many touching) on the working grid: the representation itself
    # loses almost nothing (measured 0.991 / 0.982), so what the model misses is the network's error.
    truth = read_ground_truth(shared_data / "usiigaci-train" / "set2" / "instances_ids.png")
    small = resample_labels(truth, (593, 594))
    score = evaluate(labels_from_flows(_perfect_maps(small), {}), small)
    assert score["centroid_f1"] >= 0.98 and score["ap50"] >= 0.97


@pytest.mark.parametrize("turns, mirror", [(1, False), (2, False), (3, False), (0, True), (1, True)])
def test_the_flow_turns_with_the_image(turns, mirror):
    # the target of the turned mask is the turned target (the components turned too), up to the few pixels
    # where the heat map's gradient is a rounding error; cells of odd sizes about a whole pixel, so that each
    # has one medoid in every orientation
    labels = np.zeros((80, 120), np.int32)
    rows, cols = np.ogrid[:80, :120]
    labels[(rows - 30) ** 2 + (cols - 50) ** 2 <= 10 ** 2] = 1
    labels[57:64, 80:101] = 2
    labels[64:75, 90:95] = 3
    turned_labels = np.rot90(labels, turns)
    turned_labels = turned_labels[:, ::-1] if mirror else turned_labels
    expected = _perfect_maps(np.ascontiguousarray(turned_labels))
    got = transform_maps(_perfect_maps(labels), turns, mirror)
    close = np.isclose(got, expected, atol=1e-4).all(axis=0)
    assert close.mean() > 0.995


def test_follow_flows_moves_points_along_the_flow_and_keeps_them_inside():
    flow = np.zeros((2, 6, 8), np.float32)
    flow[1] = 0.5      # right, half a pixel per step
    ys, xs = follow_flows(flow, np.ones((6, 8), bool), 4)
    assert np.allclose(ys, np.repeat(np.arange(6), 8)) and xs.max() == 7
    assert np.allclose(xs[:8], np.minimum(np.arange(8) + 2.0, 7))
    empty = follow_flows(flow, np.zeros((6, 8), bool), 4)
    assert len(empty[0]) == 0
    assert labels_from_flows(np.zeros((3, 6, 8), np.float32), {}).max() == 0


def test_faint_and_small_objects_are_dropped_by_the_chosen_filters():
    labels = _thin_touching_cells()
    maps = _perfect_maps(labels)
    maps[0][labels == 4] = 0.6        # the round cell is foreground, but faint
    s = THIN
    assert labels_from_flows(maps, s).max() == 4
    assert labels_from_flows(maps, {**s, "min_mean_foreground": 0.7}).max() == 3
    assert labels_from_flows(maps, {**s, "min_area_um2": 400}).max() == 1   # only the round cell (452 px) is left


@pytest.mark.parametrize("bad, message", [
    ({"flow_steps": 2.5}, "whole number >= 1"),
    ({"cluster_radius_px": -1}, "whole number >= 0"),
    ({"foreground_threshold": 1.0}, "foreground_threshold must lie in"),
    ({"min_mean_foreground": 1.0}, "min_mean_foreground must lie in"),
    ({"test_time_flips": 3}, "test_time_flips must be"),
    ({"seed_threshold": 0.5}, "unknown flow-model setting"),
])
def test_bad_flow_settings_are_one_clear_error(bad, message):
    with pytest.raises(SegmentationError, match=message):
        resolve_flow_settings(bad)


# ------------------------------------------------------------------------------------------------
# the shipped model (no torch needed)
# ------------------------------------------------------------------------------------------------


def test_shipped_model_is_the_flow_network_made_by_cellmap_train_on_usiigaci_train():
    meta = json.loads(sidecar_path(DEFAULT_MODEL_PATH).read_text())
    assert DEFAULT_MODEL_PATH.suffix == ".onnx" and DEFAULT_MODEL_PATH.stat().st_size <= 20e6
    assert meta["format"] == "cellmap-phase-model" and meta["kind"] == "unet heat flows + flow following"
    assert meta["version"] == 1 and meta["command"].startswith("cellmap train ") and "--kind flows" in meta["command"]
    assert len(meta["training_data"]) == 43 and all(len(d["image_sha256"]) == 64 for d in meta["training_data"])
    assert all("/usiigaci-train/" in d["image"] for d in meta["training_data"])   # never the held-out sets
    model = load_model()
    assert isinstance(model, FlowModel) and model.settings == resolve_flow_settings(meta["settings"])


def test_a_changed_or_newer_flow_model_file_is_one_clear_error(tmp_path):
    path = tmp_path / "m.onnx"
    payload = DEFAULT_MODEL_PATH.read_bytes()
    meta = json.loads(sidecar_path(DEFAULT_MODEL_PATH).read_text())
    path.write_bytes(payload)
    sidecar_path(path).write_text(json.dumps(meta))
    assert isinstance(load_model(path), FlowModel)
    path.write_bytes(payload[:-100])
    with pytest.raises(ModelError, match="checksum"):
        load_model(path)
    path.write_bytes(payload)
    sidecar_path(path).write_text(json.dumps({**meta, "version": 2}))
    with pytest.raises(ModelError, match="version 2, this cellmap reads version 1"):
        load_model(path)


@pytest.mark.data
def test_shipped_flow_network_on_held_out_usiigaci(shared_data):
    image = tifffile.imread(shared_data / "usiigaci" / "set1" / "raw.tif")
    truth = read_ground_truth(shared_data / "usiigaci" / "set1" / "instances_ids.png")
    result = segment(image, method="auto", pixel_size_um=PX)
    assert result.method == "phase" and "flow network phase_usiigaci_flows.onnx" in result.reason
    score = evaluate(result.labels, truth)
    # Measured for the shipped flow model on held-out set1: centroid F1 0.932, AP@0.5 0.928 (set20 0.664 / 0.606,
    # set50 0.695 / 0.639: segmentation_ship_check_v5.json); the floors sit a little below (the distance network
    # it replaced, 0.873 / 0.821, fails both).
    assert score["centroid_f1"] >= 0.90 and score["ap50"] >= 0.88


# ------------------------------------------------------------------------------------------------
# training (needs torch: the cellmap[train] extra)
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def torch():
    return pytest.importorskip("torch", reason="training needs torch (pip install 'cellmap[train]')")


@pytest.fixture(scope="module")
def scenes():
    return [phase_scene(shape=(200, 200), pixel_size_um=PX, n_cells=7, seed=k) for k in (1, 2, 3)]


@pytest.fixture(scope="module")
def tiny_flow_model(torch, scenes):
    from cellmap.training_flows import train_flow_network

    return train_flow_network([s.image for s in scenes[:2]], [s.labels for s in scenes[:2]], pixel_size_um=PX,
                              train_settings=TINY, threads=1)


def test_same_seed_gives_the_same_flow_network(torch, scenes, tiny_flow_model):
    from cellmap.training_flows import train_flow_network

    again = train_flow_network([s.image for s in scenes[:2]], [s.labels for s in scenes[:2]], pixel_size_um=PX,
                               train_settings=TINY, threads=1)
    assert again.onnx == tiny_flow_model.onnx and again.settings == tiny_flow_model.settings
    other = train_flow_network([s.image for s in scenes[:2]], [s.labels for s in scenes[:2]], pixel_size_um=PX,
                               train_settings=TINY, threads=1, seed=1)
    assert other.onnx != tiny_flow_model.onnx


def test_flow_post_processing_is_chosen_on_the_training_images_and_recorded(tiny_flow_model):
    from cellmap.training_flows import FLOW_TUNING_GRID

    tuning = tiny_flow_model.metadata["post_processing_tuning"]
    assert len(tuning["table"]) == int(np.prod([len(v) for v in FLOW_TUNING_GRID.values()]))
    best = max(tuning["table"], key=lambda row: row["centroid_f1"] + row["ap50"])
    assert all(tiny_flow_model.settings[k] == best[k] for k in FLOW_TUNING_GRID)
    assert tiny_flow_model.metadata["onnx_max_abs_difference"] < 1e-3


def test_a_flow_model_segments_any_size_and_its_fixed_settings_stay_fixed(tiny_flow_model, scenes):
    labels = segment_learned(scenes[2].image[:157, :193], pixel_size_um=PX, model=tiny_flow_model)
    assert labels.shape == (157, 193) and labels.dtype == np.int32
    with pytest.raises(SegmentationError, match="fixed by the model"):
        segment_learned(scenes[2].image, pixel_size_um=PX, model=tiny_flow_model, working_pixel_um=1.0)
    # tiles stitched across seams give labels of the whole image
    tiled = segment_learned(scenes[2].image, pixel_size_um=PX, model=tiny_flow_model, tile_px=120)
    assert tiled.shape == scenes[2].image.shape


def _written_pairs(tmp_path, scenes):
    paths = []
    for k, scene in enumerate(scenes):
        image, mask = tmp_path / f"img{k}.tif", tmp_path / f"mask{k}.tif"
        tifffile.imwrite(image, scene.image.astype(np.uint16))
        tifffile.imwrite(mask, scene.labels.astype(np.uint16))
        paths.append((str(image), str(mask)))
    return paths


def test_train_command_makes_a_flow_model_that_segment_and_analyze_use(torch, tmp_path, scenes, capsys):
    paths = _written_pairs(tmp_path, scenes)
    model = tmp_path / "mine.onnx"
    code = cli.main(["train", paths[0][0], paths[1][0], "--labels", paths[0][1], paths[1][1], "--pixel-size-um",
                     str(PX), "-o", str(model), "--kind", "flows", "--steps", "20"])
    err = capsys.readouterr().err
    assert code == 0, err
    meta = json.loads(sidecar_path(model).read_text())
    assert meta["kind"] == "unet heat flows + flow following" and meta["version"] == 1
    assert "--kind flows" in meta["command"] and "--steps 20" in meta["command"]
    assert meta["train_settings"]["steps"] == 20 and len(meta["training_data"]) == 2
    assert isinstance(load_model(model), FlowModel)
    code = cli.main(["segment", paths[2][0], "--pixel-size-um", str(PX), "--method", "phase", "--model", str(model),
                     "--json"])
    out = capsys.readouterr().out
    assert code == 0 and "flow network mine.onnx" in json.loads(out)["reason"]
    # a changed file is refused by its checksum, and a sidecar of a newer version by its version
    payload = model.read_bytes()
    model.write_bytes(payload[:-50])
    with pytest.raises(ModelError, match="checksum"):
        load_model(model)
    model.write_bytes(payload)
    sidecar_path(model).write_text(json.dumps({**meta, "version": 7}))
    with pytest.raises(ModelError, match="version 7, this cellmap reads version 1"):
        load_model(model)


def test_train_command_builds_the_network_with_the_base_channels_asked_for(torch, tmp_path, scenes, capsys):
    paths = _written_pairs(tmp_path, scenes[:2])
    sizes = {}
    for channels in (4, 8):
        model = tmp_path / f"c{channels}.onnx"
        code = cli.main(["train", paths[0][0], paths[1][0], "--labels", paths[0][1], paths[1][1], "--pixel-size-um",
                         str(PX), "-o", str(model), "--kind", "flows", "--steps", "5", "--base-channels", str(channels)])
        assert code == 0, capsys.readouterr().err
        meta = json.loads(sidecar_path(model).read_text())
        assert f"--base-channels {channels}" in meta["command"] and meta["train_settings"]["base_channels"] == channels
        sizes[channels] = meta["n_parameters"]
    # twice the channels at every level: about four times the weights of each convolution
    assert 3.5 < sizes[8] / sizes[4] < 4.1


@pytest.mark.parametrize("extra, message", [
    (["--members", "2"], "members is a setting of --kind unet, not of --kind flows"),
    (["--trees", "5"], "settings of --kind forest"),
])
def test_settings_of_other_kinds_are_refused_for_flows_and_nothing_is_written(torch, tmp_path, scenes, capsys,
                                                                             extra, message):
    paths = _written_pairs(tmp_path, scenes[:2])
    model = tmp_path / "m.onnx"
    code = cli.main(["train", paths[0][0], paths[1][0], "--labels", paths[0][1], paths[1][1], "--pixel-size-um",
                     str(PX), "-o", str(model), "--kind", "flows", *extra])
    err = capsys.readouterr().err
    assert code == 1 and message in err and len(err.strip().splitlines()) == 1
    assert not model.exists() and not sidecar_path(model).exists()
