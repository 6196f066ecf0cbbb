"""`cellmap segment` and `cellmap overlay`: outputs, provenance, and one-line errors with no partial output."""

import json

import numpy as np
import pandas as pd
import pytest
import tifffile

from cellmap import cli
from cellmap.imageio import read_image

PX = 0.65


@pytest.fixture()
def scene(tmp_path):
    """A calibrated ImageJ image with three bright blobs and their label image."""
    rng = np.random.default_rng(3)
    labels = np.zeros((80, 120), np.uint16)
    labels[10:22, 10:24] = 4
    labels[40:52, 60:70] = 9
    labels[70:80, 100:112] = 2  # cut by the bottom border
    image = rng.normal(100, 4, labels.shape)
    image[labels > 0] += 400
    image_path = tmp_path / "cells.tif"
    tifffile.imwrite(image_path, image.astype(np.uint16), imagej=True, resolution=(1 / PX, 1 / PX),
                     metadata={"unit": "um"})
    labels_path = tmp_path / "masks.tif"
    tifffile.imwrite(labels_path, labels)
    return tmp_path, image_path, labels_path, labels


def _run(argv, capsys):
    code = cli.main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_segment_labels_writes_table_sidecar_and_labels(scene, capsys):
    folder, image_path, labels_path, labels = scene
    out = folder / "out"
    out.mkdir()
    code, stdout, _ = _run(["segment", image_path, "--method", "labels", "--import", labels_path,
                            "-o", out / "cells.csv", "--labels-out", out / "labels.tif", "--json"], capsys)
    assert code == 0
    summary = json.loads(stdout)
    assert summary["n_cells"] == 3 and summary["n_touching_border"] == 1
    assert summary["pixel_size_source"] == "imagej" and summary["pixel_size_um"] == pytest.approx(PX)
    cells = pd.read_csv(out / "cells.csv")
    assert cells["id"].tolist() == [1, 2, 3]  # relabelled 2, 4, 9 -> 1, 2, 3
    assert cells.loc[0, "area_um2"] == pytest.approx(120 * PX**2)
    meta = json.loads((out / "cells.csv.json").read_text())
    assert meta["pixel_size_source"] == "imagej" and meta["method"] == "labels"
    assert meta["image_sha256"] == read_image(image_path).sha256 and meta["image_shape"] == [80, 120]
    written = tifffile.imread(out / "labels.tif")
    assert written.dtype == np.uint16 and written.shape == labels.shape
    np.testing.assert_array_equal(written > 0, labels > 0)
    back = read_image(out / "labels.tif")  # the pixel size travels with the labels
    assert back.pixel_size_um == pytest.approx(PX) and back.pixel_size_source == "imagej"
    assert sorted(p.name for p in out.iterdir()) == ["cells.csv", "cells.csv.json", "labels.tif"]


def test_labels_out_switches_to_float32_past_65535_cells_and_reads_back_exactly(tmp_path):
    labels = np.arange(300 * 300, dtype=np.int32).reshape(300, 300)
    from cellmap.cells import write_labels_tiff
    from cellmap.importers import import_labels

    write_labels_tiff(tmp_path / "many.tif", labels, 0.5)
    written = tifffile.imread(tmp_path / "many.tif")
    assert written.dtype == np.float32  # ImageJ has no 32-bit integer images; float32 is exact to 2**24
    np.testing.assert_array_equal(written, labels)
    np.testing.assert_array_equal(import_labels(tmp_path / "many.tif"), labels)  # 0..n-1 is already sequential


