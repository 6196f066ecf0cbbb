"""Pair maps: exact node values, symmetry, interpolation scheme, coverage errors, file format."""

import json

import numpy as np
import pytest
from scipy.interpolate import PchipInterpolator

from cellmap.models.errors import CoverageError, ModelError, PairMapFormatError
from cellmap.models.pair_map import PairMap, _IntervalLocator, fold_alpha_deg

D = np.array([15.0, 20.0, 30.0, 45.0, 70.0, 100.0])
A = np.array([0.0, 45.0, 90.0, 135.0, 180.0])


def full_map(reach=True) -> PairMap:
    """Values of my own making: shielding strongest upstream, fading with distance (not monotone in alpha
    at 45° to exercise the limiter)."""
    depth = np.array([0.10, 0.16, 0.12, 0.30, 0.45])
    fade = np.array([1.0, 0.8, 0.5, 0.25, 0.08, 0.0 if reach else 0.05])
    psi = 1.0 - fade[:, None] * depth[None, :]
    return PairMap(d_um=D, alpha_deg=A, psi={"psi_mis": psi, "psi_sz_ap": psi**2}, psi_reaches_one=reach,
                   produced_by="test values")


def ante_post_map(reach=True) -> PairMap:
    return PairMap.from_ante_post([20, 25, 35, 50, 80], [0.90, 0.93, 0.97, 0.99, 1.0 if reach else 0.97],
                                  [0.55, 0.68, 0.84, 0.95, 1.0 if reach else 0.96], psi_reaches_one=reach,
                                  produced_by="test values")


def test_exact_at_every_node():
    m = full_map()
    dd, aa = np.meshgrid(D, A, indexing="ij")
    assert np.array_equal(m(dd, aa), m.psi["psi_mis"])
    assert np.array_equal(m(dd, aa, "psi_sz_ap"), m.psi["psi_sz_ap"])
    m2 = ante_post_map()
    assert np.array_equal(m2(m2.d_um, 0.0), m2.psi["psi_mis"][:, 0])
    assert np.array_equal(m2(m2.d_um, 180.0), m2.psi["psi_mis"][:, 1])


def test_mirror_symmetric_and_periodic():
    m = full_map()
    rng = np.random.default_rng(1)
    d = rng.uniform(15, 100, 2000)
    a = rng.uniform(-720, 720, 2000)
    base = m(d, a)
    assert np.allclose(base, m(d, 360.0 - a), rtol=0, atol=1e-14)
    assert np.allclose(base, m(d, -a), rtol=0, atol=1e-14)
    assert np.allclose(base, m(d, a + 360.0), rtol=0, atol=1e-14)


def test_pchip_along_every_node_line():
    m = full_map()
    dq = np.linspace(15, 100, 777)
    for k, a in enumerate(A):
        ref = PchipInterpolator(D, m.psi["psi_mis"][:, k])(dq)
        assert np.allclose(m(dq, a), ref, rtol=1e-13, atol=1e-14)
    # along alpha at a distance node: PCHIP of the mirrored, periodic extension
    ext_a = np.concatenate([-A[:0:-1], A, 360 - A[-2::-1]])
    aq = np.linspace(0, 180, 555)
    for i in range(D.size):
        vals = m.psi["psi_mis"][i]
        ext_v = np.concatenate([vals[:0:-1], vals, vals[-2::-1]])
        assert np.allclose(m(D[i], aq), PchipInterpolator(ext_a, ext_v)(aq), rtol=1e-13, atol=1e-14)


def test_monotone_data_gives_monotone_curves_and_no_overshoot():
    m = full_map()
    dq = np.linspace(15, 100, 3001)
    for a in (0.0, 45.0, 90.0, 180.0):
        assert np.all(np.diff(m(dq, a)) >= -1e-15), f"not monotone in d at alpha {a}"
    grid = m(*np.meshgrid(dq, np.linspace(0, 360, 361), indexing="ij"))
    assert grid.max() <= 1.0 + 1e-12 and grid.min() >= m.psi["psi_mis"].min() - 1e-12


def test_smooth_zero_slope_at_0_and_180_and_continuous_between_patches():
    m = full_map()
    for a0 in (0.0, 180.0):
        for eps in (1e-3, 1e-4):
            assert abs(m(33.0, a0 + eps) - m(33.0, a0)) < 50 * eps**2
    for d_node in D[1:-1]:  # value continuity across a patch boundary
        assert abs(m(d_node * (1 - 1e-12), 60.0) - m(d_node, 60.0)) < 1e-9


def test_below_smallest_distance_is_an_error_never_extrapolated():
    m = full_map()
    with pytest.raises(CoverageError, match="below the pair map's smallest calibrated distance 15"):
        m(14.9, 0.0)


