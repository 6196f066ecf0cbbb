"""Per-cell measurements in the physical frame, and the border flags that the ψ computation needs.

Frame (SPEC §2): a pixel at (row, col) of an image with ``n_rows`` rows has its centre at
``x_um = col * px`` and ``y_um = (n_rows - 1 - row) * px``: the origin is the centre of the bottom-left
pixel and y points up as the image is displayed. Orientations are counterclockwise from +x in that frame,
so an image's rows-down mirror is undone here, once.

A cell cut by the image border is kept (it still shields its neighbours) and flagged ``touches_border``;
:func:`flag_uncertain` flags the cells whose critical neighbourhood reaches past the border, where
unseen neighbours could shield them.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pandas as pd

from cellmap.core.jsonable import to_jsonable
from cellmap.core.atomicio import atomic_path, atomic_paths, write_text_atomic

CELL_COLUMNS = (
    "id", "x_um", "y_um", "area_um2", "radius_um", "major_axis_um", "minor_axis_um", "orientation_deg",
    "touches_border",
)

# Bumped when the meaning of a column changes, so that a reader can refuse an old table.
TABLE_SCHEMA_VERSION = 1


class LabelImageError(ValueError):
    """A label image that is not a 2D array of non-negative integer instance ids."""


def measure_cells(labels: np.ndarray, *, pixel_size_um: float, **metadata) -> pd.DataFrame:
    """Measure every labelled cell: position, size, ellipse and border contact, in µm.

    Parameters
    ----------
    labels : numpy.ndarray
        2D integer instance labels (0 = background, one id per cell), row 0 at the top as displayed.
    pixel_size_um : float
        Pixel side in µm.
    **metadata
        Facts to record with the table (e.g. ``pixel_size_source``, ``image_sha256``); stored in
        ``DataFrame.attrs`` together with the pixel size, the label image's shape and the schema version.

    Returns
    -------
    pandas.DataFrame
        One row per label, sorted by id, with the columns of ``CELL_COLUMNS``:
        ``id`` (the label value), ``x_um``, ``y_um`` (centroid, physical frame), ``area_um2``,
        ``radius_um`` (radius of the disc of equal area), ``major_axis_um``, ``minor_axis_um`` (full
        lengths of the ellipse with the same second moments), ``orientation_deg`` (of the major axis,
        counterclockwise from +x with y up, in (-90, 90]) and ``touches_border`` (the cell has a pixel
        in the first or last row or column).

    Examples
    --------
    >>> labels = np.zeros((5, 8), dtype=np.int32)
    >>> labels[0, 1:6] = 1           # a bar along the top row
    >>> cells = measure_cells(labels, pixel_size_um=2.0)
    >>> cells.loc[0, ["x_um", "y_um", "area_um2", "orientation_deg"]].tolist()
    [6.0, 8.0, 20.0, 0.0]
    >>> bool(cells.loc[0, "touches_border"])
    True
    """
    labels = check_labels(labels)
    _check_positive(pixel_size_um, "pixel_size_um")
    px = float(pixel_size_um)
    n_rows, n_cols = labels.shape
    ids, area_px, row, col, mu_rr, mu_cc, mu_rc = _label_moments(labels)
    # Second moments in the physical frame (x = col, y = -row): the sign of the xy term flips.
    cov_xx, cov_yy, cov_xy = mu_cc, mu_rr, -mu_rc
    half_trace = (cov_xx + cov_yy) / 2
    spread = np.sqrt(((cov_xx - cov_yy) / 2) ** 2 + cov_xy**2)
    # Full axis lengths of the ellipse with these moments: 4 sqrt(eigenvalue), as skimage defines them.
    major = 4 * np.sqrt(np.maximum(half_trace + spread, 0))
    minor = 4 * np.sqrt(np.maximum(half_trace - spread, 0))
    orientation = np.degrees(0.5 * np.arctan2(2 * cov_xy, cov_xx - cov_yy))
    orientation = np.where(orientation <= -90 + 1e-9, orientation + 180, orientation)
    orientation = np.where(spread < 1e-12, 0.0, orientation)  # a disc has no orientation: report 0
    border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    cells = pd.DataFrame({
        "id": ids,
        "x_um": col * px,
        "y_um": (n_rows - 1 - row) * px,
        "area_um2": area_px * px**2,
        "radius_um": np.sqrt(area_px / np.pi) * px,
        "major_axis_um": major * px,
        "minor_axis_um": minor * px,
        "orientation_deg": orientation + 0.0,  # + 0.0 turns -0.0 into 0.0
        "touches_border": np.isin(ids, border[border > 0]),
    }, columns=list(CELL_COLUMNS))
    cells.attrs.update({
        "schema_version": TABLE_SCHEMA_VERSION,
        "pixel_size_um": px,
        "image_shape": [int(n_rows), int(n_cols)],
        "frame": "x_um = col * px, y_um = (n_rows - 1 - row) * px; angles counterclockwise from +x, y up",
        **metadata,
    })
    return cells


def _label_moments(labels: np.ndarray, *, pixels_per_chunk: int = 1 << 22):
    """Per label: id, pixel count, centroid (row, col) and central second moments per pixel.

    Sums of 1, r, c, r², c², rc over the cell pixels are accumulated with ``numpy.bincount`` over chunks
    of rows: linear in the pixels, memory for one chunk only, and many times faster than per-region
    properties when there are tens of thousands of cells. Integer coordinates keep the sums exact in
    float64 up to 2**53.
    """
    n_rows, n_cols = labels.shape
    n_bins = int(labels.max(initial=0)) + 1
    if n_bins > 1 << 22:  # large ids (6 sums of 8 bytes per possible id): count over 1..n, map back
        from skimage.segmentation import relabel_sequential

        compact, _, inverse = relabel_sequential(labels)
        ids, *rest = _label_moments(compact, pixels_per_chunk=pixels_per_chunk)
        return (np.asarray(inverse[ids], dtype=np.int64), *rest)
    rows_per_chunk = max(1, pixels_per_chunk // max(n_cols, 1))
    sums = np.zeros((6, n_bins))
    for start in range(0, n_rows, rows_per_chunk):
        block = labels[start:start + rows_per_chunk]
        # Only the cell pixels: a sparse layer is mostly background.
        where = np.flatnonzero(block)
        if where.size == 0:
            continue
        flat = block.ravel()[where].astype(np.intp, copy=False)
        r = (where // n_cols + start).astype(np.float64)
        c = (where % n_cols).astype(np.float64)
        sums[0] += np.bincount(flat, minlength=n_bins)
        sums[1] += np.bincount(flat, r, minlength=n_bins)
        sums[2] += np.bincount(flat, c, minlength=n_bins)
        sums[3] += np.bincount(flat, r * r, minlength=n_bins)
        sums[4] += np.bincount(flat, c * c, minlength=n_bins)
        sums[5] += np.bincount(flat, r * c, minlength=n_bins)
    ids = np.flatnonzero(sums[0])
    ids = ids[ids > 0]
    n, s_r, s_c, s_rr, s_cc, s_rc = sums[:, ids]
    row, col = s_r / n, s_c / n
    mu_rr = np.maximum(s_rr / n - row**2, 0.0)
    mu_cc = np.maximum(s_cc / n - col**2, 0.0)
    mu_rc = s_rc / n - row * col
    return ids.astype(np.int64), n, row, col, mu_rr, mu_cc, mu_rc


def flag_uncertain(cells: pd.DataFrame, *, image_shape: tuple[int, int], pixel_size_um: float,
                   critical_radius_um, angles_deg=None, flow_angle_deg: float = 0.0) -> pd.DataFrame:
    """Flag the cells whose critical neighbourhood reaches past the image border.

    A neighbour outside the field of view is unseen, so a cell whose critical area is not wholly inside
    the image may be shielded more than the image shows: its ψ is uncertain.

    Parameters
    ----------
    cells : pandas.DataFrame
        Table with ``x_um`` and ``y_um`` (physical frame).
    image_shape : (n_rows, n_cols)
        Shape of the image the cells were measured on.
    pixel_size_um : float
        Pixel side in µm.
    critical_radius_um : float or array-like
        The critical distance d_crit in µm: one number (a disc for every cell), one per cell (shape
        ``(n_cells,)``), or, with ``angles_deg``, the sampled d_crit(α) (shape ``(n_angles,)`` for all
        cells or ``(n_cells, n_angles)``).
    angles_deg : array-like, optional
        The directions α (degrees, counterclockwise from the flow) at which d_crit is sampled.
    flow_angle_deg : float
        Flow direction, counterclockwise from the image's rightward axis as displayed.

    Returns
    -------
    pandas.DataFrame
        A copy of ``cells`` with ``border_distance_um`` (from the centroid to the nearest image edge) and
        ``uncertain`` (bool).
    """
    _check_positive(pixel_size_um, "pixel_size_um")
    px = float(pixel_size_um)
    n_rows, n_cols = image_shape
    x = cells["x_um"].to_numpy(float)
    y = cells["y_um"].to_numpy(float)
    # The image covers whole pixels: half a pixel beyond the outer pixel centres.
    x_min, x_max = -px / 2, (n_cols - 0.5) * px
    y_min, y_max = -px / 2, (n_rows - 0.5) * px
    radii = np.asarray(critical_radius_um, dtype=float)
    if np.any(~np.isfinite(radii)) or np.any(radii < 0):
        raise ValueError("critical_radius_um must be finite and >= 0 µm")
    out = cells.copy()
    out["border_distance_um"] = np.minimum.reduce([x - x_min, x_max - x, y - y_min, y_max - y])
    if angles_deg is None:
        if radii.ndim == 0:
            radii = np.full(len(x), float(radii))
        if radii.shape != (len(x),):
            raise ValueError(f"critical_radius_um must be one number or one per cell ({len(x)}), "
                             f"got shape {radii.shape}")
        out["uncertain"] = out["border_distance_um"].to_numpy() < radii
        return out
    vertices_x, vertices_y = critical_area_polygons(x, y, radii, angles_deg=angles_deg,
                                                    flow_angle_deg=flow_angle_deg)
    inside = (vertices_x >= x_min) & (vertices_x <= x_max) & (vertices_y >= y_min) & (vertices_y <= y_max)
    # The image is convex, so a polygon whose vertices are all inside lies inside.
    out["uncertain"] = ~inside.all(axis=1)
    return out


def critical_area_polygons(x_um, y_um, critical_radius_um, *, angles_deg,
                           flow_angle_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Vertices of each cell's critical area {(d, α): d < d_crit(α)} in the physical frame.

    Parameters
    ----------
    x_um, y_um : array-like, shape (n_cells,)
        Cell centres.
    critical_radius_um : array-like, shape (n_angles,) or (n_cells, n_angles)
        d_crit at each angle, µm.
    angles_deg : array-like, shape (n_angles,)
        α, counterclockwise from the flow direction (α = 0: downstream).
    flow_angle_deg : float
        Flow direction, counterclockwise from the image's rightward axis.

    Returns
    -------
    x, y : numpy.ndarray, shape (n_cells, n_angles)
    """
    x_um = np.asarray(x_um, dtype=float)
    y_um = np.asarray(y_um, dtype=float)
    alpha = np.asarray(angles_deg, dtype=float)
    radii = np.asarray(critical_radius_um, dtype=float)
    if alpha.ndim != 1 or alpha.size < 3:
        raise ValueError(f"angles_deg must list at least 3 angles, got shape {alpha.shape}")
    if radii.shape == alpha.shape:
        radii = np.broadcast_to(radii, (len(x_um), alpha.size))
    if radii.shape != (len(x_um), alpha.size):
        raise ValueError(f"critical radii must have shape ({alpha.size},) or ({len(x_um)}, {alpha.size}), "
                         f"got {radii.shape}")
    direction = np.radians(alpha + flow_angle_deg)
    return x_um[:, None] + radii * np.cos(direction), y_um[:, None] + radii * np.sin(direction)


