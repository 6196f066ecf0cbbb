"""calibrate's progress (issue 14): a total known before the first solve, said honestly when it changes.

Real 2D calibrations on the coarsest mesh, sharing one cache (the second reuses the first's points).
"""

import pytest

from cellmap.cache import ResultCache
from cellmap.calibration import CalibrationSpec, calibrate
from cellmap.core.scene import Inflow


def _spec():
    return CalibrationSpec(dim=2, shape="hemisphere", young_pa=10e3, inflow=Inflow("mean", 0.05),
                           fidelity="navier-stokes/linear/one-way", mesh="coarsest")


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return ResultCache(tmp_path_factory.mktemp("cache"))


def _calibrate(cache, distances_um, **kw):
    events = []
    result = calibrate(_spec(), distances_um=distances_um, workers=1, cache=cache,
                       progress=lambda done, total, what: events.append((done, total, what)), **kw)
    return result, events


@pytest.mark.slow
def test_the_total_is_known_before_the_first_solve_and_full_once(cache):
    result, events = _calibrate(cache, [21.0, 30.0])
    assert result.record["computed"] == 3
    assert events[0] == (0, 3, "point")  # the isolated cell and two distances, before any solve
    assert {total for _, total, _ in events} == {3}
    done = [d for d, _, _ in events]
    assert done == sorted(done) and done[-1] == 3
    assert [e for e in events if e[0] == e[1]] == [(3, 3, "point")]  # 100 % once, at the end


@pytest.mark.slow
def test_a_sweep_that_stops_early_says_how_many_planned_points_it_left_out(cache):
    distances = [21.0, 30.0, 45.0, 60.0, 90.0, 130.0]
    # a loose tolerance: "psi has reached 1" after three distances, so the last ones are not needed
    result, events = _calibrate(cache, distances, tolerance=0.49)
    visited = 1 + len(result.record["distances_um"])
    left_out = 1 + len(distances) - visited
    assert left_out > 0, "the sweep did not stop early"
    assert result.record["computed"] + result.record["from_cache"] == visited
    assert result.record["from_cache"] >= 3  # the first test's points
    *before, last = events
    assert {total for _, total, _ in before} == {1 + len(distances)}  # the plan, unchanged while it runs
    assert [d for d, _, _ in before][-1] == visited and all(d < total for d, total, _ in before)
    assert last[:2] == (visited, visited)
    assert last[2] == f"psi reached 1 at {result.record['distances_um'][-1]:g} µm: {left_out} planned points not needed"
