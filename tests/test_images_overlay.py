"""Overlays: colours where the cells are, scale bar length, flow arrow direction, labels, file output."""

import math

import matplotlib
import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection, PatchCollection
from matplotlib.patches import Rectangle
from PIL import Image

from cellmap.measure import measure_cells
from cellmap.overlay import column_label, nice_length, plot_overlay, save_figure

PX = 0.5


def _psi_colour(value, values):
    """The colour of ψ ``value`` by the overlay's rule: coolwarm with 1 at its centre over psi_range."""
    from matplotlib.colors import TwoSlopeNorm

    from cellmap.overlay import PSI_CMAP, psi_range

    norm = TwoSlopeNorm(1.0, *psi_range(values))
    return np.array(matplotlib.colormaps[PSI_CMAP](norm(value))[:3])


def _scene():
    """A 60 x 100 px image: cell 1 top-left (value 0), cell 2 bottom-right (value 1)."""
    rng = np.random.default_rng(1)
    image = rng.normal(100, 5, (60, 100)).astype(np.float32)
    labels = np.zeros((60, 100), np.int32)
    labels[5:17, 8:20] = 1
    labels[40:54, 75:90] = 2
    image[labels > 0] += 50
    cells = measure_cells(labels, pixel_size_um=PX)
    cells["psi_critical"] = [0.0, 1.0]
    return image, labels, cells


def _rendered(fig):
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].astype(float) / 255


def _pixel_at(fig, ax, x_um, y_um, rgb):
    """The rendered colour at a data point (display y runs up, buffer rows run down)."""
    x_disp, y_disp = ax.transData.transform((x_um, y_um))
    height = rgb.shape[0]
    return rgb[int(round(height - y_disp)), int(round(x_disp))]


def test_fills_have_the_colour_of_their_value_where_the_cells_are():
    image, labels, cells = _scene()
    fig = plot_overlay(image, labels, cells, column="psi_critical", pixel_size_um=PX, fill_alpha=1.0)
    ax = fig.axes[0]
    rgb = _rendered(fig)
    for _, cell in cells.iterrows():
        expected = _psi_colour(cell["psi_critical"], cells["psi_critical"])
        seen = _pixel_at(fig, ax, cell["x_um"], cell["y_um"], rgb)
        assert np.abs(seen - expected).max() < 0.03, (cell["id"], seen, expected)
    # cell 1 lies in the upper part of the figure, as in the image (no rows-down mirror)
    _, y1 = ax.transData.transform((cells["x_um"][0], cells["y_um"][0]))
    _, y2 = ax.transData.transform((cells["x_um"][1], cells["y_um"][1]))
    assert y1 > y2


def test_outlines_leave_the_inside_grey_and_colour_the_edge():
    image, labels, cells = _scene()
    fig = plot_overlay(image, labels, cells, column="psi_critical", pixel_size_um=PX, style="outline")
    ax = fig.axes[0]
    rgb = _rendered(fig)
    inside = _pixel_at(fig, ax, cells["x_um"][1], cells["y_um"][1], rgb)
    assert np.ptp(inside) < 0.02  # grey
    edge_x = (labels.nonzero()[1][labels[labels > 0] == 2].max()) * PX  # rightmost column of cell 2
    edge = _pixel_at(fig, ax, edge_x, cells["y_um"][1], rgb)
    assert np.abs(edge - _psi_colour(1.0, cells["psi_critical"])).max() < 0.05


def test_scale_bar_has_its_stated_length_on_screen():
    image, labels, cells = _scene()
    fig = plot_overlay(image, labels, cells, column="psi_critical", pixel_size_um=PX)
    ax = fig.axes[0]
    FigureCanvasAgg(fig).draw()
    bars = [p for p in ax.patches if isinstance(p, Rectangle)]
    assert len(bars) == 1
    bar = bars[0]
    width_um = 100 * PX
    assert bar.get_width() == nice_length(width_um / 5) == 10.0
    assert any(t.get_text() == "10 µm" for t in ax.texts)
    (x0, _), (x1, _) = ax.transData.transform([(bar.get_x(), 0), (bar.get_x() + bar.get_width(), 0)])
    axes_width_px = ax.get_window_extent().width
    assert (x1 - x0) / axes_width_px == pytest.approx(10.0 / width_um, rel=0.01)


@pytest.mark.parametrize("flow", [0.0, 30.0, 90.0, 180.0, -45.0])
def test_flow_arrow_points_counterclockwise_from_right_as_displayed(flow):
    image, labels, cells = _scene()
    fig = plot_overlay(image, labels, cells, column="psi_critical", pixel_size_um=PX, flow_angle_deg=flow)
    ax = fig.axes[0]
    FigureCanvasAgg(fig).draw()
    (arrow,) = [t for t in ax.texts if getattr(t, "arrow_patch", None) is not None]
    tail = ax.transData.transform(arrow.xyann)
    head = ax.transData.transform(arrow.xy)
    # display coordinates have y up, as a viewer sees the figure
    shown = math.degrees(math.atan2(head[1] - tail[1], head[0] - tail[0]))
    assert (shown - flow + 180) % 360 - 180 == pytest.approx(0, abs=0.5)