def test_two_d_map_covers_0_and_180_only():
    m = ante_post_map()
    for a in (0.0, 180.0, 360.0, -180.0, 540.0):
        m(30.0, a)
    with pytest.raises(CoverageError, match="0° and 180° only"):
        m(30.0, 90.0)
    with pytest.raises(CoverageError):
        m(30.0, 1.0)


def test_partial_interval_coverage():
    psi = np.array([[0.9, 0.95], [1.0, 1.0]])
    m = PairMap(d_um=[20, 60], alpha_deg=[90, 180], psi={"psi_mis": psi}, psi_reaches_one=True, produced_by="t")
    assert m(40.0, 270.0) == pytest.approx(m(40.0, 90.0))
    with pytest.raises(CoverageError, match="outside the pair map's coverage"):
        m(40.0, 45.0)


def test_one_beyond_reach_only_where_the_map_says_so():
    assert np.all(full_map(reach=True)(np.array([100.0001, 150, 1e6]), 33.0) == 1.0)
    not_reached = full_map(reach=False)
    with pytest.raises(CoverageError, match="does not say psi has reached 1"):
        not_reached(101.0, 0.0)
    # per angle node: reached upstream only
    psi = np.array([[0.9, 0.6], [0.97, 1.0]])
    m = PairMap.from_ante_post([20, 80], psi[:, 0], psi[:, 1], psi_reaches_one=(False, True), produced_by="t")
    assert m(200.0, 180.0) == 1.0
    with pytest.raises(CoverageError):
        m(200.0, 0.0)
    assert np.isnan(m.evaluate_folded(np.array([200.0]), np.array([0.0]), beyond="nan"))[0]


def test_reach_flag_must_match_the_values():
    with pytest.raises(ModelError, match="not within"):
        PairMap.from_ante_post([20, 40], [0.8, 0.9], [0.7, 0.9], psi_reaches_one=True, produced_by="t")


@pytest.mark.parametrize("bad, match", [
    (dict(d_um=[20, 20, 30]), "strictly increasing"),
    (dict(alpha_deg=[0, 200]), "within \\[0, 180\\]"),
    (dict(psi={"psi_sz_ap": np.ones((3, 2))}), "needs psi_mis"),
    (dict(psi={"psi_mis": np.ones((3, 2)), "psi_drag": np.ones((3, 2))}), "unknown measurand"),
    (dict(psi={"psi_mis": np.ones((2, 2))}), "shape"),
    (dict(psi={"psi_mis": np.full((3, 2), np.nan)}), "NaN"),
    (dict(alpha_coverage="everything"), "alpha_coverage"),
])
def test_invalid_maps_are_rejected(bad, match):
    kwargs = dict(d_um=[20, 30, 40], alpha_deg=[0, 180], psi={"psi_mis": np.ones((3, 2))}, psi_reaches_one=True,
                  produced_by="t", alpha_coverage="nodes")
    kwargs.update(bad)
    with pytest.raises(ModelError, match=match):
        PairMap(**kwargs)


def test_save_load_round_trip_is_exact(tmp_path):
    m = full_map()
    csv_path, json_path = m.save(tmp_path / "hemi.csv")
    assert json_path.name == "hemi.json"
    assert csv_path.read_text().splitlines()[0] == "d_um,alpha_deg,psi_mis,psi_sz_ap"
    back = PairMap.load(csv_path)
    assert np.array_equal(back.d_um, m.d_um) and np.array_equal(back.alpha_deg, m.alpha_deg)
    for name in m.measurands:
        assert np.array_equal(back.psi[name], m.psi[name])
    assert back.metadata() == m.metadata()
    two_d = ante_post_map()
    two_d.save(tmp_path / "two.csv")
    assert PairMap.load(tmp_path / "two.csv").alpha_coverage == "nodes"


def test_load_order_of_rows_does_not_matter(tmp_path):
    m = full_map()
    m.save(tmp_path / "m.csv")
    lines = (tmp_path / "m.csv").read_text().splitlines()
    body = lines[1:]
    np.random.default_rng(0).shuffle(body)
    (tmp_path / "m.csv").write_text("\n".join([lines[0], *body]) + "\n")
    assert np.array_equal(PairMap.load(tmp_path / "m.csv").psi["psi_mis"], m.psi["psi_mis"])


