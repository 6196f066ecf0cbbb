"""The phase-contrast network: its target, instances from its maps, the ONNX model files, inference without
torch, and (where torch is installed) reproducible training and `cellmap train --kind unet`."""

import json
import subprocess
import sys

import numpy as np
import pytest
import tifffile

from cellmap import cli
from cellmap.metrics import evaluate, read_ground_truth
from cellmap.segmentation import segment
from cellmap.segmentation_cnn import CnnModel, labels_from_maps, normalised_distance, run_network
from cellmap.segmentation_learned import UNET_MODEL_PATH, ModelError, load_model, segment_learned, sidecar_path
from cellmap.segmentation_synthetic import phase_scene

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


def test_normalised_distance_gives_every_thin_cell_a_ridge_and_separates_touching_ones():
    labels = _thin_touching_cells()
    distance = normalised_distance(labels)
    assert distance.min() == 0 and distance.max() == 1
    assert (distance[labels == 0] == 0).all()
    for k in range(1, 5):
        assert distance[labels == k].max() == 1      # each cell, however thin, peaks at 1
    # the shared outline of two touching cells is 0 on both sides
    assert (distance[13, 20:90] == 0).all() and (distance[14, 20:90] == 0).all()


def test_instances_from_perfect_maps_recover_thin_touching_cells():
    labels = _thin_touching_cells()
    maps = np.stack([(labels > 0).astype(np.float32), normalised_distance(labels)])
    found = labels_from_maps(maps, settings={"working_pixel_um": 1.0, "min_area_um2": 10, "min_seed_area_um2": 5})
    score = evaluate(found, labels)
    assert score["centroid_f1"] == 1.0 and score["ap50"] == 1.0


def test_touching_weight_is_nonzero_exactly_between_touching_cells():
    from cellmap.training_cnn import touching_weight

    labels = _thin_touching_cells()
    labels[60:70, 100:110] = 5        # a square far from every other cell
    weight = touching_weight(labels, sigma_px=1.0)
    assert weight.min() == 0 and weight.max() <= 1
    # the shared outlines of the three touching thin cells (rows 13/14 and 17/18) carry the weight ...
    for row in (13, 14, 17, 18):
        assert (weight[row, 12:98] > 0.5).all()
    # ... and nothing else does: the isolated round cell and square, their background, the outer edges of
    # the thin stack and the background far from two cells are all 0
    assert (weight[labels == 4] == 0).all() and (weight[labels == 5] == 0).all()
    assert (weight[:8] == 0).all() and (weight[25:] == 0).all()
    assert (weight[10, 12:98] == 0).all() and (weight[21, 12:98] == 0).all()
    # a narrow gap between two cells is weighted too (the network must learn it as background)
    gap = np.zeros((20, 30), np.int32)
    gap[5:15, 2:13], gap[5:15, 14:28] = 1, 2
    w = touching_weight(gap, sigma_px=1.0)
    assert w[10, 13] > 0.1 and (w[10, 3:10] == 0).all() and (w[10, 17:26] == 0).all()
    # a wider band reaches farther into each cell
    assert (touching_weight(labels, sigma_px=3.0) > 0).sum() > (weight > 0).sum()


def test_touching_outline_is_the_shared_outline_only():
    from cellmap.training_cnn import touching_outline

    labels = _thin_touching_cells()
    line = touching_outline(labels)
    # rows 13/14 (cells 1/2) and 17/18 (cells 2/3) along the whole length, both sides of each meeting line
    expected = np.zeros_like(line)
    expected[[13, 14, 17, 18], 10:100] = True
    np.testing.assert_array_equal(line, expected)   # not the outer edges, not the isolated round cell


def test_distance_network_kept_beside_the_shipped_model_is_a_small_versioned_onnx_network_with_a_sidecar():
    meta = json.loads(sidecar_path(UNET_MODEL_PATH).read_text())
    assert UNET_MODEL_PATH.suffix == ".onnx" and UNET_MODEL_PATH.stat().st_size <= 20e6
    assert meta["format"] == "cellmap-phase-model" and meta["kind"].startswith("unet")
    assert meta["command"].startswith("cellmap train ") and "--kind unet" in meta["command"]
    assert len(meta["training_data"]) == 43 and all(len(d["image_sha256"]) == 64 for d in meta["training_data"])
    assert all("/usiigaci-train/" in d["image"] for d in meta["training_data"])   # never the held-out sets
    model = load_model(UNET_MODEL_PATH)
    assert isinstance(model, CnnModel) and model.settings["working_pixel_um"] == meta["settings"]["working_pixel_um"]


