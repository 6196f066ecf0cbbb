"""Overlays for papers: the image in grey, cells coloured by a column, colour bar, scale bar, flow arrow.

The axes are drawn in the physical frame of SPEC §2 (µm, origin at the centre of the bottom-left pixel, y
up as displayed), so every overlay element (centroids, critical areas, links) is placed straight from the
cell table, and an arrow at ``flow_angle_deg`` points the way the flow goes on the displayed image.
The default colormap, viridis, is perceptually uniform, readable with colour-vision deficiency and,
unlike cividis, has no grey that would vanish on a grey image. ψ columns get one rule everywhere (``analyze``
and ``overlay``): the diverging ``coolwarm`` map (Moreland's, perceptually balanced, blue–red for colour-vision
deficiency) centred on ψ = 1 over 0.5 to 1.1 unless the data reach further (:func:`psi_range`), so that
shielded cells are blue, cells that feel more than an isolated one red, and every figure reads on the same
scale. Cells without a value are hatched grey and named in the legend. Figures are saved with TrueType fonts in PDF (Type 42) and text as text in SVG, so
that journals' editors can change them; the PNG is RGB (no alpha channel).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from cellmap.core.atomicio import atomic_path, atomic_paths

DEFAULT_CMAP = "viridis"
#: Diverging map of ψ, centred on 1 (see the module docstring).
PSI_CMAP = "coolwarm"
#: Default colour range of ψ (:func:`psi_range`), 1 at the centre of the map.
PSI_RANGE = (0.5, 1.1)
#: Colour of the cells without a value (NaN), named in the legend.
NO_VALUE_GREY = (0.6, 0.6, 0.6, 1.0)
#: Mathtext symbols of the measurands behind ψ.
MEASURAND_SYMBOLS = {"psi_mis": r"$\psi_\mathrm{Mis}$", "psi_sz_ap": r"$\psi_{\sigma_{zz},\mathrm{AP}}$",
                     "psi_sz_bp": r"$\psi_{\sigma_{zz},\mathrm{BP}}$",
                     "psi_wall_shear_stress": r"$\psi_\mathrm{WSS}$"}
#: Matplotlib settings of every saved figure: TrueType (Type 42) fonts in PDF, text as text in SVG.
SAVE_RC = {"pdf.fonttype": 42, "ps.fonttype": 42, "svg.fonttype": "none"}
FIGURE_FORMATS = ("png", "svg", "pdf")
PNG_DPI = 300

# Units of column-name suffixes, for the colour bar label.
_SUFFIX_UNITS = {
    "_um2": "µm²", "_um": "µm", "_deg": "°", "_pa": "Pa", "_m_s": "m/s", "_per_mm2": "1/mm²", "_s": "s",
}


def plot_overlay(image: np.ndarray, labels: np.ndarray | None, cells: pd.DataFrame, *, column: str,
                 pixel_size_um: float, flow_angle_deg: float = 0.0, critical_radii_um=None,
                 critical_angles_deg: Sequence[float] | None = None, links=None, style: str = "fill",
                 cmap: str | None = None, vmin: float | None = None, vmax: float | None = None,
                 colorbar_label: str | None = None, title: str | None = None,
                 scale_bar_um: float | None = None, fill_alpha: float = 0.7,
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
    cmap, vmin, vmax : colour map name and range
        Default: for a ψ column (:func:`is_psi_column`) :data:`PSI_CMAP` over :func:`psi_range`; otherwise
        :data:`DEFAULT_CMAP` over the column's finite range. For ψ, 1 stays the centre of the map whatever the
        range (two linear halves).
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
    from matplotlib.lines import Line2D
    from matplotlib.patches import Ellipse, Patch, Polygon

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
    psi_column = is_psi_column(column)
    if psi_column:
        lo, hi = psi_range(values)
        lo, hi = (lo if vmin is None else vmin), (hi if vmax is None else vmax)
    else:
        lo = float(np.min(values[finite])) if vmin is None and finite.any() else (vmin if vmin is not None else 0.0)
        hi = float(np.max(values[finite])) if vmax is None and finite.any() else (vmax if vmax is not None else 1.0)
    if hi <= lo:
        lo, hi = lo - 0.5, hi + 0.5
    if psi_column and lo < 1.0 < hi:
        from matplotlib.colors import TwoSlopeNorm

        norm = TwoSlopeNorm(vcenter=1.0, vmin=lo, vmax=hi)
    else:
        norm = Normalize(lo, hi)
    colormap = matplotlib.colormaps[cmap or (PSI_CMAP if psi_column else DEFAULT_CMAP)]

    colorbar_width_in = 1.1
    fig_height = width_in * height_um / width_um * (width_in - colorbar_width_in) / width_in
    fig = Figure(figsize=(width_in, max(fig_height, 2.5) + (0.35 if title else 0.0)), layout="constrained")
    ax = fig.add_subplot()
    shown_image, shown_labels = _display_resolution(image, labels, max_display_px)
    grey = _stretch(shown_image)
    # a ring of the image's contrast colour around every cell: dark-blue outlines stay visible on black
    halo = (1.0, 1.0, 1.0) if float(np.median(grey)) < 0.5 else (0.0, 0.0, 0.0)
    if labels is not None:
        # One RGB image, blended here: cheaper to render and save than two layers colour-mapped by matplotlib.
        layer = _label_layer(shown_labels, cells["id"].to_numpy(), values, colormap, norm, style, fill_alpha,
                             halo=halo)
        alpha = layer[..., 3:].astype(np.float32) / 255
        rgb = grey[..., None] * (1 - alpha) + layer[..., :3].astype(np.float32) / 255 * alpha
        # "none": PNG is drawn as with "nearest"; SVG and PDF embed the image at its own pixels (crisp, and
        # about a second less to write than resampled to 300 dpi)
        from cellmap.overlay_image import show_rgb

        show_rgb(ax, np.round(rgb * 255).astype(np.uint8), extent=extent)  # imshow's, drawn quicker in PNG
    else:
        ax.imshow(grey, cmap="gray", extent=extent, origin="upper", interpolation="none", vmin=0, vmax=1)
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
            colours.append(colormap(norm(value)) if np.isfinite(value) else NO_VALUE_GREY)
        ax.add_collection(PatchCollection(patches, facecolor="none", edgecolor=(*halo, 0.7), linewidth=2.0))
        valued = [k for k, v in enumerate(values) if np.isfinite(v)]
        collection = PatchCollection([patches[k] for k in valued], match_original=False)
        if style == "fill":
            collection.set_facecolor([(*colours[k][:3], fill_alpha) for k in valued])
        else:
            collection.set_facecolor("none")
        collection.set_edgecolor([colours[k] for k in valued])
        collection.set_linewidth(0.8)
        ax.add_collection(collection)
        if len(valued) < len(patches):  # no value: hatched grey, as in the legend
            ax.add_collection(PatchCollection([patches[k] for k in range(len(patches)) if k not in set(valued)],
                                              facecolor="none", edgecolor=NO_VALUE_GREY, hatch="////",
                                              linewidth=0.8))

    legend_proxies: list = []  # (handle, label) of the marks drawn as collections
    if critical_radii_um is not None:
        if critical_angles_deg is None:
            raise ValueError("critical_radii_um needs critical_angles_deg (the α of each sample)")
        from cellmap.measure import critical_area_polygons

        vx, vy = critical_area_polygons(cells["x_um"], cells["y_um"], critical_radii_um,
                                        angles_deg=critical_angles_deg, flow_angle_deg=flow_angle_deg)
        polygons = [Polygon(np.column_stack([a, b]), closed=True) for a, b in zip(vx, vy)]
        ax.add_collection(PatchCollection(polygons, facecolor="none", edgecolor="#ffffff", linewidth=0.6,
                                          linestyle=(0, (3, 2)), alpha=0.8))
        legend_proxies.append((Patch(facecolor="none", edgecolor="#ffffff", linestyle=(0, (3, 2)), linewidth=0.6),
                               "critical area"))  # a proxy: matplotlib < 3.9 has no legend entry of a collection

    if links is not None:
        position = {int(i): (x, y) for i, x, y in zip(cells["id"], cells["x_um"], cells["y_um"])}
        segments = []
        for a, b in links:
            if int(a) not in position or int(b) not in position:
                raise KeyError(f"link ({a}, {b}) names a cell id not in the table")
            segments.append([position[int(a)], position[int(b)]])
        ax.add_collection(LineCollection(segments, colors="#ff7f0e", linewidths=0.9))
        legend_proxies.append((Line2D([], [], color="#ff7f0e", linewidth=0.9), "neighbour link"))

    for column_name, label in marks:
        marked = cells[column_name].astype(bool).to_numpy()
        if marked.any():
            ax.scatter(cells["x_um"].to_numpy()[marked], cells["y_um"].to_numpy()[marked], marker="o", s=5,
                       linewidths=0.4, facecolor="white", edgecolor="black", zorder=4, label=label)
    if mark_uncertain and "uncertain" in cells.columns:
        flagged = cells["uncertain"].astype(bool).to_numpy()
        if flagged.any():
            # yellow: no colour of either map, so the crosses never read as a value; over a wider black cross
            # (two marker layers draw far quicker than a path effect, which strokes each marker alone)
            x_um, y_um = cells["x_um"].to_numpy()[flagged], cells["y_um"].to_numpy()[flagged]
            ax.scatter(x_um, y_um, marker="x", s=14, linewidths=1.5, color="black", zorder=4)
            ax.scatter(x_um, y_um, marker="x", s=14, linewidths=0.9, color="#ffd400", zorder=4,
                       label="uncertain (critical area past the border)")
    handles, names = ax.get_legend_handles_labels()
    handles = [h for h, _ in legend_proxies] + handles  # in the order drawn: areas, links, then the marks
    names = [n for _, n in legend_proxies] + names
    if not finite.all():  # every mark in the legend, the cells without a value too
        handles.append(Patch(facecolor="none", edgecolor=NO_VALUE_GREY, hatch="////"))
        names.append("no ψ (see psi_model)" if psi_column else f"no {column}")
    if handles:
        ax.legend(handles, names, loc="lower left", fontsize=7, facecolor="black", edgecolor="none",
                  framealpha=0.6, labelcolor="white")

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
    bar.set_label(colorbar_label if colorbar_label is not None else
                  psi_column_label(column, rule=cells.attrs.get("rule"),
                                   measurand=cells.attrs.get("measurand", "psi_mis")) if psi_column
                  else column_label(column))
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
    import matplotlib

    written = figure_paths(path, formats)
    with atomic_paths(written) as temps, matplotlib.rc_context(SAVE_RC):  # every format or none
        for fmt, tmp in zip(formats, temps):
            if fmt == "png":
                _save_png_rgb(fig, tmp, dpi)
            else:
                fig.savefig(tmp, format=fmt, dpi=dpi, metadata=_metadata(fmt))
    return written


def _save_png_rgb(fig, path: Path, dpi: int) -> None:
    """The figure as an RGB PNG at ``dpi`` (matplotlib's PNG is RGBA; an opaque figure needs no alpha)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from PIL import Image, PngImagePlugin

    original_dpi, original_canvas = fig.dpi, fig.canvas
    canvas = FigureCanvasAgg(fig)
    try:
        fig.dpi = dpi
        canvas.draw()
        rgba = np.asarray(canvas.buffer_rgba())
    finally:
        fig.dpi = original_dpi
        fig.set_canvas(original_canvas)
    info = PngImagePlugin.PngInfo()
    info.add_text("Software", f"cellmap (matplotlib {__import__('matplotlib').__version__})")
    # zlib level 3: about 40 % less time than the default 6 for 15 % more bytes on a 300 dpi overlay
    Image.fromarray(rgba[..., :3]).save(path, format="png", dpi=(dpi, dpi), pnginfo=info, compress_level=3)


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


def is_psi_column(column: str) -> bool:
    """Whether ``column`` holds ψ values (``psi``, ``psi_critical``, ``psi_density``, ...; not ``psi_model``).

    >>> [is_psi_column(c) for c in ("psi", "psi_critical", "psi_model", "area_um2")]
    [True, True, False, False]
    """
    return column == "psi" or (column.startswith("psi_") and column != "psi_model")


def psi_range(values) -> tuple[float, float]:
    """The colour range of ψ: :data:`PSI_RANGE` (0.5 to 1.1), widened to the next tenth where the data reach
    further. 1 stays the centre of the diverging map (two linear halves, :class:`~matplotlib.colors.TwoSlopeNorm`):
    shielding reaches far below 1, a front cell only a little above it, and one fixed range keeps the figures
    of different images on one scale.

    >>> psi_range([0.7, 0.98, 1.02])
    (0.5, 1.1)
    >>> psi_range([0.31, 1.16])
    (0.3, 1.2)
    """
    lo, hi = PSI_RANGE
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size:
        lo = min(lo, math.floor(round(float(v.min()) * 10, 9)) / 10)
        hi = max(hi, math.ceil(round(float(v.max()) * 10, 9)) / 10)
    return float(lo), float(hi)


def psi_column_label(column: str, *, rule: str | None = None, measurand: str = "psi_mis") -> str:
    r"""The colour-bar label of a ψ column, in mathtext: ``psi`` with ``rule="critical"`` ->
    ``$\psi_\mathrm{Mis}$ (critical rule)``; ``psi_density`` -> ``... (density model)``.

    >>> psi_column_label("psi_nearest")
    '$\\psi_\\mathrm{Mis}$ (nearest rule)'
    """
    symbol = MEASURAND_SYMBOLS.get(measurand, "ψ")
    which = column[len("psi_"):] if column.startswith("psi_") else (rule or "")
    if which == "density":
        return f"{symbol} (density model)"
    return f"{symbol} ({which} rule)" if which else symbol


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


def _label_layer(labels, ids, values, colormap, norm, style, fill_alpha, halo=None) -> np.ndarray:
    """RGBA image: each cell's pixels (or a 2-pixel outline) in its value's colour; grey where NaN; with
    ``halo`` (RGB), the background pixels around every cell in that colour, so dark outlines show on black."""
    max_id = int(max(labels.max(initial=0), ids.max(initial=0)))
    lut = np.zeros((max_id + 1, 4), dtype=np.uint8)  # uint8 RGBA: a quarter of float32's memory
    colours = colormap(norm(np.nan_to_num(values, nan=1.0)))
    colours[~np.isfinite(values)] = NO_VALUE_GREY
    lut[ids.astype(np.int64)] = np.round(colours * 255).astype(np.uint8)
    lut[0] = 0
    in_table = np.zeros(max_id + 1, dtype=bool)
    in_table[ids.astype(np.int64)] = True
    if style == "fill":
        layer = lut[labels]
        known = in_table[labels]
        layer[..., 3] = np.where(known, round(255 * fill_alpha), 0)
        gaps = _no_value_stripes(labels, ids, values, max_id)
        if gaps is not None:  # no value: diagonal grey stripes, unmistakable for any colour of the map
            layer[gaps, 3] = 0
        edges = label_edges(labels)
        layer[edges & (labels != 0) & known, 3] = 255  # skimage's find_boundaries(mode="inner")
        if halo is not None:  # background pixels of find_boundaries(mode="outer")
            ring = (labels == 0) & edges
            layer[ring] = (*np.round(np.asarray(halo) * 255).astype(np.uint8), 140)
        return layer
    from skimage.segmentation import expand_labels, find_boundaries

    # Outlines two pixels wide (one inside, one outside each cell), so they stay visible when printed.
    grown = expand_labels(labels, distance=1)
    layer = lut[grown]
    layer[..., 3] = np.where(find_boundaries(labels, mode="thick") & in_table[grown], 255, 0)
    gaps = _no_value_stripes(grown, ids, values, max_id)
    if gaps is not None:  # no value: a dashed outline
        layer[gaps, 3] = 0
    if halo is not None:  # one more pixel outside the outline
        ring = (grown == 0) & find_boundaries(grown, mode="outer")
        layer[ring] = (*np.round(np.asarray(halo) * 255).astype(np.uint8), 180)
    return layer


def label_edges(labels: np.ndarray) -> np.ndarray:
    """Pixels with a 4-neighbour of another label (the image's edge pixels repeated outwards).

    The same as ``skimage.segmentation.find_boundaries(labels, mode="thick")``; ``& (labels != 0)`` gives its
    ``mode="inner"``, ``& (labels == 0)`` the background pixels of its ``mode="outer"``. In numpy, so that the
    plotting process need not import scikit-image (and scipy.ndimage) for it.

    Examples
    --------
    >>> label_edges(np.array([[0, 0, 0], [0, 1, 1], [0, 1, 2]])).astype(int)
    array([[0, 1, 1],
           [1, 1, 1],
           [1, 1, 1]])
    """
    labels = np.asarray(labels)
    padded = np.pad(labels, 1, mode="edge")
    n_rows, n_cols = labels.shape
    neighbours = [padded[1 + dr:1 + dr + n_rows, 1 + dc:1 + dc + n_cols]
                  for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1))]
    return np.maximum.reduce(neighbours + [labels]) != np.minimum.reduce(neighbours + [labels])


