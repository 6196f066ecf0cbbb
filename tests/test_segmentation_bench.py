"""The segmentation benchmark's pieces: leave-one-out choice, summary, charts, the baseline, bad input."""

import matplotlib
import numpy as np
import pandas as pd
import pytest

from cellmap.bench.segmentation import (leave_one_out, load_datasets, plot_speed_accuracy, plot_stability,
                                        segment_baseline, summarize)
from cellmap.metrics import evaluate
from cellmap.segmentation_synthetic import nuclei_scene

matplotlib.use("Agg")


def _accuracy_table() -> pd.DataFrame:
    # variant "a" wins on images 1 and 2, "b" on image 3 by far.
    rows = []
    for image, ap_a, ap_b in (("i1", 0.9, 0.5), ("i2", 0.8, 0.7), ("i3", 0.1, 0.95)):
        for variant, ap in (("nuclei defaults", ap_a), ("nuclei x=1", ap_b)):
            rows.append(dict(dataset="bbbc039", image=image, method="nuclei", variant=variant, ap50=ap,
                             dsb_mean=ap / 2, centroid_f1=ap, time_s=0.1, cpu_s=0.1))
    return pd.DataFrame(rows)


def test_leave_one_out_chooses_on_the_other_images_only():
    loo = leave_one_out(_accuracy_table()).set_index("held_out_image")
    # i1 held out: on i2+i3 "a" averages 0.45, "b" 0.825 -> b, scored on i1 = 0.5
    assert loo.loc["i1", "chosen_variant"] == "nuclei x=1" and loo.loc["i1", "ap50"] == 0.5
    # i3 held out: on i1+i2 "a" 0.85 > "b" 0.6 -> a, scored on i3 = 0.1
    assert loo.loc["i3", "chosen_variant"] == "nuclei defaults" and loo.loc["i3", "ap50"] == 0.1


def test_summary_quotes_defaults_and_leave_one_out():
    table = _accuracy_table()
    speed = pd.DataFrame([dict(method="nuclei", size_px=2048, time_s=0.5, cpu_s=0.6, peak_rss_gb=np.nan)])
    summary = summarize(table, leave_one_out(table), speed)
    assert summary["bbbc039 / nuclei defaults"]["ap50"] == pytest.approx(0.6)
    # held out i1 -> b (0.5), i2 -> b (0.7), i3 -> a (0.1); the summary rounds to 4 decimals
    assert summary["bbbc039 / nuclei leave-one-out"]["ap50"] == pytest.approx((0.5 + 0.7 + 0.1) / 3, abs=5e-5)
    assert summary["speed nuclei 2048 px"]["time_s"] == 0.5


def test_charts_are_figures_with_one_panel_per_dataset_metric_and_degradation():
    table = _accuracy_table()
    fig = plot_speed_accuracy(table)
    assert len(fig.axes) == 2
    stability = pd.DataFrame([dict(axis=axis, level=level, achieved_level=level, method=method, ap50=0.5,
                                   centroid_f1=0.6)
                              for axis in ("noise", "blur_um", "illumination", "density_per_mm2")
                              for level in (0, 1) for method in ("nuclei", "phase")])
    fig = plot_stability(stability)
    assert len(fig.axes) == 4
    assert len(fig.axes[0].lines) == 4      # AP and F1 of both methods


def test_baseline_segments_separated_nuclei():
    scene = nuclei_scene(shape=(200, 200), pixel_size_um=0.65, n_cells=8, min_gap_um=5.0, seed=3)
    assert evaluate(segment_baseline(scene.image, pixel_size_um=0.65), scene.labels)["ap50"] > 0.9


def test_missing_data_is_a_clear_error_and_writes_nothing(tmp_path, capsys):
    from cellmap.cli import main

    with pytest.raises(FileNotFoundError, match="no BBBC039 or Usiigaci images"):
        load_datasets(tmp_path)
    out = tmp_path / "out"
    assert main(["bench", "segmentation", "--data-dir", str(tmp_path), "--out-dir", str(out)]) == 1
    assert "cellmap bench: error: no BBBC039 or Usiigaci images" in capsys.readouterr().err
    assert not out.exists()


def test_learned_chart_and_folds():
    from cellmap.bench.segmentation import cross_validation_folds, plot_learned

    folds = cross_validation_folds(43, folds=5, seed=0)
    assert sorted(np.concatenate(folds).tolist()) == list(range(43)) and len(folds) == 5
    assert [len(f) for f in folds] == [9, 9, 9, 8, 8]
    curve = pd.DataFrame([dict(n_train_images=n, image=f"i{k}", centroid_f1=0.5 + 0.01 * n, ap50=0.3)
                          for n in (2, 4, 8) for k in range(3)])
    cv = pd.DataFrame([dict(fold=f, image=f"i{f}", centroid_f1=0.6, ap50=0.4) for f in range(5)])
    held = pd.DataFrame([dict(image="set1", centroid_f1=0.7, ap50=0.5)])
    fig = plot_learned(curve, cv, held)
    assert len(fig.axes) == 2
    assert len(fig.axes[1].get_xticklabels()) == 6       # 5 folds + held-out


def test_learned_fits_never_train_on_their_test_images_and_the_curve_is_nested():
    from cellmap.bench.segmentation import learned_fits

    fits = learned_fits(43, folds=5, sizes=(3, 10), seed=0)
    assert sorted(fits) == ["curve10", "curve3", "fold0", "fold1", "fold2", "fold3", "fold4"]
    tested = []
    for name, (train, test) in fits.items():
        assert not set(train) & set(test)
        if name.startswith("fold"):
            assert len(train) + len(test) == 43
            tested += test
    assert sorted(tested) == list(range(43))   # cross-validation scores every image once
    assert fits["curve3"][1] == fits["fold0"][1] == fits["curve10"][1]
    assert set(fits["curve3"][0]) < set(fits["curve10"][0]) < set(fits["fold0"][0])
