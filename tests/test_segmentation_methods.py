"""Segmentation on synthetic scenes with known cells, tile stitching, errors, and the real-data goals."""

import numpy as np
import pytest
import tifffile
from scipy.spatial import cKDTree

from cellmap.metrics import evaluate, read_ground_truth
from cellmap.segmentation import (SegmentationError, SegmentationResult, choose_method, segment,
                                  segment_nuclei, segment_phase, segment_tiled)
from cellmap.segmentation_synthetic import (nuclei_scene, phase_scene, place_cells, render_labels)

BBBC039_PIXEL_UM = 0.645
USIIGACI_PIXEL_UM = 0.87


def test_touching_discs_are_split_in_two():
    # Two nuclei of radius 8 µm whose centres are 13 µm apart: they overlap by 3 µm.
    cells = np.array([[30.0, 30.0, 8.0, 8.0, 0.0], [43.0, 30.0, 8.0, 8.0, 0.0]])
    image = nuclei_scene(shape=(120, 150), pixel_size_um=0.5, n_cells=0, cells=cells).image
    labels = segment_nuclei(image, pixel_size_um=0.5)
    assert labels.max() == 2
    areas = np.bincount(labels.ravel())[1:]
    assert abs(areas[0] - areas[1]) < 0.1 * areas.mean()


def test_min_area_is_in_square_micrometres():
    cells = np.array([[20.0, 20.0, 8.0, 8.0, 0.0],     # 201 µm²
                      [50.0, 20.0, 2.0, 2.0, 0.0]])    # 12.6 µm²
    for px in (0.3, 0.6):
        size = int(round(70 / px))
        image = nuclei_scene(shape=(size, size), pixel_size_um=px, n_cells=0, cells=cells).image
        assert segment_nuclei(image, pixel_size_um=px, min_area_um2=5.0).max() == 2
        assert segment_nuclei(image, pixel_size_um=px, min_area_um2=30.0).max() == 1


def test_same_scene_at_two_pixel_sizes_gives_the_same_cells():
    cells = place_cells((200.0, 200.0), n_cells=60, min_gap_um=-2.0, seed=4)
    found = {}
    for px in (0.4, 0.8):
        n = int(round(200 / px))
        scene = nuclei_scene(shape=(n, n), pixel_size_um=px, n_cells=0, cells=cells)
        labels = segment_nuclei(scene.image, pixel_size_um=px)
        assert evaluate(labels, scene.labels)["ap50"] > 0.95
        rows, cols = np.nonzero(labels)
        ids = labels[rows, cols]
        count = np.bincount(ids)[1:]
        # centroids (µm) and areas (µm²) of the found cells, sorted by position
        cx = np.bincount(ids, (cols + 0.5) * px)[1:] / count
        cy = np.bincount(ids, (rows + 0.5) * px)[1:] / count
        order = np.lexsort((np.round(cy), np.round(cx / 5)))
        found[px] = (cx[order], cy[order], count[order] * px**2)
    (x1, y1, a1), (x2, y2, a2) = found[0.4], found[0.8]
    assert len(x1) == len(x2)
    tree = cKDTree(np.column_stack([x2, y2]))
    distance, nearest = tree.query(np.column_stack([x1, y1]))
    assert np.all(distance < 1.0)                       # µm
    np.testing.assert_allclose(a1, a2[nearest], rtol=0.12)


def test_tiled_segmentation_keeps_cells_that_straddle_seams_whole():
    px = 0.65
    # A grid of cells centred on the seams of 200-px tiles (and between them).
    centres = [(x, y) for x in np.arange(20, 500, 32) * px for y in np.arange(20, 500, 32) * px]
    seam_cells = [(200 * px + 1.0, 100 * px), (100 * px, 400 * px - 1.0), (400 * px, 400 * px)]
    chosen = [c for c in centres if all(np.hypot(c[0] - s[0], c[1] - s[1]) > 17 for s in seam_cells)]
    cells = np.array([[x, y, 7.0, 6.0, 0.3] for x, y in chosen + seam_cells])
    scene = nuclei_scene(shape=(500, 500), pixel_size_um=px, n_cells=0, cells=cells)
    whole = segment_nuclei(scene.image, pixel_size_um=px, tile_px=10_000)
    tiled = segment_nuclei(scene.image, pixel_size_um=px, tile_px=200)
    assert tiled.max() == whole.max() == len(cells)
    assert evaluate(tiled, scene.labels)["ap50"] == 1.0
    assert evaluate(tiled, whole)["dsb_mean"] > 0.97
    # each seam cell is one label, not two halves
    for x, y in seam_cells:
        row, col = int(y / px), int(x / px)
        label = tiled[row, col]
        assert label > 0
        true = scene.labels[row, col]
        assert set(np.unique(tiled[scene.labels == true])) <= {0, label}


def test_segment_tiled_stitches_a_generic_tile_function():
    labels_true = render_labels(np.array([[50.0, 50.0, 12.0, 12.0, 0.0]]), (100, 100), 1.0)
    calls = []

    def threshold(tile):
        calls.append(tile.shape)
        return (tile > 0).astype(np.int32)

    out = segment_tiled(labels_true, threshold, tile_px=50, overlap_px=20)
    assert len(calls) == 4
    assert out.max() == 1 and np.array_equal(out > 0, labels_true > 0)