@pytest.mark.parametrize("edit, match", [
    (lambda c, j: (c.replace("psi_mis", "psi"), j), "expected d_um,alpha_deg,psi_mis"),
    (lambda c, j: ("\n".join(c.splitlines()[:-1]) + "\n", j), "not a full grid"),
    (lambda c, j: (c.replace("0.9", "nan", 1), j), "NaN"),
    (lambda c, j: (c.replace("0.9", "x", 1), j), "non-numeric"),
    (lambda c, j: (c, j.replace('"shape"', '"colour"')), "unknown keys"),
    (lambda c, j: (c, j.replace('"um"', '"mm"')), "units"),
    (lambda c, j: (c, "{not json"), "cannot read pair-map metadata"),
])
def test_load_errors_are_one_clear_line(tmp_path, edit, match):
    ante_post_map().save(tmp_path / "m.csv")
    c, j = edit((tmp_path / "m.csv").read_text(), (tmp_path / "m.json").read_text())
    (tmp_path / "m.csv").write_text(c)
    (tmp_path / "m.json").write_text(j)
    with pytest.raises(PairMapFormatError, match=match) as exc:
        PairMap.load(tmp_path / "m.csv")
    assert "\n" not in str(exc.value)


def test_load_needs_the_sidecar_and_the_file(tmp_path):
    ante_post_map().save(tmp_path / "m.csv")
    (tmp_path / "m.json").unlink()
    with pytest.raises(PairMapFormatError, match="m.json not found"):
        PairMap.load(tmp_path / "m.csv")
    with pytest.raises(PairMapFormatError, match="cannot read pair map"):
        PairMap.load(tmp_path / "absent.csv")


def test_metadata_json_is_documented_keys():
    meta = json.loads(json.dumps(full_map().metadata()))
    assert meta["units"] == {"d": "um", "alpha": "deg", "psi": "1"}
    assert meta["psi_reaches_one"] == [True] * A.size


def test_interval_locator_equals_binary_search():
    rng = np.random.default_rng(3)
    nodes = np.sort(rng.uniform(0, 100, 9))
    x = np.concatenate([rng.uniform(nodes[0], nodes[-1], 10000), nodes])
    i, t = _IntervalLocator(nodes)(x)
    ref = np.clip(np.searchsorted(nodes, x, side="right") - 1, 0, nodes.size - 1)
    assert np.array_equal(i, ref)
    assert np.all((t >= 0) & (t <= 1))
    assert np.all(t[-nodes.size:] == 0)


def test_fold_alpha():
    assert fold_alpha_deg([0, 90, 180, 270, 360, -90]).tolist() == [0, 90, 180, 90, 0, 90]


def test_vectorised_broadcasting():
    m = full_map()
    out = m(np.array([[20.0], [30.0]]), np.array([0.0, 90.0, 180.0]))
    assert out.shape == (2, 3)
    assert out[1, 2] == m(30.0, 180.0)


def test_the_pchip_slopes_are_scipys():
    """pair_map's own PCHIP slopes (no scipy.interpolate import on the warm path) equal SciPy's to rounding,
    on steps, plateaus, sign changes, uneven nodes and two-node lines."""
    from scipy.interpolate import PchipInterpolator

    from cellmap.models.pair_map import pchip_slopes

    rng = np.random.default_rng(7)
    for n in (2, 3, 5, 17):
        x = np.cumsum(rng.uniform(0.2, 3.0, n))
        y = rng.normal(size=(n, 6))
        y[:, 1] = np.round(y[:, 1])  # plateaus: zero secants
        y[:, 2] = np.sign(y[:, 2])  # steps
        y[:, 3] = 1.0  # constant
        y[:, 4] = np.linspace(0.6, 1.0, n)  # a straight line
        expected = PchipInterpolator(x, y, axis=0).derivative()(x)
        np.testing.assert_allclose(pchip_slopes(x, y, axis=0), expected, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(pchip_slopes(x, y.T, axis=1), expected.T, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("make", [full_map, ante_post_map], ids=["angles-interval", "angles-nodes"])
def test_along_distance_gives_the_evaluated_values_bit_for_bit(make):
    m = make()
    rng = np.random.default_rng(11)
    alpha = np.unique(np.concatenate([m.alpha_deg, rng.uniform(0, 180, 40)])) if m.alpha_coverage == "interval" \
        else m.alpha_deg
    d = np.concatenate([m.d_um, rng.uniform(m.d_um[0], m.d_um[-1], 300)])
    for measurand in m.measurands:
        at_angles = m.along_distance(alpha, measurand)
        k = rng.integers(0, alpha.size, d.size)
        assert np.array_equal(at_angles(d, k), m.evaluate_folded(d, alpha[k], measurand))
        grid = at_angles(d[None, :], np.arange(alpha.size)[:, None])  # broadcast: (angle, distance)
        assert grid.shape == (alpha.size, d.size)
        assert np.array_equal(grid[-1], m.evaluate_folded(d, np.full(d.size, alpha[-1]), measurand))
    with pytest.raises(CoverageError, match="calibrated range"):
        at_angles(np.array([m.d_um[-1] * 1.5]), np.array([0]))
    with pytest.raises(ModelError, match="no 'psi_unknown'"):
        m.along_distance(alpha, "psi_unknown")