def test_inference_needs_no_torch():
    # torch blocked: loading the shipped model and segmenting a synthetic scene go through OpenCV alone.
    script = ("import sys; sys.modules['torch'] = None\n"
              "from cellmap.segmentation_synthetic import phase_scene\n"
              "from cellmap.segmentation import segment\n"
              "scene = phase_scene(shape=(300, 300), pixel_size_um=0.87, n_cells=6, seed=3)\n"
              "result = segment(scene.image, method='phase', pixel_size_um=0.87)\n"
              "print(result.method, result.labels.max() > 0, 'torch' in sys.modules and sys.modules['torch'] is not None)")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["phase", "True", "False"]


def test_bad_network_files_are_one_clear_error(tmp_path):
    path = tmp_path / "m.onnx"
    path.write_bytes(UNET_MODEL_PATH.read_bytes())
    side = sidecar_path(path)
    meta = json.loads(sidecar_path(UNET_MODEL_PATH).read_text())
    side.write_text(json.dumps(meta))
    assert isinstance(load_model(path), CnnModel)
    path.write_bytes(UNET_MODEL_PATH.read_bytes()[:-100])
    with pytest.raises(ModelError, match="checksum"):
        load_model(path)
    garbage = b"not an onnx network"
    import hashlib

    path.write_bytes(garbage)
    side.write_text(json.dumps({**meta, "model_sha256": hashlib.sha256(garbage).hexdigest()}))
    with pytest.raises(ModelError, match="OpenCV cannot read the network"):
        load_model(path)
    side.write_text(json.dumps({**meta, "version": 99}))
    with pytest.raises(ModelError, match="version 99, this cellmap reads version 1, 2, 3"):
        load_model(path)


def test_fixed_settings_of_a_network_cannot_be_overridden():
    scene = phase_scene(shape=(120, 120), pixel_size_um=PX, n_cells=2, seed=1)
    with pytest.raises(ValueError, match="fixed by the model"):
        segment_learned(scene.image, pixel_size_um=PX, working_pixel_um=1.0)


def test_network_takes_any_input_size():
    # Sizes that are not multiples of the network's 8 are padded by reflection and cropped back; away from
    # the padded edge the maps are those of the larger image (the network is convolutional).
    model = load_model(UNET_MODEL_PATH)
    x = np.random.default_rng(0).normal(size=(104, 208)).astype(np.float32)
    maps = run_network(model, x[:101, :203])
    assert maps.shape == (2, 101, 203) and np.isfinite(maps).all() and 0 <= maps.min() and maps.max() <= 1
    np.testing.assert_allclose(maps[:, :50, :150], run_network(model, x)[:, :50, :150], atol=1e-5)   # field ~96 px


@pytest.mark.data
def test_distance_network_on_held_out_usiigaci(shared_data):
    image = tifffile.imread(shared_data / "usiigaci" / "set1" / "raw.tif")
    truth = read_ground_truth(shared_data / "usiigaci" / "set1" / "instances_ids.png")
    result = segment(image, method="phase", pixel_size_um=PX, model=UNET_MODEL_PATH)
    assert result.method == "phase" and "learned network phase_usiigaci.onnx" in result.reason
    score = evaluate(result.labels, truth)
    # Measured for the version-2 model (shipped in sessions 3-14) on held-out set1: centroid F1 0.879, AP@0.5 0.808 (set20 0.551 /
    # 0.476, set50 0.530 / 0.393: docs/benchmarks/segmentation.md). The floors sit a little below the measured
    # values (the version-1 model, 0.839 / 0.699, fails the AP floor).
    assert score["centroid_f1"] >= SET1_F1_FLOOR and score["ap50"] >= SET1_AP_FLOOR


SET1_F1_FLOOR, SET1_AP_FLOOR = 0.85, 0.77


# ------------------------------------------------------------------------------------------------
# training (needs torch: the cellmap[train] extra)
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def torch():
    return pytest.importorskip("torch", reason="training needs torch (pip install 'cellmap[train]')")