def test_phase_cells_on_a_synthetic_field():
    scene = phase_scene(shape=(400, 400), pixel_size_um=0.87, n_cells=20, seed=3)
    labels = segment_phase(scene.image, pixel_size_um=0.87)
    result = evaluate(labels, scene.labels)
    assert result["centroid_f1"] > 0.85


def test_auto_chooses_by_image_type_and_says_why():
    fluorescence = nuclei_scene(shape=(200, 200), pixel_size_um=0.65, n_cells=10, seed=2).image
    phase = phase_scene(shape=(300, 300), pixel_size_um=0.87, n_cells=10, seed=2).image
    assert choose_method(fluorescence)[0] == "nuclei"
    assert choose_method(phase)[0] == "phase"
    result = segment(fluorescence, pixel_size_um=0.65)
    assert isinstance(result, SegmentationResult)
    assert result.method == "nuclei" and "fluorescence" in result.reason
    assert result.labels.dtype == np.int32 and result.labels.shape == fluorescence.shape
    assert result.settings["pixel_size_um"] == 0.65 and result.settings["min_area_um2"] == 10.0
    requested = segment(fluorescence, method="nuclei", pixel_size_um=0.65, min_area_um2=20)
    assert requested.reason == "requested" and requested.settings["min_area_um2"] == 20.0


@pytest.mark.parametrize("image, kwargs, message", [
    (np.zeros((10, 10)), {}, "uniform"),
    (np.full((10, 10), np.nan), {}, "NaN"),
    (np.zeros((4, 10, 10)), {}, "2D"),
    (np.arange(100.0).reshape(10, 10), {"pixel_size_um": 0}, "> 0"),
    (np.arange(100.0).reshape(10, 10), {"pixel_size_um": -1}, "> 0"),
    (np.arange(100.0).reshape(10, 10), {"method": "magic"}, "unknown segmentation method"),
    (np.arange(100.0).reshape(10, 10), {"method": "nuclei", "radius": 3}, "unknown nuclei setting"),
    (np.arange(100.0).reshape(10, 10), {"method": "nuclei", "smoothing_um": -1}, "smoothing_um"),
])
def test_bad_input_is_a_clear_error(image, kwargs, message):
    kwargs = {"pixel_size_um": 1.0, **kwargs}
    with pytest.raises(SegmentationError, match=message):
        segment(image, **kwargs)


def _bbbc039(shared_data):
    for path in sorted((shared_data / "bbbc039" / "images").glob("*.tif")):
        yield tifffile.imread(path), read_ground_truth(shared_data / "bbbc039" / "masks" / f"{path.stem}.png")


@pytest.mark.data
def test_bbbc039_goal_with_defaults(shared_data):
    scores = [evaluate(segment(image, pixel_size_um=BBBC039_PIXEL_UM).labels, truth)
              for image, truth in _bbbc039(shared_data)]
    assert len(scores) == 9
    assert np.mean([s["ap50"] for s in scores]) >= 0.80
    assert np.mean([s["centroid_f1"] for s in scores]) >= 0.92


@pytest.mark.data
def test_bbbc039_is_recognised_as_fluorescence(shared_data):
    for image, _ in _bbbc039(shared_data):
        assert choose_method(image)[0] == "nuclei"


@pytest.mark.data
def test_usiigaci_phase_contrast_beats_the_baseline(shared_data):
    # The classical texture pipeline (auto takes the learned model, tested in test_segmentation_learned.py)
    # reaches 0.53 on the mean of the
    # three sets (see docs/benchmarks/segmentation.md), so the test guards what it does reach: well
    # above the untuned baseline (0.27-0.41).
    scores = []
    for name in ("set1", "set20", "set50"):
        image = tifffile.imread(shared_data / "usiigaci" / name / "raw.tif")
        truth = read_ground_truth(shared_data / "usiigaci" / name / "instances_ids.png")
        assert choose_method(image)[0] == "phase"
        result = segment(image, method="phase-classical", pixel_size_um=USIIGACI_PIXEL_UM)
        assert result.method == "phase-classical"
        scores.append(evaluate(result.labels, truth)["centroid_f1"])
    assert np.mean(scores) >= 0.50


def test_merge_ratio_joins_a_split_without_a_neck_but_keeps_a_real_contact():
    px = 0.5
    # A peanut: two discs of radius 8 µm, centres 6 µm apart (a shallow waist) -> one object.
    peanut = np.array([[30.0, 30.0, 8.0, 8.0, 0.0], [36.0, 30.0, 8.0, 8.0, 0.0]])
    # A contact: centres 14 µm apart (overlap 2 µm, a narrow neck) -> two objects.
    contact = np.array([[30.0, 30.0, 8.0, 8.0, 0.0], [44.0, 30.0, 8.0, 8.0, 0.0]])
    for cells, expected in ((peanut, 1), (contact, 2)):
        image = nuclei_scene(shape=(120, 160), pixel_size_um=px, n_cells=0, cells=cells).image
        merged = segment_nuclei(image, pixel_size_um=px, seed_separation_um=2.0, merge_ratio=0.8)
        assert merged.max() == expected