def test_labels_out_is_an_imagej_tiff_calibrated_in_um(tmp_path):
    from cellmap.cells import write_labels_tiff

    labels = np.zeros((700, 600), dtype=np.int32)
    labels[100:200, 50:80] = 3
    labels[600:690, 500:590] = 70000 - 1
    write_labels_tiff(tmp_path / "l.tif", labels[:, :], 0.645)
    with tifffile.TiffFile(tmp_path / "l.tif") as tif:
        page = tif.pages[0]
        assert tif.is_imagej and tif.imagej_metadata["unit"] == "um"
        assert not page.is_tiled and len(tif.pages) == 1  # ImageJ's own reader refuses tiled TIFFs
        assert page.compression in (1, 8)  # none or Adobe deflate: both read by ImageJ
        num, den = page.tags["XResolution"].value
        assert num / den == pytest.approx(1 / 0.645)  # pixels per µm, as ImageJ writes them
        num, den = page.tags["YResolution"].value
        assert num / den == pytest.approx(1 / 0.645)
        assert page.shape == labels.shape
        np.testing.assert_array_equal(page.asarray(), labels)
    with pytest.raises(ValueError, match="2\\*\\*24"):
        write_labels_tiff(tmp_path / "huge.tif", np.full((2, 2), (1 << 24) + 1), 0.5)
    assert not (tmp_path / "huge.tif").exists()


def test_segment_points_and_evaluation_against_itself(scene, capsys):
    folder, image_path, labels_path, _ = scene
    points = folder / "points.csv"
    points.write_text("x_px,y_px,radius_px\n16.5,15.5,6\n64.5,45.5,5.5\n105.5,76,6\n")
    code, stdout, _ = _run(["segment", image_path, "--method", "points", "--import", points,
                            "-o", folder / "p.csv", "--json"], capsys)
    assert code == 0
    cells = pd.read_csv(folder / "p.csv")
    assert cells["x_um"].tolist() == pytest.approx([16.5 * PX, 64.5 * PX, 105.5 * PX])
    assert cells["y_um"].tolist() == pytest.approx([(79 - 15.5) * PX, (79 - 45.5) * PX, (79 - 76) * PX])
    code, stdout, _ = _run(["segment", image_path, "--method", "labels", "--import", labels_path,
                            "--evaluate", labels_path, "--json"], capsys)
    evaluation = json.loads(stdout)["evaluation"]
    assert code == 0 and evaluation["ap50"] == 1.0 and evaluation["centroid_f1"] == 1.0


def test_segment_flags_uncertain_cells(scene, capsys):
    folder, image_path, labels_path, _ = scene
    code, stdout, _ = _run(["segment", image_path, "--method", "labels", "--import", labels_path,
                            "--critical-radius-um", "15", "-o", folder / "c.csv", "--json"], capsys)
    assert code == 0
    cells = pd.read_csv(folder / "c.csv")
    # 15 µm = 23 px. Ids follow the old labels 2, 4, 9: the bottom-border cell (2) and the one 10-16 px
    # from the top-left corner (4) are uncertain; the middle one (9), 28+ px from every edge, is not.
    assert cells["uncertain"].tolist() == [True, True, False]
    assert json.loads(stdout)["n_uncertain"] == 2


def _bad_inputs(folder):
    empty = folder / "empty.tif"
    empty.write_bytes(b"")
    text = folder / "text.tif"
    text.write_text("not an image")
    full = folder / "full.tif"
    tifffile.imwrite(full, np.random.default_rng(0).integers(0, 999, (100, 100)).astype(np.uint16))
    truncated = folder / "truncated.tif"
    truncated.write_bytes(full.read_bytes()[:5000])
    uniform = folder / "uniform.tif"
    tifffile.imwrite(uniform, np.full((20, 20), 5, np.uint16))
    saturated = folder / "saturated.tif"
    tifffile.imwrite(saturated, np.full((20, 20), 255, np.uint8))
    nan = folder / "nan.tif"
    tifffile.imwrite(nan, np.where(np.eye(20) > 0, np.nan, 1).astype(np.float32))
    stack = folder / "stack.tif"
    tifffile.imwrite(stack, np.random.default_rng(0).integers(0, 999, (3, 20, 20)).astype(np.uint16),
                     imagej=True, metadata={"axes": "ZYX"})
    return [
        ([empty, "--pixel-size-um", 1], "empty"),
        ([text, "--pixel-size-um", 1], "not a TIFF"),
        ([truncated, "--pixel-size-um", 1], "truncated"),
        ([uniform, "--pixel-size-um", 1], "uniform"),
        ([saturated, "--pixel-size-um", 1], "uniform"),
        ([nan, "--pixel-size-um", 1], "NaN"),
        ([stack, "--pixel-size-um", 1], "Z=3"),
        ([stack, "--pixel-size-um", 1, "--z", 5], "out of range"),
        ([stack, "--pixel-size-um", 1, "--z", 0, "--channel", 1], "no channel axis"),
        ([stack, "--z", 0], "no pixel size"),
        ([stack, "--z", 0, "--pixel-size-um", 0], "positive"),
        ([stack, "--z", 0, "--pixel-size-um", -2], "positive"),
        ([folder / "absent.tif", "--pixel-size-um", 1], "no such file"),
    ]