@pytest.fixture(scope="module")
def scenes():
    return [phase_scene(shape=(200, 200), pixel_size_um=PX, n_cells=7, seed=k) for k in (1, 2, 3)]


def test_same_seed_gives_the_same_network(torch, scenes):
    from cellmap.training_cnn import train_network

    images, labels = [s.image for s in scenes[:2]], [s.labels for s in scenes[:2]]
    first = train_network(images, labels, pixel_size_um=PX, seed=0, train_settings=TINY, threads=1)
    again = train_network(images, labels, pixel_size_um=PX, seed=0, train_settings=TINY, threads=1)
    other = train_network(images, labels, pixel_size_um=PX, seed=1, train_settings=TINY, threads=1)
    x = np.random.default_rng(1).normal(size=(64, 72)).astype(np.float32)
    np.testing.assert_array_equal(run_network(first, x), run_network(again, x))
    assert not np.allclose(run_network(first, x), run_network(other, x))
    # export_onnx checked that OpenCV computes what torch computes; the record says by how much
    assert first.metadata["onnx_max_abs_difference"] < 1e-4


def test_the_export_is_checked_on_an_input_the_network_can_take(torch):
    from cellmap.training_cnn import export_onnx

    class SkipOverFourPoolings(torch.nn.Module):
        """Needs sides that are multiples of 16, as a U-Net of four levels does."""

        def forward(self, x):
            return x + torch.nn.functional.interpolate(torch.nn.functional.max_pool2d(x, 16), scale_factor=16)

    net = SkipOverFourPoolings().eval()
    with pytest.raises(RuntimeError):   # the default check input (multiples of 8) does not fit it
        export_onnx(torch, net, raw=True)
    onnx, difference = export_onnx(torch, net, raw=True, size_multiple=16)
    assert onnx and difference < 1e-4


def test_touching_weight_and_gap_change_the_training_and_are_recorded(torch):
    from cellmap.training_cnn import resolve_train_settings, touching_outline, touching_weight, train_network

    crowded = [phase_scene(shape=(200, 200), pixel_size_um=PX, n_cells=20, seed=k) for k in (1, 2)]
    images, labels = [s.image for s in crowded], [s.labels for s in crowded]
    # crowded scenes hold touching cells, so the weight and the gap have something to act on
    assert all(touching_outline(lab).any() and touching_weight(lab, sigma_px=2.0).any() for lab in labels)
    plain = train_network(images, labels, pixel_size_um=PX, seed=0, train_settings=TINY, threads=1)
    weighted = train_network(images, labels, pixel_size_um=PX, seed=0, threads=1,
                             train_settings={**TINY, "boundary_weight": 10, "touching_gap": 1})
    x = np.random.default_rng(1).normal(size=(64, 72)).astype(np.float32)
    assert not np.allclose(run_network(plain, x), run_network(weighted, x))
    assert weighted.metadata["train_settings"]["boundary_weight"] == 10
    assert weighted.metadata["train_settings"]["touching_gap"] == 1
    with pytest.raises(ModelError, match="boundary_weight must be > 0"):
        resolve_train_settings({"boundary_weight": -1})


