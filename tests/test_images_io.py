"""Reading images: formats, axis selection, pixel-size precedence and provenance, bad input."""

from pathlib import Path

import numpy as np
import pytest
import tifffile
from PIL import Image

from cellmap.imageio import (
    AxisSelectionError,
    ImageContentError,
    ImageReadError,
    PixelSizeError,
    file_sha256,
    read_image,
)


def _noise(shape, dtype=np.uint16, seed=0):
    rng = np.random.default_rng(seed)
    if np.issubdtype(dtype, np.floating):
        return rng.normal(100, 10, shape).astype(dtype)
    return rng.integers(10, 200, shape).astype(dtype)


def _imagej(path, data, *, axes, size_um=0.5, unit="um"):
    tifffile.imwrite(path, data, imagej=True, resolution=(1 / size_um, 1 / size_um),
                     metadata={"axes": axes, "unit": unit})
    return path


# --- formats and pixel types --------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.uint32, np.int16, np.float32, np.float64])
def test_single_page_tiff_keeps_pixels_and_type(tmp_path, dtype):
    data = _noise((30, 40), dtype)
    path = tmp_path / "plane.tif"
    tifffile.imwrite(path, data, resolution=(1e4 / 0.8, 1e4 / 0.8), resolutionunit="CENTIMETER")
    image = read_image(path)
    np.testing.assert_array_equal(image.data, data)
    assert image.data.dtype == dtype and image.dtype == np.dtype(dtype).name
    assert image.pixel_size_um == pytest.approx(0.8) and image.pixel_size_source == "resolution-tags"
    assert image.sha256 == file_sha256(path) and len(image.sha256) == 64


def test_imagej_hyperstack_needs_and_honours_every_axis_choice(tmp_path):
    data = _noise((2, 3, 4, 20, 25))  # T Z C Y X
    data[1, 2, 3] += 1000  # a marked plane
    path = _imagej(tmp_path / "hyper.tif", data, axes="TZCYX")
    with pytest.raises(AxisSelectionError, match=r"T=2 x Z=3 x C=4 x Y=20 x X=25"):
        read_image(path)
    with pytest.raises(AxisSelectionError, match="--frame"):
        read_image(path, channel=3, z=2)
    image = read_image(path, frame=1, z=2, channel=3)
    np.testing.assert_array_equal(image.data, data[1, 2, 3])
    assert dict(image.selection) == {"T": 1, "Z": 2, "C": 3}
    assert image.axes == "TZCYX" and image.shape == data.shape
    assert image.pixel_size_um == pytest.approx(0.5) and image.pixel_size_source == "imagej"


@pytest.mark.parametrize("unit", ["um", "µm", "micron", "microns", "\\u00B5m"])
def test_imagej_unit_strings_are_read_verbatim(tmp_path, unit):
    path = _imagej(tmp_path / "u.tif", _noise((10, 12)), axes="YX", size_um=0.25, unit=unit)
    image = read_image(path)
    assert (image.pixel_size_um, image.pixel_size_source) == (pytest.approx(0.25), "imagej")


def test_imagej_nanometre_unit_is_converted(tmp_path):
    path = _imagej(tmp_path / "nm.tif", _noise((10, 12)), axes="YX", size_um=130.0, unit="nm")
    assert read_image(path).pixel_size_um == pytest.approx(0.13)


def test_imagej_uncalibrated_pixel_unit_is_not_a_size(tmp_path):
    path = _imagej(tmp_path / "px.tif", _noise((10, 12)), axes="YX", size_um=1.0, unit="pixel")
    with pytest.raises(PixelSizeError, match="--pixel-size-um"):
        read_image(path)


