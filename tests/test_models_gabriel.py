"""The fast first shell (Gabriel graph from nearest-neighbour lists) against the Delaunay-based one, edge for edge,
on layouts where exactness is hard: jittered grids, lattices with many cells on common circles, rings."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from cellmap.models.errors import LayoutError
from cellmap.models.pair_map import synthetic_pair_map
from cellmap.models.rules import _KNN_FROM, _gabriel_knn, _knn_lists, _sectors_covered, first_shell_edges, influence


def _grid(side, spacing=20.0):
    return np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2) * spacing


def _rotated(pts, deg):
    t = np.radians(deg)
    return pts @ np.array([[np.cos(t), np.sin(t)], [-np.sin(t), np.cos(t)]])


def _triangular(side, a=20.0):
    i, j = np.meshgrid(np.arange(side), np.arange(side))
    return np.column_stack([(i + 0.5 * (j % 2)).ravel() * a, j.ravel() * a * np.sqrt(3) / 2])


def _honeycomb(side, a=20.0):
    """The triangular lattice without one of its three sublattices: every hexagon's six cells on one circle."""
    i, j = (x.ravel() for x in np.meshgrid(np.arange(side), np.arange(side)))
    keep = (i - j) % 3 != 0
    return np.column_stack([i + 0.5 * j, j * np.sqrt(3) / 2])[keep] * a


def _rings(n_rings, spacing=20.0):
    """Concentric rings of equally spaced cells (each ring on one circle), rings `spacing` apart."""
    parts = [np.zeros((1, 2))]
    for k in range(1, n_rings + 1):
        r = k * spacing
        phi = np.arange(int(2 * np.pi * r / spacing)) * 2 * np.pi / int(2 * np.pi * r / spacing)
        parts.append(np.column_stack([r * np.cos(phi), r * np.sin(phi)]))
    return np.concatenate(parts)


def _jittered(side, fraction, seed):
    g = _grid(side)
    return g + np.random.default_rng(seed).uniform(-fraction, fraction, g.shape) * 20.0


def _holes():
    """A jittered grid with three round holes, a lone cell in the middle of each (its first list, cut at the
    search bound, has fewer than k cells)."""
    g = _jittered(50, 0.25, 5)
    centres = np.array([[300.0, 300.0], [700.0, 500.0], [410.0, 810.0]])
    far = np.all(np.hypot(*(g[:, None, :] - centres[None]).transpose(2, 0, 1)) > 75.0, axis=1)
    return np.concatenate([g[far], centres])


LAYOUTS = {
    "jittered grid 5 %": lambda: _jittered(60, 0.05, 1),
    "jittered grid 25 % (the benchmark's)": lambda: _jittered(60, 0.25, 2),
    "jittered grid 45 %": lambda: _jittered(60, 0.45, 3),
    "perfect grid, inexact spacing 20.3": lambda: _grid(50, 20.3),
    "grid with half-integer offsets": lambda: np.concatenate([_grid(35), _grid(35) + 10.0]),
    "grid rotated 30°": lambda: _rotated(_grid(50, 20.3), 30.0),
    "grid rotated 45°": lambda: _rotated(_grid(50), 45.0),
    "triangular lattice": lambda: _triangular(50),
    "honeycomb (cocircular hexagons)": lambda: _honeycomb(35),
    "concentric rings (cocircular)": lambda: _rings(25),
    "uniform random": lambda: np.random.default_rng(4).uniform(0, 1200, (3000, 2)),
    "jittered grid with lone cells in holes": lambda: _holes(),
}


@pytest.mark.parametrize("name", list(LAYOUTS))
def test_knn_first_shell_equals_delaunay_first_shell(name):
    pts = LAYOUTS[name]()
    knn = _gabriel_knn(pts)
    assert knn is not None  # the fast path itself answered (no fallback to Delaunay)
    delaunay = first_shell_edges(pts, algorithm="delaunay")
    assert np.array_equal(knn, delaunay)
    assert np.array_equal(first_shell_edges(pts, algorithm="knn"), delaunay)
    assert np.array_equal(_gabriel_knn(pts, workers=1), knn)  # threads do not change anything