def test_contact_map_network_is_saved_as_version_3_read_back_and_its_cut_chosen_on_training_images(torch, tmp_path):
    from cellmap.segmentation_cnn import predict_maps, save_cnn_model
    from cellmap.training import cnn_sidecar
    from cellmap.training_cnn import CONTACT_THRESHOLDS, train_network

    crowded = [phase_scene(shape=(200, 200), pixel_size_um=PX, n_cells=20, seed=k) for k in (1, 2)]
    images, labels = [s.image for s in crowded], [s.labels for s in crowded]
    model = train_network(images, labels, pixel_size_um=PX, seed=0, threads=1,
                          train_settings={**TINY, "contact_weight": 5, "contact_reach_um": 3.0})
    plain = train_network(images, labels, pixel_size_um=PX, seed=0, threads=1, train_settings=TINY)
    x = np.random.default_rng(1).normal(size=(64, 72)).astype(np.float32)
    assert run_network(model, x).shape == (3, 64, 72) and run_network(plain, x).shape == (2, 64, 72)
    assert model.metadata["n_maps"] == 3 and model.metadata["train_settings"]["contact_weight"] == 5
    assert model.metadata["train_settings"]["contact_reach_um"] == 3
    # the cut is one more choice on the training images: every contact threshold tried, and "off" too
    table = model.metadata["post_processing_tuning"]["table"]
    assert {row["contact_threshold"] for row in table} == {0.0, *CONTACT_THRESHOLDS}
    assert {row["contact_threshold"] for row in plain.metadata["post_processing_tuning"]["table"]} == {0.0}
    assert model.settings["contact_threshold"] in {0.0, *CONTACT_THRESHOLDS}
    # the file says version 3 and names the third map; a 2-map network stays version 2
    assert cnn_sidecar(plain)["version"] == 2 and len(cnn_sidecar(plain)["outputs"]) == 2
    path = tmp_path / "contact.onnx"
    save_cnn_model(model, path, sidecar=cnn_sidecar(model))
    meta = json.loads(sidecar_path(path).read_text())
    assert meta["version"] == 3 and meta["outputs"][2] == "contact logit"
    loaded = load_model(path)
    assert loaded.settings == model.settings
    maps = predict_maps(images[0], pixel_size_um=PX, model=loaded)
    assert maps.shape[0] == 3 and 0 <= maps[2].min() and maps[2].max() <= 1
    # segmenting with the cut is the seeds cut where the contact map reaches the threshold
    from cellmap.segmentation_learned import resample_labels

    s = {**loaded.settings, "contact_threshold": 0.3}
    np.testing.assert_array_equal(
        segment_learned(images[0], pixel_size_um=PX, model=loaded, n_jobs=1, contact_threshold=0.3),
        resample_labels(labels_from_maps(maps, settings=s), images[0].shape))
    from cellmap.training_cnn import resolve_train_settings

    for key in ("contact_weight", "contact_reach_um"):
        with pytest.raises(ModelError, match=f"{key} must be > 0"):
            resolve_train_settings({key: -1})


def test_contact_zone_is_the_shared_outline_or_the_band_where_two_cells_are_close():
    from cellmap.training_cnn import contact_zone, touching_outline

    labels = _thin_touching_cells()
    labels[60:70, 100:110] = 5        # a square 1 px from nothing, far from every other cell
    labels[60:70, 112:118] = 6        # and one 2 px to its right: a gap, no shared outline
    np.testing.assert_array_equal(contact_zone(labels, reach_px=0), touching_outline(labels))
    zone = contact_zone(labels, reach_px=3.0)
    assert zone[:, 110:112][60:70].all() and zone[65, 109] and zone[65, 112]     # the gap and its two edges
    assert not zone[65, 105] and not zone[55, 60] and not touching_outline(labels)[60:70, 100:118].any()
    assert (zone & touching_outline(labels)).sum() == touching_outline(labels).sum()   # it holds the outline


def test_train_command_makes_a_network_that_segment_uses(torch, tmp_path, scenes, capsys):
    paths = []
    for k, scene in enumerate(scenes):
        image, mask = tmp_path / f"img{k}.tif", tmp_path / f"mask{k}.tif"
        tifffile.imwrite(image, scene.image.astype(np.uint16))
        tifffile.imwrite(mask, scene.labels.astype(np.uint16))
        paths.append((image, mask))
    model = tmp_path / "mine.onnx"
    code = cli.main([str(a) for a in ["train", paths[0][0], paths[1][0], "--labels", paths[0][1], paths[1][1],
                                      "--pixel-size-um", PX, "-o", model, "--steps", 20, "--kind", "unet"]])
    err = capsys.readouterr().err
    assert code == 0, err
    meta = json.loads(sidecar_path(model).read_text())
    assert meta["kind"].startswith("unet") and "--kind unet" in meta["command"] and "--steps 20" in meta["command"]
    assert meta["train_settings"]["steps"] == 20 and len(meta["training_data"]) == 2
    code = cli.main([str(a) for a in ["segment", paths[2][0], "--pixel-size-um", PX, "--method", "phase",
                                      "--model", model, "--json"]])
    out = capsys.readouterr().out
    assert code == 0 and "mine.onnx" in json.loads(out)["reason"]


