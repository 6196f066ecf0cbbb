"""The cells of an image: found (segmented, or imported from another tool), measured, checked against a truth.

The steps of ``cellmap segment`` and the first step of ``cellmap analyze``, each a function of frozen
dataclasses: :func:`find_cells` → :class:`FoundCells` → :func:`segment_table` (the table with its metadata)
and :func:`evaluate_cells` (scores against ground-truth labels). Errors are
:class:`~cellmap.core.scene.ParameterError` naming the parameters (``import_path``), which a front end maps to its own
names.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from cellmap.core.scene import ParameterError

#: Ways to find cells: segmented here (``auto``, ``nuclei``, ``phase`` (the learned model), ``phase-classical``)
#: or imported (``labels``, ``points``).
SEGMENTED = ("auto", "nuclei", "phase", "phase-classical")
IMPORTED = ("labels", "points")


@dataclasses.dataclass(frozen=True)
class FoundCells:
    """The cells of an image: instance labels (None for imported points without a radius), how they were found,
    and the measured cell table (µm, one row per cell)."""

    labels: np.ndarray | None
    method: str
    reason: str
    settings: Mapping[str, Any]
    table: Any  # pandas.DataFrame (cellmap.measure.measure_cells, cellmap.importers.import_points)


def find_cells(image, *, method: str = "auto", import_path: str | os.PathLike | None = None,
               model: str | os.PathLike | None = None) -> FoundCells:
    """Segment ``image`` (a :class:`~cellmap.imageio.MicroscopyImage`), or import its cells, and measure them.

    Parameters
    ----------
    image : MicroscopyImage
    method : {"auto", "nuclei", "phase", "labels", "points"}
        ``labels``: an instance label image made elsewhere (Cellpose, StarDist, Fiji, napari); ``points``: a CSV
        of centroids (see :func:`cellmap.importers.import_points`); otherwise :func:`cellmap.segmentation.segment`.
    import_path : path, optional
        The labels or points file (only for the imported methods).
    model : path, optional
        For ``phase`` and ``auto``: a model made by ``cellmap train`` (default: the shipped one for ``phase``).
    """
    from cellmap.measure import measure_cells

    if method in IMPORTED and not import_path:
        raise ParameterError(f"method {method} needs import_path, the {method} made elsewhere",
                             parameters=("method", "import_path"))
    if import_path and method not in IMPORTED:
        raise ParameterError("import_path is for method labels or points", parameters=("method", "import_path"))
    px, shape = image.pixel_size_um, image.data.shape
    if method == "points":
        from cellmap.importers import import_points, points_to_labels

        table = import_points(import_path, pixel_size_um=px, image_shape=shape)
        labels = points_to_labels(table, image_shape=shape, pixel_size_um=px) if table["radius_um"].notna().any() \
            else None
        return FoundCells(labels, "points", f"centroids imported from {Path(import_path).name}",
                          _import_record(import_path), table)
    if method == "labels":
        from cellmap.importers import import_labels

        labels = import_labels(import_path, shape=shape)
        found = ("labels", f"instance labels imported from {Path(import_path).name}", _import_record(import_path))
    else:
        from cellmap.segmentation import segment

        result = segment(image.data, method=method, pixel_size_um=px, model=model)
        labels, found = result.labels, (result.method, result.reason, dict(result.settings))
    return FoundCells(labels, *found, measure_cells(labels, pixel_size_um=px))


def _import_record(import_path) -> dict[str, str]:
    """The imported file and its SHA-256, so that a run records exactly which cells it was given."""
    import hashlib

    return {"import_path": str(Path(import_path).resolve()),
            "import_sha256": hashlib.sha256(Path(import_path).read_bytes()).hexdigest()}


def segment_table(image, cells: FoundCells, *, critical_radius_um: float | None = None,
                  seconds: float | None = None):
    """The table of ``cellmap segment``: the cells (border flags within ``critical_radius_um`` µm of the edge,
    if given) with the image's metadata and how they were found in ``attrs``."""
    from cellmap.measure import flag_uncertain

    table = cells.table.copy()  # the found cells stay as they were
    if critical_radius_um is not None:
        table = flag_uncertain(table, image_shape=image.data.shape, pixel_size_um=image.pixel_size_um,
                               critical_radius_um=critical_radius_um)
    table.attrs.update(image.metadata())
    table.attrs.update({"method": cells.method, "reason": cells.reason, "settings": dict(cells.settings)}
                       | ({} if seconds is None else {"segment_seconds": round(seconds, 4)}))
    return table


def evaluate_cells(cells: FoundCells, ground_truth_path: str | os.PathLike) -> dict[str, Any]:
    """AP@0.5, the DSB mean AP and the centroid F1 of the cells' labels against ground-truth labels."""
    from cellmap.metrics import evaluate, read_ground_truth

    if cells.labels is None:
        raise ParameterError("ground_truth_path needs instance labels; the points have no radius to draw them",
                             parameters=("ground_truth_path",))
    truth = read_ground_truth(ground_truth_path)
    if truth.shape != cells.labels.shape:
        raise ParameterError(f"ground truth {Path(ground_truth_path).name} has shape {truth.shape}, "
                             f"the image {cells.labels.shape}", parameters=("ground_truth_path",))
    return evaluate(cells.labels, truth)


def write_labels_tiff(path: str | os.PathLike, labels: np.ndarray, pixel_size_um: float) -> None:
    """Labels as an ImageJ TIFF that Fiji's own reader and napari open as they are, calibrated in µm.

    ImageJ-style (one plane in strips, never tiles: ImageJ's reader refuses tiled files), deflate-compressed
    (ImageJ reads it; label images shrink ~50x), the pixel size in µm both in the ImageJ calibration
    (``unit=um``) and in the resolution tags (pixels per µm). ImageJ images are 8, 16 or 32-bit float:
    uint16 up to 65535 cells, else float32, which holds every id up to 2**24 exactly (MorphoLibJ does the
    same); more cells than that are an error.
    """
    import tifffile

    from cellmap.core.atomicio import atomic_path

    top = int(labels.max(initial=0))
    if top > 1 << 24:
        raise ParameterError(f"{top} labels do not fit an ImageJ TIFF (at most 2**24 = 16777216 ids)",
                             parameters=("labels",))
    dtype = np.uint16 if top <= np.iinfo(np.uint16).max else np.float32
    per_um = 1.0 / float(pixel_size_um)
    with atomic_path(path, suffix=".tif") as tmp:
        tifffile.imwrite(tmp, labels.astype(dtype), imagej=True, resolution=(per_um, per_um),
                         metadata={"unit": "um", "axes": "YX"}, compression="zlib",
                         compressionargs={"level": 1})
