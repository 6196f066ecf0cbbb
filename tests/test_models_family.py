"""A family of pair maps over the cell Reynolds number (cellmap.models.family) and its use by the rules."""

import numpy as np
import pytest

from cellmap.models.errors import CoverageError, ModelError
from cellmap.models.family import family_from, leave_one_out_errors, reynolds_shear
from cellmap.models.layer import layer_psi
from cellmap.models.pair_map import PairMap, synthetic_pair_map
from cellmap.models.rules import influence


def _family():
    # made-up members: the posterior shielding deepens with Re (as inertia does, SPEC §7)
    maps = [synthetic_pair_map(d_min_um=21.0, d_max_um=80.0, depth_post=p) for p in (0.15, 0.25, 0.40)]
    return family_from([maps[2], maps[0], maps[1]], [4.0, 0.0, 1.0])  # any order


def test_members_are_sorted_and_interpolated_linearly_in_re():
    fam = _family()
    assert fam.reynolds == (0.0, 1.0, 4.0)
    np.testing.assert_allclose(fam.at(0.5).psi["psi_mis"], 0.5 * (fam.members[0].psi["psi_mis"]
                                                                 + fam.members[1].psi["psi_mis"]))
    np.testing.assert_array_equal(fam.at(4.0).psi["psi_mis"], fam.members[2].psi["psi_mis"])


def test_the_family_never_extrapolates_in_re():
    with pytest.raises(CoverageError, match="outside the family's 0..4"):
        _family().at(5.0)


def test_members_of_other_shapes_or_reach_are_refused_but_other_grids_are_not():
    with pytest.raises(ModelError, match="share"):
        family_from([synthetic_pair_map(), synthetic_pair_map(d_min_um=12.0)], [0.0, 1.0])
    # a calibration stops where psi has reached 1, so members may end at other distances
    fam = family_from([synthetic_pair_map(d_max_um=60.0), synthetic_pair_map(d_max_um=80.0, n_d=15)], [0.0, 1.0])
    mid = fam.at(0.5)
    assert mid.d_max_um == 80.0 and set(np.round(fam.members[0].d_um, 9)) <= set(np.round(mid.d_um, 9))
    np.testing.assert_allclose(mid(70.0, 30.0), 0.5 * (1.0 + fam.members[1](70.0, 30.0)))
    with pytest.raises(ModelError, match="distinct"):
        family_from([synthetic_pair_map(), synthetic_pair_map()], [1.0, 1.0])


def test_leave_one_out_of_a_linear_family_is_exact():
    fam = _family()
    err = leave_one_out_errors(fam)
    assert [e["reynolds"] for e in err] == [1.0]
    ends = family_from([fam.members[0], fam.members[2]], [0.0, 4.0])
    lin = family_from([fam.members[0], ends.at(2.0), fam.members[2]], [0.0, 2.0, 4.0])
    assert leave_one_out_errors(lin)[0]["max_abs_error"] < 1e-12


def test_cells_of_the_familys_size_read_the_map_at_the_scene_re():
    fam = _family()
    pts = np.array([[0, 0], [25, 0], [60, 10]], float)
    got = influence(pts, fam, reynolds=2.5, rules=("product", "critical"))
    ref = influence(pts, fam.at(2.5), rules=("product", "critical"))
    for rule in ref.psi:
        np.testing.assert_allclose(got.psi[rule], ref.psi[rule], rtol=1e-12)


def test_a_crowded_pair_is_read_at_its_own_lower_re():
    fam = _family()
    pts = np.array([[0, 0], [15, 0]], float)  # clipped to 15/2.1 µm: Re × (15/21)²
    r = layer_psi(pts, 10.0, fam, bounds_um=(-50, -50, 100, 50), rule="nearest", reynolds=4.0)
    own_re = 4.0 * (15 / 21) ** 2
    np.testing.assert_allclose(r.psi, [fam.at(own_re)(21.0, 0.0), fam.at(own_re)(21.0, 180.0)], rtol=1e-12)
    with pytest.raises(ModelError, match="reynolds"):
        influence(pts, fam)


def test_reynolds_shear_is_quadratic_in_size_and_linear_in_stress():
    base = reynolds_shear(1.0, 10.0, density_kg_m3=993.3, viscosity_pa_s=0.6913e-3)
    assert reynolds_shear(1.0, 20.0, density_kg_m3=993.3, viscosity_pa_s=0.6913e-3) == pytest.approx(4 * base)
    assert reynolds_shear(3.0, 10.0, density_kg_m3=993.3, viscosity_pa_s=0.6913e-3) == pytest.approx(3 * base)


def test_a_family_can_interpolate_in_log1p_of_re():
    from cellmap.models.family import PairMapFamily

    lo = PairMap.from_ante_post([20, 60], [0.80, 1.0], [0.80, 1.0], psi_reaches_one=True, produced_by="lo")
    hi = PairMap.from_ante_post([20, 60], [0.92, 1.0], [0.60, 1.0], psi_reaches_one=True, produced_by="hi")
    fam = PairMapFamily(members=(lo, hi), reynolds=(0.0, 3.0), interpolation="log1p_re")
    w = np.log1p(0.5) / np.log1p(3.0)
    fwd, bwd = fam.evaluate_both_directions(np.array([20.0]), np.array([0.0]), np.array([0.5]))
    assert fwd[0] == pytest.approx(0.80 + w * 0.12) and bwd[0] == pytest.approx(0.80 - w * 0.20)
    linear = PairMapFamily(members=(lo, hi), reynolds=(0.0, 3.0))
    assert linear.evaluate_both_directions(np.array([20.0]), np.array([0.0]), np.array([0.5]))[0][0] == \
        pytest.approx(0.80 + 0.12 / 6)
    with pytest.raises(ModelError):
        PairMapFamily(members=(lo, hi), reynolds=(0.0, 3.0), interpolation="cubic")
