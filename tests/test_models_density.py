"""Square-grid density model (SPEC §5) and critical distances/areas (SPEC §3)."""

import itertools
import math

import numpy as np
import pytest

from cellmap.models.critical import critical_area, critical_distance_um
from cellmap.models.density import arbitrary_cell, cells_per_side, density_table, diagonal_pairs, grid_density
from cellmap.models.errors import CoverageError, ModelError
from cellmap.models.pair_map import PairMap
from cellmap.models.rules import influence


def full_map(d_max=60.0) -> PairMap:
    d = np.array([10.0, 15.0, 22.0, 35.0, 48.0, d_max])
    a = np.array([0.0, 45.0, 90.0, 135.0, 180.0])
    depth = np.array([0.12, 0.15, 0.22, 0.35, 0.42])
    fade = np.array([1.0, 0.7, 0.45, 0.2, 0.06, 0.0])
    return PairMap(d_um=d, alpha_deg=a, psi={"psi_mis": 1 - fade[:, None] * depth[None, :]}, psi_reaches_one=True,
                   produced_by="test values")


def _count_pairs(k):
    pts = list(itertools.product(range(k), range(k)))
    lateral = diagonal = 0
    for p, q in itertools.combinations(pts, 2):
        d2 = (p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2
        lateral += d2 == 1
        diagonal += d2 == 2
    return lateral, diagonal


@pytest.mark.parametrize("k", [2, 3, 4, 7])
def test_counts_against_an_enumerated_grid(k):
    g = grid_density(k * k, diag_count="exact")
    lateral, diagonal = _count_pairs(k)
    assert g.n_grid == lateral == 2 * (k * k - k)
    assert g.n_diag == diagonal == 2 * (k - 1) ** 2


def test_paper_count_is_the_source_formula():
    for k in range(2, 12):
        assert diagonal_pairs(k, "paper") == 2 * (k - 1) + sum(range(1, k - 1))
    assert diagonal_pairs(10, "paper") == 54 and diagonal_pairs(10, "exact") == 162


def test_spacings_and_mean_distance():
    g = grid_density(2500)
    assert g.d_grid_um == 20.0
    assert g.d_diag_um == pytest.approx(20.0 * math.sqrt(2), rel=1e-15)
    assert g.d_mean_um == pytest.approx((g.n_grid * 20.0 + g.n_diag * g.d_diag_um) / (g.n_grid + g.n_diag))
    assert g.d_grid_um < g.d_mean_um < g.d_diag_um
    paper, exact = grid_density(400, diag_count="paper"), grid_density(400, diag_count="exact")
    assert exact.d_mean_um > paper.d_mean_um  # more diagonal pairs pull the mean towards d_diag
    assert [r.n_per_mm2 for r in density_table([100, 400])] == [100.0, 400.0]


def test_non_square_or_single_cell_densities_are_errors():
    with pytest.raises(ModelError, match="not a square number.*961, 1024"):
        cells_per_side(1000)
    with pytest.raises(ModelError, match="single cell"):
        cells_per_side(1)
    with pytest.raises(ModelError, match="diagonal count"):
        grid_density(100, diag_count="approx")


def test_arbitrary_cell_equals_the_critical_rule_on_a_big_grid():
    m = full_map()
    for n_per_mm2, flow in ((2500, 0.0), (1600, 30.0), (400, 0.0)):
        cell = arbitrary_cell(n_per_mm2, m, threshold=0.95, flow_angle_deg=flow)
        k, spacing = 15, 1000 / math.sqrt(n_per_mm2)
        g = np.stack(np.meshgrid(np.arange(k), np.arange(k), indexing="ij"), -1).reshape(-1, 2)
        centre = int(np.flatnonzero((g == k // 2).all(axis=1))[0])
        res = influence(g * spacing, m, flow_angle_deg=flow, threshold=0.95, neighbours_for=("critical",))
        assert cell.psi == pytest.approx(res.psi["critical"][centre], rel=1e-12)
        offsets = {tuple(o) for o in (g[res.neighbours["critical"].of(centre)] - k // 2).tolist()}
        assert offsets == {tuple(o) for o in cell.counted_offsets.tolist()}
        assert np.all(cell.psi_pair[cell.counted] < 0.95) and np.all(cell.psi_pair[~cell.counted] >= 0.95)


def test_arbitrary_cell_with_a_two_d_map_is_a_coverage_error():
    m = PairMap.from_ante_post([10, 60], [0.9, 1.0], [0.6, 1.0], psi_reaches_one=True, produced_by="t")
    with pytest.raises(CoverageError, match="arbitrary cell at 2500"):
        arbitrary_cell(2500, m)


def test_critical_distance_is_the_threshold_crossing():
    m = full_map()
    alpha = np.linspace(0, 360, 73)
    d_crit = critical_distance_um(m, alpha, threshold=0.95)
    assert np.allclose(m(d_crit, alpha), 0.95, atol=1e-12)
    assert np.allclose(d_crit, critical_distance_um(m, 360 - alpha, threshold=0.95), atol=1e-12)
    assert d_crit[0] < d_crit[36]  # shielding reaches further upstream (180°) than downstream
    # nothing below the threshold: d_crit is the smallest distance; a lower threshold shrinks the area
    assert critical_distance_um(m, [0.0], threshold=0.5)[0] == m.d_min_um
    assert critical_area(m, threshold=0.9).area_um2 < critical_area(m, threshold=0.95).area_um2


def test_critical_area_of_an_isotropic_map_is_a_disc():
    d = np.array([10.0, 30.0, 50.0])
    psi = np.repeat(np.array([[0.8], [0.9], [1.0]]), 3, axis=1)
    m = PairMap(d_um=d, alpha_deg=[0, 90, 180], psi={"psi_mis": psi}, psi_reaches_one=True, produced_by="t")
    area = critical_area(m, threshold=0.95)
    assert np.allclose(area.d_crit_um, 40.0, atol=1e-9)
    assert area.area_um2 == pytest.approx(math.pi * 40.0**2, rel=1e-12)


def test_critical_area_beyond_the_map_is_an_error():
    m = PairMap.from_ante_post([10, 60], [0.9, 0.93], [0.6, 0.9], psi_reaches_one=False, produced_by="t")
    with pytest.raises(CoverageError, match="extends beyond the map"):
        critical_area(m)
    two_d = critical_area(PairMap.from_ante_post([10, 60], [0.9, 1.0], [0.6, 1.0], psi_reaches_one=True,
                                                 produced_by="t"))
    assert two_d.area_um2 is None and two_d.alpha_deg.tolist() == [0.0, 180.0]
