"""Reading microscopy images faithfully: one 2D plane and its pixel size, with where that size came from.

TIFF (single page, multi-page, ImageJ hyperstacks, OME-TIFF, MetaMorph STK/MetaSeries) is read with
tifffile; PNG and JPEG with Pillow. 8/16/32-bit integer, float and RGB(A) pixels are accepted. A file with
more than one plane needs the channel, z-slice or frame chosen; otherwise the error names its axes.

The pixel size is taken from the first of these that the file carries, and the source is recorded:

1. ``"ome"``: OME-XML ``PhysicalSizeX``/``PhysicalSizeY`` with their units;
2. ``"imagej"``: the ImageJ ``unit`` string (µm, um, micron, nm, mm, ...) with the resolution tags;
3. vendor tags: ``"metamorph"``, the MetaMorph ``UIC1tag`` ``XCalibration``/``YCalibration`` (STK) or
   the MetaSeries ``spatial-calibration-x``/``-y`` of the image description; ``"nis-elements"``, the Nikon
   NIS-Elements private tag 65326 (µm per pixel), trusted only beside NIS's own ``SLx`` metadata tags
   (65330/65331), since a private tag number means nothing on its own;
4. ``"resolution-tags"``: the baseline TIFF ``XResolution``/``YResolution`` in inch or cm (PNG: ``pHYs``
   in metres), ignoring unit-less values and screen/print defaults (coarser than 1000 dpi, e.g. 72 dpi);
5. ``"user"``: the caller's ``pixel_size_um``, which overrides all of the above.

With none of them the reader raises :class:`PixelSizeError`; it never assumes 1 µm/px.

Of a multi-page TIFF (hyperstack, OME, page sequence) only the page of the chosen plane is read, so one
plane of a many-gigabyte time lapse costs the memory of that plane.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import math
import os
import xml.etree.ElementTree as ET
from pathlib import Path
from struct import error as struct_error

import numpy as np

#: Pixel sizes cellmap accepts (µm): 10 nm (below any light microscope, expansion microscopy included) to 1 mm.
PIXEL_SIZE_RANGE_UM = (1e-2, 1e3)
PIXEL_SIZE_SOURCES = ("ome", "imagej", "metamorph", "nis-elements", "resolution-tags", "user")

# Nikon NIS-Elements private tags: calibration in µm/px, and the binary metadata blocks that prove the
# writer (they hold "SLx..." class names in UTF-16).
_NIS_CALIBRATION_TAG = 65326
_NIS_METADATA_TAGS = (65330, 65331)

# Length units as written by OME, ImageJ, MetaMorph and others, in µm per unit.
_UNIT_IN_UM = {
    "m": 1e6, "meter": 1e6, "metre": 1e6,
    "cm": 1e4, "centimeter": 1e4, "centimetre": 1e4,
    "mm": 1e3, "millimeter": 1e3, "millimetre": 1e3,
    "µm": 1.0, "μm": 1.0, "um": 1.0, "micron": 1.0, "microns": 1.0, "micrometer": 1.0,
    "micrometre": 1.0, "\\u00b5m": 1.0, "u": 1.0, "µ": 1.0,
    "nm": 1e-3, "nanometer": 1e-3, "nanometre": 1e-3,
    "pm": 1e-6, "å": 1e-4, "angstrom": 1e-4, "Å": 1e-4,
}

# tifffile axis codes that each selecting argument may choose from.
_CHANNEL_AXES = "CSE"  # channel, RGB sample, wavelength
_Z_AXES = "Z"
_FRAME_AXES = "TIQ"  # time, generic page sequence, unknown

# A resolution coarser than this (in pixels per inch) is a screen or print default, not a calibration:
# 1000 dpi means 25.4 µm pixels, far coarser than any microscope camera behind an objective.
_MIN_CALIBRATED_DPI = 1000.0

# Integer images with at least this fraction of pixels at the type's maximum are called saturated.
_SATURATED_FRACTION = 0.5

_TIFF_MAGIC = (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+")
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_JPEG_MAGIC = b"\xff\xd8\xff"


class ImageReadError(ValueError):
    """A file that cannot be read as a microscopy image (missing, empty, truncated, wrong format)."""


class AxisSelectionError(ValueError):
    """A multi-dimensional image without the needed channel/z/frame choice, or a choice it lacks."""


class PixelSizeError(ValueError):
    """No usable pixel size in the file and none given, or an invalid one (<= 0, anisotropic)."""


class ImageContentError(ValueError):
    """Pixel values that cannot be segmented: uniform, saturated, NaN or infinite."""


@dataclasses.dataclass(frozen=True, eq=False)
class MicroscopyImage:
    """One 2D plane of a microscopy image and its physical scale.

    Attributes
    ----------
    data : numpy.ndarray
        The selected plane, shape ``(n_rows, n_cols)``, in the file's own pixel type (RGB becomes
        float32 luminance unless a channel is chosen). Row 0 is the top row as displayed.
    pixel_size_um : float
        Side of a (square) pixel in µm.
    pixel_size_source : str
        Where ``pixel_size_um`` came from: one of ``PIXEL_SIZE_SOURCES`` (``"ome"``, ``"imagej"``,
        ``"metamorph"``, ``"nis-elements"``, ``"resolution-tags"``, ``"user"``).
    axes : str
        The axes of the file's data as tifffile names them (e.g. ``"TZCYX"``, ``"YXS"``), before selection.
    shape : tuple of int
        The file's data shape, matching ``axes``.
    dtype : str
        The file's pixel type (e.g. ``"uint16"``).
    path : str
        The file read.
    sha256 : str
        SHA-256 of the file's bytes (hex), to tie every result to its input.
    selection : tuple of (str, int)
        The axis choices applied, e.g. ``(("C", 1), ("Z", 4))``.
    file_pixel_size_um : float or None
        The pixel size the file itself carries (``None`` if none), kept when the user overrides it.
    file_pixel_size_source : str or None
        Where ``file_pixel_size_um`` came from.
    """

    data: np.ndarray
    pixel_size_um: float
    pixel_size_source: str
    axes: str
    shape: tuple[int, ...]
    dtype: str
    path: str
    sha256: str
    selection: tuple[tuple[str, int], ...] = ()
    file_pixel_size_um: float | None = None
    file_pixel_size_source: str | None = None

    def metadata(self) -> dict:
        """The facts about this image worth recording beside every result (JSON-ready)."""
        return {
            "image_path": self.path,
            "image_sha256": self.sha256,
            "file_axes": self.axes,
            "file_shape": list(self.shape),
            "file_dtype": self.dtype,
            "selection": {axis: index for axis, index in self.selection},
            "image_shape": list(self.data.shape),
            "pixel_size_um": self.pixel_size_um,
            "pixel_size_source": self.pixel_size_source,
            "file_pixel_size_um": self.file_pixel_size_um,
            "file_pixel_size_source": self.file_pixel_size_source,
        }


def read_image(path: str | os.PathLike, *, channel: int | None = None, z: int | None = None,
               frame: int | None = None, pixel_size_um: float | None = None) -> MicroscopyImage:
    """Read one 2D plane of a microscopy image with its pixel size.

    Parameters
    ----------
    path : path-like
        A TIFF (incl. ImageJ, OME, MetaMorph), PNG or JPEG file.
    channel, z, frame : int, optional
        0-based index along the channel (or RGB sample), z and time (or page) axis. Required for each
        such axis longer than 1; an error if the file has no such axis or the index is out of range.
    pixel_size_um : float, optional
        Pixel size in µm; overrides whatever the file says (source ``"user"``).

    Returns
    -------
    MicroscopyImage

    Raises
    ------
    ImageReadError
        Missing, empty, truncated or non-image file.
    AxisSelectionError
        More than one plane and no choice, or a choice the file does not have.
    PixelSizeError
        No pixel size found and none given, or a given/stored one that is not a positive finite number.
    ImageContentError
        A uniform or saturated plane, or NaN/infinite values.

    Examples
    --------
    >>> import tempfile, pathlib, numpy as np, tifffile
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "nuclei.tif"
    >>> plane = np.arange(12, dtype=np.uint16).reshape(3, 4)
    >>> tifffile.imwrite(path, plane, imagej=True, resolution=(2.0, 2.0), metadata={"unit": "um"})
    >>> image = read_image(path)
    >>> image.pixel_size_um, image.pixel_size_source, image.data.shape
    (0.5, 'imagej', (3, 4))
    """
    if pixel_size_um is not None:
        _check_pixel_size(pixel_size_um, "the pixel size (--pixel-size-um)")
    path = Path(path)
    kind = _sniff(path)
    if kind == "tiff":
        plane, selection, axes, shape, dtype, file_size, file_source = _read_tiff_plane(
            path, channel=channel, z=z, frame=frame)
    else:
        array, axes, file_size, file_source = _read_pillow(path)
        plane, selection = select_plane(array, axes, channel=channel, z=z, frame=frame)
        shape, dtype = tuple(array.shape), array.dtype
    check_plane(plane, source_dtype=dtype)
    if isinstance(file_size, PixelSizeError):
        if pixel_size_um is None:
            raise file_size
        file_size, file_source = None, None
    if pixel_size_um is not None:
        size, source = float(pixel_size_um), "user"
    elif file_size is not None:
        size, source = file_size, file_source
    else:
        raise PixelSizeError(
            f"no pixel size in {path.name} (no OME, ImageJ, MetaMorph, NIS-Elements or calibrated "
            "resolution tags); "
            "give it with --pixel-size-um"
        )
    return MicroscopyImage(
        data=plane, pixel_size_um=size, pixel_size_source=source, axes=axes, shape=shape,
        dtype=str(dtype), path=str(path), sha256=file_sha256(path), selection=selection,
        file_pixel_size_um=file_size, file_pixel_size_source=file_source,
    )


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 (hex) of a file's bytes, read in chunks so that large files need little memory."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def select_plane(array: np.ndarray, axes: str, *, channel: int | None = None, z: int | None = None,
                 frame: int | None = None) -> tuple[np.ndarray, tuple[tuple[str, int], ...]]:
    """Pick the 2D ``YX`` plane of ``array`` (axes named as tifffile does) chosen by the indices.

    RGB(A) samples without a chosen channel become float32 luminance (Rec. 601 weights, alpha dropped),
    since a colour rendering of a single stain is the common case for PNG/JPEG.

    Returns
    -------
    plane : numpy.ndarray
        2D array.
    selection : tuple of (axis, index)
    """
    plan = _plan_selection(array.shape, axes, channel=channel, z=z, frame=frame)
    return _apply_plan(array, axes, plan), plan.selection


@dataclasses.dataclass(frozen=True)
class _Plan:
    index: tuple  # an int or slice(None) per axis
    luminance_axis: int | None
    selection: tuple[tuple[str, int], ...]


def _plan_selection(shape: tuple[int, ...], axes: str, *, channel, z, frame) -> _Plan:
    """Decide which index of every non-YX axis to take, from the shape alone (no pixels read)."""
    if len(axes) != len(shape) or "Y" not in axes or "X" not in axes:
        raise AxisSelectionError(f"cannot find the Y and X axes in axes {axes!r} of shape {tuple(shape)}")
    describe = " x ".join(f"{a}={n}" for a, n in zip(axes, shape))
    wanted = {"channel": (channel, _CHANNEL_AXES), "z": (z, _Z_AXES), "frame": (frame, _FRAME_AXES)}
    selection: list[tuple[str, int]] = []
    index: list[int | slice] = [slice(None)] * len(shape)
    luminance_axis = None
    used: set[int] = set()
    for name, (choice, codes) in wanted.items():
        candidates = [i for i, a in enumerate(axes) if a in codes and shape[i] > 1]
        if len(candidates) > 1:
            raise AxisSelectionError(
                f"{name} is ambiguous: axes {', '.join(axes[i] for i in candidates)} of {describe}")
        if choice is None:
            if candidates and axes[candidates[0]] == "S" and shape[candidates[0]] in (3, 4):
                luminance_axis = candidates[0]
            continue
        if not isinstance(choice, (int, np.integer)) or isinstance(choice, bool):
            raise AxisSelectionError(f"{name} must be an integer index, got {choice!r}")
        if not candidates:
            if choice == 0:
                continue  # a single plane is plane 0
            raise AxisSelectionError(f"the image has no {name} axis to choose {choice} from (axes {describe})")
        axis = candidates[0]
        if not 0 <= choice < shape[axis]:
            raise AxisSelectionError(
                f"{name} {choice} is out of range: axis {axes[axis]} has {shape[axis]} entries "
                f"(0..{shape[axis] - 1}) in {describe}")
        index[axis] = int(choice)
        used.add(axis)
        selection.append((axes[axis], int(choice)))
    left = [i for i, a in enumerate(axes) if a not in "YX" and i not in used and i != luminance_axis
            and shape[i] > 1]
    if left:
        flags = {**{c: "--channel" for c in _CHANNEL_AXES}, "Z": "--z", **{c: "--frame" for c in _FRAME_AXES}}
        hints = ", ".join(f"{axes[i]} ({shape[i]}): {flags.get(axes[i], 'not selectable')}" for i in left)
        raise AxisSelectionError(f"the image has more than one plane (axes {describe}); choose {hints}")
    for i, a in enumerate(axes):  # every remaining length-1 axis
        if a not in "YX" and i not in used and i != luminance_axis:
            index[i] = 0
    return _Plan(tuple(index), luminance_axis, tuple(selection))


def _apply_plan(array: np.ndarray, axes: str, plan: _Plan) -> np.ndarray:
    plane = array[plan.index]
    kept_axes = "".join(a for i, a in enumerate(axes) if isinstance(plan.index[i], slice))
    if plan.luminance_axis is not None:
        plane = _luminance(np.moveaxis(plane, kept_axes.index("S"), -1))
        kept_axes = "YX"
    if kept_axes == "XY":
        plane = plane.T
    return np.ascontiguousarray(plane)


def check_plane(plane: np.ndarray, *, source_dtype: np.dtype | None = None) -> None:
    """Raise :class:`ImageContentError` for a plane that holds nothing to segment.

    NaN or infinite values, a uniform plane, and an integer plane with half or more of its pixels at the
    type's maximum (saturated) are errors.
    """
    if plane.size == 0:
        raise ImageContentError(f"the image plane is empty (shape {plane.shape})")
    if np.issubdtype(plane.dtype, np.floating):
        bad = ~np.isfinite(plane)
        if bad.any():
            n_nan = int(np.isnan(plane).sum())
            raise ImageContentError(
                f"the float image has {n_nan} NaN and {int(bad.sum()) - n_nan} infinite pixels "
                f"of {plane.size}; expected finite values")
    low, high = plane.min(), plane.max()
    if low == high:
        raise ImageContentError(f"the image is uniform (every pixel is {low}): nothing to segment")
    dtype = np.dtype(source_dtype) if source_dtype is not None else plane.dtype
    if np.issubdtype(dtype, np.integer) and np.issubdtype(plane.dtype, np.integer):
        top = np.iinfo(dtype).max
        fraction = float(np.count_nonzero(plane == top)) / plane.size
        if fraction >= _SATURATED_FRACTION:
            raise ImageContentError(
                f"the image is saturated: {fraction:.0%} of its pixels are at the {dtype} maximum {top}")


# --- formats ------------------------------------------------------------------------------------------


def _sniff(path: Path) -> str:
    if not path.exists():
        raise ImageReadError(f"no such file: {path}")
    if path.is_dir():
        raise ImageReadError(f"expected an image file, got a folder: {path}")
    with open(path, "rb") as handle:
        head = handle.read(8)
    if not head:
        raise ImageReadError(f"the file is empty: {path}")
    if head[:4] in _TIFF_MAGIC:
        return "tiff"
    if head.startswith(_PNG_MAGIC):
        return "png"
    if head.startswith(_JPEG_MAGIC):
        return "jpeg"
    raise ImageReadError(f"not a TIFF, PNG or JPEG image: {path} (starts with {head[:8]!r})")


def _read_tiff(path: Path) -> tuple[np.ndarray, str, float | None, str | None]:
    """The whole first series of a TIFF, its axes and pixel size (for label images)."""
    import tifffile

    try:
        with _tifffile_log() as log, tifffile.TiffFile(path) as tif:
            series = _first_series(tif, path, log)
            _check_tiff_dtype(series.dtype, path)
            _check_pixel_count(series.shape, path)
            array = series.asarray()
            size, source = _tiff_pixel_size(tif, series)
    except (ImageReadError, AxisSelectionError, PixelSizeError):
        raise
    except _TIFF_ERRORS as exc:
        raise _tiff_error(path, exc, log) from exc
    if array.size == 0:
        raise ImageReadError(f"the TIFF {path.name} holds no pixels (shape {array.shape})")
    return array, series.axes, size, source


def _read_tiff_plane(path: Path, *, channel, z, frame):
    """One plane of the first series; of a multi-page file only that plane's page is read."""
    import tifffile

    try:
        with _tifffile_log() as log, tifffile.TiffFile(path) as tif:
            series = _first_series(tif, path, log)
            axes, shape, dtype = series.axes, tuple(series.shape), series.dtype
            _check_tiff_dtype(dtype, path)
            if 0 in shape:
                raise ImageReadError(f"the TIFF {path.name} holds no pixels (shape {shape})")
            plan = _plan_selection(shape, axes, channel=channel, z=z, frame=frame)
            _check_pixel_count(shape[-2:], path)
            array, plan = _read_planned_pages(series, shape, plan)
            plane = _apply_plan(array, axes, plan)
            size, source = _tiff_pixel_size(tif, series)
    except (ImageReadError, AxisSelectionError, PixelSizeError):
        raise
    except _TIFF_ERRORS as exc:
        raise _tiff_error(path, exc, log) from exc
    return plane, plan.selection, axes, shape, dtype, size, source


