"""The rung choice rests on the measured error table (cellmap/data/fidelity_errors.csv)."""

import pytest

from cellmap.calibration import CalibrationSpec
from cellmap.core.scene import Inflow
from cellmap.fidelity import TOP_RUNG, choose_rung, read_error_table


def _spec(v, e, dim=2):
    return CalibrationSpec(dim=dim, young_pa=e, inflow=Inflow("at-height", v, 10.0))


def test_the_measured_table_shows_the_physics_of_the_ladder():
    rows = [r for r in read_error_table() if r["dim"] == 2]
    assert {r["rung"] for r in rows} >= {TOP_RUNG, "stokes/linear/one-way"}
    assert all(r["psi_mis_error_max"] == 0.0 for r in rows if r["rung"] == TOP_RUNG)
    stokes = sorted((r["reynolds_cell"], r["psi_mis_error_max"]) for r in rows
                    if r["rung"] == "stokes/linear/one-way" and r["young_pa"] == 10e3)
    errors = [e for _, e in stokes]
    assert errors == sorted(errors) and errors[-1] > 10 * errors[0]  # inertia matters more at higher Re
    ns = {r["young_pa"]: r["psi_mis_error_max"] for r in rows
          if r["rung"] == "navier-stokes/linear/one-way" and r["velocity_at_10um_m_s"] == 0.2}
    assert ns[625.0] > 5 * ns[10e3]  # soft cells at high load need the deformation


def test_the_3d_rows_grow_with_softness_and_stay_within_the_2d_rows_at_the_same_load():
    rows = read_error_table()
    three = [r for r in rows if r["dim"] == 3]
    assert {r["rung"] for r in three} == {TOP_RUNG, "stokes/linear/one-way", "navier-stokes/linear/one-way",
                                          "navier-stokes/neo-hookean/one-way"}
    velocities = {r["velocity_at_10um_m_s"] for r in three}
    assert {0.2, 0.05, 0.02, 0.005} <= velocities  # the source's flow and three below it
    stokes = {r["velocity_at_10um_m_s"]: r["psi_mis_error_max"] for r in three
              if r["rung"] == "stokes/linear/one-way" and r["young_pa"] == 10e3}
    assert stokes[0.005] < stokes[0.02] < stokes[0.05] < stokes[0.2]  # in 3D too, inertia matters more at higher Re
    for rung in ("navier-stokes/linear/one-way", "navier-stokes/neo-hookean/one-way"):
        soft_over_stiff = {}
        for v in velocities:  # at one flow, softer cells: further off
            by_e = sorted((r["young_pa"], r["psi_mis_error_max"]) for r in three
                          if r["rung"] == rung and r["velocity_at_10um_m_s"] == v)
            errors = [e for _, e in by_e]
            assert errors == sorted(errors, reverse=True)
            soft_over_stiff[v] = dict(by_e)[625.0] / dict(by_e)[10e3]  # the two E measured at every flow
        # the softest cell's lead grows with the load (the deformation): 2.5-29x for linear one-way, 16-25x for
        # Neo-Hookean one-way from 0.005 to 0.2 m/s (at low flow a small E-independent part is left)
        ratios = [soft_over_stiff[v] for v in sorted(soft_over_stiff)]
        assert ratios == sorted(ratios) and soft_over_stiff[0.2] > 10
    two = {(r["rung"], r["velocity_at_10um_m_s"], r["young_pa"]): r["psi_mis_error_max"] for r in rows
           if r["dim"] == 2}
    shared = [(r, two[(r["rung"], r["velocity_at_10um_m_s"], r["young_pa"])]) for r in three
              if (r["rung"], r["velocity_at_10um_m_s"], r["young_pa"]) in two]
    assert len(shared) >= 8  # the loads both dimensions measured: the 2D error bounds the 3D one
    assert all(r["psi_mis_error_max"] <= bound for r, bound in shared)


def test_the_lowest_rung_within_the_tolerance_answers():
    assert choose_rung(_spec(0.001, 10e3), tolerance=0.01)["rung"] == "stokes/linear/one-way"
    headline = choose_rung(_spec(0.2, 10e3), tolerance=0.01)
    assert headline["rung"] == "navier-stokes/linear/one-way"
    assert "measured" in headline["why"] and headline["estimated_error"] <= 0.01
    assert choose_rung(_spec(0.2, 1e3), tolerance=0.01)["rung"] == TOP_RUNG
    # measured at 625 Pa, 0.2 m/s: linear one-way is 0.052 off the top rung, Neo-Hookean one-way 0.028
    assert choose_rung(_spec(0.2, 1e3), tolerance=0.05)["rung"] == "navier-stokes/neo-hookean/one-way"
    assert choose_rung(_spec(0.2, 2e3), tolerance=0.06)["rung"] == "navier-stokes/linear/one-way"
    # a load beyond everything measured gets the top rung, and says why
    beyond = choose_rung(_spec(1.0, 10e3), tolerance=0.01)
    assert beyond["rung"] == TOP_RUNG and "no lower rung" in beyond["why"]