def _written_pairs(tmp_path, scenes):
    """Two scenes written as image and mask files; the `cellmap train` arguments that name them."""
    paths = []
    for k, scene in enumerate(scenes[:2]):
        image, mask = tmp_path / f"img{k}.tif", tmp_path / f"mask{k}.tif"
        tifffile.imwrite(image, scene.image.astype(np.uint16))
        tifffile.imwrite(mask, scene.labels.astype(np.uint16))
        paths.append((image, mask))
    return [str(paths[0][0]), str(paths[1][0]), "--labels", str(paths[0][1]), str(paths[1][1]), "--pixel-size-um",
            str(PX)]


def test_train_without_torch_is_one_line_and_writes_nothing(tmp_path, scenes):
    model = tmp_path / "m.onnx"
    script = ("import sys; sys.modules['torch'] = None\nimport cli\n"
              f"sys.exit(cli.main({['train', *_written_pairs(tmp_path, scenes), '-o', str(model)]!r}))")
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert run.returncode == 1
    assert "needs torch" in run.stderr and "cellmap[train]" in run.stderr and len(run.stderr.strip().splitlines()) == 1
    assert not model.exists() and not sidecar_path(model).exists() and not list(tmp_path.glob(".m.onnx*"))


# ------------------------------------------------------------------------------------------------
# input scaling (version 2) and test-time flips
# ------------------------------------------------------------------------------------------------


def test_percentile_input_scaling_is_blind_to_contrast_and_version_1_models_keep_theirs(tmp_path):
    from cellmap.segmentation_cnn import network_input

    scene = phase_scene(shape=(200, 220), pixel_size_um=PX, n_cells=6, seed=4)
    image = scene.image.astype(np.float64) + 100.0
    # The flattened image is a ratio to its own blur; a stretch about that blur (more contrast, same
    # illumination) scales it, and the percentile scaling takes the scale out.
    blur = cv2_blur(image)
    stretched = blur + 2.5 * (image - blur)
    percentile = {"input_percentile": 0.5}
    a, b = (network_input(im, pixel_size_um=PX, settings=percentile) for im in (image, stretched))
    assert np.abs(np.percentile(a, 99.5) - np.percentile(a, 0.5) - 10) < 0.5   # the range is 10 wide
    np.testing.assert_allclose(a, b, atol=0.05 * np.abs(a).max())
    # a version-1 sidecar (no input_percentile, flips or prominence: they came with version 2) reads as the
    # median-absolute-deviation scaling it was made with
    path = tmp_path / "v1.onnx"
    path.write_bytes(UNET_MODEL_PATH.read_bytes())
    meta = json.loads(sidecar_path(UNET_MODEL_PATH).read_text())
    settings = {k: v for k, v in meta["settings"].items()
                if k not in ("input_percentile", "test_time_flips", "seed_prominence")}
    sidecar_path(path).write_text(json.dumps({**meta, "version": 1, "settings": settings}))
    v1 = load_model(path).settings
    assert v1["input_percentile"] == 0 and v1["test_time_flips"] == 0 and v1["seed_prominence"] == 0
    sidecar_path(path).write_text(json.dumps({**meta, "version": 2, "settings": {**settings, "input_percentile": 1}}))
    assert load_model(path).settings["input_percentile"] == 1


def test_version_1_input_is_the_uncentred_mad_scaling_it_was_trained_with():
    from cellmap.segmentation import _blur
    from cellmap.segmentation_cnn import network_input

    # at the working pixel size there is no resampling, so the version-1 formula can be written out
    scene = phase_scene(shape=(160, 176), pixel_size_um=1.5, n_cells=5, seed=3)
    image = scene.image.astype(np.float32) + 100.0
    flat = image / _blur(image, 60.0 / 1.5) - 1.0
    spread = 1.4826 * np.median(np.abs(flat - np.median(flat)))
    expected = np.clip(flat / spread, -20, 20)
    assert abs(np.median(flat) / spread) > 0.05      # centring would change this input visibly
    x = network_input(image, pixel_size_um=1.5, settings={"input_percentile": 0})
    np.testing.assert_allclose(x, expected, atol=1e-4)


def cv2_blur(image):
    from cellmap.segmentation import _blur
    from cellmap.segmentation_cnn import CNN_DEFAULTS

    return _blur(image.astype(np.float32), CNN_DEFAULTS["flatten_um"] / PX).astype(np.float64)


