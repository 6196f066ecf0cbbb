"""The learned phase-contrast segmenter: reproducible training, model files, `cellmap train`, the shipped model."""

import json

import numpy as np
import pytest
import tifffile

from cellmap import cli
from cellmap.metrics import evaluate, read_ground_truth
from cellmap.segmentation import choose_method, segment
from cellmap.segmentation_learned import (FOREST_MODEL_PATH, ModelError, load_model, pixel_classes,
                                          predict_probabilities, save_model, segment_learned, sidecar_path,
                                          train_model)
from cellmap.segmentation_synthetic import phase_scene

PX = 0.87
SMALL = {"n_estimators": 6, "samples_per_image": 4000}


@pytest.fixture(scope="module")
def scenes():
    return [phase_scene(shape=(220, 220), pixel_size_um=PX, n_cells=8, seed=k) for k in (1, 2, 3)]


@pytest.fixture(scope="module")
def small_model(scenes):
    return train_model([s.image for s in scenes[:2]], [s.labels for s in scenes[:2]], pixel_size_um=PX,
                       seed=0, train_settings=SMALL)


def _run(argv, capsys):
    code = cli.main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_pixel_classes_mark_a_boundary_band_between_touching_cells():
    labels = np.zeros((60, 90), np.int32)
    labels[10:50, 10:45] = 1
    labels[10:50, 45:80] = 2          # touching along column 45
    classes = pixel_classes(labels, pixel_size_um=1.5, settings={"working_pixel_um": 1.5, "boundary_um": 3.0})
    assert classes.shape == labels.shape
    assert (classes[:, 43:47] != 2).all()           # no interior across the contact
    assert classes[30, 25] == 2 and classes[30, 60] == 2 and classes[5, 5] == 0


def test_same_seed_gives_the_same_model(scenes, small_model):
    again = train_model([s.image for s in scenes[:2]], [s.labels for s in scenes[:2]], pixel_size_um=PX,
                        seed=0, train_settings=SMALL)
    other = train_model([s.image for s in scenes[:2]], [s.labels for s in scenes[:2]], pixel_size_um=PX,
                        seed=1, train_settings=SMALL)
    image = scenes[2].image
    p0 = predict_probabilities(image, pixel_size_um=PX, model=small_model)
    np.testing.assert_array_equal(p0, predict_probabilities(image, pixel_size_um=PX, model=again))
    assert not np.array_equal(p0, predict_probabilities(image, pixel_size_um=PX, model=other))


def test_model_trained_on_synthetic_cells_finds_unseen_ones(scenes, small_model):
    labels = segment_learned(scenes[2].image, pixel_size_um=PX, model=small_model)
    assert labels.shape == scenes[2].image.shape and labels.dtype == np.int32
    assert evaluate(labels, scenes[2].labels)["centroid_f1"] > 0.8


def test_saved_model_round_trips_and_bad_files_are_clear_errors(tmp_path, scenes, small_model):
    path = tmp_path / "m.joblib"
    side = save_model(small_model, path, extra={"command": "test"})
    assert side == sidecar_path(path)
    meta = json.loads(side.read_text())
    assert meta["format"] == "cellmap-phase-model" and meta["versions"]["scikit-learn"]
    loaded = load_model(path)
    image = scenes[2].image
    np.testing.assert_array_equal(predict_probabilities(image, pixel_size_um=PX, model=loaded),
                                  predict_probabilities(image, pixel_size_um=PX, model=small_model))
    with pytest.raises(ModelError, match="not found"):
        load_model(tmp_path / "missing.joblib")
    meta["version"] = 99
    side.write_text(json.dumps(meta))
    with pytest.raises(ModelError, match="version 99"):
        load_model(path)
    meta["version"] = 1
    side.write_text(json.dumps(meta))
    path.write_bytes(path.read_bytes()[:-10])
    with pytest.raises(ModelError, match="checksum"):
        load_model(path)
    side.unlink()
    with pytest.raises(ModelError, match="no sidecar"):
        load_model(path)


def _write_pair(folder, k, scene, *, calibrated=True):
    image_path, mask_path = folder / f"img{k}.tif", folder / f"mask{k}.tif"
    if calibrated:
        tifffile.imwrite(image_path, scene.image.astype(np.uint16), imagej=True,
                         resolution=(1 / PX, 1 / PX), metadata={"unit": "um"})
    else:
        tifffile.imwrite(image_path, scene.image.astype(np.uint16))
    tifffile.imwrite(mask_path, scene.labels.astype(np.uint16))
    return image_path, mask_path


def test_train_command_then_segment_with_the_model(tmp_path, scenes, capsys):
    pairs = [_write_pair(tmp_path, k, s) for k, s in enumerate(scenes)]
    model = tmp_path / "mine.joblib"
    code, out, err = _run(["train", pairs[0][0], pairs[1][0], "--labels", pairs[0][1], pairs[1][1],
                           "-o", model, "--kind", "forest", "--trees", 6, "--samples-per-image", 4000], capsys)
    assert code == 0, err
    meta = json.loads(sidecar_path(model).read_text())
    assert meta["command"].startswith("cellmap train ") and "--trees 6" in meta["command"]
    assert len(meta["training_data"]) == 2 and len(meta["training_data"][0]["mask_sha256"]) == 64
    assert meta["seed"] == 0 and "centroid_f1" in meta["metrics_on_training_images"]
    code, out, err = _run(["segment", pairs[2][0], "--method", "phase", "--model", model, "--json",
                           "--evaluate", pairs[2][1]], capsys)
    assert code == 0, err
    summary = json.loads(out)
    assert summary["method"] == "phase" and "mine.joblib" in summary["reason"]
    assert summary["evaluation"]["centroid_f1"] > 0.8
    code, _, err = _run(["segment", pairs[2][0], "--method", "nuclei", "--model", model], capsys)
    assert code == 1 and "--model is for --method phase" in err