def _read_planned_pages(series, shape, plan: _Plan):
    """Read only the page that holds the planned plane when the pages tile the leading axes."""
    pages = list(series.pages)
    page_shape = tuple(series.keyframe.shape) if series.keyframe is not None else None
    n_lead = len(shape) - len(page_shape) if page_shape else -1
    lead_index = plan.index[:n_lead] if n_lead > 0 else ()
    if (n_lead > 0 and tuple(shape[n_lead:]) == page_shape and len(pages) == int(np.prod(shape[:n_lead]))
            and all(isinstance(i, int) for i in lead_index) and all(p is not None for p in pages)):
        flat = int(np.ravel_multi_index(lead_index, shape[:n_lead]))
        array = pages[flat].asarray().reshape((1,) * n_lead + page_shape)
        return array, dataclasses.replace(plan, index=(0,) * n_lead + plan.index[n_lead:])
    return series.asarray(), plan


# what tifffile and imagecodecs raise on damaged files (codec errors such as imagecodecs.DeflateError are
# RuntimeErrors)
_TIFF_ERRORS = (ValueError, OSError, EOFError, IndexError, KeyError, TypeError, AttributeError, ZeroDivisionError,
                OverflowError, MemoryError, RecursionError, struct_error, UnicodeDecodeError, RuntimeError,
                AssertionError)  # tifffile asserts on some inconsistent headers (a page without a dtype)
