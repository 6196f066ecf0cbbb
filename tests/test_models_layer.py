"""Every cell answered (cellmap.models.layer): which model answers each cell, and why a cell has none."""

import numpy as np
import pytest

from cellmap.models.errors import ModelError
from cellmap.models.layer import density_psi, layer_psi
from cellmap.models.pair_map import synthetic_pair_map

M = synthetic_pair_map(d_min_um=21.0, d_max_um=80.0)  # full circle, 10 µm footprints, contact ratio 2.1
FIELD = (0.0, 0.0, 400.0, 200.0)


def test_sparse_cells_of_the_maps_size_are_answered_by_the_pair_rules_as_before():
    from cellmap.models.rules import influence

    pts = np.array([[50, 100], [80, 100], [110, 130], [300, 60]], float)
    r = layer_psi(pts, 10.0, M, bounds_um=FIELD)
    assert r.psi_model.tolist() == ["pair-rules"] * 4
    np.testing.assert_array_equal(r.psi, influence(pts, M, rules=("critical",)).psi["critical"])
    assert not r.clipped.any() and r.counts() == {"pair-rules": 4}


def test_a_crowded_pair_is_modelled_and_its_neighbours_say_so():
    pts = np.array([[50, 100], [64, 100], [95, 100], [300, 60]], float)
    r = layer_psi(pts, 10.0, M, bounds_um=FIELD)
    assert r.clipped.tolist() == [True, True, False, False]
    np.testing.assert_allclose(r.footprint_radius_um[:2], 14 / 2.1)
    assert r.psi_model[0] == "crowded" and r.psi_model[1] == "crowded"
    assert r.psi_model[3] == "pair-rules"  # far from everything
    assert np.isfinite(r.psi).all()
    # the crowded pair sits at the map's closest distance in units of radius (21 µm at 10 µm); cell 2, 45 µm
    # downstream at a mean radius of 8.3 µm, reads as 54 µm: outside the critical area of this map
    assert r.psi[0] == pytest.approx(float(M(21.0, 0.0)), rel=1e-12)


def test_bigger_cells_are_read_in_units_of_radius():
    pts = np.array([[50, 100], [100, 100], [300, 100]], float)
    r = layer_psi(pts, 25.0, M, bounds_um=FIELD)
    assert r.psi_model.tolist() == ["crowded", "crowded", "scaled"]  # 50 µm apart: 50/2.1 < 25
    np.testing.assert_allclose(r.reynolds_ratio[2], 6.25)


def test_overlapping_nuclei_get_a_reason_and_no_number():
    pts = np.array([[50, 100], [52, 100], [150, 100]], float)
    r = layer_psi(pts, 10.0, M, bounds_um=FIELD)
    assert r.psi_model[:2].tolist() == ["none: overlaps a cell 2 µm away"] * 2
    assert np.isnan(r.psi[:2]).all() and np.isfinite(r.psi[2])
    assert any("overlap" in n for n in r.notes)


def test_the_density_rule_answers_every_cell_from_its_local_density():
    g = np.stack(np.meshgrid(np.arange(10) * 20.0 + 10, np.arange(10) * 20.0 + 10), -1).reshape(-1, 2)
    r = layer_psi(g, 10.0, M, bounds_um=(0, 0, 200, 200), rule="density")
    inside = ~r.density_at_border
    assert r.density_at_border.sum() == 36  # the outer ring: 10 µm from the edge, its 4th neighbour at 20 µm
    np.testing.assert_allclose(r.density_per_mm2[inside], 2500.0, rtol=1e-9)
    assert set(r.psi_model) == {"density"} and np.isfinite(r.psi).all()
    np.testing.assert_allclose(r.psi[inside], density_psi([2500.0], M, preset_radius_um=10.0)[0])


def test_the_density_model_is_monotone_and_refuses_impossible_densities():
    n = np.geomspace(50, 60000, 200)
    psi = density_psi(n, M, preset_radius_um=10.0)
    finite = np.isfinite(psi)
    assert np.all(np.diff(psi[finite]) <= 1e-12)  # denser: never less shielded
    assert not finite[-1]  # 60 000 cells/mm²: footprints below the smallest a cell can have
    with pytest.raises(ModelError, match="positive"):
        density_psi([0.0], M, preset_radius_um=10.0)


def test_an_unknown_rule_is_a_clear_error():
    with pytest.raises(ModelError, match="unknown rule"):
        layer_psi([[1, 1]], 10.0, M, bounds_um=FIELD, rule="magic")
