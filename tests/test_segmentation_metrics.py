"""Instance metrics on tiny literal arrays with known TP/FP/FN, invariants, and ground-truth reading."""

import numpy as np
import pytest
from PIL import Image

from cellmap.metrics import (GroundTruthError, _max_matching, evaluate, labels_from_colours,
                             read_ground_truth)


def _two_squares() -> np.ndarray:
    true = np.zeros((8, 8), np.int32)
    true[0:4, 0:4] = 1
    true[4:8, 4:8] = 2
    return true


def test_perfect_prediction_scores_one_with_any_ids():
    true = _two_squares()
    pred = np.where(true == 1, 40, np.where(true == 2, 7, 0))
    result = evaluate(pred, true)
    assert result["ap50"] == 1.0 and result["dsb_mean"] == 1.0 and result["centroid_f1"] == 1.0
    assert (result["tp50"], result["fp50"], result["fn50"]) == (2, 0, 0)


def test_missing_object_and_false_positive_counts():
    true = _two_squares()
    pred = np.zeros_like(true)
    pred[0:4, 0:4] = 1          # matches true 1
    pred[0:2, 6:8] = 2          # in background: a false positive
    result = evaluate(pred, true)
    assert (result["tp50"], result["fp50"], result["fn50"]) == (1, 1, 1)
    assert result["ap50"] == pytest.approx(1 / 3)
    assert result["centroid_f1"] == pytest.approx(2 * 1 / (2 * 1 + 1 + 1))


def test_iou_threshold_is_inclusive_at_one_half_and_dsb_counts_thresholds():
    true = np.zeros((4, 8), np.int32)
    true[:, 0:4] = 1                      # 16 px
    pred = np.zeros_like(true)
    pred[:, 0:2] = 1                      # 8 px inside: IoU = 8/16 = 0.5 exactly
    result = evaluate(pred, true)
    assert result["tp50"] == 1
    assert result["ap_by_iou"][0.55] == 0.0
    assert result["dsb_mean"] == pytest.approx(0.1)


def test_one_prediction_covering_two_truths_matches_at_most_one():
    true = _two_squares()
    pred = (true > 0).astype(np.int32)    # one blob over both squares: IoU 0.5 with each
    result = evaluate(pred, true)
    assert result["tp50"] == 1 and result["fp50"] == 0 and result["fn50"] == 1


def test_matching_maximises_the_number_of_pairs_before_their_quality():
    # Candidate pairs: pred 0 fits truths 0 (best quality) and 1; pred 1 fits only truth 0. A greedy
    # best-first choice (0-0) would leave pred 1 alone; the one-to-one optimum is 0-1 and 1-0.
    rows, cols = np.array([0, 0, 1]), np.array([0, 1, 0])
    chosen = _max_matching(rows, cols, np.array([0.9, 0.1, 0.5]), 2, 2)
    assert sorted(zip(rows[chosen], cols[chosen])) == [(0, 1), (1, 0)]


def test_centroids_match_within_half_the_median_true_radius():
    true = np.zeros((60, 60), np.int32)
    true[0:20, 0:20] = 1                  # equivalent radius 11.28 px -> match radius 5.64 px
    pred = np.zeros_like(true)
    pred[5:9, 5:9] = 1                    # centroid (6.5, 6.5): 4.24 px from (9.5, 9.5) -> match
    assert evaluate(pred, true)["centroid_tp"] == 1
    pred[:] = 0
    pred[2:6, 2:6] = 1                    # centroid (3.5, 3.5): 8.49 px away -> no match
    assert evaluate(pred, true)["centroid_tp"] == 0


def test_evaluate_is_symmetric_in_ap_and_rejects_bad_input():
    rng = np.random.default_rng(0)
    true = np.kron(rng.integers(0, 5, (6, 6)), np.ones((4, 4), int))
    pred = np.roll(true, 1, axis=1)
    a, b = evaluate(pred, true), evaluate(true, pred)
    assert a["ap50"] == pytest.approx(b["ap50"])
    assert a["dsb_mean"] == pytest.approx(b["dsb_mean"])
    with pytest.raises(ValueError, match="same shape"):
        evaluate(pred[:5], true)
    with pytest.raises(ValueError, match="integer"):
        evaluate(pred.astype(float), true)
    assert evaluate(np.zeros((3, 3), int), np.zeros((3, 3), int))["ap50"] == 1.0


def test_colour_mask_components_become_separate_instances(tmp_path):
    colours = np.array([[1, 1, 0, 2],
                        [0, 0, 0, 2],
                        [1, 0, 3, 3],
                        [1, 0, 0, 1]], np.uint8)
    labels = labels_from_colours(colours)
    # colour 1 has three 4-connected parts (top-left pair, left column pair, bottom-right pixel)
    assert len(np.unique(labels[labels > 0])) == 5
    assert labels[0, 0] == labels[0, 1] and labels[2, 0] == labels[3, 0] != labels[0, 0]
    assert labels[1, 1] == 0
    rgba = np.zeros((4, 4, 4), np.uint8)
    rgba[..., 0] = colours
    rgba[..., 3] = 255
    Image.fromarray(rgba, "RGBA").save(tmp_path / "mask.png")
    np.testing.assert_array_equal(read_ground_truth(tmp_path / "mask.png"), labels)


def test_read_ground_truth_errors(tmp_path):
    with pytest.raises(GroundTruthError, match="not found"):
        read_ground_truth(tmp_path / "absent.png")
    (tmp_path / "junk.png").write_bytes(b"not a png")
    with pytest.raises(GroundTruthError, match="cannot read"):
        read_ground_truth(tmp_path / "junk.png")


@pytest.mark.data
def test_real_ground_truth_counts_match_the_data_readme(shared_data):
    bbbc = read_ground_truth(shared_data / "bbbc039" / "masks" / "K12_s7.png")
    assert len(np.unique(bbbc)) - 1 == 231
    usiigaci = read_ground_truth(shared_data / "usiigaci" / "set1" / "instances_ids.png")
    assert len(np.unique(usiigaci)) - 1 == 66
