"""Importing cells made elsewhere: instance label images and centroid tables."""

import numpy as np
import pandas as pd
import pytest
import tifffile
from PIL import Image

from cellmap.importers import PointsTableError, import_labels, import_points, points_to_labels
from cellmap.measure import CELL_COLUMNS, LabelImageError


def test_labels_are_relabelled_sequentially_in_order():
    labels = np.array([[0, 40, 40], [7, 0, 1000], [7, 0, 1000]], dtype=np.uint32)
    out = import_labels(labels)
    assert out.dtype == np.int32
    np.testing.assert_array_equal(out, [[0, 2, 2], [1, 0, 3], [1, 0, 3]])


@pytest.mark.parametrize("suffix", [".tif", ".png", ".npy"])
def test_label_files_of_common_tools(tmp_path, suffix):
    labels = np.zeros((20, 30), np.uint16)
    labels[2:6, 3:8] = 5
    labels[10:15, 20:25] = 9
    path = tmp_path / f"masks{suffix}"
    if suffix == ".tif":
        tifffile.imwrite(path, labels)
    elif suffix == ".png":
        Image.fromarray(labels).save(path)
    else:
        np.save(path, labels.astype(np.int64))
    out = import_labels(path, shape=(20, 30))
    assert set(np.unique(out)) == {0, 1, 2} and (out == 1).sum() == 20 and (out == 2).sum() == 25


def test_float_labels_with_whole_values_are_accepted_others_rejected():
    whole = np.array([[0, 3.0], [3.0, 8.0]], dtype=np.float32)  # e.g. MorphoLibJ 32-bit label images
    np.testing.assert_array_equal(import_labels(whole), [[0, 1], [1, 2]])
    with pytest.raises(LabelImageError, match="non-integer"):
        import_labels(np.array([[0, 0.5], [1.0, 2.0]]))
    with pytest.raises(LabelImageError, match="non-integer"):
        import_labels(np.array([[0, np.nan], [1.0, 2.0]]))


def test_bad_label_images_are_rejected(tmp_path):
    with pytest.raises(LabelImageError, match="shape"):
        import_labels(np.zeros((4, 5), np.int32), shape=(5, 4))
    with pytest.raises(LabelImageError, match=">= 0"):
        import_labels(np.array([[0, -2]]))
    with pytest.raises(LabelImageError, match="2D"):
        import_labels(np.zeros((2, 3, 4), np.int32))
    mask = np.zeros((10, 10), np.uint8)
    mask[1:3, 1:3] = mask[6:9, 6:9] = 255
    with pytest.raises(LabelImageError, match="binary mask"):
        import_labels(mask)
    rgb = tmp_path / "rgb.png"
    Image.fromarray(np.zeros((5, 5, 3), np.uint8)).save(rgb)
    with pytest.raises(LabelImageError, match="single-channel"):
        import_labels(rgb)
    (tmp_path / "empty.tif").write_bytes(b"")
    with pytest.raises(LabelImageError, match="empty"):
        import_labels(tmp_path / "empty.tif")


def test_pixel_points_are_converted_to_the_physical_frame():
    table = pd.DataFrame({"x_px": [0.0, 9.0, 4.5], "y_px": [0.0, 4.0, 2.0], "radius_px": [1.0, 2.0, 1.0],
                          "intensity": [5, 6, 7]})
    cells = import_points(table, pixel_size_um=0.5, image_shape=(5, 10))
    assert list(cells.columns)[: len(CELL_COLUMNS)] == list(CELL_COLUMNS)
    assert cells["x_um"].tolist() == [0.0, 4.5, 2.25]
    assert cells["y_um"].tolist() == [2.0, 0.0, 1.0]  # row 0 is the top: y = (n_rows - 1 - row) px
    assert cells["radius_um"].tolist() == [0.5, 1.0, 0.5]
    assert cells["area_um2"].iloc[1] == pytest.approx(np.pi)
    assert cells["touches_border"].tolist() == [True, True, False]
    assert cells["id"].tolist() == [1, 2, 3] and cells["intensity"].tolist() == [5, 6, 7]


def test_micrometre_points_keep_their_ids_and_have_no_size_without_a_radius(tmp_path):
    path = tmp_path / "points.csv"
    path.write_text("id,x_um,y_um\n10,1.0,2.0\n20,3.0,4.0\n")
    cells = import_points(path, pixel_size_um=1.0, image_shape=(10, 10))
    assert cells["id"].tolist() == [10, 20]
    assert cells["radius_um"].isna().all() and not cells["touches_border"].any()


@pytest.mark.parametrize("text, message", [
    ("a,b\n1,2\n", "x_um,y_um or x_px,y_px"),
    ("x_um,y_um\n", "no rows"),
    ("x_um,y_um\n1,\n", "missing or non-numeric"),
    ("x_um,y_um\n1,abc\n", "missing or non-numeric"),
    ("x_um,y_um\n500,1\n", "outside the image"),
    ("id,x_um,y_um\n1,1,1\n1,2,2\n", "unique positive integers"),
    ("x_um,y_um,radius_um\n1,1,0\n", "radii must be > 0"),
    ("", "empty"),
])
def test_bad_points_tables(tmp_path, text, message):
    path = tmp_path / "points.csv"
    path.write_text(text)
    with pytest.raises(PointsTableError, match=message):
        import_points(path, pixel_size_um=1.0, image_shape=(10, 10))


def test_points_become_discs_split_between_close_neighbours():
    table = pd.DataFrame({"x_px": [10.0, 16.0, 40.0], "y_px": [10.0, 10.0, 30.0], "radius_px": [5.0, 5.0, 3.0]})
    cells = import_points(table, pixel_size_um=1.0, image_shape=(40, 50))
    labels = points_to_labels(cells, image_shape=(40, 50), pixel_size_um=1.0)
    assert set(np.unique(labels)) == {0, 1, 2, 3}
    assert labels[10, 10] == 1 and labels[10, 16] == 2 and labels[30, 40] == 3
    assert labels[10, 12] == 1 and labels[10, 14] == 2  # the overlap goes to the nearer centre
    assert (labels == 3).sum() == pytest.approx(np.pi * 9, rel=0.15)


def test_sparse_huge_ids_are_relabelled_too():
    labels = np.array([[0, 2**40], [5, 2**40]], dtype=np.int64)
    np.testing.assert_array_equal(import_labels(labels), [[0, 2], [1, 2]])
