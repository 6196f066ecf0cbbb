"""Overlays for papers: the image in grey, cells coloured by a column, colour bar, scale bar, flow arrow.

The axes are drawn in the physical frame of SPEC §2 (µm, origin at the centre of the bottom-left pixel, y
up as displayed), so every overlay element (centroids, critical areas, links) is placed straight from the
cell table, and an arrow at ``flow_angle_deg`` points the way the flow goes on the displayed image.
The default colormap, viridis, is perceptually uniform, readable with colour-vision deficiency and,
unlike cividis, has no grey that would vanish on a grey image.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from core.atomicio import atomic_path, atomic_paths

DEFAULT_CMAP = "viridis"
FIGURE_FORMATS = ("png", "svg", "pdf")
PNG_DPI = 300

# Units of column-name suffixes, for the colour bar label.
_SUFFIX_UNITS = {
    "_um2": "µm²", "_um": "µm", "_deg": "°", "_pa": "Pa", "_m_s": "m/s", "_per_mm2": "1/mm²", "_s": "s",
}


def plot_overlay(image: np.ndarray, labels: np.ndarray | None, cells: pd.DataFrame, *, column: str,
                 pixel_size_um: float, flow_angle_deg: float = 0.0, critical_radii_um=None,
                 critical_angles_deg: Sequence[float] | None = None, links=None, style: str = "fill",
                 cmap: str = DEFAULT_CMAP, vmin: float | None = None, vmax: float | None = None,
                 colorbar_label: str | None = None, title: str | None = None,
                 scale_bar_um: float | None = None, fill_alpha: float = 0.6,
                 width_in: float = 7.0, max_display_px: int = 2400, mark_uncertain: bool = True,
                 marks: Sequence[tuple[str, str]] = ()):
    """Draw the image with its cells coloured by ``cells[column]``.

    Parameters
    ----------
    image : numpy.ndarray
        2D grey image (row 0 at the top), shown with a 0.5–99.5 percentile contrast stretch.
    labels : numpy.ndarray or None
        Instance labels of the same shape whose values are the ``id`` column. ``None``: each cell is
        drawn as the ellipse of its measured axes (or a disc of ``radius_um``, or a dot).
    cells : pandas.DataFrame
        Cell table with ``id``, ``x_um``, ``y_um`` and ``column``.
    column : str
        The column that colours the cells; NaN values are drawn as grey outlines.
    pixel_size_um : float
        Pixel side in µm.
    flow_angle_deg : float
        Flow direction, counterclockwise from the image's rightward axis as displayed.
    critical_radii_um : array-like, optional
        d_crit(α) in µm at ``critical_angles_deg``: shape ``(n_angles,)`` (the same area around every
        cell) or ``(n_cells, n_angles)`` (rows in the order of ``cells``); drawn as dashed polygons.
    critical_angles_deg : sequence of float, optional
        α of those samples, degrees counterclockwise from the flow.
    links : iterable of (id, id), optional
        Neighbour pairs, drawn as lines between centroids.
    style : {"fill", "outline"}
        Translucent fills or coloured outlines.
    cmap, vmin, vmax : colour map name and range (default: the column's finite range).
    colorbar_label : str, optional
        Default: the column name with its unit from the suffix (``_um`` -> µm).
    title : str, optional
    scale_bar_um : float, optional
        Length of the scale bar; default a round number near a fifth of the image width.
    fill_alpha : float
        Opacity of fills.
    width_in : float
        Figure width in inches.
    max_display_px : int
        Larger images are shown resampled to this many pixels along their longer side (area average for
        the image, nearest for the labels), which bounds time, memory and file size; a 7-inch figure at
        300 dpi has about 1800 pixels across its image anyway. Positions stay exact: the extent is that
        of the full image.
    marks : sequence of (column, label)
        Boolean columns whose cells get a small white dot, with ``label`` in the legend (e.g. the cells
        the crowded model answered).
    mark_uncertain : bool
        Mark the cells of a boolean ``uncertain`` column (see :func:`cellmap.measure.flag_uncertain`)
        with a red cross.

    Returns
    -------
    matplotlib.figure.Figure
    """
    import matplotlib

    from matplotlib.collections import LineCollection, PatchCollection
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure
    from matplotlib.patches import Ellipse, Polygon

    image = np.asarray(image)
    if image.ndim != 2:
        raise ValueError(f"expected a 2D image, got shape {image.shape}")
    if labels is not None and np.shape(labels) != image.shape:
        raise ValueError(f"labels shape {np.shape(labels)} differs from the image shape {image.shape}")
    if column not in cells.columns:
        raise KeyError(f"column {column!r} not in the cell table (columns: {', '.join(map(str, cells.columns))})")
    if style not in ("fill", "outline"):
        raise ValueError(f"style must be 'fill' or 'outline', got {style!r}")
    if not (np.isfinite(pixel_size_um) and pixel_size_um > 0):
        raise ValueError(f"pixel_size_um must be a positive number, got {pixel_size_um!r}")
    px = float(pixel_size_um)
    n_rows, n_cols = image.shape
    extent = (-px / 2, (n_cols - 0.5) * px, -px / 2, (n_rows - 0.5) * px)
    width_um, height_um = extent[1] - extent[0], extent[3] - extent[2]

    values = pd.to_numeric(cells[column], errors="coerce").to_numpy(float)
    finite = np.isfinite(values)
    lo = float(np.min(values[finite])) if vmin is None and finite.any() else (vmin if vmin is not None else 0.0)
    hi = float(np.max(values[finite])) if vmax is None and finite.any() else (vmax if vmax is not None else 1.0)
    if hi <= lo:
        lo, hi = lo - 0.5, hi + 0.5
    norm = Normalize(lo, hi)
    colormap = matplotlib.colormaps[cmap]

    colorbar_width_in = 1.1
    fig_height = width_in * height_um / width_um * (width_in - colorbar_width_in) / width_in
    fig = Figure(figsize=(width_in, max(fig_height, 2.5) + (0.35 if title else 0.0)), layout="constrained")
    ax = fig.add_subplot()
    shown_image, shown_labels = _display_resolution(image, labels, max_display_px)
    grey = _stretch(shown_image)
    if labels is not None:
        # One RGB image, blended here: cheaper to render and save than two layers colour-mapped by matplotlib.
        layer = _label_layer(shown_labels, cells["id"].to_numpy(), values, colormap, norm, style, fill_alpha)
        alpha = layer[..., 3:].astype(np.float32) / 255
        rgb = grey[..., None] * (1 - alpha) + layer[..., :3].astype(np.float32) / 255 * alpha
        ax.imshow(np.round(rgb * 255).astype(np.uint8), extent=extent, origin="upper", interpolation="nearest")
    else:
        ax.imshow(grey, cmap="gray", extent=extent, origin="upper", interpolation="nearest", vmin=0, vmax=1)
    if labels is None:
        patches, colours = [], []
        for x, y, row, value in zip(cells["x_um"], cells["y_um"], cells.itertuples(), values):
            major = getattr(row, "major_axis_um", np.nan)
            minor = getattr(row, "minor_axis_um", np.nan)
            if not (np.isfinite(major) and np.isfinite(minor)):
                radius = getattr(row, "radius_um", np.nan)
                major = minor = 2 * radius if np.isfinite(radius) else 2 * px * 3
            angle = getattr(row, "orientation_deg", 0.0)
            patches.append(Ellipse((x, y), major, minor, angle=0.0 if not np.isfinite(angle) else angle))
            colours.append(colormap(norm(value)) if np.isfinite(value) else (0.6, 0.6, 0.6, 1.0))
        collection = PatchCollection(patches, match_original=False)
        if style == "fill":
            collection.set_facecolor([(*c[:3], fill_alpha) for c in colours])
            collection.set_edgecolor(colours)
        else:
            collection.set_facecolor("none")
            collection.set_edgecolor(colours)
        collection.set_linewidth(0.8)
        ax.add_collection(collection)

    if critical_radii_um is not None:
        if critical_angles_deg is None:
            raise ValueError("critical_radii_um needs critical_angles_deg (the α of each sample)")
        from cellmap.measure import critical_area_polygons

        vx, vy = critical_area_polygons(cells["x_um"], cells["y_um"], critical_radii_um,
                                        angles_deg=critical_angles_deg, flow_angle_deg=flow_angle_deg)
        polygons = [Polygon(np.column_stack([a, b]), closed=True) for a, b in zip(vx, vy)]
        ax.add_collection(PatchCollection(polygons, facecolor="none", edgecolor="#ffffff", linewidth=0.6,
                                          linestyle=(0, (3, 2)), alpha=0.8, label="critical area"))

    if links is not None:
        position = {int(i): (x, y) for i, x, y in zip(cells["id"], cells["x_um"], cells["y_um"])}
        segments = []
        for a, b in links:
            if int(a) not in position or int(b) not in position:
                raise KeyError(f"link ({a}, {b}) names a cell id not in the table")
            segments.append([position[int(a)], position[int(b)]])
        ax.add_collection(LineCollection(segments, colors="#ff7f0e", linewidths=0.9, label="neighbour link"))

    for column_name, label in marks:
        marked = cells[column_name].astype(bool).to_numpy()
        if marked.any():
            ax.scatter(cells["x_um"].to_numpy()[marked], cells["y_um"].to_numpy()[marked], marker="o", s=5,
                       linewidths=0.4, facecolor="white", edgecolor="black", zorder=4, label=label)
    if mark_uncertain and "uncertain" in cells.columns:
        flagged = cells["uncertain"].astype(bool).to_numpy()
        if flagged.any():
            ax.scatter(cells["x_um"].to_numpy()[flagged], cells["y_um"].to_numpy()[flagged], marker="x",
                       s=14, linewidths=0.9, color="#ff4040", zorder=4,
                       label="uncertain (critical area past the border)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="lower left", fontsize=7, facecolor="black", edgecolor="none", framealpha=0.6,
                  labelcolor="white")

    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_aspect("equal")  # keeps angles true, so the flow arrow points where the flow goes
    ax.set_xticks([])
    ax.set_yticks([])
    _add_scale_bar(ax, scale_bar_um if scale_bar_um is not None else nice_length(width_um / 5), width_um,
                   height_um, extent)
    _add_flow_arrow(ax, flow_angle_deg, width_um, height_um, extent)

    mappable = matplotlib.cm.ScalarMappable(norm=norm, cmap=colormap)
    bar = fig.colorbar(mappable, ax=ax, fraction=0.05, pad=0.02)
    bar.set_label(colorbar_label if colorbar_label is not None else column_label(column))
    if title:
        ax.set_title(title)
    return fig


def save_figure(fig, path: str | os.PathLike, *, formats: Sequence[str] = FIGURE_FORMATS,
                dpi: int = PNG_DPI) -> list[Path]:
    """Write ``fig`` as PNG (``dpi``), SVG and PDF beside ``path`` (its suffix is replaced), atomically.

    Returns the paths written, in the order of ``formats``.
    """
    for fmt in formats:
        if fmt not in FIGURE_FORMATS:
            raise ValueError(f"unknown figure format {fmt!r}; expected one of {', '.join(FIGURE_FORMATS)}")
    written = figure_paths(path, formats)
    with atomic_paths(written) as temps:  # every format or none
        for fmt, tmp in zip(formats, temps):
            fig.savefig(tmp, format=fmt, dpi=dpi, metadata=_metadata(fmt))
    return written


def figure_paths(path: str | os.PathLike, formats: Sequence[str] = FIGURE_FORMATS) -> list[Path]:
    """The files :func:`save_figure` writes for ``path``: its stem with each format's suffix.

    A suffix that names another format (``x.tiff``, ``x.jpg``) is refused rather than written as ``x.tiff.png``.

    Examples
    --------
    >>> [p.name for p in figure_paths("fig.png")]
    ['fig.png', 'fig.svg', 'fig.pdf']
    >>> figure_paths("fig.tiff")
    Traceback (most recent call last):
    ...
    ValueError: figures are written as PNG, SVG and PDF (fig.png, fig.svg, fig.pdf); got fig.tiff
    """
    path = Path(path)
    suffix = path.suffix.lower().lstrip(".")
    if suffix and suffix.isalpha() and suffix not in FIGURE_FORMATS:
        names = ", ".join(f"{path.stem}.{fmt}" for fmt in FIGURE_FORMATS)
        raise ValueError(f"figures are written as PNG, SVG and PDF ({names}); got {path.name}")
    stem = path.with_suffix("") if path.suffix.lower().lstrip(".") in FIGURE_FORMATS else path
    return [stem.with_name(f"{stem.name}.{fmt}") for fmt in formats]


def column_label(column: str) -> str:
    """A colour-bar label from a column name: ``psi_critical`` -> ``ψ critical (1)``, ``area_um2`` -> µm²."""
    unit = "1"
    name = column
    for suffix, text in sorted(_SUFFIX_UNITS.items(), key=lambda kv: -len(kv[0])):
        if column.lower().endswith(suffix):
            unit, name = text, column[: -len(suffix)]
            break
    words = name.replace("_", " ").strip()
    if words.lower().startswith("psi"):
        words = "ψ" + words[3:]
    return f"{words} ({unit})"


def nice_length(target: float) -> float:
    """The largest 1, 2 or 5 × 10^k not above ``target`` (for scale bars)."""
    if not target > 0:
        raise ValueError(f"expected a positive length, got {target}")
    power = 10 ** math.floor(math.log10(target))
    for step in (5, 2, 1):
        if step * power <= target:
            return float(step * power)
    return float(power)


def _display_resolution(image: np.ndarray, labels, max_display_px: int):
    """Image and labels resampled so that the longer side has at most ``max_display_px`` pixels."""
    n_rows, n_cols = image.shape
    factor = max(n_rows, n_cols) / max_display_px
    if factor <= 1:
        return image, (None if labels is None else np.asarray(labels))
    import cv2

    new_rows, new_cols = max(1, round(n_rows / factor)), max(1, round(n_cols / factor))
    shown = cv2.resize(image.astype(np.float32, copy=False), (new_cols, new_rows), interpolation=cv2.INTER_AREA)
    if labels is None:
        return shown, None
    # Nearest sampling at the centres of the display pixels, in the same frame as the image.
    rows = np.minimum(((np.arange(new_rows) + 0.5) * n_rows / new_rows).astype(np.int64), n_rows - 1)
    cols = np.minimum(((np.arange(new_cols) + 0.5) * n_cols / new_cols).astype(np.int64), n_cols - 1)
    return shown, np.asarray(labels)[np.ix_(rows, cols)]


def _stretch(image: np.ndarray) -> np.ndarray:
    data = image.astype(np.float32, copy=False)
    lo, hi = np.percentile(data, (0.5, 99.5))
    if hi <= lo:
        lo, hi = float(data.min()), float(data.max()) if data.max() > data.min() else float(data.min()) + 1
    return np.clip((data - lo) / (hi - lo), 0, 1)


def _label_layer(labels, ids, values, colormap, norm, style, fill_alpha) -> np.ndarray:
    """RGBA image: each cell's pixels (or a 2-pixel outline) in its value's colour; grey where NaN."""
    from skimage.segmentation import expand_labels, find_boundaries

    max_id = int(max(labels.max(initial=0), ids.max(initial=0)))
    lut = np.zeros((max_id + 1, 4), dtype=np.uint8)  # uint8 RGBA: a quarter of float32's memory
    colours = colormap(norm(np.nan_to_num(values, nan=0.0)))
    colours[~np.isfinite(values)] = (0.6, 0.6, 0.6, 1.0)
    lut[ids.astype(np.int64)] = np.round(colours * 255).astype(np.uint8)
    lut[0] = 0
    in_table = np.zeros(max_id + 1, dtype=bool)
    in_table[ids.astype(np.int64)] = True
    if style == "fill":
        layer = lut[labels]
        known = in_table[labels]
        layer[..., 3] = np.where(known, round(255 * fill_alpha), 0)
        layer[find_boundaries(labels, mode="inner") & known, 3] = 255
        return layer
    # Outlines two pixels wide (one inside, one outside each cell), so they stay visible when printed.
    grown = expand_labels(labels, distance=1)
    layer = lut[grown]
    layer[..., 3] = np.where(find_boundaries(labels, mode="thick") & in_table[grown], 255, 0)
    return layer


def _add_scale_bar(ax, length_um, width_um, height_um, extent) -> None:
    from matplotlib.patches import Rectangle

    margin = 0.04 * min(width_um, height_um)
    thickness = max(0.012 * height_um, 0.004 * width_um)
    x0 = extent[1] - margin - length_um
    y0 = extent[2] + margin
    ax.add_patch(Rectangle((x0, y0), length_um, thickness, facecolor="white", edgecolor="black",
                           linewidth=0.6, zorder=5))
    label = f"{length_um:g} µm"
    ax.text(x0 + length_um / 2, y0 + thickness + 0.01 * height_um, label, color="white", ha="center",
            va="bottom", fontsize=9, zorder=5,
            path_effects=_outline())


def _add_flow_arrow(ax, flow_angle_deg, width_um, height_um, extent) -> None:
    length = 0.12 * min(width_um, height_um)
    centre_x = extent[0] + 0.04 * min(width_um, height_um) + length * 0.6
    centre_y = extent[3] - 0.04 * min(width_um, height_um) - length * 0.6
    dx = length * math.cos(math.radians(flow_angle_deg))
    dy = length * math.sin(math.radians(flow_angle_deg))
    ax.annotate("", xy=(centre_x + dx / 2, centre_y + dy / 2), xytext=(centre_x - dx / 2, centre_y - dy / 2),
                arrowprops={"arrowstyle": "-|>,head_width=0.4,head_length=0.8", "color": "white", "lw": 2.0,
                            "path_effects": _outline()}, zorder=6)
    label_y = centre_y - abs(dy) / 2 - 0.02 * min(width_um, height_um)  # just below the arrow
    ax.text(centre_x, label_y, "flow", color="white", ha="center", va="top", fontsize=9,
            zorder=6, path_effects=_outline())


def _outline():
    from matplotlib import patheffects

    return [patheffects.withStroke(linewidth=2.0, foreground="black")]


def _metadata(fmt: str) -> dict:
    # Fixed metadata keeps the files reproducible (no creation dates in SVG/PDF).
    if fmt == "svg":
        return {"Date": None}
    if fmt == "pdf":
        return {"CreationDate": None, "ModDate": None}
    return {}