def _no_value_stripes(labels, ids, values, max_id: int):
    """Pixels of the cells without a value that a diagonal stripe pattern leaves out (None: every cell has one)."""
    missing_ids = ids[~np.isfinite(values)].astype(np.int64)
    if not missing_ids.size:
        return None
    no_value = np.zeros(max_id + 1, dtype=bool)
    no_value[missing_ids] = True
    rows, cols = np.indices(labels.shape, sparse=True)
    return no_value[labels] & (((rows + cols) // 3) % 2 == 1)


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
            va="bottom", fontsize=9, zorder=5, bbox=_text_box())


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
            zorder=6, bbox=_text_box())


def _text_box() -> dict:
    """A dark box behind white labels: readable on any image, and the text stays text in SVG and PDF (a stroke
    path effect would turn it into outlines)."""
    return {"boxstyle": "round,pad=0.15", "facecolor": "black", "alpha": 0.55, "edgecolor": "none"}


def _outline(linewidth: float = 2.0):
    from matplotlib import patheffects

    return [patheffects.withStroke(linewidth=linewidth, foreground="black")]


def _metadata(fmt: str) -> dict:
    # Fixed metadata keeps the files reproducible (no creation dates in SVG/PDF).
    if fmt == "svg":
        return {"Date": None}
    if fmt == "pdf":
        return {"CreationDate": None, "ModDate": None}
    return {}