#: Largest plane read (pixels): 16384 x 16384 as promised, with room for a non-square frame of that area.
MAX_PLANE_PIXELS = 16384 * 16384


def _tiff_error(path: Path, exc: BaseException, log: list[str] | None = None) -> ImageReadError:
    if isinstance(exc, MemoryError):
        return ImageReadError(f"cannot read TIFF {path.name}: not enough memory for its pixels")
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    said = f"; tifffile: {log[0]}" if log else ""
    return ImageReadError(f"cannot read TIFF {path.name} (truncated or damaged?): {first}{said}")


@contextlib.contextmanager
def _tifffile_log():
    """Collect tifffile's logged warnings instead of letting them reach stderr (they go into our message)."""
    import logging

    lines: list[str] = []

    class Collect(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            text = record.getMessage().strip().splitlines()
            lines.append(text[0] if text else record.levelname)

    logger = logging.getLogger("tifffile")
    handler, propagate = Collect(), logger.propagate
    logger.addHandler(handler)
    logger.propagate = False
    try:
        yield lines
    finally:
        logger.removeHandler(handler)
        logger.propagate = propagate


def _first_series(tif, path: Path, log: list[str]):
    if not tif.pages or not tif.series:
        said = f" ({log[0]})" if log else ""
        raise ImageReadError(f"the TIFF {path.name} has no readable image (truncated or damaged?){said}")
    return tif.series[0]


def _check_pixel_count(shape, path: Path) -> None:
    """Refuse a plane larger than cellmap reads before its pixels are allocated."""
    if len(shape) >= 2 and int(shape[-1]) * int(shape[-2]) > MAX_PLANE_PIXELS:
        raise ImageReadError(f"{path.name} has {int(shape[-2])} x {int(shape[-1])} pixels per plane; cellmap reads "
                             f"at most {MAX_PLANE_PIXELS // 10**6} Mpx (16384 x 16384): crop or bin it")


def _check_tiff_dtype(dtype, path: Path) -> None:
    if dtype is None:  # np.dtype(None) would be float64
        raise ImageReadError(f"the TIFF {path.name} declares no pixel type it can be read with (damaged?)")
    dtype = np.dtype(dtype)
    if dtype.kind not in "uifb":
        raise ImageReadError(f"unsupported pixel type {dtype} in {path.name}; expected integer or float")


def _tiff_pixel_size(tif, series) -> tuple[float | None, str | None]:
    """Pixel size (µm) and its source, in the documented order of precedence."""
    page = series.pages[0] if series.pages else tif.pages[0]
    readers = (
        ("ome", lambda: _ome_pixel_size(tif.ome_metadata) if tif.is_ome else None),
        ("imagej", lambda: _imagej_pixel_size(tif.imagej_metadata, page) if tif.is_imagej else None),
        ("metamorph", lambda: _metamorph_pixel_size(tif)),
        ("nis-elements", lambda: _nis_elements_pixel_size(page)),
        ("resolution-tags", lambda: _resolution_tag_pixel_size(page)),
    )
    for source, reader in readers:
        try:
            size = reader()
        except PixelSizeError as exc:  # raised later, unless the user gives the size
            return exc, source
        if size is not None:
            return size, source
    return None, None


def _ome_pixel_size(ome_xml: str | None) -> float | None:
    if not ome_xml:
        return None
    try:
        root = ET.fromstring(ome_xml)
    except ET.ParseError:
        return None  # damaged OME-XML: fall through to the other sources
    pixels = next((el for el in root.iter() if el.tag.rsplit("}", 1)[-1] == "Pixels"), None)
    if pixels is None or "PhysicalSizeX" not in pixels.attrib:
        return None
    sizes = []
    for axis in "XY":
        if f"PhysicalSize{axis}" not in pixels.attrib:
            continue
        value = float(pixels.attrib[f"PhysicalSize{axis}"])
        unit = pixels.attrib.get(f"PhysicalSize{axis}Unit", "µm")  # the OME schema's default unit
        sizes.append(value * _unit_in_um(unit, "OME PhysicalSizeUnit"))
    return _isotropic(sizes, "OME PhysicalSizeX/Y")


def _imagej_pixel_size(meta: dict | None, page) -> float | None:
    unit = (meta or {}).get("unit")
    if not unit or str(unit).strip().lower() in ("pixel", "pixels", "inch", ""):
        return None  # ImageJ writes "pixel" for an uncalibrated image
    per_unit = _unit_in_um(str(unit), "ImageJ unit")
    sizes = []
    for tag in ("XResolution", "YResolution"):
        if tag in page.tags:
            num, den = page.tags[tag].value
            if num > 0 and den > 0:
                sizes.append(per_unit * den / num)  # resolution = pixels per unit
    return _isotropic(sizes, "ImageJ resolution") if sizes else None


def _metamorph_pixel_size(tif) -> float | None:
    stk = tif.stk_metadata if tif.is_stk else None
    if stk and stk.get("XCalibration"):
        if not stk.get("SpatialCalibration", 1):
            return None
        unit = stk.get("CalibrationUnits") or "um"
        per_unit = _unit_in_um(str(unit), "MetaMorph CalibrationUnits")
        sizes = [float(stk[k]) * per_unit for k in ("XCalibration", "YCalibration") if stk.get(k)]
        return _isotropic(sizes, "MetaMorph X/YCalibration")
    if tif.is_metaseries:
        plane = (tif.metaseries_metadata or {}).get("PlaneInfo", {})
        if "spatial-calibration-x" in plane:
            unit = plane.get("spatial-calibration-units", "um")
            per_unit = _unit_in_um(str(unit), "MetaSeries spatial-calibration-units")
            sizes = [float(plane[k]) * per_unit for k in ("spatial-calibration-x", "spatial-calibration-y")
                     if k in plane]
            return _isotropic(sizes, "MetaSeries spatial-calibration")
    return None


def _nis_elements_pixel_size(page) -> float | None:
    if _NIS_CALIBRATION_TAG not in page.tags:
        return None
    signature = "SLx".encode("utf-16-le")
    if not any(isinstance(page.tags[t].value, bytes) and signature in page.tags[t].value
               for t in _NIS_METADATA_TAGS if t in page.tags):
        return None
    value = page.tags[_NIS_CALIBRATION_TAG].value
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        return None
    if value == 1.0:
        return None  # exactly 1 µm/px looks like a default, not a calibration: refuse it, never assume it
    return _isotropic([float(value)], "NIS-Elements calibration tag 65326")


def _resolution_tag_pixel_size(page) -> float | None:
    if "XResolution" not in page.tags:
        return None
    unit_code = int(page.tags["ResolutionUnit"].value) if "ResolutionUnit" in page.tags else 2
    um_per_unit = {2: 25400.0, 3: 10000.0}.get(unit_code)  # inch, cm; 1 = no unit
    if um_per_unit is None:
        return None
    sizes = []
    for tag in ("XResolution", "YResolution"):
        if tag in page.tags:
            num, den = page.tags[tag].value
            if num <= 0 or den <= 0:
                return None
            pixels_per_inch = num / den * 25400.0 / um_per_unit
            if pixels_per_inch < _MIN_CALIBRATED_DPI:
                return None
            sizes.append(um_per_unit * den / num)
    return _isotropic(sizes, "TIFF X/YResolution")


def _open_pillow(path: Path, Image):
    """``Image.open`` with cellmap's own pixel limit (16k x 16k) in place of Pillow's 89 Mpx warning."""
    limit = Image.MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = MAX_PLANE_PIXELS
    try:
        return Image.open(path)
    finally:
        Image.MAX_IMAGE_PIXELS = limit


def _read_pillow(path: Path) -> tuple[np.ndarray, str, float | None, str | None]:
    import warnings

    from PIL import Image, UnidentifiedImageError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            warnings.simplefilter("ignore", UserWarning)  # e.g. a broken ICC profile: not a pixel matter
            img = _open_pillow(path, Image)
        with img:
            width, height = img.size
            _check_pixel_count((height, width), path)
            img.load()
            info = dict(img.info)
            if img.mode == "P":
                img = img.convert("RGBA" if "transparency" in info else "RGB")
            elif img.mode in ("CMYK", "YCbCr", "LAB", "HSV"):
                img = img.convert("RGB")
            elif img.mode in ("1", "LA", "PA"):
                img = img.convert("L" if img.mode != "LA" else "LA")
            array = np.array(img)
    except MemoryError:
        raise ImageReadError(f"cannot read {path.name}: not enough memory for its pixels") from None
    except (Image.DecompressionBombWarning, Image.DecompressionBombError):
        raise ImageReadError(f"{path.name} has more pixels than cellmap reads (at most "
                             f"{MAX_PLANE_PIXELS // 10**6} Mpx, 16384 x 16384): crop or bin it") from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, TypeError, IndexError, KeyError,
            struct_error, EOFError, ZeroDivisionError, OverflowError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ImageReadError(f"cannot read {path.name} (truncated or damaged?): {first}") from None
    if array.ndim == 3 and array.shape[2] == 2:  # grey + alpha
        array = array[..., 0]
    axes = "YXS" if array.ndim == 3 else "YX"
    size: float | PixelSizeError | None = None
    dpi = info.get("dpi")
    # Pillow gives the PNG pHYs (metre unit) and JPEG JFIF densities as dots per inch.
    if dpi and all(d and d >= _MIN_CALIBRATED_DPI for d in dpi):
        try:
            size = _isotropic([25400.0 / d for d in dpi], "pixel density")
        except PixelSizeError as exc:
            size = exc
    return array, axes, size, ("resolution-tags" if size is not None else None)


# --- helpers ------------------------------------------------------------------------------------------


def _unit_in_um(unit: str, what: str) -> float:
    key = unit.strip()
    for candidate in (key, key.lower(), key.replace("\\u00B5", "µ").lower()):
        if candidate in _UNIT_IN_UM:
            return _UNIT_IN_UM[candidate]
    raise PixelSizeError(f"unknown length unit {unit!r} in {what}; expected one of µm, um, micron, nm, mm")


def _isotropic(sizes: list[float], what: str) -> float | None:
    if not sizes:
        return None
    for value in sizes:
        _check_pixel_size(value, what)
    if len(sizes) == 2 and not math.isclose(sizes[0], sizes[1], rel_tol=1e-3):
        raise PixelSizeError(
            f"non-square pixels in {what}: x {sizes[0]:.6g} µm, y {sizes[1]:.6g} µm; cellmap needs square "
            "pixels (resample the image, or give --pixel-size-um to override)")
    return float(sizes[0])


def _check_pixel_size(value, what: str) -> None:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise PixelSizeError(f"{what} must be a number in µm, got {value!r}") from None
    if not (math.isfinite(number) and number > 0):
        raise PixelSizeError(f"{what} must be a positive finite size in µm, got {value!r}")
    if not PIXEL_SIZE_RANGE_UM[0] <= number <= PIXEL_SIZE_RANGE_UM[1]:
        raise PixelSizeError(f"{what} is {number:g} µm; expected {PIXEL_SIZE_RANGE_UM[0]:g} to "
                             f"{PIXEL_SIZE_RANGE_UM[1]:g} µm (a light-microscope pixel; check the unit)")


def _luminance(rgb: np.ndarray) -> np.ndarray:
    weights = np.array([0.299, 0.587, 0.114], dtype=np.float32)
    return (rgb[..., :3].astype(np.float32) @ weights).astype(np.float32)