@pytest.mark.parametrize("extra", [["--steps", "20"], ["--base-channels", "4"]])
def test_network_settings_are_refused_for_the_forest_and_nothing_is_written(tmp_path, scenes, capsys, extra):
    pairs = [_write_pair(tmp_path, k, s) for k, s in enumerate(scenes[:2])]
    model = tmp_path / "m.joblib"
    code, out, err = _run(["train", pairs[0][0], pairs[1][0], "--labels", pairs[0][1], pairs[1][1], "-o", model,
                           "--kind", "forest", *extra], capsys)
    assert code == 1 and "settings of --kind unet or flows, not of the forest" in err
    assert len(err.strip().splitlines()) == 1 and not model.exists() and not sidecar_path(model).exists()


@pytest.mark.parametrize("case, message", [
    ("count", "2 images but 1 masks"),
    ("one", "at least 2 annotated images"),
    ("shape", "differs from the image's"),
    ("empty", "is empty"),
    ("uncalibrated", "no pixel size"),
])
@pytest.mark.parametrize("kind", ["forest", "unet", "flows"])
def test_bad_input_to_train_is_one_line_and_writes_nothing(tmp_path, scenes, capsys, case, message, kind):
    if kind in ("unet", "flows"):
        pytest.importorskip("torch", reason="the network's training needs torch (pip install 'cellmap[train]')")
    pairs = [_write_pair(tmp_path, k, s, calibrated=case != "uncalibrated") for k, s in enumerate(scenes[:2])]
    images, masks = [p[0] for p in pairs], [p[1] for p in pairs]
    if case == "count":
        masks = masks[:1]
    elif case == "one":
        images, masks = images[:1], masks[:1]
    elif case == "shape":
        tifffile.imwrite(masks[1], np.ones((50, 60), np.uint16))
    elif case == "empty":
        tifffile.imwrite(masks[1], np.zeros(scenes[1].labels.shape, np.uint16))
    model = tmp_path / "m.joblib"
    code, out, err = _run(["train", *images, "--labels", *masks, "-o", model, "--kind", kind], capsys)
    assert code == 1
    assert message in err and len(err.strip().splitlines()) == 1
    assert not model.exists() and not sidecar_path(model).exists()
    assert not list(tmp_path.glob(".m.joblib*"))


def test_auto_takes_a_given_learned_model_for_phase_contrast_and_says_so(scenes, small_model):
    result = segment(scenes[2].image, pixel_size_um=PX, model=small_model)
    assert choose_method(scenes[2].image)[0] == "phase"
    assert result.method == "phase" and "learned" in result.reason
    assert result.settings["model"] == "in-memory model"
    # Without a model auto takes the shipped network (it beats the classical pipeline on held-out data) and
    # says why.
    default = segment(scenes[2].image, pixel_size_um=PX)
    assert default.method == "phase" and "held-out" in default.reason and "network" in default.reason


def test_auto_keeps_the_classical_pipeline_while_the_shipped_model_does_not_beat_it(scenes, monkeypatch):
    from cellmap import segmentation

    monkeypatch.setitem(segmentation.HELD_OUT_PHASE_F1, "phase", 0.40)
    result = segment(scenes[2].image, pixel_size_um=PX)
    assert result.method == "phase-classical" and "0.40 against 0.53" in result.reason


def test_auto_choice_matches_the_benchmarked_held_out_figures():
    # The constants auto decides by are measured ones: the shipped model's by a ship check that scored this very
    # file (matched by SHA-256), the classical pipeline's by the bench (segmentation_summary.json).
    import hashlib
    import json
    from pathlib import Path

    from cellmap.segmentation import HELD_OUT_PHASE_F1
    from cellmap.segmentation_learned import DEFAULT_MODEL_PATH

    bench = Path(__file__).resolve().parents[1] / "docs" / "benchmarks"
    summary = json.loads((bench / "segmentation_summary.json").read_text())
    assert round(summary["usiigaci / phase-classical defaults"]["centroid_f1"], 3) == HELD_OUT_PHASE_F1["phase-classical"]
    shipped = hashlib.sha256(DEFAULT_MODEL_PATH.read_bytes()).hexdigest()
    scored = [check["held_out"][role]["mean"]["centroid_f1"]
              for check in (json.loads(p.read_text()) for p in sorted(bench.glob("segmentation_ship_check_v*.json")))
              for role, model in check["models"].items() if model["sha256"] == shipped]
    assert scored, "no ship check scored the shipped phase model"
    assert {round(f1, 3) for f1 in scored} == {HELD_OUT_PHASE_F1["phase"]}


@pytest.mark.data
def test_shipped_forest_segments_held_out_usiigaci(shared_data):
    model = load_model(FOREST_MODEL_PATH)
    assert FOREST_MODEL_PATH.stat().st_size <= 20e6
    assert model.metadata["command"].startswith("cellmap train ")
    image = tifffile.imread(shared_data / "usiigaci" / "set1" / "raw.tif")
    truth = read_ground_truth(shared_data / "usiigaci" / "set1" / "instances_ids.png")
    result = evaluate(segment_learned(image, pixel_size_um=PX, model=model), truth)
    # Held-out set1, measured for the shipped pixel classifier: centroid F1 0.803, AP@0.5 0.593 (set20 0.27 / 0.08, set50
    # 0.13 / 0.07: see docs/benchmarks/segmentation.md). The floors sit a little below the measured values.
    assert result["centroid_f1"] >= 0.75 and result["ap50"] >= 0.50
