"""The reproduction scripts of issue 15 (examples/repro_*.py) run in their --quick mode and say what they should.

Each runs as a user runs it (a subprocess, its own outputs in a temporary folder, a temporary result cache).
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"


def run_script(name: str, out: Path, *extra: str, cache: Path | None = None) -> None:
    env = os.environ | {"CELLMAP_CACHE_DIR": str(cache or out / "cache"), "MPLBACKEND": "Agg"}
    done = subprocess.run([sys.executable, str(EXAMPLES / name), "--quick", "--out", str(out), *extra], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=1800)
    assert done.returncode == 0, done.stderr[-3000:]


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def assert_figure(out: Path, stem: str) -> None:
    from PIL import Image

    png, pdf = out / f"{stem}.png", out / f"{stem}.pdf"
    assert pdf.read_bytes()[:5] == b"%PDF-"
    with Image.open(png) as image:
        assert round(image.info["dpi"][0]) == 300
        assert image.width > 1000


@pytest.mark.slow
def test_density_script_draws_both_diagonal_counts_and_denser_is_more_shielded(tmp_path):
    run_script("repro_08_density.py", tmp_path)
    rows = read_csv(tmp_path / "repro_08_density.csv")
    assert {r["diag_count"] for r in rows} == {"paper", "exact"}
    for count in ("paper", "exact"):
        mine = sorted((r for r in rows if r["diag_count"] == count), key=lambda r: float(r["n_per_mm2"]))
        post = [float(r["psi_mis_alpha180_at_d_mean"]) for r in mine]
        assert all(b <= a + 1e-12 for a, b in zip(post, post[1:]))  # denser grid, closer pairs, more shielding
        assert post[-1] < 0.95 and post[0] == pytest.approx(1.0)
    by = {(r["n_per_mm2"], r["diag_count"]): float(r["d_mean_um"]) for r in rows}
    assert all(by[(n, "exact")] > by[(n, "paper")] for n, _ in by)  # more diagonal pairs, longer mean distance
    assert_figure(tmp_path, "repro_08_density")


@pytest.mark.slow
@pytest.mark.data
def test_overlay_script_analyzes_a_real_nuclei_image(tmp_path, shared_data):
    run_script("repro_09_overlays.py", tmp_path)
    summary = read_csv(tmp_path / "repro_09_overlays.csv")
    cells = read_csv(tmp_path / "repro_09_bbbc039_A02_s1_cells.csv")
    assert len(summary) == 1 and int(summary[0]["n_cells"]) == len(cells) > 50
    psi = [float(c["psi"]) for c in cells]
    assert all(0 < p <= 1.0 + 1e-9 for p in psi) and min(psi) < 0.9
    assert_figure(tmp_path, "repro_09_overlays")
    assert (tmp_path / "repro_09_bbbc039_A02_s1_overlay.png").stat().st_size > 10_000


@pytest.mark.slow
def test_2d_rows_script_compares_direct_rows_with_the_rules(tmp_path):
    run_script("repro_07_2d_rows.py", tmp_path)
    pairs = {r["side"]: r for r in read_csv(tmp_path / "repro_07_2d_rows_pairs.csv")}
    # inertia at 0.2 m/s (Re ~ 3): the posterior cell is shielded far more than the anterior one (SPEC §7)
    assert float(pairs["post"]["psi_mis_direct"]) < float(pairs["ante"]["psi_mis_direct"]) - 0.1
    for side in pairs.values():  # the coarse direct pair against the embedded (default-mesh) map
        assert float(side["psi_mis_direct"]) == pytest.approx(float(side["psi_mis_map"]), abs=0.03)
    cells = read_csv(tmp_path / "repro_07_2d_rows.csv")
    assert [int(c["cell"]) for c in cells] == [1, 2, 3]
    for c in cells:
        for rule in ("product", "nearest", "critical"):
            error = float(c[f"psi_mis_{rule}"]) - float(c["psi_mis_direct"])
            assert float(c[f"psi_mis_{rule}_error"]) == pytest.approx(error)
            assert abs(error) < 0.15  # first-order superposition: errors of several per cent, not tens
    record = json.loads((tmp_path / "repro_07_2d_rows.json").read_text())
    assert record["mesh"] == "coarse" and record["quick"] is True
    assert_figure(tmp_path, "repro_07_2d_rows")


@pytest.mark.slow
def test_fidelity_script_measures_the_planes_and_auto_chooses_from_its_table(tmp_path):
    from cellmap.calibration import CalibrationSpec, RUNG_ORDER
    from cellmap.fidelity import choose_rung, read_error_table
    from cellmap.core.scene import Inflow

    run_script("repro_10_fidelity_2d.py", tmp_path)
    errors = read_csv(tmp_path / "repro_10_fidelity_2d.csv")
    stokes = sorted((float(r["reynolds_cell"]), float(r["error"])) for r in errors
                    if r["cheap"] == "stokes/linear/one-way")
    assert len(stokes) == 2 and stokes[1][1] > 3 * stokes[0][1]  # inertia: Stokes errs more at higher Re
    table = read_error_table(tmp_path / "repro_10_fidelity_2d_fidelity_errors.csv")
    assert {r["rung"] for r in table} == set(RUNG_ORDER)
    for row in table:  # auto at each measured load: the cheapest rung whose measured error there is in tolerance
        spec = CalibrationSpec(dim=2, young_pa=row["young_pa"], inflow=Inflow("at-height", row["velocity_at_10um_m_s"], 10.0))
        here = {r["rung"]: r["psi_mis_error_max"] for r in table
                if (r["velocity_at_10um_m_s"], r["young_pa"]) == (row["velocity_at_10um_m_s"], row["young_pa"])}
        chosen = choose_rung(spec, tolerance=0.01, table=table)["rung"]
        expected = next(r for r in RUNG_ORDER if here.get(r, 1.0) <= 0.01)
        assert chosen == expected
    assert_figure(tmp_path, "repro_10_fidelity_2d")


@pytest.mark.slow
def test_3d_fidelity_script_reuses_the_load_invariant_points_and_writes_its_table_rows(tmp_path):
    from cellmap.fidelity import read_error_table

    run_script("repro_13_fidelity_3d.py", tmp_path)
    points = read_csv(tmp_path / "repro_13_fidelity_3d_points.csv")
    stokes = [r for r in points if r["rung"] == "stokes/linear/one-way"]
    # Stokes with a linear one-way cell is load-invariant: one solve, the same ψ at every load it is read at
    assert len({(r["psi_ante"], r["psi_post"]) for r in stokes}) == 1 and len(stokes) >= 3
    errors = read_csv(tmp_path / "repro_13_fidelity_3d.csv")
    two_way = sorted((float(r["strain_estimate"]), float(r["error"])) for r in errors
                     if r["rich"] == "navier-stokes/neo-hookean/two-way")
    assert len(two_way) == 2 and two_way[1][1] > two_way[0][1]  # softer cells: the coupling matters more
    table = read_error_table(tmp_path / "repro_13_fidelity_3d_fidelity_errors.csv")
    assert {int(r["dim"]) for r in table} == {2} and len(table) == 2 * 4  # two loads, four rungs (quick: 2D)
    assert all(r["psi_mis_error_max"] == 0.0 for r in table if r["rung"] == "navier-stokes/neo-hookean/two-way")
    assert_figure(tmp_path, "repro_13_fidelity_3d")


@pytest.mark.slow
def test_limits_script_finds_the_gap_guard_and_the_two_way_limits(tmp_path):
    run_script("repro_11_solver_limits.py", tmp_path)
    rows = read_csv(tmp_path / "repro_11_solver_limits.csv")
    gap = {float(r["gap_um"]): r for r in rows if r["sweep"] == "gap"}
    assert gap[1.0]["converged"] == "True"
    assert "at least 0.5 µm is needed" in gap[0.25]["refused_with_guard"]  # one line naming the guard
    young = [r for r in rows if r["sweep"] == "young"]
    assert young[0]["converged"] == "True"  # 625 Pa at 0.2 m/s converges
    assert any(r["converged"] == "False" and "two-way coupling failed at E =" in r["error"] for r in young)
    assert_figure(tmp_path, "repro_11_solver_limits")


@pytest.mark.slow
def test_two_way_beyond_its_measured_limit_is_one_line_naming_the_limit(tmp_path):
    env = os.environ | {"CELLMAP_CACHE_DIR": str(tmp_path / "cache")}
    done = subprocess.run([sys.executable, "-m", "cellmap.cli", "simulate", "--dim", "2", "--cells", "0,0", "25,0",
                           "--young-pa", "150", "--fidelity", "navier-stokes/neo-hookean/two-way", "--json"],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=1800)
    assert done.returncode != 0 and done.stdout == ""
    assert "Traceback" not in done.stderr
    errors = [line for line in done.stderr.splitlines() if line.startswith("cellmap simulate: error:")]
    assert len(errors) == 1, done.stderr[-2000:]
    assert "two-way coupling failed at E = 150 Pa" in errors[0] and "E >= 625 Pa at 0.2 m/s" in errors[0]


@pytest.mark.slow
def test_distance_script_posterior_more_shielded_and_both_tend_to_one(tmp_path):
    run_script("repro_01_distance.py", tmp_path)
    rows = read_csv(tmp_path / "repro_01_distance.csv")
    up = sorted((r for r in rows if r["cell"] == "upstream"), key=lambda r: float(r["d_um"]))
    down = sorted((r for r in rows if r["cell"] == "downstream"), key=lambda r: float(r["d_um"]))
    assert float(up[0]["d_um"]) == 25.0 and float(up[-1]["d_um"]) == 80.0
    for cell in (up, down):  # shielding fades with distance (SPEC §7: ψ → 1 as d → ∞)
        psi = [float(r["psi_mis"]) for r in cell]
        assert all(b >= a - 1e-9 for a, b in zip(psi, psi[1:])) and psi[-1] > 0.97
    # inertia at Re 3: the cell in the lee is shielded more than the one in front
    assert all(float(d["psi_mis"]) < float(u["psi_mis"]) for u, d in zip(up, down))
    assert_figure(tmp_path, "repro_01_distance")


@pytest.mark.slow
def test_angle_script_is_mirror_symmetric_strongest_behind(tmp_path):
    run_script("repro_02_angle.py", tmp_path)
    rows = {float(r["alpha_deg"]): float(r["psi_mis"]) for r in read_csv(tmp_path / "repro_02_angle.csv")}
    assert all(rows[a] == pytest.approx(rows[(360.0 - a) % 360.0], abs=1e-12) for a in rows)
    assert min(rows, key=rows.get) == 180.0
    record = json.loads((tmp_path / "repro_02_angle.json").read_text())
    lo, hi = record["critical_sector_deg"]
    assert lo < 180.0 < hi and all(rows[a] >= 0.9 for a in rows if a < lo or a > hi)
    assert_figure(tmp_path, "repro_02_angle")


@pytest.mark.slow
def test_velocity_script_fore_aft_asymmetry_grows_with_velocity(tmp_path):
    run_script("repro_06_velocity.py", tmp_path)
    by = json.loads((tmp_path / "repro_06_velocity.json").read_text())["by_velocity_m_s"]
    asymmetry = [by[v]["fore_aft_difference"] for v in sorted(by, key=float)]
    assert abs(asymmetry[0]) < 0.01  # near the Stokes limit the pair is nearly fore-aft symmetric (SPEC §7)
    assert all(b > a for a, b in zip(asymmetry, asymmetry[1:]))  # inertia breaks it, more with velocity
    assert_figure(tmp_path, "repro_06_velocity")


@pytest.mark.slow
def test_shapes_script_maps_what_is_computed_and_says_what_is_not(tmp_path):
    run_script("repro_03_05_shapes.py", tmp_path)
    rows = read_csv(tmp_path / "repro_03_05_shapes.csv")
    record = json.loads((tmp_path / "repro_03_05_shapes.json").read_text())
    assert "hemisphere" in record["maps"] and set(record["maps"]) | set(record["missing"]) == {
        "sphere", "hemisphere", "high ellipsoid", "flat ellipsoid"}
    assert all("cellmap calibrate --dim 3" in command for command in record["missing"].values())
    hemi = {(float(r["d_um"]), float(r["alpha_deg"])): r for r in rows if r["shape"] == "hemisphere"}
    # mirror symmetry, the strongest shielding behind the neighbour, and the state from the threshold
    assert all(hemi[(d, a)]["psi_mis"] == hemi[(d, (360.0 - a) % 360.0)]["psi_mis"] for d, a in hemi)
    near = [k for k in hemi if k[0] == 25.0]
    assert min(near, key=lambda k: float(hemi[k]["psi_mis"]))[1] == 180.0
    assert all((r["state"] == "influenced") == (float(r["psi_mis"]) < 0.97) for r in hemi.values()
               if float(r["d_um"]) >= 21.0)
    assert all(r["state"].startswith("no data") for r in hemi.values() if float(r["d_um"]) < 21.0)
    assert_figure(tmp_path, "repro_03_05_shapes")


@pytest.mark.slow
def test_young_script_two_way_moves_psi_only_for_soft_cells(tmp_path):
    run_script("repro_04_young.py", tmp_path)
    rows = read_csv(tmp_path / "repro_04_young.csv")
    youngs = (625.0, 10000.0, 40000.0)
    rungs = ("navier-stokes/neo-hookean/two-way", "navier-stokes/neo-hookean/one-way", "navier-stokes/linear/one-way")
    assert len(rows) == len(youngs) * len(rungs) * 2  # every E, rung and cell has a row
    assert all(r["failed"] == "" for r in rows)  # 625 Pa at 0.2 m/s is inside the measured two-way limit
    by = {(float(r["young_pa"]), r["rung"], r["cell"]): r for r in rows}
    assert set(by) == {(e, rung, cell) for e in youngs for rung in rungs for cell in ("upstream", "downstream")}
    for r in rows:
        assert all(0.0 < float(r[m]) < 1.2 for m in ("psi_mis", "psi_sz_ap", "psi_sz_bp"))
    for key in by:  # inertia at Re 3: the cell in the lee is shielded, and more than the one in front
        if key[2] == "downstream":
            assert float(by[key]["psi_mis"]) < 0.9 < float(by[key[:2] + ("upstream",)]["psi_mis"])
    linear = {float(by[(e, rungs[2], "downstream")]["psi_mis"]) for e in youngs}
    assert len(linear) == 1  # linear one-way is E-invariant: one point serves every E
    assert all(float(r["solved_at_young_pa"]) == (10000.0 if r["rung"] == rungs[2] else float(r["young_pa"]))
               for r in rows)

    def coupling_effect(e):  # |two-way - one-way| of the downstream cell, the same Neo-Hookean material
        return abs(float(by[(e, rungs[0], "downstream")]["psi_mis"]) - float(by[(e, rungs[1], "downstream")]["psi_mis"]))

    assert coupling_effect(40000.0) < 0.01 and coupling_effect(625.0) > 2 * coupling_effect(40000.0)
    disp = {e: float(by[(e, rungs[0], "upstream")]["lone_displacement_max_um"]) for e in youngs}
    assert disp[625.0] > 20 * disp[40000.0] > 0  # the deformation through which E acts, ~1/E
    record = json.loads((tmp_path / "repro_04_young.json").read_text())
    assert record["quick"] is True and record["runs"] == [{"dim": 2, "mesh": "coarse", "youngs_pa": list(youngs)}]
    assert record["summary"]["2D"]["failed"] == []
    assert_figure(tmp_path, "repro_04_young")


@pytest.mark.slow
def test_young_script_mesh_check_solves_one_two_way_point_on_both_meshes_beside_the_sweep(tmp_path):
    run_script("repro_04_young.py", tmp_path, "--mesh-check-pa", "625")  # --quick: 2D coarse against default
    rows = read_csv(tmp_path / "repro_04_young_mesh_check.csv")
    assert not (tmp_path / "repro_04_young.csv").exists()  # the sweep's outputs are left alone
    two_way, linear = "navier-stokes/neo-hookean/two-way", "navier-stokes/linear/one-way"
    by = {(r["mesh"], r["rung"], r["cell"]): r for r in rows}
    assert len(rows) == 8 and set(by) == {(m, rung, c) for m in ("coarse", "default") for rung in (two_way, linear)
                                          for c in ("upstream", "downstream")}
    assert all(r["failed"] == "" and float(r["young_pa"]) == 625 for r in rows)
    for (mesh, rung, cell), row in by.items():
        for m in ("psi_mis", "psi_sz_ap", "psi_sz_bp"):
            change = float(by[("default", rung, cell)][m]) - float(by[("coarse", rung, cell)][m])
            assert float(row[f"default_minus_coarse_{m}"]) == pytest.approx(change, abs=1e-12)
        # the integral measurand is the mesh-robust one: the two meshes agree on it to well under 0.02
        assert abs(float(row["default_minus_coarse_psi_mis"])) < 0.02
    record = json.loads((tmp_path / "repro_04_young_mesh_check.json").read_text())
    assert record["dim"] == 2 and record["peak_rss_mb_this_run"] > 0 and len(record["wall_time_s"]) == 4
    for mesh in ("coarse", "default"):  # on both meshes the soft cell in the lee is shielded more than a stiff one
        assert record["two_way_minus_linear_one_way"][f"{mesh} downstream"]["psi_mis"] < 0


def test_young_script_rejects_a_bad_mesh_check_modulus(tmp_path):
    done = subprocess.run([sys.executable, str(EXAMPLES / "repro_04_young.py"), "--mesh-check-pa", "-5",
                           "--out", str(tmp_path)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode != 0 and "--mesh-check-pa must be a positive" in done.stderr
    assert not list(tmp_path.glob("repro_04_young*"))


@pytest.mark.slow
def test_2d_against_3d_script_finds_2d_far_off_behind_the_neighbour(tmp_path):
    run_script("repro_12_fidelity_2d_3d.py", tmp_path)
    rows = read_csv(tmp_path / "repro_12_fidelity_2d_3d.csv")
    bounds = {(float(b["reynolds_cell"]), b["alpha_deg"]): b
              for b in read_csv(tmp_path / "repro_12_fidelity_2d_3d_boundaries.csv")}
    reynolds = sorted({float(r["reynolds_cell"]) for r in rows})
    assert len(reynolds) == 4 and reynolds[0] == 0.0 and 3.0 < reynolds[2] < 3.2  # the 3D family's members
    # the error is the difference of the two maps' values, and both maps tend to 1 far apart
    assert all(abs(abs(float(r["psi_mis_2d"]) - float(r["psi_mis_3d"])) - float(r["error_2d"])) < 1e-12 for r in rows)
    # Stokes: fore-aft symmetric in both dimensions, so the same error for both cells
    stokes = bounds[(0.0, "0.0")], bounds[(0.0, "180.0")]
    assert abs(float(stokes[0]["error_at_25um"]) - float(stokes[1]["error_at_25um"])) < 0.005
    # with inertia the 2D wake (a cylinder's) shields the cell behind far more than the 3D one: beyond 5 %
    inertial = [b for (re, a), b in bounds.items() if re > 0 and a == "180.0"]
    assert inertial and all(float(b["error_at_25um"]) > 0.05 for b in inertial)
    assert_figure(tmp_path, "repro_12_fidelity_2d_3d")