def test_a_3d_scene_reads_the_least_severe_covering_row_its_own_dimension_first_at_one_load():
    def row(dim, rung, re, strain, error):
        return {"rung": rung, "dim": dim, "shape": "hemisphere", "mesh": "coarse", "velocity_at_10um_m_s": 0.0,
                "young_pa": 0.0, "reynolds_cell": re, "strain_estimate": strain, "psi_mis_error_max": error,
                "psi_mis_top_min": 0.8, "wall_time_s_per_point": 1.0}

    stokes, linear = "stokes/linear/one-way", "navier-stokes/linear/one-way"
    table = [row(3, stokes, 3.0, 0.01, 0.004), row(3, linear, 3.0, 0.01, 0.0),
             row(2, stokes, 3.0, 0.01, 0.03), row(2, stokes, 10.0, 0.01, 0.2), row(2, linear, 10.0, 0.01, 0.009)]
    load = _spec(0.2, 10e3, dim=3)  # Re 2.87, strain 1.4e-4: inside the 3D rows
    inside = choose_rung(load, tolerance=0.01, table=table)
    assert inside["rung"] == stokes and inside["estimated_error"] == 0.004 and "3D rows" in inside["why"]
    # the 2D rows alone would not let Stokes answer at this load
    assert choose_rung(_spec(0.2, 10e3, dim=2), tolerance=0.01, table=table)["rung"] == linear
    beyond = choose_rung(_spec(0.4, 10e3, dim=3), tolerance=0.01, table=table)  # Re 5.7: no 3D row covers it
    assert beyond["rung"] == linear and beyond["estimated_error"] == 0.009
    assert "2D rows, which bound the 3D errors" in beyond["why"]
    # a 2D row at a less severe load than every 3D row bounds a gentle 3D scene more tightly
    gentle = [*table, row(2, stokes, 0.5, 0.001, 0.002)]
    low = choose_rung(_spec(0.02, 10e3, dim=3), tolerance=0.01, table=gentle)  # Re 0.29
    assert low["rung"] == stokes and low["estimated_error"] == 0.002 and "2D rows" in low["why"]


def test_an_asked_for_rung_is_used_and_recorded():
    choice = choose_rung(_spec(0.2, 10e3), requested="stokes/linear/one-way")
    assert choice["rung"] == "stokes/linear/one-way" and "asked for" in choice["why"]
    with pytest.raises(ValueError, match="fidelity"):
        choose_rung(_spec(0.2, 10e3), requested="fast")


@pytest.mark.parametrize("tolerance", [0.01, 0.05])
def test_auto_chooses_the_cheapest_rung_measured_within_tolerance_at_every_measured_load(tolerance):
    """At each load of the 2D table (examples/repro_10_fidelity_2d.py), auto takes the first rung of the ladder
    whose measured error there is within the tolerance, and every cheaper rung's measured error is not."""
    from cellmap.calibration import RUNG_ORDER

    rows = [r for r in read_error_table() if int(r["dim"]) == 2]
    loads = sorted({(r["velocity_at_10um_m_s"], r["young_pa"]) for r in rows})
    assert len(loads) >= 6
    chosen = set()
    for v, e in loads:
        errors = {r["rung"]: r["psi_mis_error_max"] for r in rows
                  if (r["velocity_at_10um_m_s"], r["young_pa"]) == (v, e)}
        choice = choose_rung(_spec(v, e), tolerance=tolerance, table=rows)
        position = RUNG_ORDER.index(choice["rung"])
        assert all(errors.get(rung, 1.0) > tolerance for rung in RUNG_ORDER[:position]), (v, e, choice["why"])
        assert errors[choice["rung"]] <= tolerance
        chosen.add(choice["rung"])
    assert len(chosen) >= 2  # the table separates the loads: no single rung answers every scene


@pytest.mark.parametrize("tolerance", [0.01, 0.05])
def test_a_3d_scene_at_a_load_with_every_rung_in_3d_reads_its_rung_from_the_3d_rows(tolerance):
    """At each load where the 3D table has every rung (examples/repro_13_fidelity_3d.py: 0.2 m/s at seven E,
    0.05, 0.02, 0.01 and 0.005 m/s at 625 Pa and 10 kPa), auto for a 3D scene takes the cheapest rung whose
    measured 3D error there is within the tolerance, and says it read the 3D rows."""
    from cellmap.calibration import RUNG_ORDER

    three = [r for r in read_error_table() if int(r["dim"]) == 3]
    errors: dict = {}
    for r in three:
        errors.setdefault((r["velocity_at_10um_m_s"], r["young_pa"]), {})[r["rung"]] = r["psi_mis_error_max"]
    complete = sorted(load for load, by_rung in errors.items() if set(by_rung) == set(RUNG_ORDER))
    assert {(v, e) for v in (0.005, 0.01, 0.02, 0.05) for e in (625.0, 10e3)} <= set(complete) and len(complete) >= 15
    for v, e in complete:
        choice = choose_rung(_spec(v, e, dim=3), tolerance=tolerance)
        position = RUNG_ORDER.index(choice["rung"])
        assert "3D rows of the table" in choice["why"], (v, e, choice["why"])
        assert choice["estimated_error"] == errors[(v, e)][choice["rung"]] <= tolerance
        assert all(errors[(v, e)][rung] > tolerance for rung in RUNG_ORDER[:position]), (v, e, choice["why"])
    # at 0.02 m/s (Re 0.29) Stokes is 0.014 off in 3D: out at 1 %, in at 5 %; a 3D scene between the 2D
    # table's 0.01 m/s and the 3D 0.02 m/s rows reads the latter
    low = choose_rung(_spec(0.015, 10e3, dim=3), tolerance=tolerance)
    assert "3D rows" in low["why"] and "Re 0.287" in low["why"]
    assert low["rung"] == ("navier-stokes/linear/one-way" if tolerance == 0.01 else "stokes/linear/one-way")
    # at 0.005 m/s (Re 0.072) Stokes is 0.004 off in 3D: a 3D scene there takes it at 1 % from the 3D rows,
    # where the 2D rows (Stokes 0.032 at 0.01 m/s) had ruled it out; likewise at 0.01 m/s (0.0077)
    slow = choose_rung(_spec(0.004, 625.0, dim=3), tolerance=0.01)
    assert slow["rung"] == "stokes/linear/one-way" and "3D rows" in slow["why"] and "Re 0.0718" in slow["why"]