def test_test_time_flips_make_the_maps_turn_with_the_image():
    from cellmap.segmentation_cnn import flipped_maps

    model = load_model(UNET_MODEL_PATH)
    x = np.random.default_rng(1).normal(size=(64, 96)).astype(np.float32)
    np.testing.assert_array_equal(flipped_maps(model, x, 0), run_network(model, x))
    # one network alone is not equivariant; the mean over the 8 orientations is, exactly
    plain = run_network(model, x)
    assert np.abs(np.rot90(plain, 1, axes=(1, 2)) - run_network(model, np.ascontiguousarray(np.rot90(x)))).max() > 1e-3
    mean = flipped_maps(model, x, 8)
    np.testing.assert_allclose(np.rot90(mean, 1, axes=(1, 2)), flipped_maps(model, np.ascontiguousarray(np.rot90(x)), 8),
                               atol=1e-5)
    np.testing.assert_allclose(mean[:, :, ::-1], flipped_maps(model, np.ascontiguousarray(x[:, ::-1]), 8), atol=1e-5)
    assert mean.shape == plain.shape and 0 <= mean.min() and mean.max() <= 1


@pytest.mark.parametrize("bad, message", [({"test_time_flips": 3}, "test_time_flips"),
                                          ({"input_percentile": 50}, "input_percentile"),
                                          ({"input_percentile": -1}, "input_percentile")])
def test_bad_flip_and_scaling_settings_are_one_clear_error(bad, message):
    from cellmap.segmentation_cnn import resolve_cnn_settings

    with pytest.raises(ValueError, match=message):
        resolve_cnn_settings(bad)


def test_seed_prominence_splits_two_cells_whose_ridges_meet_above_the_threshold():
    # one foreground strip whose distance ridge has two peaks (0.8 and 0.79) joined by a saddle of 0.6: a
    # seed threshold of 0.5 sees one seed; a prominence of 0.1 (the valley is 0.19 deep) two, 0.3 one again
    along = np.linspace(0, 1, 200)
    distance = np.zeros((40, 200), np.float32)
    distance[15:25] = 0.6 + 0.2 * np.abs(np.sin(2 * np.pi * along)) * np.where(along > 0.5, 0.95, 1.0)
    maps = np.stack([(distance > 0).astype(np.float32), distance])
    base = {"seed_threshold": 0.5, "min_seed_area_um2": 1, "min_area_um2": 1, "working_pixel_um": 1}
    counts = [labels_from_maps(maps, settings={**base, "seed_prominence": h}).max() for h in (0, 0.1, 0.3)]
    assert counts == [1, 2, 1]


def test_contact_cut_gives_two_cells_whose_ridges_join_above_the_threshold_a_seed_each():
    from cellmap.segmentation import SegmentationError
    from cellmap.training_cnn import touching_outline

    # two cells side by side, touching along a column; the distance map is a band that does not dip at the
    # contact (the merge of session 11); the contact map marks their shared outline
    labels = np.zeros((30, 80), np.int32)
    labels[8:22, 5:40], labels[8:22, 40:75] = 1, 2
    distance = np.where(labels > 0, 0.8, 0.0).astype(np.float32)
    contact = touching_outline(labels).astype(np.float32)
    maps = np.stack([(labels > 0).astype(np.float32), distance, contact])
    base = {"seed_threshold": 0.5, "min_seed_area_um2": 1, "min_area_um2": 1, "working_pixel_um": 1}
    counts = [labels_from_maps(maps, settings={**base, "contact_threshold": c}).max() for c in (0, 0.5)]
    assert counts == [1, 2]
    cut = labels_from_maps(maps, settings={**base, "contact_threshold": 0.5})
    assert evaluate(cut, labels)["ap50"] == 1.0
    # without a contact map (or with it and the cut off) the maps are read as before
    np.testing.assert_array_equal(labels_from_maps(maps[:2], settings=base), labels_from_maps(maps, settings=base))
    with pytest.raises(SegmentationError, match="needs a network with a contact map"):
        labels_from_maps(maps[:2], settings={**base, "contact_threshold": 0.5})
    with pytest.raises(ValueError, match="contact_threshold must lie in"):
        labels_from_maps(maps, settings={**base, "contact_threshold": 1.5})