def check_labels(labels: np.ndarray) -> np.ndarray:
    """Return ``labels`` as a 2D integer array, or raise :class:`LabelImageError`."""
    labels = np.asarray(labels)
    if labels.ndim != 2:
        raise LabelImageError(f"expected a 2D label image, got shape {labels.shape}")
    if not (np.issubdtype(labels.dtype, np.integer) or labels.dtype == bool):
        raise LabelImageError(f"expected integer instance labels, got dtype {labels.dtype}")
    if labels.size and labels.min() < 0:
        raise LabelImageError(f"expected labels >= 0 (0 = background), got {labels.min()}")
    return labels.astype(np.int64, copy=False) if labels.dtype == bool else labels


def write_cells_csv(cells: pd.DataFrame, path: str | os.PathLike) -> Path:
    """Write the table as CSV (or Parquet for a ``.parquet`` path: :mod:`cellmap.tables`) and its ``attrs`` as a
    JSON sidecar ``<path>.json``, both atomically.

    Returns the sidecar's path.
    """
    from cellmap.tables import table_format, write_table

    path = Path(path)
    fmt = table_format(path)  # an unknown suffix is refused, never written as CSV under its name
    sidecar = path.with_name(path.name + ".json")
    with atomic_paths([path, sidecar]) as (tmp, tmp_sidecar):  # both or neither
        write_table(cells, tmp, fmt=fmt)
        tmp_sidecar.write_text(json.dumps(to_jsonable(cells.attrs), indent=1, sort_keys=True) + "\n",
                               encoding="utf-8")
    return sidecar


