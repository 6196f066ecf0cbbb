"""Measurements in the physical frame: positions, sizes, ellipses, the rows-down mirror, border flags."""

import json

import numpy as np
import pandas as pd
import pytest

from cellmap.measure import (
    CELL_COLUMNS,
    LabelImageError,
    critical_area_polygons,
    flag_uncertain,
    measure_cells,
    read_cells_csv,
    write_cells_csv,
)


def _ellipse_labels(shape, centre_xy_px, semi_axes_px, angle_deg, cell_id=1, labels=None):
    """Rasterise an ellipse defined in the physical frame (x right, y up) onto a rows-down image."""
    n_rows, n_cols = shape
    rows, cols = np.mgrid[0:n_rows, 0:n_cols]
    x, y = cols - centre_xy_px[0], (n_rows - 1 - rows) - centre_xy_px[1]
    t = np.radians(angle_deg)
    u, v = x * np.cos(t) + y * np.sin(t), -x * np.sin(t) + y * np.cos(t)
    labels = np.zeros(shape, np.int32) if labels is None else labels
    labels[(u / semi_axes_px[0]) ** 2 + (v / semi_axes_px[1]) ** 2 <= 1] = cell_id
    return labels


def test_literal_square_position_area_and_frame():
    labels = np.zeros((6, 9), np.int32)
    labels[1:3, 5:7] = 4  # rows 1-2, cols 5-6: centre row 1.5, col 5.5
    cells = measure_cells(labels, pixel_size_um=0.5)
    assert list(cells.columns) == list(CELL_COLUMNS)
    row = cells.iloc[0]
    assert row["id"] == 4
    assert row["x_um"] == pytest.approx(5.5 * 0.5)
    assert row["y_um"] == pytest.approx((6 - 1 - 1.5) * 0.5)  # y up from the bottom-left pixel centre
    assert row["area_um2"] == pytest.approx(4 * 0.25)
    assert row["radius_um"] == pytest.approx(np.sqrt(1.0 / np.pi))
    assert not row["touches_border"]


@pytest.mark.parametrize("angle", [0, 20, 45, 70, -30, -75, 90])
def test_orientation_is_counterclockwise_from_x_with_y_up(angle):
    labels = _ellipse_labels((161, 161), (80, 80), (40, 14), angle)
    cells = measure_cells(labels, pixel_size_um=0.25)
    measured = cells.loc[0, "orientation_deg"]
    difference = (measured - angle + 90) % 180 - 90  # an axis: 90 and -90 are the same
    assert abs(difference) < 1.0
    assert cells.loc[0, "major_axis_um"] == pytest.approx(80 * 0.25, rel=0.02)
    assert cells.loc[0, "minor_axis_um"] == pytest.approx(28 * 0.25, rel=0.05)


def test_image_mirror_flips_the_sign_of_orientation():
    labels = _ellipse_labels((101, 101), (50, 50), (30, 8), 30)
    upright = measure_cells(labels, pixel_size_um=1.0).loc[0, "orientation_deg"]
    flipped = measure_cells(labels[::-1], pixel_size_um=1.0).loc[0, "orientation_deg"]
    assert upright == pytest.approx(30, abs=1) and flipped == pytest.approx(-30, abs=1)


def test_a_cell_in_the_top_row_is_high_y():
    labels = np.zeros((50, 40), np.int32)
    labels[2:6, 10:14] = 1  # near the top as displayed
    labels[44:48, 10:14] = 2  # near the bottom
    cells = measure_cells(labels, pixel_size_um=1.0).set_index("id")
    assert cells.loc[1, "y_um"] > cells.loc[2, "y_um"]
    assert cells.loc[1, "y_um"] == pytest.approx(49 - 3.5)


def test_cells_cut_by_the_border_are_kept_and_flagged():
    labels = np.zeros((30, 30), np.int32)
    labels[0:4, 10:15] = 1
    labels[10:14, 26:30] = 2
    labels[10:14, 10:14] = 3
    labels[26:30, 0:3] = 4
    cells = measure_cells(labels, pixel_size_um=1.0).set_index("id")
    assert cells["touches_border"].to_dict() == {1: True, 2: True, 3: False, 4: True}


def test_empty_label_image_gives_an_empty_table_with_the_columns():
    cells = measure_cells(np.zeros((8, 8), np.uint16), pixel_size_um=1.0)
    assert len(cells) == 0 and list(cells.columns) == list(CELL_COLUMNS)


def test_pixel_size_scales_lengths_and_areas():
    labels = _ellipse_labels((80, 90), (40, 35), (20, 9), 10)
    one = measure_cells(labels, pixel_size_um=1.0).iloc[0]
    scaled = measure_cells(labels, pixel_size_um=0.3).iloc[0]
    for column in ("x_um", "y_um", "radius_um", "major_axis_um", "minor_axis_um"):
        assert scaled[column] == pytest.approx(0.3 * one[column])
    assert scaled["area_um2"] == pytest.approx(0.09 * one["area_um2"])
    assert scaled["orientation_deg"] == pytest.approx(one["orientation_deg"])


@pytest.mark.parametrize("bad", [np.zeros((3, 3, 2), np.int32), np.zeros((4, 4), np.float32),
                                 np.full((4, 4), -1, np.int32)])
def test_invalid_label_images_are_rejected(bad):
    with pytest.raises(LabelImageError):
        measure_cells(bad, pixel_size_um=1.0)


