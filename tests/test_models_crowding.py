"""Crowded footprints (literal layouts) and the pair rules on cells of their own sizes."""

import numpy as np
import pytest

from cellmap.models.crowding import contact_ratio_of, crowded_footprints
from cellmap.models.errors import LayoutError, ModelError
from cellmap.models.pair_map import PairMap, synthetic_pair_map
from cellmap.models.rules import influence


def _map(r_um=10.0):
    d = np.array([21.0, 30.0, 45.0, 70.0])
    return PairMap.from_ante_post(d, [0.90, 0.95, 0.99, 1.0], [0.70, 0.85, 0.97, 1.0], psi_reaches_one=True,
                                  produced_by="test", footprint_radius_um=r_um)


def test_a_row_of_crowded_cells_is_clipped_to_the_contact_ratio():
    pts = [[0, 0], [14, 0], [28, 0], [80, 0]]
    f = crowded_footprints(pts, 10.0, contact_ratio=2.1)
    np.testing.assert_allclose(f.radius_um, [14 / 2.1, 14 / 2.1, 14 / 2.1, 10.0])
    assert f.clipped.tolist() == [True, True, True, False] and not f.overlapping.any()
    assert f.nearest_um.tolist() == [14, 14, 14, 52]


def test_per_cell_presets_are_kept_where_the_neighbours_leave_room():
    f = crowded_footprints([[0, 0], [40, 0]], [5.0, 25.0], contact_ratio=2.1)
    np.testing.assert_allclose(f.radius_um, [5.0, 40 / 2.1])
    assert f.clipped.tolist() == [False, True]


def test_nuclei_two_micrometres_apart_are_an_overlap_not_a_number():
    f = crowded_footprints([[0, 0], [2, 0], [50, 0]], 10.0, contact_ratio=2.1)
    assert f.overlapping.tolist() == [True, True, False]
    assert np.isnan(f.radius_um[:2]).all() and f.radius_um[2] == 10.0
    assert not f.clipped[:2].any()


def test_a_lone_cell_keeps_its_preset():
    f = crowded_footprints([[3, 4]], 8.0, contact_ratio=2.1)
    assert f.radius_um.tolist() == [8.0] and f.nearest_um.tolist() == [np.inf]


@pytest.mark.parametrize("kwargs, match", [({"contact_ratio": 2.0}, "contact_ratio"),
                                           ({"contact_ratio": 2.1, "min_radius_um": 0}, "min_radius_um")])
def test_bad_parameters_are_clear_errors(kwargs, match):
    with pytest.raises(ModelError, match=match):
        crowded_footprints([[0, 0], [30, 0]], 10.0, **kwargs)


def test_contact_ratio_of_the_embedded_maps():
    assert contact_ratio_of(21.0, 10.0) == pytest.approx(2.1)
    with pytest.raises(ModelError, match="overlapping"):
        contact_ratio_of(19.0, 10.0)


def test_cells_of_the_maps_own_size_give_the_same_psi_as_without_radii():
    pts = np.array([[0, 0], [25, 0], [50, 5], [60, 40]], float)
    m = synthetic_pair_map(d_min_um=21.0, d_max_um=80.0)  # full circle, footprint 10 µm
    plain = influence(pts, m, rules=("product", "nearest", "critical"))
    sized = influence(pts, m, rules=("product", "nearest", "critical"), radii_um=np.full(4, 10.0))
    for rule in plain.psi:
        np.testing.assert_array_equal(plain.psi[rule], sized.psi[rule])


def test_a_layout_scaled_with_its_cells_keeps_every_psi():
    pts = np.array([[0, 0], [25, 0], [50, 5], [60, 40], [20, 30]], float)
    m = synthetic_pair_map(d_min_um=21.0, d_max_um=80.0)
    ref = influence(pts, m, rules=("product", "nearest", "critical"))
    for s in (0.5, 0.7, 2.0):
        got = influence(pts * s, m, rules=("product", "nearest", "critical"), radii_um=np.full(5, 10.0 * s))
        for rule in ref.psi:
            np.testing.assert_allclose(got.psi[rule], ref.psi[rule], rtol=1e-12)
        assert got.n_relevant.tolist() == ref.n_relevant.tolist()


def test_crowded_cells_are_answered_where_the_plain_map_refuses():
    pts = np.array([[0, 0], [15, 0], [30, 0]], float)
    with pytest.raises(LayoutError, match="below the pair map's smallest"):
        influence(pts, _map(), rules=("nearest",))
    f = crowded_footprints(pts, 10.0, contact_ratio=2.1)
    r = influence(pts, _map(), rules=("nearest",), radii_um=f.radius_um)
    # each pair sits at the map's closest distance in units of radius: psi_ante(21), psi_post(21) psi_ante(21), ...
    np.testing.assert_allclose(r.psi["nearest"], [0.90, 0.70 * 0.90, 0.70])


def test_radii_that_bring_a_pair_too_close_are_refused():
    with pytest.raises(LayoutError, match="in units of radius"):
        influence([[0, 0], [30, 0]], _map(), rules=("nearest",), radii_um=[20.0, 20.0])
    with pytest.raises(ModelError, match="one radius per cell"):
        influence([[0, 0], [30, 0]], _map(), radii_um=[10.0])
    with pytest.raises(ModelError, match="footprint_radius_um"):
        influence([[0, 0], [30, 0]], _map(None), radii_um=[10.0, 10.0])
