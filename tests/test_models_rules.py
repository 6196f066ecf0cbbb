"""Product and neighbourhood rules: identities on pair values of my own making."""

import itertools

import numpy as np
import pytest
from scipy.spatial import Delaunay

from cellmap.models.errors import LayoutError, ModelError
from cellmap.models.pair_map import PairMap
from cellmap.models.rules import _gabriel_knn, first_shell_edges, influence

ROW_D = np.array([12.0, 18.0, 25.0, 40.0, 60.0, 90.0])
ANTE = np.array([0.88, 0.92, 0.95, 0.985, 0.997, 1.0])
POST = np.array([0.50, 0.62, 0.76, 0.90, 0.97, 1.0])


def row_map(reach=True) -> PairMap:
    ante, post = ANTE.copy(), POST.copy()
    if not reach:
        ante[-1], post[-1] = 0.995, 0.99
    return PairMap.from_ante_post(ROW_D, ante, post, psi_reaches_one=reach, produced_by="test values")


def full_map() -> PairMap:
    a = np.array([0.0, 30.0, 60.0, 90.0, 120.0, 150.0, 180.0])
    weight = (1 - np.cos(np.radians(a))) / 2  # 0 downstream .. 1 upstream
    psi = (1 - weight)[None, :] * ANTE[:, None] + weight[None, :] * POST[:, None]
    return PairMap(d_um=ROW_D, alpha_deg=a, psi={"psi_mis": psi}, psi_reaches_one=True, produced_by="test values")


def random_scene(n=80, seed=0, spacing=22.0):
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    g = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:n] * spacing
    return g + rng.uniform(-0.2, 0.2, g.shape) * spacing  # no pair closer than 13.2 µm


def brute_force_factors(pts, pair_map, flow_deg):
    """psi_pair of every ordered pair (observed j, neighbour k), directly from the map."""
    n = len(pts)
    f = np.ones((n, n))
    for j, k in itertools.permutations(range(n), 2):
        dx, dy = pts[k] - pts[j]
        d = np.hypot(dx, dy)
        f[j, k] = pair_map(d, np.degrees(np.arctan2(dy, dx)) - flow_deg) if d <= pair_map.d_max_um else 1.0
    return f


@pytest.mark.parametrize("n", [2, 3, 4, 7])
def test_nearest_equals_the_row_formula_exactly(n):
    rng = np.random.default_rng(n)
    gaps = rng.uniform(12.0, 95.0, n - 1)
    x = np.concatenate([[0.0], np.cumsum(gaps)])
    m = row_map()
    res = influence(np.column_stack([x, np.zeros(n)]), m, rules=("nearest",))
    ante = lambda d: float(m(d, 0.0))  # noqa: E731
    post = lambda d: float(m(d, 180.0))  # noqa: E731
    expected = [ante(gaps[0])] + [post(gaps[j - 1]) * ante(gaps[j]) for j in range(1, n - 1)] + [post(gaps[-1])]
    assert res.psi["nearest"].tolist() == expected


def test_nearest_row_formula_on_a_rotated_row_and_shuffled_order():
    m = row_map()
    x = np.array([0.0, 15.0, 33.0, 50.0, 71.0])
    theta = 37.0
    c, s = np.cos(np.radians(theta)), np.sin(np.radians(theta))
    pts = np.column_stack([x * c, x * s]) + [5.0, -3.0]
    order = np.array([3, 0, 4, 1, 2])
    res = influence(pts[order], m, flow_angle_deg=theta, rules=("nearest",))
    gaps = np.diff(x)
    expected = np.array([m(gaps[0], 0)] + [m(gaps[j - 1], 180) * m(gaps[j], 0) for j in range(1, 4)]
                        + [m(gaps[-1], 180)])
    assert np.allclose(res.psi["nearest"], expected[order], rtol=1e-13, atol=0)


def test_product_rule_on_a_row_is_the_spec_formula():
    m = row_map()
    x = np.array([0.0, 14.0, 30.0, 52.0, 80.0, 130.0])
    res = influence(np.column_stack([x, np.zeros_like(x)]), m, rules=("product",))
    for j in range(x.size):
        expected = np.prod([m(x[j] - x[i], 180) for i in range(j) if x[j] - x[i] <= 90]
                           + [m(x[i] - x[j], 0) for i in range(j + 1, x.size) if x[i] - x[j] <= 90])
        assert res.psi["product"][j] == pytest.approx(expected, rel=1e-13)