def test_a_two_map_model_gives_the_labels_it_gave_before_the_contact_map():
    import hashlib

    # recorded with the code before the contact map existed (commit 4cb8e91): the shipped version-2 model on
    # this synthetic scene, one thread
    model = load_model(UNET_MODEL_PATH)
    assert json.loads(sidecar_path(UNET_MODEL_PATH).read_text())["version"] == 2
    assert model.settings["contact_threshold"] == 0
    scene = phase_scene(shape=(300, 280), pixel_size_um=PX, n_cells=14, seed=3)
    found = segment_learned(scene.image, pixel_size_um=PX, model=model, n_jobs=1)
    digest = hashlib.sha256(np.ascontiguousarray(found, np.int32).tobytes()).hexdigest()
    assert found.max() == 13
    assert digest == "a9ef8b2bc6ccdc7de66994b4bfb598b9dca9b02a3f8115545df391b62597344c"
    with pytest.raises(ValueError, match="needs a network with a contact map"):
        segment_learned(scene.image, pixel_size_um=PX, model=model, n_jobs=1, contact_threshold=0.5)


def test_small_cell_rule_segments_fields_of_small_cells_on_the_finer_grid():
    from cellmap.segmentation_cnn import inference_grid_um, predict_maps
    from cellmap.segmentation_learned import resample_labels

    model = load_model(UNET_MODEL_PATH)
    scene = phase_scene(shape=(240, 240), pixel_size_um=PX, n_cells=6, seed=3)
    base = model.settings["working_pixel_um"]
    every_field_small = {**model.settings, "small_cell_area_um2": 1e5, "small_cell_pixel_um": 1.2}
    no_field_small = {**every_field_small, "small_cell_area_um2": 1.0}
    assert inference_grid_um(scene.image, pixel_size_um=PX, model=model, settings=every_field_small) == 1.2
    assert inference_grid_um(scene.image, pixel_size_um=PX, model=model, settings=no_field_small) == base
    # the rule's fine pass is the network on the finer grid, its objects measured on that grid
    fine = segment_learned(scene.image, pixel_size_um=PX, model=model, n_jobs=1, small_cell_area_um2=1e5,
                           small_cell_pixel_um=1.2)
    maps = predict_maps(scene.image, pixel_size_um=PX, model=model, working_pixel_um=1.2)
    expected = resample_labels(labels_from_maps(maps, settings={**every_field_small, "working_pixel_um": 1.2}),
                               scene.image.shape)
    np.testing.assert_array_equal(fine, expected)
    assert maps.shape[1] > predict_maps(scene.image, pixel_size_um=PX, model=model).shape[1]
    # a field the rule does not call small is segmented exactly as without the rule
    np.testing.assert_array_equal(
        segment_learned(scene.image, pixel_size_um=PX, model=model, n_jobs=1, small_cell_area_um2=1.0,
                        small_cell_pixel_um=1.2),
        segment_learned(scene.image, pixel_size_um=PX, model=model, n_jobs=1))


def test_small_cell_rule_is_switched_off_unless_it_scores_better_and_needs_both_settings():
    from cellmap.segmentation_cnn import resolve_cnn_settings
    from cellmap.training_cnn import choose_small_cell_rule

    rows = [{"estimated_median_cell_um2": 900, "f1@1.5": 0.7, "ap50@1.5": 0.6, "f1@1.2": 0.7, "ap50@1.2": 0.6},
            {"estimated_median_cell_um2": 2500, "f1@1.5": 0.9, "ap50@1.5": 0.8, "f1@1.2": 0.8, "ap50@1.2": 0.7}]
    rule, table = choose_small_cell_rule(rows, base_grid_um=1.5, areas_um2=(0.0, 1000.0, 3000.0))
    assert rule == {"small_cell_area_um2": 0.0, "small_cell_pixel_um": 0.0} and len(table) == 3
    with pytest.raises(ValueError, match="go together"):
        resolve_cnn_settings({"small_cell_area_um2": 1500})


# ------------------------------------------------------------------------------------------------
# ensembles: several networks in one ONNX graph (`cellmap train --members N`)
# ------------------------------------------------------------------------------------------------