def read_cells_csv(path: str | os.PathLike) -> pd.DataFrame:
    """Read a table written by :func:`write_cells_csv`, CSV or Parquet (the sidecar, if present, fills
    ``attrs``)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such cell table: {path}")
    from cellmap.tables import read_table

    try:
        cells = read_table(path)
    except (pd.errors.EmptyDataError, pd.errors.ParserError, UnicodeDecodeError) as exc:
        raise ValueError(f"cannot read the cell table {path.name}: {str(exc).splitlines()[0]}") from None
    missing = [c for c in ("id", "x_um", "y_um") if c not in cells.columns]
    if missing:
        raise ValueError(f"the cell table {path.name} lacks the columns {', '.join(missing)}")
    # A float written as "13" reads back as an integer; the measured columns are floats.
    for column in CELL_COLUMNS[1:-1]:
        if column in cells.columns:
            try:
                cells[column] = cells[column].astype(float)
            except (ValueError, TypeError):
                raise ValueError(f"the cell table {path.name}: column {column} holds a value that is not a "
                                 "number") from None
    sidecar = path.with_name(path.name + ".json")
    if sidecar.is_file():
        try:
            attrs = json.loads(sidecar.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
            reason = getattr(exc, "msg", None) or type(exc).__name__
            raise ValueError(f"cannot read the table's sidecar {sidecar.name}: {reason}; expected the JSON "
                             "object that `cellmap segment` writes (or remove it)") from None
        if not isinstance(attrs, dict):
            raise ValueError(f"the table's sidecar {sidecar.name} must be a JSON object, got {type(attrs).__name__}")
        cells.attrs.update(attrs)
    return cells


def _check_positive(value, name: str) -> None:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not (np.isfinite(number) and number > 0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