def test_product_and_critical_against_brute_force_and_product_below_each_factor():
    m = full_map()
    pts = random_scene(60, seed=4)
    res = influence(pts, m, flow_angle_deg=20.0, threshold=0.95, neighbours_for=("critical", "product"))
    f = brute_force_factors(pts, m, 20.0)
    assert np.all(f <= 1.0)
    assert np.allclose(res.psi["product"], f.prod(axis=1), rtol=1e-12)
    assert np.all(res.psi["product"] <= f.min(axis=1) * (1 + 1e-14))
    inside = f < 0.95
    assert np.array_equal(res.n_relevant, inside.sum(axis=1))
    assert np.allclose(res.psi["critical"], np.where(inside, f, 1.0).prod(axis=1), rtol=1e-12)
    for j in range(len(pts)):
        assert res.neighbours["critical"].of(j).tolist() == np.flatnonzero(inside[j]).tolist()
        assert res.neighbours["product"].of(j).tolist() == np.flatnonzero(f[j] != 1.0).tolist()
    assert np.array_equal(res.influenced, inside.any(axis=1))
    # the critical rule uses a subset of the product's factors, each <= 1
    assert np.all(res.psi["critical"] >= res.psi["product"] * (1 - 1e-14))


@pytest.mark.parametrize("theta", [0.0, 23.0, 90.0, 181.5, -77.0])
def test_rotating_scene_and_flow_together_changes_nothing(theta):
    m = full_map()
    pts = random_scene(70, seed=2)
    base = influence(pts, m, flow_angle_deg=10.0, neighbours_for=("nearest", "critical"))
    c, s = np.cos(np.radians(theta)), np.sin(np.radians(theta))
    rotated = pts @ np.array([[c, s], [-s, c]]) + [1234.5, -77.0]
    res = influence(rotated, m, flow_angle_deg=10.0 + theta, neighbours_for=("nearest", "critical"))
    for rule in ("product", "nearest", "critical"):
        assert np.allclose(res.psi[rule], base.psi[rule], rtol=1e-12, atol=0), rule
    for rule in ("nearest", "critical"):
        assert np.array_equal(res.neighbours[rule].rows, base.neighbours[rule].rows)
    assert np.array_equal(res.influenced, base.influenced)


def test_mirroring_the_scene_across_the_flow_axis_changes_nothing():
    m = full_map()
    pts = random_scene(50, seed=7)
    base = influence(pts, m)
    res = influence(pts * [1.0, -1.0], m)
    for rule in ("product", "nearest", "critical"):
        assert np.allclose(res.psi[rule], base.psi[rule], rtol=1e-12, atol=0)


def test_flow_reversal_swaps_ante_and_post():
    m = row_map()
    pts = np.array([[0.0, 0.0], [20.0, 0.0]])
    fwd = influence(pts, m, flow_angle_deg=0.0).psi["nearest"]
    rev = influence(pts, m, flow_angle_deg=180.0).psi["nearest"]
    assert fwd.tolist() == [m(20.0, 0.0), m(20.0, 180.0)]
    assert rev.tolist() == fwd[::-1].tolist()


def test_single_cell_is_isolated_with_psi_one():
    res = influence([[3.0, 4.0]], full_map())
    assert [res.psi[r][0] for r in ("product", "nearest", "critical")] == [1.0, 1.0, 1.0]
    assert res.state.tolist() == ["isolated"]


def test_two_cells_every_rule_is_the_pair_factor():
    m = full_map()
    pts = np.array([[0.0, 0.0], [14.0, 9.0]])
    res = influence(pts, m, flow_angle_deg=5.0)
    d = np.hypot(14, 9)
    a = np.degrees(np.arctan2(9, 14)) - 5.0
    expected = [m(d, a), m(d, a + 180)]
    for rule in ("product", "nearest", "critical"):
        assert np.allclose(res.psi[rule], expected, rtol=1e-14)


def test_duplicates_are_merged_and_reported():
    m = full_map()
    pts = random_scene(30, seed=1)
    with_dups = np.vstack([pts, pts[[4, 4, 17]]])
    res = influence(with_dups, m, neighbours_for=("nearest",))
    base = influence(pts, m, neighbours_for=("nearest",))
    for rule in ("product", "nearest", "critical"):
        assert np.array_equal(res.psi[rule][:30], base.psi[rule])
        assert res.psi[rule][30] == res.psi[rule][4] and res.psi[rule][32] == res.psi[rule][17]
    assert any("merged" in note for note in res.notes)
    assert res.neighbours["nearest"].of(31).tolist() == base.neighbours["nearest"].of(4).tolist()


def test_collinear_row_not_along_the_flow_and_duplicate_in_a_row():
    m = full_map()
    t = np.array([0.0, 20.0, 45.0, 45.0, 65.0])
    pts = np.column_stack([t, t]) / np.sqrt(2)
    res = influence(pts, m, neighbours_for=("nearest",))
    assert res.neighbours["nearest"].of(1).tolist() == [0, 2]
    assert res.neighbours["nearest"].of(4).tolist() == [2]
    assert res.psi["nearest"][2] == res.psi["nearest"][3]


