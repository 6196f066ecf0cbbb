"""The convergence analysis of ``cellmap bench fsi`` on sequences with a known limit and order."""

import math

import pytest

from fsi.bench import richardson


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
