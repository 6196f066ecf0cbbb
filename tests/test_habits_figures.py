"""Figures that pass review: one diverging ψ map centred on 1, mathtext labels, every mark in the legend,
TrueType fonts in PDF, text as text in SVG, RGB PNG, outlines that show on dark images."""

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from cellmap.overlay import PSI_CMAP, plot_overlay, psi_column_label, psi_range, save_figure

ROOT = Path(__file__).resolve().parents[1]
PSI_LABEL = r"$\psi_\mathrm{Mis}$ (critical rule)"


def _scene(psi):
    """A black image with discs of the given ψ (NaN: none), in a row 40 px apart."""
    n = len(psi)
    image = np.zeros((60, 40 * n + 20), dtype=np.uint16)
    image[0, 0] = 10  # not constant
    labels = np.zeros(image.shape, dtype=np.int32)
    rows, cols = np.indices(image.shape)
    for k in range(n):
        labels[(rows - 30) ** 2 + (cols - 30 - 40 * k) ** 2 <= 12 ** 2] = k + 1
    cells = pd.DataFrame({"id": np.arange(1, n + 1), "x_um": 30.0 + 40 * np.arange(n), "y_um": np.full(n, 29.0),
                          "psi": psi})
    cells.attrs["rule"] = "critical"
    return image, labels, cells


def test_psi_gets_the_diverging_map_centred_on_one_with_a_mathtext_label():
    image, labels, cells = _scene([0.55, 0.8, 1.0, np.nan])
    fig = plot_overlay(image, labels, cells, column="psi", pixel_size_um=1.0)
    bar = fig.axes[1]._colorbar
    assert bar.ax.get_ylabel() == PSI_LABEL
    assert bar.cmap.name == PSI_CMAP and bar.norm(1.0) == pytest.approx(0.5)
    assert (bar.norm.vmin, bar.norm.vmax) == (0.5, 1.1)
    legend = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert "no ψ (see psi_model)" in legend  # the cells without ψ are explained in the standalone overlay too


def test_the_colour_range_rule_widens_only_where_the_data_reach_further():
    assert psi_range([0.6, 0.99]) == (0.5, 1.1)
    assert psi_range([0.42, 1.25]) == (0.4, 1.3)
    assert psi_column_label("psi", rule="density") == r"$\psi_\mathrm{Mis}$ (density model)"
    assert psi_column_label("psi_density") == r"$\psi_\mathrm{Mis}$ (density model)"


def test_dark_outlines_get_a_halo_and_cells_without_psi_are_hatched():
    image, labels, cells = _scene([0.5, np.nan])
    fig = plot_overlay(image, labels, cells, column="psi", pixel_size_um=1.0, width_in=4.0, max_display_px=10_000)
    ax = fig.axes[0]
    picture = np.asarray(ax.images[0].get_array())  # the blended image layer, one pixel per image pixel
    ring = picture[30, 30 - 13]  # just outside the darkest-blue cell: the halo, bright on the black image
    assert picture.ndim == 3 and ring.mean() > 80
    inside = picture[18:42, 58:82][labels[18:42, 58:82] == 2].mean(axis=1)
    assert inside.min() < 5 and inside.max() > 60  # stripes: some pixels of the no-ψ cell show the black image


@pytest.fixture(scope="module")
def analyzed(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fig")
    subprocess.run([sys.executable, str(ROOT / "examples" / "make_example_image.py"), str(folder / "ex.tif")],
                   check=True, capture_output=True)
    done = subprocess.run([sys.executable, "-m", "cellmap.cli", "analyze", str(folder / "ex.tif"), "--no-simulate",
                           "-o", str(folder / "a")], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    done = subprocess.run([sys.executable, "-m", "cellmap.cli", "overlay", str(folder / "a" / "cells.csv"),
                           str(folder / "ex.tif"), "--column", "psi", "-o", str(folder / "ov.png")], cwd=ROOT,
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return folder


def test_png_is_rgb_at_300_dpi(analyzed):
    for path in (analyzed / "a" / "overlay.png", analyzed / "ov.png"):
        with Image.open(path) as png:
            assert png.mode == "RGB" and png.info["dpi"] == pytest.approx((300, 300), abs=0.01)


def test_svg_text_is_text_and_pdf_fonts_are_truetype(analyzed):
    for svg in (analyzed / "a" / "overlay.svg", analyzed / "ov.svg"):
        shown = re.sub(r"\s+", "", re.sub(r"<[^>]+>", "", svg.read_text().split("</defs>", 1)[-1]))
        # every label is text an editor can change: the colour bar's (mathtext: ψ, subscript Mis), the scale
        # bar's, the flow arrow's and the legend's
        assert "ψMis(criticalrule)" in shown and "µm" in shown and "flow" in shown and "uncertain" in shown
    pdf = (analyzed / "ov.pdf").read_bytes()
    subtypes = set(re.findall(rb"/Subtype\s*/(\w+)", pdf))
    assert b"Type3" not in subtypes and ({b"TrueType", b"CIDFontType2"} & subtypes)


def test_analyze_and_overlay_draw_psi_alike(analyzed):
    # the same label and the same colour bar ticks in both figures
    def bar_texts(svg):
        return sorted(set(re.findall(r">([^<>]*(?:rule|\d\.\d))<", svg.read_text())))

    assert bar_texts(analyzed / "a" / "overlay.svg") == bar_texts(analyzed / "ov.svg")


def test_save_figure_restores_the_figure(tmp_path):
    image, labels, cells = _scene([0.7])
    fig = plot_overlay(image, labels, cells, column="psi", pixel_size_um=1.0)
    dpi = fig.dpi
    save_figure(fig, tmp_path / "f.png")
    assert fig.dpi == dpi and {p.name for p in tmp_path.iterdir()} == {"f.png", "f.svg", "f.pdf"}