def test_cells_closer_than_the_map_are_an_error_naming_them():
    with pytest.raises(LayoutError, match="rows 0 and 1 are 5 µm apart, below the pair map's smallest"):
        influence([[0.0, 0.0], [5.0, 0.0], [40.0, 0.0]], row_map())


def test_two_d_map_on_an_off_axis_layout_is_a_coverage_error():
    with pytest.raises(ModelError, match="0° and 180° only"):
        influence([[0.0, 0.0], [20.0, 20.0]], row_map())


def test_map_that_has_not_reached_one_says_what_that_means():
    m = row_map(reach=False)
    x = np.array([0.0, 20.0, 200.0])
    res = influence(np.column_stack([x, np.zeros(3)]), m)
    assert np.all(np.isnan(res.psi["product"]))
    assert any("psi_product is unknown" in n for n in res.notes)
    assert np.isnan(res.psi["nearest"][1]) and np.isnan(res.psi["nearest"][2])
    assert res.psi["nearest"][0] == m(20.0, 0.0)


def test_bad_input():
    m = full_map()
    with pytest.raises(LayoutError, match="NaN"):
        influence([[0.0, np.nan]], m)
    with pytest.raises(LayoutError, match="shape"):
        influence([1.0, 2.0], m)
    with pytest.raises(ModelError, match="unknown rule"):
        influence([[0.0, 0.0]], m, rules=("nearst",))
    with pytest.raises(ModelError, match="threshold"):
        influence([[0.0, 0.0]], m, threshold=1.5)


def _brute_gabriel(pts):
    edges = set()
    for i, j in itertools.combinations(range(len(pts)), 2):
        mid, r2 = (pts[i] + pts[j]) / 2, np.sum((pts[i] - pts[j]) ** 2) / 4
        others = np.delete(np.arange(len(pts)), [i, j])
        if np.all(np.sum((pts[others] - mid) ** 2, axis=1) > r2 * (1 + 1e-9)):
            edges.add((i, j))
    return edges


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_first_shell_is_the_gabriel_graph_and_inside_delaunay(seed):
    pts = np.random.default_rng(seed).uniform(0, 300, (70, 2))
    gab = {tuple(e) for e in first_shell_edges(pts).tolist()}
    assert gab == _brute_gabriel(pts)
    tri = Delaunay(pts)
    delaunay = {tuple(sorted(e)) for s in tri.simplices for e in itertools.combinations(s.tolist(), 2)}
    assert gab <= delaunay == {tuple(e) for e in first_shell_edges(pts, method="delaunay").tolist()}


def test_first_shell_of_a_square_grid_is_the_four_lateral_neighbours():
    g = np.stack(np.meshgrid(np.arange(5), np.arange(5)), -1).reshape(-1, 2) * 20.0
    edges = first_shell_edges(g)
    d = np.hypot(*(g[edges[:, 1]] - g[edges[:, 0]]).T)
    assert np.allclose(d, 20.0) and len(edges) == 2 * 5 * 4


def test_first_shell_of_an_almost_straight_row_skips_hidden_cells():
    x = np.arange(8) * 20.0
    pts = np.column_stack([x, 1e-3 * (-1.0) ** np.arange(8)])
    assert first_shell_edges(pts).tolist() == [[k, k + 1] for k in range(7)]


def _layouts():
    rng = np.random.default_rng(11)
    g = np.stack(np.meshgrid(np.arange(40), np.arange(40)), -1).reshape(-1, 2) * 20.0
    theta = np.radians(17.0)
    rot = np.array([[np.cos(theta), np.sin(theta)], [-np.sin(theta), np.cos(theta)]])
    return {
        "uniform random": rng.uniform(0, 1000, (2500, 2)),
        "jittered grid": g + rng.uniform(-5, 5, g.shape),
        "perfect grid": g,
        "rotated perfect grid": g @ rot,
        "clusters and gaps": np.concatenate([rng.normal(c, 25, (150, 2)) for c in rng.uniform(0, 3000, (10, 2))]),
    }


@pytest.mark.parametrize("name", list(_layouts()))
def test_nearest_neighbour_algorithm_finds_the_same_first_shell_as_delaunay(name):
    pts = _layouts()[name]
    assert np.array_equal(first_shell_edges(pts, algorithm="knn"), first_shell_edges(pts, algorithm="delaunay"))
    if name != "clusters and gaps":  # there the neighbour lists cannot prove completeness: Delaunay fallback
        assert _gabriel_knn(pts) is not None