def test_ome_tiff_wins_over_resolution_tags_and_converts_units(tmp_path):
    data = _noise((3, 2, 16, 18))
    path = tmp_path / "image.ome.tif"
    tifffile.imwrite(path, data, ome=True, resolution=(1e4 / 5.0, 1e4 / 5.0), resolutionunit="CENTIMETER",
                     metadata={"axes": "ZCYX", "PhysicalSizeX": 325.0, "PhysicalSizeXUnit": "nm",
                               "PhysicalSizeY": 325.0, "PhysicalSizeYUnit": "nm"})
    image = read_image(path, z=1, channel=0)
    assert image.pixel_size_source == "ome" and image.pixel_size_um == pytest.approx(0.325)
    np.testing.assert_array_equal(image.data, data[1, 0])


def test_one_plane_of_a_large_stack_is_read_without_the_rest(tmp_path):
    import tracemalloc

    stack = np.random.default_rng(0).integers(0, 4000, (16, 3, 512, 512)).astype(np.uint16)  # 25 MB
    for name, options in {"ij.tif": {"imagej": True, "metadata": {"axes": "TCYX", "unit": "um"},
                                     "resolution": (2.0, 2.0)},
                          "ome.tif": {"ome": True, "metadata": {"axes": "TCYX", "PhysicalSizeX": 0.5,
                                                                "PhysicalSizeY": 0.5}}}.items():
        tifffile.imwrite(tmp_path / name, stack, **options)
        tracemalloc.start()
        try:
            image = read_image(tmp_path / name, frame=9, channel=2)
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        np.testing.assert_array_equal(image.data, stack[9, 2])
        # one plane is 0.5 MB; tifffile's own bookkeeping adds about 2 MB
        assert peak < stack.nbytes / 5, f"{name}: peak {peak} bytes to read one plane of {stack.nbytes}"


def test_multi_page_tiff_pages_are_frames(tmp_path):
    path = tmp_path / "pages.tif"
    pages = [_noise((12, 14), seed=k) for k in range(3)]
    for page in pages:
        tifffile.imwrite(path, page, append=True, metadata=None, resolution=(1e4, 1e4),
                         resolutionunit="CENTIMETER")
    with pytest.raises(AxisSelectionError, match="I=3"):
        read_image(path)
    np.testing.assert_array_equal(read_image(path, frame=2).data, pages[2])
    with pytest.raises(AxisSelectionError, match="out of range"):
        read_image(path, frame=3)


def test_rgb_is_luminance_unless_a_channel_is_chosen(tmp_path):
    rgb = np.zeros((10, 12, 3), dtype=np.uint8)
    rgb[..., 0] = 200
    rgb[2:5, 3:7, 2] = 100
    path = tmp_path / "rgb.tif"
    tifffile.imwrite(path, rgb, photometric="rgb", resolution=(1e4, 1e4), resolutionunit="CENTIMETER")
    grey = read_image(path).data
    assert grey.dtype == np.float32 and grey.shape == (10, 12)
    assert grey[3, 4] == pytest.approx(0.299 * 200 + 0.114 * 100, rel=1e-5)
    np.testing.assert_array_equal(read_image(path, channel=2).data, rgb[..., 2])


def test_png_density_is_a_resolution_tag_and_16_bit_survives(tmp_path):
    data = _noise((20, 30), np.uint16) * 100
    path = tmp_path / "plane.png"
    Image.fromarray(data).save(path, dpi=(25400 / 0.5, 25400 / 0.5))
    image = read_image(path)
    np.testing.assert_array_equal(image.data, data)
    assert (image.pixel_size_um, image.pixel_size_source) == (pytest.approx(0.5, rel=1e-4), "resolution-tags")


def test_jpeg_without_calibration_needs_the_user_size(tmp_path):
    path = tmp_path / "plane.jpg"
    Image.fromarray(_noise((20, 30), np.uint8)).save(path, quality=95)
    with pytest.raises(PixelSizeError):
        read_image(path)
    image = read_image(path, pixel_size_um=0.4)
    assert image.data.shape == (20, 30) and image.pixel_size_source == "user"


