"""The convergence analysis of ``cellmap bench fsi`` on sequences with a known limit and order."""

import math

import numpy as np
import pytest

from cellmap.fsi.bench import richardson


@pytest.mark.parametrize("order, ratio", [(2.0, 2.0), (0.7, 2.0), (1.5, 1.4)])
def test_richardson_recovers_order_and_limit(order, ratio):
    h = [1.0, 1.0 / ratio, 1.0 / ratio**2, 1.0 / ratio**3]
    values = [0.6 + 0.05 * x**order for x in h]
    est = richardson(h, values)
    assert est["order"] == pytest.approx(order, rel=1e-6)
    assert est["extrapolated"] == pytest.approx(0.6, abs=1e-9)


def test_richardson_with_uneven_ratios():
    h = [2.8, 2.0, 1.4]
    values = [1.0 - 0.1 * x**2 for x in h]
    est = richardson(h, values)
    assert est["order"] == pytest.approx(2.0, rel=1e-6)
    assert est["extrapolated"] == pytest.approx(1.0, abs=1e-9)


def test_oscillating_sequences_give_no_order():
    est = richardson([1.0, 0.5, 0.25], [0.60, 0.62, 0.61])
    assert math.isnan(est["order"]) and est["extrapolated"] == 0.61


def test_power_law_fit_recovers_limit_and_order_from_noisy_means():
    from cellmap.fsi.bench import fit_power_law

    rng = np.random.default_rng(7)
    h = [2.8, 2.0, 1.4, 1.0]
    sem = [2e-4] * 4
    values = [0.81 - 0.02 * x**1.5 + e for x, e in zip(h, rng.normal(0, 2e-4, 4))]
    fit = fit_power_law(h, values, sem)
    assert fit["limit"] == pytest.approx(0.81, abs=3 * fit["limit_se"] + 1e-4)
    assert fit["order"] == pytest.approx(1.5, abs=3 * fit["order_se"])
    assert fit["dof"] == 1 and fit["limit_se"] < 5e-3


def test_level_means_and_the_summary_of_a_non_monotone_sequence():
    from cellmap.fsi.bench import convergence_summary, level_means

    rows = []
    for level, h, values in (("coarsest", 2.8, (0.800, 0.802)), ("coarse", 2.0, (0.8062, 0.8058)),
                             ("default", 1.4, (0.8081, 0.8079)), ("fine", 1.0, (0.8090, 0.8092))):
        for k, v in enumerate(values):
            rows.append({"dim": 3, "level": level, "cell_size_um": h, "psi_mis_post": v, "psi_mis_ante": 0.91,
                         "fluid_dofs": 10, "solid_dofs": 5, "pair_wall_time_s": 1.0 + k,
                         "total_wall_time_s": 2.0, "peak_memory_mb": 100.0 + k})
    levels = level_means(rows)
    assert [r["level"] for r in levels] == ["coarsest", "coarse", "default", "fine"]
    default = levels[2]
    assert default["psi_mis_post"] == pytest.approx(0.8080) and default["psi_mis_post_sem"] == pytest.approx(1e-4)
    assert default["mesh_samples"] == 2 and default["pair_wall_time_s"] == 1.5 and default["peak_memory_mb"] == 101.0
    row = convergence_summary(levels, 3, "psi_mis_post")
    assert row["estimate_from"] == "richardson"  # increments 6e-3, 1.8e-3, 1.1e-3: monotone
    assert row["extrapolated"] > 0.8091 and row["default_rel_error"] < row["default_rel_error_bound"]
    assert row["meets_goal"] == (row["default_rel_error"] <= 0.01)
    # constant psi_ante: no order, and the estimate is the level value itself
    flat = convergence_summary(levels, 3, "psi_mis_ante")
    assert flat["default_rel_error"] == pytest.approx(0.0, abs=1e-12)
