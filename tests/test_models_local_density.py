"""Per-cell local density (Voronoi regions clipped by the field) and the grid model at any spacing."""

import numpy as np
import pytest

from cellmap.models.density import arbitrary_cell, grid_cell_at_spacing, local_density
from cellmap.models.errors import CoverageError, ModelError
from cellmap.models.pair_map import synthetic_pair_map


def _grid(k, spacing, angle_deg=0.0, origin=(0.0, 0.0)):
    g = np.stack(np.meshgrid(np.arange(k) * spacing, np.arange(k) * spacing), -1).reshape(-1, 2)
    c = np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))
    rot = np.array([[c[0], -c[1]], [c[1], c[0]]])
    return g @ rot.T + np.asarray(origin)


def test_a_perfect_grid_gives_its_density_inside_and_flags_the_border():
    pts = _grid(12, 20.0, origin=(10.0, 10.0))  # 20 µm spacing: 2500 cells/mm²; field = the cells' own squares
    est = local_density(pts, (0.0, 0.0, 240.0, 240.0))
    np.testing.assert_allclose(est.density_per_mm2, 2500.0, rtol=1e-9)  # the field edges are the squares' own
    on_edge = (pts.min(axis=1) < 11) | (pts.max(axis=1) > 229)
    assert est.at_border.tolist() == on_edge.tolist()


def test_a_rotated_grid_keeps_its_density_away_from_the_border():
    pts = _grid(30, 15.0, angle_deg=30.0, origin=(300.0, 0.0))
    lo, hi = pts.min(axis=0) - 7.5, pts.max(axis=0) + 7.5
    est = local_density(pts, (*lo, *hi))
    inside = ~est.at_border
    assert inside.sum() > 500
    np.testing.assert_allclose(est.density_per_mm2[inside], 1e6 / 15.0**2, rtol=1e-9)


def test_the_regions_tile_the_field():
    rng = np.random.default_rng(3)
    pts = rng.uniform([0, 0], [400, 300], (500, 2))
    est = local_density(pts, (0, 0, 400, 300))
    assert est.area_um2.sum() == pytest.approx(400 * 300, rel=1e-9)
    assert np.all(est.area_um2 > 0) and est.at_border.any() and not est.at_border.all()


def test_one_cell_owns_the_whole_field():
    est = local_density([[5.0, 5.0]], (0, 0, 10, 20))
    assert est.density_per_mm2.tolist() == [1e6 / 200] and est.at_border.tolist() == [True]


@pytest.mark.parametrize("pts, bounds, match", [
    ([[0.0, 0.0], [0.0, 0.0]], (-1, -1, 1, 1), "position"),
    ([[5.0, 50.0]], (0, 0, 10, 10), "inside the field"),
    ([[np.nan, 1.0]], (0, 0, 10, 10), "finite"),
    ([[1.0, 1.0]], (0, 0, 0, 10), "max > min"),
])
def test_bad_layouts_are_clear_errors(pts, bounds, match):
    with pytest.raises(ModelError, match=match):
        local_density(pts, bounds)


def test_the_grid_model_at_a_square_density_equals_the_arbitrary_cell():
    m = synthetic_pair_map()
    a, b = arbitrary_cell(2500, m), grid_cell_at_spacing(20.0, m)
    assert a.psi == b.psi and a.n_per_mm2 == b.n_per_mm2


def test_the_grid_model_is_continuous_in_spacing_and_shields_more_when_denser():
    m = synthetic_pair_map()
    spacings = np.linspace(12.0, 40.0, 57)
    psi = np.array([grid_cell_at_spacing(s, m).psi for s in spacings])
    assert np.all(np.diff(psi) >= -1e-12)  # sparser: never more shielded
    with pytest.raises(ModelError, match="positive"):
        grid_cell_at_spacing(0.0, m)


def test_the_vectorised_grid_model_equals_the_one_cell_version():
    from cellmap.models.density import grid_psi_at_spacings

    m = synthetic_pair_map(d_min_um=10.0, d_max_um=60.0)
    spacings = np.concatenate([np.linspace(10.0, 70.0, 121), [61.0, 90.0]])
    one = [grid_cell_at_spacing(s, m, flow_angle_deg=20.0).psi for s in spacings]
    np.testing.assert_allclose(grid_psi_at_spacings(spacings, m, flow_angle_deg=20.0), one, rtol=1e-12)
    with pytest.raises(CoverageError):  # closer than the map reaches: an error in both, never a number
        grid_psi_at_spacings([5.5], m)


def test_the_nearest_neighbour_density_of_a_grid_is_its_density_and_flags_the_edge():
    from cellmap.models.density import nearest_neighbour_density

    pts = _grid(20, 15.0, origin=(7.5, 7.5))
    est = nearest_neighbour_density(pts, (0.0, 0.0, 300.0, 300.0))
    inside = ~est.at_border
    assert inside.sum() == 18 * 18
    np.testing.assert_allclose(est.density_per_mm2[inside], 1e6 / 15.0**2, rtol=1e-9)
    assert est.density_per_mm2[est.at_border].min() < 1e6 / 15.0**2  # edge cells miss neighbours
    with pytest.raises(ModelError, match="share one position"):
        nearest_neighbour_density([[0, 0], [0, 0], [5, 5], [9, 9], [1, 8], [7, 2]], (-1, -1, 10, 10))