def test_colour_bar_is_labelled_with_the_unit():
    image, labels, cells = _scene()
    fig = plot_overlay(image, labels, cells, column="area_um2", pixel_size_um=PX)
    assert fig.axes[1].get_ylabel() == "area (µm²)"
    lo, hi = fig.axes[1].get_ylim()
    assert (lo, hi) == (pytest.approx(cells["area_um2"].min()), pytest.approx(cells["area_um2"].max()))
    assert column_label("psi_critical") == "ψ critical (1)"
    assert column_label("tau_effective_pa") == "tau effective (Pa)"
    fig = plot_overlay(image, labels, cells, column="psi_critical", pixel_size_um=PX, colorbar_label="ψ_Mis")
    assert fig.axes[1].get_ylabel() == "ψ_Mis"


def test_critical_areas_and_links_are_drawn_where_the_cells_are():
    image, labels, cells = _scene()
    angles = np.arange(0, 360, 30.0)
    radii = np.where(angles == 0, 8.0, 3.0)
    fig = plot_overlay(image, labels, cells, column="psi_critical", pixel_size_um=PX, flow_angle_deg=90,
                       critical_radii_um=radii, critical_angles_deg=angles, links=[(1, 2)])
    ax = fig.axes[0]
    (polygons,) = [c for c in ax.collections if isinstance(c, PatchCollection)]
    paths = polygons.get_paths()
    assert len(paths) == 2
    first = paths[0].vertices[0]  # α = 0 with the flow pointing up: 8 µm above cell 1
    assert first == pytest.approx([cells["x_um"][0], cells["y_um"][0] + 8.0])
    (lines,) = [c for c in ax.collections if isinstance(c, LineCollection)]
    segment = lines.get_segments()[0]
    assert segment == pytest.approx(cells[["x_um", "y_um"]].to_numpy())


def test_without_labels_cells_are_ellipses_and_nan_is_grey():
    image, _, cells = _scene()
    cells.loc[1, "psi_critical"] = np.nan
    fig = plot_overlay(image, None, cells, column="psi_critical", pixel_size_um=PX, fill_alpha=1.0)
    ax = fig.axes[0]
    rgb = _rendered(fig)
    grey = _pixel_at(fig, ax, cells["x_um"][1], cells["y_um"][1], rgb)
    assert np.ptp(grey) < 0.03  # no colour: hatched grey over the grey image
    coloured = _pixel_at(fig, ax, cells["x_um"][0], cells["y_um"][0], rgb)
    assert np.ptp(coloured) > 0.1


def test_bad_overlay_arguments():
    image, labels, cells = _scene()
    with pytest.raises(KeyError, match="psi_missing"):
        plot_overlay(image, labels, cells, column="psi_missing", pixel_size_um=PX)
    with pytest.raises(ValueError, match="shape"):
        plot_overlay(image, labels[:, :-1], cells, column="psi_critical", pixel_size_um=PX)
    with pytest.raises(KeyError, match="not in the table"):
        plot_overlay(image, labels, cells, column="psi_critical", pixel_size_um=PX, links=[(1, 99)])
    with pytest.raises(ValueError, match="critical_angles_deg"):
        plot_overlay(image, labels, cells, column="psi_critical", pixel_size_um=PX, critical_radii_um=[1, 2, 3])


