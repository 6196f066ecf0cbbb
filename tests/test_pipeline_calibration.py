"""Calibration: cache keys and load invariance, resumability after a kill, concurrency, Dask, embedded maps."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cellmap.cache import ResultCache
from cellmap.calibration import (PHYSICS_SCHEMA_VERSION, CalibrationError, CalibrationSpec, calibrate,
                                 load_invariance, solve_point, wetted_measure_um)
from cellmap.core.scene import Inflow
from cellmap.fsi.parallel import find_mpiexec
from cellmap.models.pair_map import PairMap

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "cellmap" / "data"


def _spec(**kw):
    base = dict(dim=2, shape="hemisphere", young_pa=10e3, inflow=Inflow("mean", 0.05),
                fidelity="navier-stokes/linear/one-way", mesh="coarsest")
    return CalibrationSpec(**(base | kw))


def test_load_invariance_follows_the_physics_of_each_rung():
    assert load_invariance("stokes/linear/one-way") | {"why": ""} == {"velocity": True, "young": True, "why": ""}
    assert load_invariance("navier-stokes/linear/one-way")["velocity"] is False
    assert load_invariance("navier-stokes/linear/one-way")["young"] is True
    assert load_invariance("navier-stokes/neo-hookean/one-way") | {"why": ""} == {"velocity": False, "young": False,
                                                                              "why": ""}
    assert load_invariance("stokes/linear/two-way")["young"] is False


def test_cache_key_drops_only_what_psi_does_not_depend_on():
    stokes_a = _spec(fidelity="stokes/linear/one-way", inflow=Inflow("mean", 0.01), young_pa=1e3)
    stokes_b = _spec(fidelity="stokes/linear/one-way", inflow=Inflow("mean", 0.2), young_pa=40e3)
    assert stokes_a.point_parameters(25.0, 0.0) == stokes_b.point_parameters(25.0, 0.0)
    assert "normalised" in stokes_a.point_parameters(25.0, 0.0)["inflow"]
    ns_a, ns_b = _spec(inflow=Inflow("mean", 0.01)), _spec(inflow=Inflow("mean", 0.2))
    assert ns_a.point_parameters(25.0, 0.0) != ns_b.point_parameters(25.0, 0.0)
    assert _spec(young_pa=1e3).point_parameters(25.0, 0.0) == _spec(young_pa=40e3).point_parameters(25.0, 0.0)
    nh_a = _spec(fidelity="ns/nh/one-way", young_pa=1e3)
    nh_b = _spec(fidelity="ns/nh/one-way", young_pa=40e3)
    assert nh_a.point_parameters(25.0, 0.0) != nh_b.point_parameters(25.0, 0.0)
    # the mesh settings are part of the key
    assert _spec(mesh="coarse").point_parameters(25.0, 0.0) != _spec().point_parameters(25.0, 0.0)


@pytest.mark.parametrize("scene_type, changed", [("Fluid", {"viscosity_pa_s": 1.0e-3}),
                                                  ("Fluid", {"density_kg_m3": 1000.0}),
                                                  ("FlowBox", {"height_um": 80.0}),
                                                  ("FlowBox", {"width_um": 300.0})])
def test_cache_key_changes_with_a_default_of_the_scene_types(monkeypatch, scene_type, changed):
    import dataclasses

    import cellmap.core.scene
    from cellmap.cache import cache_key

    spec = _spec()
    before = cache_key(spec.point_parameters(25.0, 0.0), schema_version=PHYSICS_SCHEMA_VERSION)
    cls = getattr(cellmap.core.scene, scene_type)
    defaults = {f.name: f.default for f in dataclasses.fields(cls)} | changed  # the class default, edited
    monkeypatch.setattr(cls.__init__, "__defaults__", tuple(defaults.values()))
    assert dataclasses.asdict(spec.scene(25.0, 0.0)) != {}  # the scene is still valid
    assert getattr(getattr(spec.scene(25.0, 0.0), "fluid" if scene_type == "Fluid" else "box"),
                   next(iter(changed))) == next(iter(changed.values()))
    assert cache_key(spec.point_parameters(25.0, 0.0), schema_version=PHYSICS_SCHEMA_VERSION) != before


@pytest.mark.parametrize("name", ["pair_map_2d_hemisphere_aligned", "pair_map_3d_hemisphere_default"])
def test_cache_keys_of_the_embedded_maps_are_those_of_the_current_scene_types(name):
    # the embedded maps record the cache keys of their points: the key layout must still produce them, or
    # every cached point (an hour of solver time for the 3D map) would be computed again
    from cellmap.cache import cache_key

    record = json.loads((DATA / f"{name}.calibration.json").read_text(encoding="utf-8"))
    spec = CalibrationSpec.from_dict(record["spec"])
    recomputed = {}
    for point in record["point_keys"]:
        d, a = (float(v) for v in point.split(","))
        recomputed[point] = cache_key(spec.point_parameters(d, a), schema_version=record["physics_schema_version"])
    assert recomputed == record["point_keys"]
    assert recomputed["0,0"] == record["isolated_key"]


#: Keys of points computed and cached before CalibrationSpec held an Inflow (main at 71c64fe): the 3D Stokes
#: family in /work/family/cache (0.02 m/s at 10 µm, coarse) and a 2D Navier–Stokes point given by its wall shear
#: stress. A layout change of the key would silently orphan every cached point: it must fail here, loudly.
PINNED_KEYS = [
    (dict(dim=3, mesh="coarse", fidelity="stokes/linear/one-way", inflow=Inflow("at-height", 0.02, 10.0)), (26.0, 0.0),
     "2afa4bb07e46f5bbbde1783a0f1f4ace6acf78cbbdb162a15ddff8e1e3d22e87"),
    (dict(dim=3, mesh="coarse", fidelity="stokes/linear/one-way", inflow=Inflow("at-height", 0.02, 10.0)), (0.0, 0.0),
     "8dd1a246559456a5c1fb0c0ee30e29f7c1f654eee2ef34a0f0020be422d80b65"),
    (dict(dim=2, mesh="coarsest", young_pa=5e3, inflow=Inflow("wall-shear-stress", 1.5)), (25.0, 0.0),
     "5df728efc877a8e9abcb875bcd83ce3305a9c840fc2f88afad1ff7e56fa8f8a1"),
]


@pytest.mark.parametrize("fields, point, key", PINNED_KEYS)
def test_the_cache_key_of_a_point_is_pinned_to_its_literal_value(fields, point, key):
    from cellmap.cache import cache_key
    from cellmap.calibration import physics_schema_version

    spec = CalibrationSpec(**fields)
    assert cache_key(spec.point_parameters(*point), schema_version=physics_schema_version(spec.fidelity)) == key
    again = CalibrationSpec.from_dict(json.loads(json.dumps(spec.to_dict())))  # as a worker or a record reads it
    assert cache_key(again.point_parameters(*point), schema_version=physics_schema_version(spec.fidelity)) == key


def test_a_spec_reads_back_from_the_old_flat_record_layout_and_the_new_one():
    old = {"dim": 3, "fidelity": "navier-stokes/linear/one-way", "inflow_given": "at-height", "inflow_height_um": 10.0,
           "inflow_value": 0.2, "mesh": "default", "poisson_ratio": 0.49, "shape": "hemisphere", "young_pa": 10000.0}
    spec = CalibrationSpec.from_dict(old)
    assert spec == CalibrationSpec(dim=3) and spec.inflow == Inflow("at-height", 0.2, 10.0)
    assert CalibrationSpec.from_dict(spec.to_dict()) == spec
    assert spec.to_dict()["inflow"] == {"given": "at-height", "value": 0.2, "height_um": 10.0}
    with pytest.raises(CalibrationError, match="inflow must be a cellmap.core.scene.Inflow"):
        CalibrationSpec(dim=2, inflow="0.2 m/s")
    with pytest.raises(ValueError, match="unknown key"):
        CalibrationSpec.from_dict(old | {"inflow_velocity": 1.0})


def test_wetted_measure_of_the_hemisphere_is_exact():
    from cellmap.fsi.problem import shape_preset

    hemi = shape_preset("hemisphere")
    assert wetted_measure_um(hemi, 3) == pytest.approx(2 * np.pi * 100.0, rel=1e-6)
    assert wetted_measure_um(hemi, 2) == pytest.approx(np.pi * 10.0, rel=1e-6)


def test_bad_requests_are_one_clear_error(tmp_path):
    with pytest.raises(CalibrationError, match="closer than the sweep allows"):
        calibrate(_spec(), distances_um=[5.0, 30.0], cache=ResultCache(tmp_path), progress=False)
    with pytest.raises(CalibrationError, match="0° and 180° only"):
        calibrate(_spec(), angles_deg=[0, 90, 180], cache=ResultCache(tmp_path), progress=False)


@pytest.mark.slow
def test_stokes_linear_psi_is_independent_of_load_and_stiffness():
    """The physics behind normalising velocity and E out of the key (SPEC §7)."""
    from cellmap.fsi.problem import Cell, Fidelity, Inflow, Material, MeshLevel, Scene
    from cellmap.fsi.scene import simulate

    def psi(velocity, young):
        scene = Scene(cells=(Cell(0, 0), Cell(25, 0)), dim=2, inflow=Inflow("mean", velocity),
                      material=Material(young), fidelity=Fidelity.parse("stokes/linear/one-way"),
                      mesh=MeshLevel.named("coarsest", 2))
        return [c["psi_mis"] for c in simulate(scene, progress=False)["cells"]]

    # 100x the load, 40x the stiffness: the same psi to rounding (measured 1e-14)
    a, b = psi(0.001, 1e3), psi(0.1, 40e3)
    np.testing.assert_allclose(a, b, rtol=1e-9)


def _entries(root: Path) -> dict[str, str]:
    return {p.name: p.read_text() for p in root.glob("??/*.json")}


def _calibrate_cmd(cache: Path, out: Path, distances: str) -> list[str]:
    return [sys.executable, "-m", "cellmap.cli", "calibrate", "--dim", "2", "--mesh", "coarsest", "--fidelity",
            "ns/linear/one-way", "--velocity-mean-m-s", "0.05", "--distances-um", distances, "--workers", "1",
            "--cache-dir", str(cache), "--no-progress", "--json", "-o", str(out)]


@pytest.mark.slow
def test_a_killed_calibration_resumes_without_recomputing_a_finished_point(tmp_path):
    cache = tmp_path / "cache"
    distances = "21,24,28,34,42,55,70,90,110,130"
    first = subprocess.Popen(_calibrate_cmd(cache, tmp_path / "a.csv", distances), cwd=ROOT,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    while len(_entries(cache)) < 3 and time.monotonic() < deadline and first.poll() is None:
        time.sleep(0.2)
    first.send_signal(signal.SIGKILL)
    first.wait()
    before = _entries(cache)
    assert len(before) >= 3, f"the kill came too early: {len(before)} points stored"
    assert not (tmp_path / "a.csv").exists()
    done = subprocess.run(_calibrate_cmd(cache, tmp_path / "a.csv", distances), cwd=ROOT, capture_output=True,
                          text=True, check=True)
    summary = json.loads(done.stdout)
    after = _entries(cache)
    total = len(after)
    assert summary["computed"] == total - len(before) > 0  # the kill came midway
    assert summary["from_cache"] == len(before)
    for name, text in before.items():  # no finished point was computed (or written) again
        assert after[name] == text
    pmap = PairMap.load(tmp_path / "a.csv")
    assert pmap.alpha_deg.tolist() == [0.0, 180.0]
    assert (pmap.psi["psi_mis"][:, 1] < pmap.psi["psi_mis"][:, 0]).all()  # the posterior cell is shielded more


@pytest.mark.slow
def test_two_calibrations_at_once_over_the_same_points_corrupt_nothing(tmp_path):
    cache = tmp_path / "cache"
    procs = [subprocess.Popen(_calibrate_cmd(cache, tmp_path / f"{n}.csv", "21,30"), cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True) for n in ("a", "b")]
    outs = [p.communicate(timeout=600)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0]
    a, b = PairMap.load(tmp_path / "a.csv"), PairMap.load(tmp_path / "b.csv")
    np.testing.assert_array_equal(a.psi["psi_mis"], b.psi["psi_mis"])
    entries = list(ResultCache(cache).entries())  # every entry reads back whole
    assert len(entries) == 3 and all(e.schema_version == PHYSICS_SCHEMA_VERSION for e in entries)
    assert sum(json.loads(o)["computed"] + json.loads(o)["from_cache"] for o in outs) == 6


@pytest.mark.slow
def test_calibration_on_a_dask_local_cluster(tmp_path):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        result = calibrate(_spec(), distances_um=[21.0, 30.0], tolerance=0.01, scheduler=cluster.scheduler_address,
                           cache=ResultCache(tmp_path), progress=False)
    assert result.record["computed"] == 3 and result.record["scheduler"] == cluster.scheduler_address
    local = calibrate(_spec(), distances_um=[21.0, 30.0], workers=1, cache=ResultCache(tmp_path), progress=False)
    assert local.record["computed"] == 0
    np.testing.assert_array_equal(local.pair_map.psi["psi_mis"], result.pair_map.psi["psi_mis"])


MPIEXEC = find_mpiexec()


@pytest.mark.slow
@pytest.mark.skipif(MPIEXEC is None, reason="mpiexec not found next to the Python interpreter")
def test_points_solved_under_mpiexec_give_the_serial_map(tmp_path):
    parallel = calibrate(_spec(), distances_um=[21.0, 30.0], workers=1, mpi_processes=2,
                         cache=ResultCache(tmp_path / "mpi"), progress=False)
    assert parallel.record["computed"] == 3 and parallel.record["mpi_processes"] == 2
    stored = [e for e in ResultCache(tmp_path / "mpi").entries()]
    assert len(stored) == 3 and all(e.result["mpi_processes"] == 2 for e in stored)
    serial = calibrate(_spec(), distances_um=[21.0, 30.0], workers=1, cache=ResultCache(tmp_path / "serial"),
                       progress=False)
    np.testing.assert_allclose(parallel.pair_map.psi["psi_mis"], serial.pair_map.psi["psi_mis"], rtol=1e-4)


@pytest.mark.slow
def test_the_embedded_2d_map_is_reproduced_by_the_solver():
    csv = DATA / "pair_map_2d_hemisphere_aligned.csv"
    record = json.loads((DATA / "pair_map_2d_hemisphere_aligned.calibration.json").read_text())
    assert record["command"].startswith("cellmap calibrate --dim 2")
    pmap = PairMap.load(csv)
    spec = CalibrationSpec.from_dict(record["spec"])
    tolerance = record["tolerance"]
    for d in (pmap.d_um[0], pmap.d_um[3]):
        point = solve_point(spec, float(d), 0.0)
        assert point["psi_observed"]["psi_mis"] == pytest.approx(float(pmap(d, 0.0)), abs=tolerance)
        assert point["psi_neighbour"]["psi_mis"] == pytest.approx(float(pmap(d, 180.0)), abs=tolerance)


def test_calibrate_command_rejects_bad_output_before_any_work(tmp_path):
    done = subprocess.run([sys.executable, "-m", "cellmap.cli", "calibrate", "--dim", "2", "--cache-dir", str(tmp_path),
                           "-o", str(tmp_path / "map.txt")], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 1
    assert done.stderr.strip().splitlines()[-1] == "cellmap calibrate: error: the pair map is written as MAP.csv, got map.txt"
    assert not list(tmp_path.iterdir())
    done = subprocess.run([sys.executable, "-m", "cellmap.cli", "calibrate", "--dim", "2", "--height-um", "5",
                           "--cache-dir", str(tmp_path), "-o", str(tmp_path / "m.csv")], cwd=ROOT, capture_output=True,
                          text=True)
    assert done.returncode == 1 and "--height-um goes with --velocity-at-height-m-s" in done.stderr


@pytest.mark.slow
def test_a_point_of_the_embedded_3d_map_is_reproduced_by_the_current_solver():
    """One 3D default-mesh point (pair + references, about 90 s): the headline map agrees with the solver now."""
    stem = DATA / "pair_map_3d_hemisphere_default"
    record = json.loads(stem.with_suffix(".calibration.json").read_text())
    pmap = PairMap.load(stem.with_suffix(".csv"))
    point = solve_point(CalibrationSpec.from_dict(record["spec"]), 26.0, 0.0)
    assert point["psi_observed"]["psi_mis"] == pytest.approx(float(pmap(26.0, 0.0)), abs=record["tolerance"])
    assert point["psi_neighbour"]["psi_mis"] == pytest.approx(float(pmap(26.0, 180.0)), abs=record["tolerance"])


@pytest.mark.slow
@pytest.mark.skipif(MPIEXEC is None, reason="mpiexec not found next to the Python interpreter")
def test_a_solver_failure_under_mpiexec_is_a_failed_point_not_a_crash(tmp_path):
    from cellmap.calibration import compute_point

    # a 1 Pa Neo-Hookean cell in two-way coupling really diverges, on every rank (no injection)
    spec = _spec(fidelity="navier-stokes/neo-hookean/two-way", young_pa=1.0)
    answer = compute_point(spec.to_dict(), 21.0, 0.0, str(tmp_path), mpi_processes=2)
    assert set(answer) == {"failed"} and "mpiexec -n 2" in answer["failed"]
    assert "SolverDivergedError" in answer["failed"] or "InvertedElementError" in answer["failed"]
    assert not list(ResultCache(tmp_path).entries())  # nothing cached: a later run tries it again


def test_a_map_records_the_radius_the_image_sees_the_sphere_its_own_not_its_contact_disc(tmp_path):
    from cellmap.core.scene import shape_preset

    sphere = shape_preset("sphere")
    result = calibrate(_spec(shape="sphere"), distances_um=[17.0, 30.0], workers=1, cache=ResultCache(tmp_path),
                       progress=False)
    # layers size their cells by the outline (7.95 µm); the bonded disc (3 µm) would read every pair 2.6x too far
    assert result.pair_map.footprint_radius_um == pytest.approx(sphere.max_radius_um) != sphere.footprint_radius_um
    hemisphere = calibrate(_spec(), distances_um=[21.0, 30.0], workers=1, cache=ResultCache(tmp_path), progress=False)
    assert hemisphere.pair_map.footprint_radius_um == shape_preset("hemisphere").footprint_radius_um == 10.0