@pytest.mark.parametrize("size", [0, -1, float("nan")])
def test_invalid_pixel_size_is_rejected(size):
    with pytest.raises(ValueError, match="pixel_size_um"):
        measure_cells(np.ones((4, 4), np.int32), pixel_size_um=size)


def test_uncertain_when_the_critical_disc_reaches_past_the_border():
    labels = np.zeros((100, 200), np.int32)
    labels[48:52, 8:12] = 1  # 10 µm from the left edge
    labels[48:52, 98:102] = 2  # 50 µm from the left/right edges, 50 from top/bottom
    cells = measure_cells(labels, pixel_size_um=1.0)
    flagged = flag_uncertain(cells, image_shape=labels.shape, pixel_size_um=1.0, critical_radius_um=20)
    assert flagged.set_index("id")["uncertain"].to_dict() == {1: True, 2: False}
    assert flagged.loc[0, "border_distance_um"] == pytest.approx(9.5 + 0.5)
    both = flag_uncertain(cells, image_shape=labels.shape, pixel_size_um=1.0, critical_radius_um=[5, 55])
    assert both["uncertain"].tolist() == [False, True]
    assert "uncertain" not in cells  # a copy, not in place


def test_uncertain_follows_the_direction_of_the_critical_area():
    """A critical area reaching far only downstream flags only cells near the downstream edge."""
    labels = np.zeros((100, 100), np.int32)
    labels[48:52, 8:12] = 1  # near the left edge
    labels[48:52, 88:92] = 2  # near the right edge
    cells = measure_cells(labels, pixel_size_um=1.0)
    angles = np.arange(0, 360, 10.0)
    radii = np.where(np.cos(np.radians(angles)) > 0.9, 30.0, 5.0)  # long lobe at α ≈ 0 (downstream)
    to_right = flag_uncertain(cells, image_shape=labels.shape, pixel_size_um=1.0, critical_radius_um=radii,
                              angles_deg=angles, flow_angle_deg=0.0)
    to_left = flag_uncertain(cells, image_shape=labels.shape, pixel_size_um=1.0, critical_radius_um=radii,
                             angles_deg=angles, flow_angle_deg=180.0)
    assert to_right["uncertain"].tolist() == [False, True]
    assert to_left["uncertain"].tolist() == [True, False]


def test_critical_polygon_vertices_point_along_the_flow():
    x, y = critical_area_polygons([10.0], [20.0], [5.0, 1.0, 1.0, 1.0], angles_deg=[0, 90, 180, 270],
                                  flow_angle_deg=90.0)
    assert (x[0, 0], y[0, 0]) == (pytest.approx(10.0), pytest.approx(25.0))  # α = 0 is downstream = up
    assert (x[0, 1], y[0, 1]) == (pytest.approx(9.0), pytest.approx(20.0))  # α = 90 is left of the flow


def test_csv_and_sidecar_round_trip(tmp_path):
    labels = _ellipse_labels((40, 50), (20, 20), (8, 5), 15)
    cells = measure_cells(labels, pixel_size_um=0.65, pixel_size_source="imagej", image_sha256="ab" * 32)
    path = tmp_path / "cells.csv"
    sidecar = write_cells_csv(cells, path)
    assert sidecar == tmp_path / "cells.csv.json"
    meta = json.loads(sidecar.read_text())
    assert meta["pixel_size_source"] == "imagej" and meta["pixel_size_um"] == 0.65
    back = read_cells_csv(path)
    pd.testing.assert_frame_equal(back, cells, check_exact=False, rtol=1e-5)
    assert back.attrs["image_sha256"] == "ab" * 32
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cells.csv", "cells.csv.json"]  # no temporaries


def test_reading_a_table_without_coordinates_is_an_error(tmp_path):
    (tmp_path / "t.csv").write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="x_um"):
        read_cells_csv(tmp_path / "t.csv")


def test_moments_match_scikit_image_regionprops():
    from skimage.measure import regionprops_table
    from skimage.segmentation import expand_labels

    rng = np.random.default_rng(5)
    seeds = np.zeros((300, 400), np.int32)
    seeds[rng.integers(0, 300, 60), rng.integers(0, 400, 60)] = rng.permutation(np.arange(1, 61)) * 7
    labels = expand_labels(seeds, distance=12)
    cells = measure_cells(labels, pixel_size_um=1.0)
    props = regionprops_table(labels, properties=("label", "area", "centroid", "axis_major_length",
                                                  "axis_minor_length"))
    assert cells["id"].tolist() == props["label"].tolist()
    np.testing.assert_allclose(cells["area_um2"], props["area"])
    np.testing.assert_allclose(cells["x_um"], props["centroid-1"])
    np.testing.assert_allclose(cells["y_um"], 299 - props["centroid-0"])
    np.testing.assert_allclose(cells["major_axis_um"], props["axis_major_length"], rtol=1e-9)
    np.testing.assert_allclose(cells["minor_axis_um"], props["axis_minor_length"], rtol=1e-9, atol=1e-9)


def test_huge_sparse_ids_are_measured_under_their_own_ids():
    labels = np.zeros((20, 20), np.int64)
    labels[2:5, 2:5] = 2**40
    labels[10:14, 10:12] = 3
    cells = measure_cells(labels, pixel_size_um=1.0)
    assert cells["id"].tolist() == [3, 2**40] and cells["area_um2"].tolist() == [8.0, 9.0]