def test_save_figure_writes_png_at_300_dpi_svg_and_pdf(tmp_path):
    image, labels, cells = _scene()
    fig = plot_overlay(image, labels, cells, column="psi_critical", pixel_size_um=PX, width_in=4.0)
    written = save_figure(fig, tmp_path / "fig.png")
    assert [p.name for p in written] == ["fig.png", "fig.svg", "fig.pdf"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fig.pdf", "fig.png", "fig.svg"]
    with Image.open(written[0]) as png:
        assert png.info["dpi"] == pytest.approx((300, 300), abs=0.5)
        assert png.size[0] == pytest.approx(4.0 * 300, abs=2)
    assert written[1].read_text().lstrip().startswith("<?xml")
    assert written[2].read_bytes().startswith(b"%PDF")


def test_save_figure_refuses_a_missing_folder(tmp_path):
    image, labels, cells = _scene()
    fig = plot_overlay(image, labels, cells, column="psi_critical", pixel_size_um=PX)
    with pytest.raises(FileNotFoundError):
        save_figure(fig, tmp_path / "absent" / "fig.png")


def test_nice_length():
    assert [nice_length(v) for v in (0.3, 1, 7, 19.9, 20, 460)] == [0.2, 1, 5, 10, 20, 200]


def test_large_images_are_shown_resampled_with_cells_in_place():
    labels = np.zeros((3000, 5000), np.int32)
    labels[1200:1400, 1500:1700] = 1  # away from the flow arrow in the top-left corner
    labels[2500:2800, 4400:4700] = 2
    image = np.where(labels > 0, 200, 100).astype(np.uint16)
    cells = measure_cells(labels, pixel_size_um=PX)
    cells["psi_critical"] = [0.0, 1.0]
    fig = plot_overlay(image, labels, cells, column="psi_critical", pixel_size_um=PX, fill_alpha=1.0,
                       max_display_px=1000)
    ax = fig.axes[0]
    assert all(max(im.get_array().shape[:2]) <= 1000 for im in ax.get_images())
    rgb = _rendered(fig)
    for _, cell in cells.iterrows():
        expected = _psi_colour(cell["psi_critical"], cells["psi_critical"])
        assert np.abs(_pixel_at(fig, ax, cell["x_um"], cell["y_um"], rgb) - expected).max() < 0.03


def test_uncertain_cells_are_marked_and_explained_in_a_legend():
    image, labels, cells = _scene()
    cells["uncertain"] = [True, False]
    fig = plot_overlay(image, labels, cells, column="psi_critical", pixel_size_um=PX, links=[(1, 2)])
    ax = fig.axes[0]
    (marks,) = ax.collections[-1:]
    assert marks.get_offsets().tolist() == [[cells["x_um"][0], cells["y_um"][0]]]
    texts = [t.get_text() for t in ax.get_legend().get_texts()]
    assert texts == ["neighbour link", "uncertain (critical area past the border)"]
    plain = plot_overlay(image, labels, cells, column="psi_critical", pixel_size_um=PX, mark_uncertain=False)
    assert plain.axes[0].get_legend() is None


def _segmented_real_or_synthetic():
    """Image and labels of a real BBBC039 image when the shared data are there (touching nuclei, cells at the
    border), else a random layout of touching blocks."""
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "shared" / "data" / "bbbc039" / "images" / "K12_s7.tif"
    if path.exists():
        from cellmap.cells import find_cells
        from cellmap.imageio import read_image

        image = read_image(path)
        return image.data, find_cells(image, method="auto").labels
    rng = np.random.default_rng(3)
    labels = np.kron(rng.integers(0, 6, (30, 40)), np.ones((4, 4), int)).astype(np.int32)
    return rng.normal(100, 5, labels.shape).astype(np.float32) + 40 * (labels > 0), labels


def test_label_edges_are_scikit_images_boundaries():
    from skimage.segmentation import find_boundaries

    from cellmap.overlay import label_edges
    rng = np.random.default_rng(0)
    real = _segmented_real_or_synthetic()[1]
    cases = [real, real.astype(np.uint16), rng.integers(0, 4, (40, 50)), np.zeros((5, 5), np.int32),
             np.ones((1, 7), np.int32), np.eye(6, dtype=np.int32) * 3]
    for labels in cases:
        edges = label_edges(labels)
        np.testing.assert_array_equal(edges, find_boundaries(labels, mode="thick"))
        np.testing.assert_array_equal(edges & (labels != 0), find_boundaries(labels, mode="inner"))
        np.testing.assert_array_equal(edges & (labels == 0), find_boundaries(labels, mode="outer") & (labels == 0))


@pytest.mark.parametrize("dpi", [100, 300])
def test_overlay_image_drawn_from_8_bit_pixels_is_matplotlibs_picture(dpi):
    """The PNG canvas of the overlay's RGB image (NearestRGBImage) has exactly the pixels of imshow's."""
    import matplotlib.image as mimage

    from cellmap.overlay_image import NearestRGBImage
    image, labels = _segmented_real_or_synthetic()
    cells = measure_cells(labels, pixel_size_um=PX)
    cells["psi"] = np.linspace(0.6, 1.05, len(cells))
    cells.loc[cells.index[::7], "psi"] = np.nan
    pictures = []
    for artist in (NearestRGBImage, mimage.AxesImage):
        fig = plot_overlay(image, labels, cells, column="psi", pixel_size_um=PX, title="t")
        shown = fig.axes[0].images[0]
        assert type(shown) is NearestRGBImage
        shown.__class__ = artist  # the same artist drawn by matplotlib's own code
        canvas = FigureCanvasAgg(fig)
        fig.dpi = dpi
        canvas.draw()
        pictures.append(np.asarray(canvas.buffer_rgba()).copy())
    assert pictures[0].shape == pictures[1].shape
    np.testing.assert_array_equal(pictures[0], pictures[1])