def test_sector_test_never_claims_more_than_the_arcs_cover():
    """The quick sector test is only ever a sufficient condition: wherever it says 'covered', open arcs
    (centre +- half) really cover the circle (every arc's start lies strictly inside another arc)."""
    rng = np.random.default_rng(0)
    k, m = 10, 20000
    centre = rng.uniform(-np.pi, np.pi, (k, m))
    half = rng.uniform(0.0, np.pi / 2, (k, m)) * (rng.uniform(size=(k, m)) < 0.9)
    quick = _sectors_covered(centre, half)
    start = centre - half
    exact = np.ones(m, dtype=bool)
    for a in range(k):
        inside = np.zeros(m, dtype=bool)
        for b in range(k):
            if b != a:
                d = np.mod(start[a] - (centre[b] - half[b]), 2 * np.pi)
                inside |= (half[b] > 0) & (d > 0) & (d < 2 * half[b])
        exact &= (half[a] <= 0) | inside
    assert not np.any(quick & ~exact)
    assert quick.sum() > 0.5 * exact.sum()  # and it is not trivially False


@pytest.mark.parametrize("extra, expected", [(0.0, False), (1e-12, False), (1e-6, True)])
def test_sector_test_on_four_arcs_that_just_touch(extra, expected):
    centre = (np.arange(4) * np.pi / 2)[:, None]
    half = np.full((4, 1), np.pi / 4 + extra)  # touching open arcs leave four directions uncovered
    assert _sectors_covered(centre, half).tolist() == [expected]


def test_first_lists_cut_at_the_search_bound_go_on_to_longer_lists():
    pts = LAYOUTS["jittered grid with lone cells in holes"]()
    dist, idx, bound = _knn_lists(cKDTree(pts), pts)
    cut = ~np.isfinite(dist[:, -1])
    assert np.isfinite(bound) and cut[-3:].all() and 0 < cut.sum() < 0.1 * len(pts)
    assert np.all(idx[~np.isfinite(dist)] == len(pts))
    edges = _gabriel_knn(pts)
    assert {len(pts) - 3, len(pts) - 2, len(pts) - 1} <= set(edges.ravel().tolist())


def _layout_for_influence():
    side = int(np.ceil(np.sqrt(_KNN_FROM))) + 1
    return _jittered(side, 0.25, 7)


def test_influence_first_shell_on_the_fast_path_equals_delaunay():
    pts = _layout_for_influence()
    res = influence(pts, synthetic_pair_map(), rules=("nearest",), neighbours_for=("nearest",), state=False)
    edges = first_shell_edges(pts, algorithm="delaunay")
    nb = res.neighbours["nearest"]
    got = np.column_stack([np.repeat(np.arange(len(pts)), nb.counts()), nb.rows])
    assert np.array_equal(got[got[:, 0] < got[:, 1]], edges)
    assert np.array_equal(got[got[:, 0] > got[:, 1]][:, ::-1][np.lexsort(got[got[:, 0] > got[:, 1]].T)], edges)


def test_influence_fast_path_merges_duplicates_like_the_pair_search():
    pts = _layout_for_influence()
    m = synthetic_pair_map()
    copies = np.array([5, 17, 4000])
    with_dups = np.concatenate([pts, pts[copies]])
    base = influence(pts, m, rules=("nearest",), state=False)
    res = influence(with_dups, m, rules=("nearest",), state=False)
    assert any("share the exact position" in note for note in res.notes)
    assert np.array_equal(res.psi["nearest"][: len(pts)], base.psi["nearest"])
    assert np.array_equal(res.psi["nearest"][len(pts):], base.psi["nearest"][copies])


def test_influence_fast_path_reports_too_close_cells_like_the_pair_search():
    pts = _layout_for_influence()
    pts[100] = pts[101] + [4.0, 0.0]  # below the synthetic map's 10 µm
    m = synthetic_pair_map()
    with pytest.raises(LayoutError) as fast:
        influence(pts, m, rules=("nearest",), state=False)
    with pytest.raises(LayoutError) as pairs:
        influence(pts, m, rules=("critical",))
    assert str(fast.value) == str(pairs.value)
    assert "rows 100 and 101" in str(fast.value) or "rows 101 and 100" in str(fast.value)