# --- pixel size precedence ----------------------------------------------------------------------------


@pytest.mark.data
def test_bbbc039_metamorph_calibration_beats_its_72_dpi(shared_data):
    path = sorted((shared_data / "bbbc039" / "images").glob("*.tif"))[0]
    with tifffile.TiffFile(path) as tif:  # the trap: the baseline tags say 72 dpi
        assert tif.pages[0].tags["XResolution"].value == (72, 1)
    image = read_image(path)
    assert image.pixel_size_um == pytest.approx(0.645) and image.pixel_size_source == "metamorph"
    assert image.data.shape == (520, 696) and image.data.dtype == np.uint16


@pytest.mark.data
def test_user_pixel_size_overrides_the_file_and_the_file_value_is_kept(shared_data):
    path = sorted((shared_data / "bbbc039" / "images").glob("*.tif"))[0]
    image = read_image(path, pixel_size_um=0.5)
    assert (image.pixel_size_um, image.pixel_size_source) == (0.5, "user")
    assert (image.file_pixel_size_um, image.file_pixel_size_source) == (pytest.approx(0.645), "metamorph")


@pytest.mark.data
def test_usiigaci_nis_elements_calibration_matches_the_optics(shared_data):
    """The README derives about 0.87 µm/px from the optics; NIS-Elements wrote 0.8708 in its tag 65326."""
    image = read_image(shared_data / "usiigaci" / "set1" / "raw.tif")
    assert image.pixel_size_source == "nis-elements"
    assert image.pixel_size_um == pytest.approx(0.87, abs=0.005)


def _nis_tags(calibration, signature=True):
    block = ("SLxPictureMetadata" if signature else "SomethingElse").encode("utf-16-le")
    return [(65326, "d", 1, calibration, True), (65331, 7, len(block), block, True)]


def test_nis_elements_tag_counts_only_beside_its_own_metadata(tmp_path):
    path = tmp_path / "nis.tif"
    tifffile.imwrite(path, _noise((10, 10)), extratags=_nis_tags(0.33))
    assert (read_image(path).pixel_size_um, read_image(path).pixel_size_source) == (0.33, "nis-elements")
    for name, tags in {"foreign.tif": _nis_tags(0.33, signature=False), "uncalibrated.tif": _nis_tags(1.0),
                       "bare.tif": _nis_tags(0.33)[:1]}.items():
        tifffile.imwrite(tmp_path / name, _noise((10, 10)), extratags=tags)
        with pytest.raises(PixelSizeError, match="no pixel size"):
            read_image(tmp_path / name)


@pytest.mark.parametrize("resolution, unit", [((72, 72), "INCH"), ((96, 96), "INCH"), ((1, 1), "NONE"),
                                              ((1e4, 1e4), "NONE")])
def test_screen_defaults_and_unitless_resolution_are_ignored(tmp_path, resolution, unit):
    path = tmp_path / "screen.tif"
    tifffile.imwrite(path, _noise((10, 10)), resolution=resolution, resolutionunit=unit)
    with pytest.raises(PixelSizeError, match="no pixel size"):
        read_image(path)


def test_inch_resolution_of_a_scanner_is_used(tmp_path):
    path = tmp_path / "inch.tif"
    tifffile.imwrite(path, _noise((10, 10)), resolution=(25400 / 2.0, 25400 / 2.0), resolutionunit="INCH")
    assert read_image(path).pixel_size_um == pytest.approx(2.0)


def test_non_square_pixels_are_an_error_unless_the_user_gives_a_size(tmp_path):
    path = tmp_path / "aniso.tif"
    tifffile.imwrite(path, _noise((10, 10)), resolution=(1e4 / 0.5, 1e4 / 0.7), resolutionunit="CENTIMETER")
    with pytest.raises(PixelSizeError, match="non-square"):
        read_image(path)
    image = read_image(path, pixel_size_um=0.6)
    assert image.pixel_size_um == 0.6 and image.file_pixel_size_um is None