def test_bad_input_is_one_line_exit_1_and_leaves_no_output(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    for argv, message in _bad_inputs(tmp_path):
        code, stdout, stderr = _run(["segment", *argv, "-o", out / "cells.csv",
                                     "--labels-out", out / "labels.tif"], capsys)
        assert code == 1, (argv, stderr)
        lines = stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("cellmap segment: error: "), stderr
        assert message in lines[0], (message, lines[0])
        assert list(out.iterdir()) == [], argv


def test_late_failure_leaves_no_output(scene, capsys):
    folder, image_path, labels_path, _ = scene
    wrong = folder / "wrong.tif"
    tifffile.imwrite(wrong, np.ones((10, 10), np.uint16))
    out = folder / "out"
    out.mkdir()
    code, _, stderr = _run(["segment", image_path, "--method", "labels", "--import", labels_path,
                            "--evaluate", wrong, "-o", out / "cells.csv", "--labels-out", out / "l.tif"], capsys)
    assert code == 1 and "shape" in stderr
    code, _, stderr = _run(["segment", image_path, "--method", "labels", "--import", wrong,
                            "-o", out / "cells.csv"], capsys)
    assert code == 1 and "differs from the image" in stderr
    code, _, stderr = _run(["segment", image_path, "--method", "points", "-o", out / "cells.csv"], capsys)
    assert code == 1 and "--import" in stderr
    assert list(out.iterdir()) == []


def test_overlay_from_segment_outputs(scene, capsys):
    folder, image_path, labels_path, _ = scene
    assert _run(["segment", image_path, "--method", "labels", "--import", labels_path,
                 "-o", folder / "cells.csv", "--labels-out", folder / "labels.tif"], capsys)[0] == 0
    (folder / "pairs.csv").write_text("id_a,id_b\n1,2\n2,3\n")
    (folder / "dcrit.csv").write_text("alpha_deg,d_crit_um\n" + "".join(
        f"{a},{10 + 5 * np.cos(np.radians(a)):.3f}\n" for a in range(0, 360, 20)))
    code, stdout, stderr = _run(["overlay", folder / "cells.csv", image_path, "--column", "area_um2",
                                 "-o", folder / "fig.png", "--labels", folder / "labels.tif",
                                 "--links", folder / "pairs.csv", "--critical-areas", folder / "dcrit.csv",
                                 "--flow-angle-deg", "30", "--json"], capsys)
    assert code == 0, stderr
    written = json.loads(stdout)["written"]
    assert [p.rsplit("/", 1)[-1] for p in written] == ["fig.png", "fig.svg", "fig.pdf"]
    assert all((folder / name).stat().st_size > 1000 for name in ("fig.png", "fig.svg", "fig.pdf"))
    # without labels the cells are drawn from the table
    code, _, stderr = _run(["overlay", folder / "cells.csv", image_path, "--column", "radius_um",
                            "-o", folder / "ellipses.png", "--style", "outline"], capsys)
    assert code == 0, stderr


def test_overlay_refuses_an_image_at_another_scale(scene, capsys):
    folder, image_path, labels_path, _ = scene
    assert _run(["segment", image_path, "--method", "labels", "--import", labels_path,
                 "-o", folder / "cells.csv"], capsys)[0] == 0
    code, _, stderr = _run(["overlay", folder / "cells.csv", image_path, "--column", "area_um2",
                            "-o", folder / "fig.png", "--pixel-size-um", "0.3"], capsys)
    assert code == 1 and "µm/px" in stderr
    code, _, stderr = _run(["overlay", folder / "cells.csv", image_path, "--column", "psi_nope",
                            "-o", folder / "fig.png"], capsys)
    assert code == 1 and "psi_nope" in stderr
    assert not list(folder.glob("fig.*"))