def test_stability_under_tiny_moves_product_continuous_neighbourhood_jumps_bounded():
    """Where the rules are discontinuous: product is continuous in the positions; critical can only jump by
    one factor in [threshold, 1] per neighbour crossing d_crit; nearest jumps when first-shell edges switch
    (on a perfect grid, where diagonals sit exactly on the Gabriel circle)."""
    m = full_map()
    g = np.stack(np.meshgrid(np.arange(9), np.arange(9)), -1).reshape(-1, 2) * 20.0
    base = influence(g, m, flow_angle_deg=0.0, neighbours_for=("nearest",))
    rng = np.random.default_rng(5)
    for _ in range(5):
        moved = g + rng.uniform(-1e-6, 1e-6, g.shape)
        res = influence(moved, m, flow_angle_deg=0.0, neighbours_for=("nearest",))
        assert np.allclose(res.psi["product"], base.psi["product"], rtol=1e-6)
        ratio = res.psi["critical"] / base.psi["critical"]
        assert np.all((np.abs(ratio - 1) < 1e-6) | ((ratio >= 0.95**2) & (ratio <= 1 / 0.95**2)))
        # the perfect grid keeps only lateral edges; tiny moves may add diagonals, never remove laterals
        for r in range(len(g)):
            assert set(base.neighbours["nearest"].of(r)) <= set(res.neighbours["nearest"].of(r))


def test_nearest_without_state_skips_only_the_state():
    m = full_map()
    pts = random_scene(40, seed=9)
    full = influence(pts, m, rules=("nearest",))
    lean = influence(pts, m, rules=("nearest",), state=False)
    assert np.array_equal(full.psi["nearest"], lean.psi["nearest"])
    assert lean.n_relevant is None and lean.influenced is None and full.influenced.any()


def test_the_critical_reach_skips_no_pair_inside_the_critical_area():
    """With the product rule off, pairs beyond the critical distance d_crit(α) in both directions are not
    evaluated; the critical rule, the counted neighbours and the state must be those of the full pass (the
    product rule on evaluates every pair), for cells of the map's size and for crowded cells of their own."""
    from importlib.resources import files

    pm = PairMap.load(files("cellmap.data") / "pair_map_3d_hemisphere_default.csv")
    rng = np.random.default_rng(3)
    pts = rng.uniform(0, 600, (900, 2))
    pts = pts[np.min(np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(len(pts)) * 1e9, axis=1) > 22]
    for radii in (None, np.clip(rng.uniform(4, 12, len(pts)), None, 10.0)):
        kw = dict(flow_angle_deg=30.0, neighbours_for=("critical",), radii_um=radii)
        if radii is not None:  # keep every pair apart in units of radius
            kw["radii_um"] = np.minimum(radii, 22 / 2.1)
        fast = influence(pts, pm, rules=("critical",), **kw)
        full = influence(pts, pm, rules=("critical", "product"), **kw)
        np.testing.assert_array_equal(fast.psi["critical"], full.psi["critical"])
        np.testing.assert_array_equal(fast.n_relevant, full.n_relevant)
        np.testing.assert_array_equal(fast.neighbours["critical"].rows, full.neighbours["critical"].rows)
        assert fast.influenced.any() and (~fast.influenced).any()


def test_the_critical_reach_of_a_family_skips_no_pair_inside_any_members_area():
    """A family read at each pair's own Re: the envelope of the members' critical areas bounds the pairs
    evaluated; the result equals the full pass."""
    from importlib.resources import files

    from cellmap.models.family import PairMapFamily

    fine = PairMap.load(files("cellmap.data") / "pair_map_3d_hemisphere_default.csv")
    stokes = PairMap.load(files("cellmap.data") / "family" / "pair_map_3d_hemisphere_re0.csv")
    family = PairMapFamily(members=(stokes, fine), reynolds=(0.0, 3.079), interpolation="log1p_re")
    rng = np.random.default_rng(5)
    pts = rng.uniform(0, 500, (700, 2))
    nearest = np.sort(np.linalg.norm(pts[:, None] - pts[None], axis=-1), axis=1)[:, 1]
    pts, nearest = pts[nearest > 6], nearest[nearest > 6]
    nearest = np.sort(np.linalg.norm(pts[:, None] - pts[None], axis=-1), axis=1)[:, 1]
    radii = np.minimum(10.0, nearest / 2.1)
    kw = dict(neighbours_for=("critical",), radii_um=radii, reynolds=1.2)
    fast = influence(pts, family, rules=("critical",), **kw)
    full = influence(pts, family, rules=("critical", "product"), **kw)
    np.testing.assert_array_equal(fast.psi["critical"], full.psi["critical"])
    np.testing.assert_array_equal(fast.n_relevant, full.n_relevant)
    np.testing.assert_array_equal(fast.neighbours["critical"].rows, full.neighbours["critical"].rows)
    assert fast.influenced.any()
