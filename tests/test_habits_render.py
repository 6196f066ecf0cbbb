"""The 3D render (fsi/render.py) has an orientation triad, a scale bar and colour bars that start where the data
do: drawn with real pyvista on grids shaped as the solver's (no solve needed)."""

import numpy as np
import pytest

pyvista = pytest.importorskip("pyvista")  # the solver extra


def _grids():
    cell = pyvista.Sphere(radius=10, center=(0, 0, 0)).clip("-z").cast_to_unstructured_grid()
    cell.point_data["sigma_zz_pa"] = -cell.points[:, 0] * 0.3
    box = pyvista.ImageData(dimensions=(21, 21, 9), spacing=(10, 10, 9.375), origin=(-100, -100, 0))
    fluid = box.cast_to_unstructured_grid()
    # no slip: the speed is 0 at the walls up to rounding, as a solve leaves it
    fluid.point_data["speed_m_s"] = fluid.points[:, 2] / 75 * 0.2 + 4.46e-21
    return cell, fluid


@pytest.mark.parametrize("dim", [2, 3])
def test_render_has_triad_scale_bar_and_sane_colour_bars(dim):
    from cellmap.fsi.render import render_scene, scene_plotter

    cell, fluid = _grids()
    plotter = scene_plotter(cell, fluid, dim=dim, window_size=(700, 350))
    try:
        assert plotter.renderer.axes_widget is not None and plotter.renderer.axes_widget.GetEnabled()
        assert "scale_bar" in plotter.actors and "scale_bar_label-labels" in plotter.actors
        speed = plotter.scalar_bars["speed (m/s)"]
        low, high = speed.GetLookupTable().GetRange()
        assert low == 0.0 and high == pytest.approx(0.2)
        assert speed.GetLabelFormat() == "%.3g"
        stress_low, stress_high = plotter.scalar_bars["sigma_zz (Pa)"].GetLookupTable().GetRange()
        assert stress_low == -stress_high > 0 or stress_low < 0 < stress_high
    finally:
        plotter.close()
    image = render_scene(cell, fluid, dim=dim, window_size=(700, 350))
    assert image.shape == (350, 700, 3) and image.std() > 10