def test_an_ensemble_graph_gives_the_mean_of_its_members_maps_and_its_seeds_are_chosen_on_them(torch, scenes):
    from cellmap.segmentation_cnn import resolve_cnn_settings
    from cellmap.training_cnn import ENSEMBLE_EPS, prepare_pair, train_network, tune_post_processing

    images, labels = [s.image for s in scenes[:2]], [s.labels for s in scenes[:2]]
    pair = train_network(images, labels, pixel_size_um=PX, seed=3, train_settings=TINY, threads=1, members=2)
    first = train_network(images, labels, pixel_size_um=PX, seed=3, train_settings=TINY, threads=1)
    second = train_network(images, labels, pixel_size_um=PX, seed=4, train_settings=TINY, threads=1)
    x = np.random.default_rng(1).normal(size=(64, 72)).astype(np.float32)
    mean = (run_network(first, x) + run_network(second, x)) / 2
    ensemble = run_network(pair, x)
    assert ensemble.shape == (2, 64, 72)
    np.testing.assert_allclose(ensemble, mean, rtol=0, atol=1e-5 + ENSEMBLE_EPS)
    assert not np.allclose(run_network(first, x), run_network(second, x), atol=1e-3)   # two different members
    assert pair.metadata["members"] == 2 and pair.metadata["member_seeds"] == [3, 4] and pair.metadata["seed"] == 3
    assert pair.metadata["n_parameters"] == first.metadata["n_parameters"] + second.metadata["n_parameters"]
    assert pair.metadata["onnx_max_abs_difference"] < 1e-4
    # the seed threshold, area and prominence are chosen on the ensemble's own maps, as for one network
    s = resolve_cnn_settings({})
    pairs = [prepare_pair(image, mask, pixel_size_um=PX, settings=s) for image, mask in zip(images, labels)]
    tuned, table = tune_post_processing(CnnModel(onnx=pair.onnx, settings=s), pairs)
    assert pair.settings == tuned and pair.metadata["post_processing_tuning"]["table"] == table


def test_one_member_is_the_single_network_file_unchanged(torch, scenes):
    from cellmap.training import cnn_sidecar
    from cellmap.training_cnn import train_network

    images, labels = [s.image for s in scenes[:2]], [s.labels for s in scenes[:2]]
    default = train_network(images, labels, pixel_size_um=PX, seed=0, train_settings=TINY, threads=1)
    one = train_network(images, labels, pixel_size_um=PX, seed=0, train_settings=TINY, threads=1, members=1)
    assert one.onnx == default.onnx and one.settings == default.settings
    assert "members" not in one.metadata and "member_seeds" not in cnn_sidecar(one)


def test_train_command_records_the_members_and_their_seeds(torch, tmp_path, scenes, capsys):
    model = tmp_path / "pair.onnx"
    code = cli.main(["train", *_written_pairs(tmp_path, scenes), "-o", str(model), "--steps", "20", "--seed", "5",
                     "--members", "2", "--kind", "unet"])
    assert code == 0, capsys.readouterr().err
    meta = json.loads(sidecar_path(model).read_text())
    assert "--members 2" in meta["command"] and meta["members"] == 2 and meta["member_seeds"] == [5, 6]
    assert isinstance(load_model(model), CnnModel)


@pytest.mark.parametrize("members", ["0", "-1", "two"])
def test_bad_members_is_one_line_and_writes_nothing(tmp_path, scenes, capsys, members):
    model = tmp_path / "m.onnx"
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["train", *_written_pairs(tmp_path, scenes), "-o", str(model), "--members", members, "--kind", "unet"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "--members" in err and len(err.strip().splitlines()) == 1
    assert not model.exists() and not sidecar_path(model).exists() and not list(tmp_path.glob(".m.onnx*"))


def test_members_outside_the_network_or_below_one_are_one_clear_error(tmp_path, scenes):
    from cellmap.training import train_from_files
    from cellmap.training_cnn import train_network

    images, labels = [s.image for s in scenes[:2]], [s.labels for s in scenes[:2]]
    for bad in (0, -2, 1.5, True):
        with pytest.raises(ModelError, match="members .* must be a whole number >= 1"):
            train_network(images, labels, pixel_size_um=PX, train_settings=TINY, threads=1, members=bad)
    args = _written_pairs(tmp_path, scenes)
    with pytest.raises(ModelError, match="members is a setting of --kind unet"):
        train_from_files(args[:2], args[3:5], str(tmp_path / "f.joblib"), pixel_size_um=PX, kind="forest", members=2)
    assert not list(tmp_path.glob("f.joblib*")) and not list(tmp_path.glob(".f.joblib*"))
