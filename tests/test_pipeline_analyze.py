"""`cellmap analyze` end to end on the example image and on BBBC039, with the embedded default map."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from cellmap.pipeline import AnalyzeError, analyze, embedded_maps, load_calibrated_map

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def example_image(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("example")
    subprocess.run([sys.executable, str(ROOT / "examples" / "make_example_image.py"), str(folder / "example.tif")],
                   check=True, capture_output=True)
    return folder / "example.tif"


def _run(args, **kw):
    return subprocess.run([sys.executable, "-m", "cellmap.cli", *args], cwd=ROOT, capture_output=True, text=True, **kw)


def test_an_embedded_full_circle_map_with_its_record_ships():
    full = [p for p in embedded_maps() if load_calibrated_map(p)[0].covers_full_circle]
    assert full, "the package must ship a 3D map that covers every angle"
    pmap, record = load_calibrated_map(full[0])
    assert record["command"].startswith("cellmap calibrate --dim 3")
    assert record["isolated"]["mises_mean_pa"] > 0


def test_analyze_writes_table_overlays_and_run_record(example_image, tmp_path):
    out = tmp_path / "out"
    done = _run(["analyze", str(example_image), "--no-simulate", "--json", "-o", str(out)], check=True)
    summary = json.loads(done.stdout)
    assert sorted(p.name for p in out.iterdir()) == ["cells.csv", "cells.csv.json", "overlay.png", "overlay.svg",
                                                     "run.json"]
    cells = pd.read_csv(out / "cells.csv")
    run = json.loads((out / "run.json").read_text())
    assert len(cells) == summary["n_cells"] > 20
    assert run["inputs"]["pixel_size_source"] == "imagej" and run["inputs"]["pixel_size_um"] == pytest.approx(0.65)
    assert len(run["inputs"]["image_sha256"]) == 64
    assert run["pair_data"]["source"].startswith("embedded: pair_map_3d")
    assert run["pair_data"]["rung"] and run["pair_data"]["rung_why"]
    assert run["pair_data"]["calibration_keys"] and run["pair_data"]["calibration_command"]
    assert set(run["timings"]) >= {"read_s", "segment_measure_s", "psi_s", "overlay_s", "total_s"}
    ok = cells["psi"].notna()
    assert ok.any()
    assert (cells.loc[ok, "psi"] > 0).all() and (cells.loc[ok, "psi"] <= 1.05).all()
    iso = run["summary"]["isolated_stress_pa"]
    assert run["summary"]["measurand"] == "psi_mis" and run["summary"]["stress"]["unit"] == "Pa"
    np.testing.assert_allclose(cells.loc[ok, "effective_mises_stress_pa"],
                               cells.loc[ok, "psi"] * cells.loc[ok, "isolated_mises_stress_pa"], rtol=1e-5)
    # cells of the map's own size at the map's flow: the map's isolated stress; smaller (crowded) cells have
    # their own Re, and with it their own σ/τ
    own = ok & (cells["footprint_radius_um"] == 10)
    used = [p for p in embedded_maps() if p.name in run["pair_data"]["source"]]
    np.testing.assert_allclose(cells.loc[own, "isolated_mises_stress_pa"],
                               load_calibrated_map(used[0])[1]["isolated"]["mises_mean_pa"], rtol=1e-5)
    assert iso == pytest.approx(float(cells["isolated_mises_stress_pa"].median()))
    # every cell says which model answered it; the example's two overlapping pairs are crowded, not blanks
    assert set(cells["psi_model"]) <= {"pair-rules", "crowded"} and (cells["psi_model"] == "crowded").sum() >= 2
    assert cells["psi"].notna().all() and summary["n_without_psi"] == 0
    assert summary["psi_models"] == cells["psi_model"].value_counts().to_dict()
    crowded = cells["psi_model"] == "crowded"
    assert (cells.loc[crowded, "footprint_radius_um"] < 10).any()
    assert (cells.loc[~crowded, "footprint_radius_um"] == 10).all()
    assert cells["density_per_mm2"].gt(0).all() and cells["psi_density"].between(0, 1.05).all()
    assert summary["footprint_source"] == "shape preset hemisphere"
    # the aligned rows of the example are shielded: some cell is clearly influenced
    assert (cells.loc[ok, "psi"] < 0.95).any()


def test_the_warm_path_never_imports_dolfinx(example_image, tmp_path):
    code = ("import sys; from cellmap.cli import main; "
            f"rc = main(['analyze', {str(example_image)!r}, '--no-simulate', '-o', {str(tmp_path / 'o')!r}]); "
            "assert rc == 0, rc; bad = [m for m in ('dolfinx', 'gmsh', 'petsc4py') if m in sys.modules]; "
            "assert not bad, bad; print('clean')")
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0 and "clean" in done.stdout, done.stderr


def test_a_scene_the_map_was_not_made_for_warns_how_far_off(example_image, tmp_path):
    """A flow beyond the embedded data (2 m/s mean: Re about 11 at 10 µm, above the family's 3.08)."""
    out = tmp_path / "o"
    done = _run(["analyze", str(example_image), "--no-simulate", "--velocity-mean-m-s", "2", "-o", str(out)],
                check=True)
    assert "warning: pair data not made for this scene" in done.stderr and "m/s" in done.stderr
    run = json.loads((out / "run.json").read_text())
    assert "velocity_mean_m_s" in run["pair_data"]["mismatch"]
    assert run["summary"]["warnings"]


def test_bigger_footprints_from_the_user_are_limited_by_more_neighbours_and_say_how_far_off(example_image, tmp_path):
    said = []
    small = analyze(example_image, tmp_path / "a", no_simulate=True, say=lambda s: None)
    big = analyze(example_image, tmp_path / "b", no_simulate=True, cell_radius_um=25.0, say=said.append)
    assert big["footprint_source"] == "user (--cell-radius-um)"
    assert big["n_footprints_limited"] > small["n_footprints_limited"] and big["n_without_psi"] == 0
    cells = pd.read_csv(tmp_path / "b" / "cells.csv")
    # read from the 10 µm map in units of radius: the cells' Re is not the map's, and the output says so
    assert (cells["reynolds_cell"] != cells["reynolds_pair_data"]).any()
    assert any("another cell Reynolds number" in line for line in said)
    auto = analyze(example_image, tmp_path / "c", no_simulate=True, shape="auto", say=lambda s: None)
    assert "nuclei" in auto["footprint_source"] and "positions, not footprints" in auto["footprint_source"]


def test_a_failure_leaves_the_output_folder_as_it_was(tmp_path, example_image):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("earlier run")
    bad = tmp_path / "bad.tif"
    bad.write_bytes(b"not an image at all")
    done = _run(["analyze", str(bad), "--no-simulate", "-o", str(out)])
    assert done.returncode == 1 and done.stderr.startswith("cellmap analyze: error:")
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    # a failure after segmentation (an unknown pair map) leaves no temporary folder either
    with pytest.raises(Exception):
        analyze(example_image, out, pair_map_path=str(tmp_path / "missing.csv"), say=lambda s: None)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.tif", "out"]
    assert [p.name for p in out.iterdir()] == ["keep.txt"]


def test_unknown_rule_is_a_clear_error(example_image, tmp_path):
    with pytest.raises(AnalyzeError, match="unknown rule"):
        analyze(example_image, tmp_path / "x", rule="sum", no_simulate=True)


@pytest.mark.data
def test_analyze_a_bbbc039_image(shared_data, tmp_path):
    image = shared_data / "bbbc039" / "images" / "A02_s1.tif"
    summary = analyze(image, tmp_path / "o", no_simulate=True, say=lambda s: None)
    assert summary["pixel_size_um"] == pytest.approx(0.645) and summary["pixel_size_source"] == "metamorph"
    assert 69 <= summary["n_cells"] <= 231 * 1.3
    assert summary["n_influenced"] + summary["n_isolated"] + summary["n_without_psi"] == summary["n_cells"]
    assert summary["n_without_psi"] == 0  # the crowded model answers the dense cells


def test_a_cold_scene_says_what_it_must_compute_and_how_long_before_it_starts(example_image, tmp_path):
    # 0.5 m/s at 10 µm: Re 7.7 at 10 µm, beyond the embedded family (0-3.08)
    proc = subprocess.Popen([sys.executable, "-m", "cellmap.cli", "analyze", str(example_image),
                             "--velocity-at-height-m-s", "0.5", "--cache-dir", str(tmp_path / "cache"), "--workers",
                             "1", "-o", str(tmp_path / "o")], cwd=ROOT, stderr=subprocess.PIPE,
                            stdout=subprocess.DEVNULL, text=True)
    try:
        line = ""
        for line in proc.stderr:
            if "calibrating" in line:
                break
    finally:
        proc.kill()
        proc.wait()
        proc.stderr.close()
    assert "no pair data for this scene" in line
    assert "points to compute" in line and " min at " in line and "s per point" in line
    assert not (tmp_path / "o").exists()  # nothing written before the work is done


# ----------------------------------------------------------------------------------------------------
# the steps of analyze, one at a time
# ----------------------------------------------------------------------------------------------------


def test_settings_check_the_rule_and_name_the_parameter():
    from cellmap.pipeline import AnalysisSettings

    with pytest.raises(AnalyzeError, match="unknown rule 'sum'") as caught:
        AnalysisSettings(rule="sum")
    assert caught.value.parameters == ("rule",)
    assert AnalysisSettings(shape="auto").pair_shape == "hemisphere"


def test_pair_data_request_is_the_scene_as_a_3d_calibration_spec():
    from cellmap.pipeline import AnalysisSettings, pair_data_request
    from cellmap.core.scene import Inflow

    spec = pair_data_request(AnalysisSettings(shape="high-ellipsoid", young_pa=2e3, inflow=Inflow("mean", 0.05)))
    assert (spec.dim, spec.shape, spec.young_pa, spec.velocity_mean_m_s()) == (3, "high ellipsoid", 2e3, 0.05)


def test_pair_data_source_says_where_the_map_came_from(tmp_path):
    import hashlib

    from cellmap.pipeline import PairDataSource

    csv = tmp_path / "m.csv"
    csv.write_text("d_um\n")
    assert str(PairDataSource("given", str(csv))) == f"given: {csv}"
    assert str(PairDataSource("embedded", str(csv))) == "embedded: m.csv"
    assert str(PairDataSource("embedded-nearest", str(csv))) == "embedded (nearest, --no-simulate): m.csv"
    assert str(PairDataSource("calibrated")) == "calibrated now (cache)"
    assert PairDataSource("embedded", str(csv)).csv_sha256() == hashlib.sha256(b"d_um\n").hexdigest()
    assert PairDataSource("calibrated").csv_sha256() is None
    with pytest.raises(AnalyzeError):
        PairDataSource("guessed")


def test_find_pair_data_takes_the_embedded_map_made_for_the_scene_or_the_nearest():
    from cellmap.pipeline import AnalysisSettings, find_pair_data, pair_data_request
    from cellmap.core.scene import Inflow

    exact = find_pair_data(pair_data_request(AnalysisSettings()), AnalysisSettings(), say=print)
    assert exact.source.kind == "embedded" and exact.mismatch == {} and exact.computed_points == 0
    # a flow in the family's range of Re: the family answers it, nothing off
    slow = AnalysisSettings(inflow=Inflow("mean", 0.05), no_simulate=True)
    covered = find_pair_data(pair_data_request(slow), slow, say=print)
    if _embedded_family_present():
        assert covered.source.kind == "embedded" and covered.mismatch == {} and covered.family is not None
    # beyond it (2 m/s mean: Re about 11 at 10 µm): the nearest map, and how far off
    fast = AnalysisSettings(inflow=Inflow("mean", 2.0), no_simulate=True)
    nearest = find_pair_data(pair_data_request(fast), fast, say=print)
    assert nearest.source.kind == "embedded-nearest" and set(nearest.mismatch) == {"velocity_mean_m_s"}


def test_footprints_say_where_they_came_from_and_warn_for_nuclei():
    from cellmap.pipeline import footprints

    cells = pd.DataFrame({"radius_um": [3.0, 4.0]})
    user = footprints(cells, shape="auto", cell_radius_um=12.0, method="nuclei")
    assert user.radius_um.tolist() == [12.0, 12.0] and user.warning is None
    nuclei = footprints(cells, shape="auto", cell_radius_um=None, method="nuclei")
    assert nuclei.radius_um.tolist() == [3.0, 4.0] and nuclei.warning == nuclei.source
    phase = footprints(cells, shape="auto", cell_radius_um=None, method="phase")
    assert phase.warning is None and "equal-area radius" in phase.source
    preset = footprints(cells, shape="hemisphere", cell_radius_um=None, method="nuclei")
    assert preset.radius_um.tolist() == [10.0, 10.0] and preset.source == "shape preset hemisphere"


def test_compute_psi_answers_crowded_cells_and_leaves_overlaps_without_psi():
    from cellmap.pipeline import PairData, PairDataSource, compute_psi
    from cellmap.models import synthetic_pair_map

    pmap = synthetic_pair_map(d_min_um=21.0, d_max_um=80.0)
    record = {"flow": {"wall_shear_stress_pa": 14.8}, "isolated": {"mises_mean_pa": 100.0}}
    data = PairData(pair_map=pmap, record=record, source=PairDataSource(kind="given", path="synthetic"),
                    mismatch={}, computed_points=0)
    xy = np.array([[10.0, 50.0], [24.0, 50.0], [200.0, 50.0], [202.0, 50.0], [300.0, 50.0]])
    result = compute_psi(xy, np.full(5, 10.0), data, bounds_um=(0, 0, 400, 100), flow_angle_deg=0.0, threshold=0.95,
                         rule="nearest", wall_shear_stress_pa=14.8)
    assert result.layer.psi_model.tolist()[:2] == ["crowded", "crowded"]
    assert result.layer.psi_model[2].startswith("none: overlaps") and np.isnan(result.psi[2:4]).all()
    assert np.isfinite(result.psi[[0, 1, 4]]).all()
    # the crowded cells are smaller, so their Re is lower than the map's; the lone cell's is the map's
    assert (result.reynolds_cell[:2] < result.reynolds_pair_data[:2]).all()
    assert result.reynolds_cell[4] == pytest.approx(result.reynolds_pair_data[4])

def test_the_effective_stress_follows_the_flow_and_the_measurand(example_image, tmp_path):
    """A map given alone is read as calibrated, its isolated stress carried to the scene's flow in proportion to
    the wall shear stress; another measurand gives its own ψ and its own stress, in Pa or dyn/cm²."""
    the_map = [p for p in embedded_maps() if "3d_hemisphere_default" in p.name][0]
    record = load_calibrated_map(the_map)[1]
    runs = {}
    for name, extra in {"default": [], "slow": ["--wall-shear-stress-pa", "1.5"],
                        "ap": ["--measurand", "psi_sz_ap", "--stress-unit", "dyn_cm2"]}.items():
        out = tmp_path / name
        _run(["analyze", str(example_image), "--no-simulate", "--pair-map", str(the_map), "-o", str(out), *extra],
             check=True)
        runs[name] = (pd.read_csv(out / "cells.csv"), json.loads((out / "run.json").read_text()))
    (base, base_run), (slow, slow_run), (ap, ap_run) = runs["default"], runs["slow"], runs["ap"]
    assert base_run["pair_data"]["family"] is None  # a given map is read alone
    tau = base_run["scene"]["flow"]["wall_shear_stress_pa"]
    np.testing.assert_allclose(slow["psi"], base["psi"])  # the same map read at the same places
    np.testing.assert_allclose(base["isolated_mises_stress_pa"], record["isolated"]["mises_mean_pa"], rtol=1e-6)
    np.testing.assert_allclose(slow["isolated_mises_stress_pa"], base["isolated_mises_stress_pa"] * 1.5 / tau,
                               rtol=1e-6)
    np.testing.assert_allclose(slow["effective_mises_stress_pa"], base["effective_mises_stress_pa"] * 1.5 / tau,
                               rtol=1e-6)
    # ψ of σzz at the anterior point is not ψ_Mis, and its stress is σzz,AP of the isolated cell, in dyn/cm²
    assert ap_run["summary"]["measurand"] == "psi_sz_ap" and ap_run["summary"]["stress"]["unit"] == "dyn/cm²"
    assert not np.allclose(ap["psi"], base["psi"])
    np.testing.assert_allclose(ap["isolated_sigma_zz_ap_dyn_cm2"], 10 * record["isolated"]["sigma_zz_ap_pa"],
                               rtol=1e-6)
    np.testing.assert_allclose(ap["effective_sigma_zz_ap_dyn_cm2"], ap["psi"] * ap["isolated_sigma_zz_ap_dyn_cm2"],
                               rtol=1e-6)
    assert "effective_mises_stress_pa" not in ap.columns


def test_the_wall_shear_stress_of_a_hemisphere_is_read_from_the_hemispheres_own_coarse_family(example_image,
                                                                                               tmp_path):
    out = tmp_path / "o"  # the default-mesh map holds no psi_wall_shear_stress; the coarse hemisphere family does
    done = _run(["analyze", str(example_image), "--no-simulate", "--measurand", "psi_wall_shear_stress",
                 "-o", str(out)], check=True)
    assert "not made for this scene" not in done.stderr
    run = json.loads((out / "run.json").read_text())
    assert not run["pair_data"]["mismatch"]
    assert run["pair_data"]["family"]["index"] == "family_3d_hemisphere-coarse.json"
    assert run["pair_data"]["source"] == "embedded: pair_map_3d_hemisphere_coarse.csv"
    assert run["summary"]["stress"]["kind"] == "wall_shear_stress"
    cells = pd.read_csv(out / "cells.csv")
    assert cells["psi"].notna().all()


def test_of_two_embedded_maps_of_one_scene_the_finer_mesh_answers():
    from cellmap.pipeline import AnalysisSettings, find_pair_data, pair_data_request

    settings = AnalysisSettings(no_simulate=True)  # hemisphere at the source's flow: a default and a coarse family
    found = find_pair_data(pair_data_request(settings), settings, say=lambda line: None)
    assert Path(found.source.path).name == "pair_map_3d_hemisphere_default.csv" and not found.mismatch


def test_a_measurand_the_scenes_maps_lack_is_read_from_another_shape_only_with_the_mismatch_said(monkeypatch):
    from cellmap import pipeline
    from cellmap.pipeline import AnalysisSettings, find_pair_data, pair_data_request

    without_own = [p for p in embedded_maps() if "hemisphere_coarse" not in p.name]
    monkeypatch.setattr(pipeline, "embedded_maps", lambda: without_own)
    settings = AnalysisSettings(no_simulate=True, measurand="psi_wall_shear_stress")
    found = find_pair_data(pair_data_request(settings), settings, say=lambda line: None)
    assert found.source.kind == "embedded-nearest" and "vs scene hemisphere" in found.mismatch["shape"]


def test_a_measurand_no_embedded_map_holds_is_refused_without_the_solver(monkeypatch):
    from cellmap import pipeline
    from cellmap.pipeline import AnalysisSettings, AnalyzeError, find_pair_data, pair_data_request

    without_it = [p for p in embedded_maps() if "psi_wall_shear_stress" not in p.read_text().splitlines()[0]]
    monkeypatch.setattr(pipeline, "embedded_maps", lambda: without_it)
    settings = AnalysisSettings(no_simulate=True, measurand="psi_wall_shear_stress")
    with pytest.raises(AnalyzeError, match="psi_wall_shear_stress to fall back on with no_simulate"):
        find_pair_data(pair_data_request(settings), settings, say=lambda line: None)


def _embedded_family_present() -> bool:
    from cellmap.pipeline import FAMILY_DIR

    return any(FAMILY_DIR.glob("family_*.json"))


@pytest.mark.skipif(not _embedded_family_present(), reason="no embedded pair-map family in this checkout")
@pytest.mark.parametrize("shape", ["hemisphere", "sphere", "high-ellipsoid", "flat-ellipsoid"])
def test_a_physiological_flow_is_read_from_the_family_at_each_cells_own_reynolds_number(example_image, tmp_path,
                                                                                      shape):
    """At 1 Pa no embedded map was made for the flow, yet the family answers every cell at its own Re (no
    calibration, no warning about Re), and the isolated stress is the family's σ/τ at that Re times 1 Pa."""
    out = tmp_path / "o"
    done = _run(["analyze", str(example_image), "--no-simulate", "--wall-shear-stress-pa", "1", "--shape", shape,
                 "-o", str(out)], check=True)
    cells = pd.read_csv(out / "cells.csv")
    run = json.loads((out / "run.json").read_text())
    family = run["pair_data"]["family"]
    assert family and family["reynolds_range"][0] == 0.0
    assert not run["pair_data"]["mismatch"] and "another cell Reynolds number" not in done.stderr
    ok = cells["psi"].notna()
    assert ok.all()
    np.testing.assert_allclose(cells.loc[ok, "reynolds_pair_data"], cells.loc[ok, "reynolds_cell"], rtol=1e-6)
    # the isolated cell's σ/τ, linear in Re between the members' records, times the scene's 1 Pa
    from cellmap.pipeline import FAMILY_DIR

    index = json.loads((FAMILY_DIR / family["index"]).read_text())
    assert index["shape"] == shape.replace("-", " ")
    # 1 Pa: Re ≈ 0.21 on 10 µm footprints, ∝ r² (the sphere's 7.95 µm: 0.13; the high ellipsoid's 14.1 µm: 0.42;
    # the flat one's 20 µm: 0.83)
    assert cells["reynolds_cell"].max() < 0.25 * (index["footprint_radius_um"] / 10.0) ** 2
    per_tau = []
    for m in sorted(index["members"], key=lambda m: m["reynolds"]):
        record = load_calibrated_map(FAMILY_DIR / m["map"])[1]
        per_tau.append(record["isolated"]["mises_mean_pa"] / record["flow"]["wall_shear_stress_pa"])
    nodes = np.array([m["reynolds"] for m in sorted(index["members"], key=lambda m: m["reynolds"])])
    x = cells["reynolds_cell"].to_numpy()
    if index.get("interpolation") == "log1p_re":
        x, nodes = np.log1p(x), np.log1p(nodes)
    expected = np.interp(x, nodes, per_tau)
    np.testing.assert_allclose(cells["isolated_mises_stress_pa"], expected * 1.0, rtol=1e-5)
    assert per_tau[0] != pytest.approx(per_tau[-1], rel=1e-3)  # the members differ: the Re matters