@pytest.mark.parametrize("size", [0, -0.5, float("nan"), float("inf")])
def test_pixel_size_of_zero_or_below_is_an_error(tmp_path, size):
    path = _imagej(tmp_path / "a.tif", _noise((10, 10)), axes="YX")
    with pytest.raises(PixelSizeError, match="positive"):
        read_image(path, pixel_size_um=size)


# --- bad input ----------------------------------------------------------------------------------------


def test_missing_empty_and_non_image_files(tmp_path):
    with pytest.raises(ImageReadError, match="no such file"):
        read_image(tmp_path / "absent.tif")
    (tmp_path / "empty.tif").write_bytes(b"")
    with pytest.raises(ImageReadError, match="empty"):
        read_image(tmp_path / "empty.tif")
    (tmp_path / "notes.tif").write_text("cells, not pixels\n")
    with pytest.raises(ImageReadError, match="not a TIFF, PNG or JPEG"):
        read_image(tmp_path / "notes.tif")


@pytest.mark.parametrize("keep", [0.5, 0.01])
def test_truncated_tiff_and_png_are_errors(tmp_path, keep):
    tif = tmp_path / "full.tif"
    tifffile.imwrite(tif, _noise((200, 300)), resolution=(1e4, 1e4), resolutionunit="CENTIMETER")
    png = tmp_path / "full.png"
    Image.fromarray(_noise((200, 300), np.uint8)).save(png)
    for full in (tif, png):
        cut = tmp_path / f"cut{full.suffix}"
        data = full.read_bytes()
        cut.write_bytes(data[: max(int(len(data) * keep), 9)])
        with pytest.raises(ImageReadError, match="truncated"):
            read_image(cut, pixel_size_um=1.0)


def test_uniform_saturated_and_nan_images_are_errors(tmp_path):
    cases = {
        "uniform": (np.full((10, 10), 7, np.uint16), "uniform"),
        "saturated": (np.where(np.arange(100).reshape(10, 10) < 80, 65535, 3).astype(np.uint16), "saturated"),
        "all_saturated": (np.full((10, 10), 255, np.uint8), "uniform"),
        "nan": (np.where(np.eye(10) > 0, np.nan, 1.0).astype(np.float32), "NaN"),
        "inf": (np.where(np.eye(10) > 0, np.inf, 1.0).astype(np.float32), "infinite"),
    }
    for name, (data, message) in cases.items():
        path = tmp_path / f"{name}.tif"
        tifffile.imwrite(path, data)
        with pytest.raises(ImageContentError, match=message):
            read_image(path, pixel_size_um=1.0)


def test_wrong_axis_choices_are_errors(tmp_path):
    plane = _imagej(tmp_path / "plane.tif", _noise((10, 10)), axes="YX")
    with pytest.raises(AxisSelectionError, match="no z axis"):
        read_image(plane, z=1)
    assert read_image(plane, z=0).data.shape == (10, 10)  # a single plane is plane 0
    stack = _imagej(tmp_path / "stack.tif", _noise((3, 10, 10)), axes="ZYX")
    with pytest.raises(AxisSelectionError, match="out of range"):
        read_image(stack, z=3)
    with pytest.raises(AxisSelectionError, match="out of range"):
        read_image(stack, z=-1)
    with pytest.raises(AxisSelectionError, match="no channel axis"):
        read_image(stack, z=0, channel=1)


def test_metadata_is_json_ready(tmp_path):
    import json

    path = _imagej(tmp_path / "m.tif", _noise((3, 10, 11)), axes="ZYX")
    meta = read_image(path, z=2).metadata()
    assert json.loads(json.dumps(meta))["selection"] == {"Z": 2}
    assert meta["image_shape"] == [10, 11] and meta["file_shape"] == [3, 10, 11]
    assert Path(meta["image_path"]).name == "m.tif"
