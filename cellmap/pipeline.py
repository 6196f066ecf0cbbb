"""``cellmap analyze``: image → cells → pair data → ψ per cell → effective stress → table, overlay, run record.

:func:`analyze` is a composition of named steps, each a function of frozen dataclasses that can be run and
tested alone:

1. :class:`AnalysisSettings` — what is asked for, checked on construction; :func:`check_output_folder`.
2. :func:`pair_data_request` — the scene's shape, stiffness and load as the
   :class:`~cellmap.calibration.CalibrationSpec` its pair data must match.
3. :func:`find_cells` — read the image (pixel size and its source), segment and measure:
   :class:`~cellmap.cells.FoundCells`.
4. :func:`find_pair_data` — a calibrated map (given, embedded, or calibrated now through the cache):
   :class:`PairData` with a typed :class:`PairDataSource`.
5. :func:`footprints` — footprint radii from the user, the segmented outlines or the shape preset, and where
   they came from: :class:`Footprints`.
6. :func:`compute_psi` — pairs closer than the pair data reach are flagged, never extrapolated; ψ by the
   chosen rule (:func:`cellmap.models.influence`) over the critical area computed once: :class:`PsiResult`.
7. :func:`cell_table`, :func:`summarize`, :func:`run_record` — the table (effective stress = ψ × the isolated
   cell's value for that flow, Pa), the summary and ``run.json``.
8. :func:`write_analysis` — ``cells.csv``, ``overlay.png``, ``overlay.svg`` and ``run.json`` in OUTDIR, all
   written into a temporary sibling folder that replaces OUTDIR only when everything succeeded (a failure
   leaves no partial OUTDIR content). The overlay is drawn by a plotting process forked at the start, which
   imports matplotlib while this one segments (:mod:`cellmap.plotting_process`).

Errors are :class:`AnalyzeError` naming the parameters (``no_simulate``), which a front end maps to its own
names. The warm path (a map is at hand) never imports dolfinx: the solver is imported only to compute a
missing point (:func:`cellmap.calibration.solve_point`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import platform
import shutil
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cellmap.core.jsonable import to_jsonable
from cellmap.cells import SEGMENTED, FoundCells
from cellmap.core.scene import DEFAULT_INFLOW, Inflow, ParameterError

DATA_DIR = Path(__file__).with_name("data")
#: Embedded pair-map families over the cell Reynolds number (docs/benchmarks/family_embed.py makes them).
FAMILY_DIR = DATA_DIR / "family"
RULES = ("critical", "nearest", "product", "density")
#: The files ``analyze`` writes into OUTDIR (the only ones it may replace there).
OUTPUT_FILES = ("cells.csv", "cells.csv.json", "overlay.png", "overlay.svg", "run.json")
#: Relative difference of two loads or stiffnesses below which a map counts as made for the scene.
MATCH_RTOL = 1e-6


class AnalyzeError(ParameterError):
    """An analysis that cannot be run as asked (inputs, pair data, outputs)."""


# ----------------------------------------------------------------------------------------------------
# what is asked for
# ----------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class AnalysisSettings:
    """Everything :func:`analyze` is asked for apart from the image and the output folder.

    Parameters
    ----------
    pixel_size_um : float, optional
        Overrides the file's calibration.
    channel, z, frame : int, optional
        The image plane (see :func:`cellmap.imageio.read_image`).
    method : {"auto", "nuclei", "phase", "phase-classical", "labels", "points"}
        Segmentation method (``phase``: the learned model), or cells made elsewhere: ``labels`` (an instance
        label image) and ``points`` (a centroid CSV), read from ``import_path``.
    import_path : str, optional
        The labels or points file of ``method="labels"`` / ``"points"`` (Cellpose, StarDist, Fiji, napari).
    model : str, optional
        For ``phase`` and ``auto``: a model made by ``cellmap train``; default the shipped one for ``phase``.
    flow_angle_deg : float
        Flow direction, counterclockwise from the image's rightward axis as displayed.
    inflow : Inflow
        The load (default :data:`cellmap.core.scene.DEFAULT_INFLOW`, 0.2 m/s at 10 µm).
    shape : str
        A shape preset, or ``"auto"`` (footprints from the segmented outlines; hemisphere pair data).
    cell_radius_um : float, optional
        Footprint radius of every cell (µm) for the dense-layer check.
    young_pa : float
    rule : {"critical", "nearest", "product", "density"}
    threshold : float
        ψ threshold of the critical area.
    measurand : str
        Which stress ψ is the ratio of (:data:`cellmap.stress.STRESS_KINDS`: ``psi_mis``, ``psi_sz_ap``,
        ``psi_sz_bp``, ``psi_wall_shear_stress``); the effective stress is that stress.
    stress_unit : {"pa", "dyn_cm2"}
        Unit of the stress columns.
    no_simulate : bool
        Never run the solver: the nearest embedded map, with a warning that says how far off it is.
    pair_map_path : str, optional
        A map from ``cellmap calibrate`` (with its ``.calibration.json``).
    tolerance, fidelity, mesh, cache_dir, workers
        On-demand calibration: allowed ψ error, rung (``"auto"`` or a name), mesh level (default coarse),
        cache folder and local processes.
    """

    pixel_size_um: float | None = None
    channel: int | None = None
    z: int | None = None
    frame: int | None = None
    method: str = "auto"
    import_path: str | None = None
    model: str | None = None
    flow_angle_deg: float = 0.0
    inflow: Inflow = DEFAULT_INFLOW
    shape: str = "hemisphere"
    cell_radius_um: float | None = None
    young_pa: float = 10e3
    rule: str = "critical"
    threshold: float = 0.95
    measurand: str = "psi_mis"
    stress_unit: str = "pa"
    no_simulate: bool = False
    pair_map_path: str | None = None
    tolerance: float = 0.01
    fidelity: str = "auto"
    mesh: str | None = None
    cache_dir: str | None = None
    workers: int | None = None

    def __post_init__(self) -> None:
        if self.rule not in RULES:
            raise AnalyzeError(f"unknown rule {self.rule!r}; expected critical, nearest, product or density",
                               parameters=("rule",))
        if not isinstance(self.inflow, Inflow):
            raise AnalyzeError(f"inflow must be an Inflow, got {type(self.inflow).__name__}", parameters=("inflow",))
        if (self.method in ("labels", "points")) != (self.import_path is not None):
            raise AnalyzeError("method labels or points reads its cells from import_path, and import_path is only "
                               f"for those (method {self.method}, import_path {self.import_path})",
                               parameters=("method", "import_path"))
        from cellmap.stress import stress_kind, stress_unit

        stress_kind(self.measurand)
        stress_unit(self.stress_unit)

    @property
    def pair_shape(self) -> str:
        """The shape of the pair data: the preset, or the hemisphere for ``shape="auto"``."""
        return "hemisphere" if self.shape == "auto" else self.shape


def check_output_folder(out_dir: str | os.PathLike) -> Path:
    """``out_dir`` once it is safe to fill (:func:`cellmap.outdir.check_output_folder`: a new folder, an empty
    one or one holding only cellmap's own outputs; never the current folder), before any work."""
    from cellmap.outdir import check_output_folder as check

    return check(out_dir, OUTPUT_FILES)  # never deletes what cellmap did not write


def check_settings_before_work(settings: AnalysisSettings) -> None:
    """The options an on-demand calibration would use, and the cache folder, checked before any work."""
    from cellmap.calibration import check_options

    check_options(dim=3, mesh=settings.mesh, fidelity=settings.fidelity, tolerance=settings.tolerance)
    if settings.cache_dir is not None:
        from cellmap.cache import ResultCache

        ResultCache(settings.cache_dir)  # an empty path is an error now, not after the segmentation
    if not 0 < settings.threshold <= 1:
        raise AnalyzeError(f"the threshold must lie in (0, 1], got {settings.threshold}", parameters=("threshold",))


def pair_data_request(settings: AnalysisSettings):
    """The 3D :class:`~cellmap.calibration.CalibrationSpec` the scene's pair data must match (validates the
    shape and the flow)."""
    from cellmap.calibration import CalibrationSpec

    return CalibrationSpec(dim=3, shape=settings.pair_shape, young_pa=settings.young_pa, inflow=settings.inflow)


# ----------------------------------------------------------------------------------------------------
# cells
# ----------------------------------------------------------------------------------------------------


def find_cells(image, *, method: str, name: str = "the image", model: str | None = None,
               import_path: str | None = None):
    """Segment ``image`` and measure its cells, or import them (:func:`cellmap.cells.find_cells`); none found is
    an error."""
    from cellmap.cells import IMPORTED, find_cells as find

    if method not in SEGMENTED + IMPORTED:
        raise AnalyzeError(f"method must be one of {', '.join(SEGMENTED + IMPORTED)}, got {method!r}",
                           parameters=("method",))
    if model is not None and method not in ("auto", "phase"):
        raise AnalyzeError(f"a model is for method phase or auto, not {method}", parameters=("model",))
    cells = find(image, method=method, model=model, import_path=import_path)
    if len(cells.table) == 0:
        raise AnalyzeError(f"no cells found in {name} by {cells.method} ({cells.reason})")
    return cells


# ----------------------------------------------------------------------------------------------------
# pair data at hand
# ----------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class PairDataSource:
    """Where the pair data came from: ``"given"`` (``path`` as given), ``"embedded"`` (made for the scene),
    ``"embedded-nearest"`` (the nearest embedded map, no solver run allowed) or ``"calibrated"`` (now)."""

    kind: str
    path: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("given", "embedded", "embedded-nearest", "calibrated"):
            raise AnalyzeError(f"unknown pair data source {self.kind!r}", parameters=("kind",))

    def __str__(self) -> str:
        if self.kind == "given":
            return f"given: {self.path}"
        if self.kind == "embedded":
            return f"embedded: {Path(self.path).name}"
        if self.kind == "embedded-nearest":
            return f"embedded (nearest, --no-simulate): {Path(self.path).name}"
        return "calibrated now (cache)"

    def csv_sha256(self) -> str | None:
        """SHA-256 of the map's CSV file (None for a map calibrated now)."""
        import hashlib

        return None if self.path is None else hashlib.sha256(Path(self.path).read_bytes()).hexdigest()


@dataclasses.dataclass(frozen=True)
class FamilyData:
    """An embedded family of pair maps over the cell Reynolds number with each member's calibration record."""

    family: Any  # cellmap.models.family.PairMapFamily, members in increasing Re
    records: tuple[Mapping[str, Any], ...]
    index: Mapping[str, Any]
    path: str

    def covers(self, reynolds: float) -> bool:
        return self.family.reynolds[0] * (1 - 1e-9) <= reynolds <= self.family.reynolds[-1] * (1 + 1e-9)


@dataclasses.dataclass(frozen=True)
class PairData:
    """A calibrated pair map for the scene with its record (isolated-cell values, spec, command)."""

    pair_map: Any  # models.PairMap
    record: Mapping[str, Any]
    source: PairDataSource
    #: How the map differs from the scene, ``{parameter: "map X vs scene Y"}`` (empty: made for it).
    mismatch: Mapping[str, str] = dataclasses.field(default_factory=dict)
    computed_points: int = 0
    #: The family the map is a member of, read at each pair's own Re (None: the map alone).
    family: FamilyData | None = None


def embedded_family(map_path: str | os.PathLike, measurand: str) -> FamilyData | None:
    """The embedded family the map at ``map_path`` belongs to, if one holds ``measurand`` (else None)."""
    from cellmap.models.family import PairMapFamily

    map_path = Path(map_path).resolve()
    for index_path in sorted(FAMILY_DIR.glob("family_*.json")):
        index = json.loads(index_path.read_text(encoding="utf-8"))
        paths = [(index_path.parent / m["map"]).resolve() for m in index["members"]]
        if map_path not in paths or measurand not in index["measurands"]:
            continue
        loaded = [load_calibrated_map(p) for p in paths]
        maps = [dataclasses.replace(pm, psi={k: v for k, v in pm.psi.items() if k in index["measurands"]})
                for pm, _ in loaded]
        family = PairMapFamily(members=tuple(maps), reynolds=tuple(float(m["reynolds"]) for m in index["members"]),
                               outside="end-member", interpolation=index.get("interpolation", "re"))
        order = np.argsort([float(m["reynolds"]) for m in index["members"]])
        return FamilyData(family, tuple(loaded[i][1] for i in order), index, str(index_path))
    return None


def embedded_maps() -> list[Path]:
    """The pair maps shipped with the package (each with its ``.calibration.json``)."""
    return sorted(p for p in DATA_DIR.glob("pair_map_*.csv") if _record_path(p).exists())


def _record_path(csv_path: Path) -> Path:
    return csv_path.with_name(csv_path.stem + ".calibration.json")


def load_calibrated_map(csv_path: str | os.PathLike) -> tuple[Any, dict]:
    """A pair map and its calibration record (isolated-cell values, spec, command)."""
    from cellmap.models.pair_map import PairMap

    csv_path = Path(csv_path)
    record_path = _record_path(csv_path)
    if not record_path.exists():
        raise AnalyzeError(f"{csv_path.name} has no {record_path.name} beside it: the isolated-cell values for the "
                           "effective stress come from `cellmap calibrate`")
    pair_map = PairMap.load(csv_path)
    try:
        record = json.loads(record_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise AnalyzeError(f"cannot read {record_path.name}: {getattr(exc, 'msg', None) or type(exc).__name__}; "
                           "expected the JSON record `cellmap calibrate` writes") from None
    needed = {"spec": dict, "flow": dict, "isolated": dict}
    if not isinstance(record, dict) or any(not isinstance(record.get(k), t) for k, t in needed.items()):
        raise AnalyzeError(f"{record_path.name} is not a calibration record: expected a JSON object with spec, "
                           "flow and isolated (as `cellmap calibrate` writes)")
    return pair_map, record


def mismatch(record: Mapping[str, Any], wanted) -> dict[str, str]:
    """How a calibrated map differs from the scene's ``wanted`` spec: ``{parameter: "map X vs scene Y"}``."""
    spec, flow = record["spec"], record["flow"]
    out = {}
    if spec["shape"] != wanted.shape:
        out["shape"] = f"map {spec['shape']} vs scene {wanted.shape}"
    invariant = record.get("load_invariance", {})
    if not invariant.get("young") and not math.isclose(spec["young_pa"], wanted.young_pa, rel_tol=MATCH_RTOL):
        out["young_pa"] = f"map {spec['young_pa']:g} Pa vs scene {wanted.young_pa:g} Pa"
    v_map, v_scene = flow["velocity_mean_m_s"], wanted.velocity_mean_m_s()
    if not invariant.get("velocity") and not math.isclose(v_map, v_scene, rel_tol=MATCH_RTOL):
        out["velocity_mean_m_s"] = (f"map {v_map:.4g} m/s vs scene {v_scene:.4g} m/s mean inlet velocity "
                                    f"({v_scene / v_map:.3g}x)")
    return out


def _mesh_size_um(record: Mapping[str, Any]) -> float:
    """The element size at the cells of the mesh a calibration record's map was made on (µm)."""
    from cellmap.core.scene import MESH_LEVELS

    spec = record["spec"]
    return MESH_LEVELS.get(spec.get("dim"), {}).get(spec.get("mesh"), (math.inf,))[0]


def _distance(record, wanted) -> float:
    """Order maps by closeness to the scene: shape first, then log load and log stiffness."""
    spec, flow = record["spec"], record["flow"]
    return ((spec["shape"] != wanted.shape) * 100.0
            + abs(math.log(flow["velocity_mean_m_s"] / wanted.velocity_mean_m_s()))
            + abs(math.log(spec["young_pa"] / wanted.young_pa)) + (spec["dim"] != 3) * 1000.0)


def find_pair_data(wanted, settings: AnalysisSettings, *, say: Callable[[str], None]) -> PairData:
    """The map for the scene: given, embedded (exact, or nearest with ``no_simulate``), or calibrated now."""
    measurand = settings.measurand
    if settings.pair_map_path:
        pmap, record = load_calibrated_map(settings.pair_map_path)
        if measurand not in pmap.psi:
            raise AnalyzeError(f"the pair map holds no {measurand} (it holds {', '.join(pmap.measurands)})",
                               parameters=("measurand",))
        return PairData(pmap, record, PairDataSource("given", settings.pair_map_path), mismatch(record, wanted))
    candidates = []
    for path in embedded_maps():
        pmap, record = load_calibrated_map(path)
        if pmap.covers_full_circle and measurand in pmap.psi:  # an image layout has pairs at every angle
            candidates.append((path, pmap, record))
    candidates.sort(key=lambda c: _mesh_size_um(c[2]))  # of two maps of one scene, the finer mesh answers
    scene_tau = wanted.flow_record()["wall_shear_stress_pa"]
    for path, pmap, record in candidates:  # a family of the map that covers the scene's Re answers its flow
        family = embedded_family(path, measurand)
        off = mismatch(record, wanted)
        if family is not None and family.covers(float(scene_reynolds(scene_tau, pmap.footprint_radius_um))):
            off.pop("velocity_mean_m_s", None)
            if not off:
                return PairData(pmap, record, PairDataSource("embedded", str(path)), family=family)
    exact = [c for c in candidates if not mismatch(c[2], wanted)]
    if exact:
        path, pmap, record = exact[0]
        return PairData(pmap, record, PairDataSource("embedded", str(path)), family=embedded_family(path, measurand))
    if settings.no_simulate:
        if not candidates:
            raise AnalyzeError(f"no embedded full-circle pair map holding {measurand} to fall back on with "
                               "no_simulate", parameters=("no_simulate", "measurand"))
        path, pmap, record = min(candidates, key=lambda c: _distance(c[2], wanted))
        return PairData(pmap, record, PairDataSource("embedded-nearest", str(path)), mismatch(record, wanted),
                        family=embedded_family(path, measurand))
    return calibrate_for_scene(wanted, settings, say=say)


def points_said(say: Callable[[str], None]):
    """A :class:`cellmap.core.progress.Progress` that says one line per finished point of a calibration."""
    last = [0]

    def progress(done: int, total: int, what: str) -> None:
        if done > last[0]:
            last[0] = done
            say(f"calibration: {done} of {total} {what}s done")

    return progress


def calibrate_for_scene(wanted, settings: AnalysisSettings, *, say: Callable[[str], None]) -> PairData:
    """Calibrate the 3D map the scene needs through the cache, saying first what it costs."""
    from cellmap.core.extras import require

    from cellmap.cache import ResultCache
    from cellmap.calibration import calibrate, estimate_points
    from cellmap.fidelity import choose_rung

    probe = dataclasses.replace(wanted, mesh=settings.mesh or "coarse")
    choice = choose_rung(probe, tolerance=settings.tolerance, requested=settings.fidelity)
    spec = dataclasses.replace(probe, fidelity=choice["rung"])
    cache = ResultCache(settings.cache_dir)
    need = estimate_points(spec, cache=cache)
    if need["missing_at_most"]:  # a scene whose points are all cached needs no solver
        require("solver", "calibrating pair data for this scene (no embedded map was made for it; --no-simulate "
                          "takes the nearest one)")
    per_point = seconds_per_point(spec)
    flow = {"inflow_given": spec.inflow.given, "inflow_value": spec.inflow.value,
            "inflow_height_um": spec.inflow.height_um}
    say(f"no pair data for this scene ({', '.join(f'{k}={v}' for k, v in flow.items() if v is not None)}, "
        f"{spec.shape}, E {spec.young_pa:g} Pa): calibrating 3D {choice['rung']} on the "
        f"{spec.mesh} mesh; at least {need['missing_at_most']} of {need['points_at_most']} points to compute, "
        f"about {need['missing_at_most'] * per_point / 60:.0f} min at {per_point:.0f} s per point "
        f"(plus any angle refinement); finished points are cached. Use --no-simulate to use the nearest "
        f"embedded map instead.")
    result = calibrate(spec, tolerance=settings.tolerance, workers=settings.workers, cache=cache, log=say,
                       progress=points_said(say))
    record = dict(result.record) | {"isolated": result.isolated, "rung_choice": choice}
    return PairData(result.pair_map, record, PairDataSource("calibrated"), computed_points=result.record["computed"])


def seconds_per_point(spec) -> float:
    """Measured solver wall time of one point at the spec's rung and mesh (docs/benchmarks/calibrate*)."""
    table = DATA_DIR / "point_times.json"
    if table.exists():
        times = json.loads(table.read_text(encoding="utf-8"))
        key = f"{spec.dim}d/{spec.mesh}/{spec.fidelity}"
        if key in times:
            return float(times[key])
        same_dim = [v for k, v in times.items() if k.startswith(f"{spec.dim}d/{spec.mesh}/")]
        if same_dim:
            return float(max(same_dim))
    return 60.0 if spec.dim == 3 else 5.0


def pair_data_warning(pair_data: PairData) -> str | None:
    """What the output must say when the pair data were not made for the scene (None when they were)."""
    if not pair_data.mismatch:
        return None
    return ("pair data not made for this scene (" + "; ".join(pair_data.mismatch.values()) + "): ψ is the "
            "nearest calibrated data, not this scene's; the isolated-cell stress is that map's, carried to this "
            "flow in proportion to the wall shear stress (exact in the Stokes limit); calibrate this scene for "
            "its own")


# ----------------------------------------------------------------------------------------------------
# footprints, dense layers and ψ
# ----------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Footprints:
    """Footprint radius per cell (µm), where it came from, and what the output must warn about."""

    radius_um: np.ndarray
    source: str
    warning: str | None = None


def footprints(cells, *, shape: str, cell_radius_um: float | None, method: str) -> Footprints:
    """Footprint radii of ``cells``: the user's, the segmented outlines (``shape="auto"``) or the preset's."""
    n = len(cells)
    if cell_radius_um is not None:
        return Footprints(np.full(n, float(cell_radius_um)), "user (--cell-radius-um)")
    if shape == "auto":
        radii = cells["radius_um"].to_numpy(float)
        if not np.isfinite(radii).all():
            raise AnalyzeError("shape auto takes the footprints from the cells' radii, and the imported points have "
                               "none (give radius_um or radius_px, cell_radius_um, or a shape preset)",
                               parameters=("shape", "cell_radius_um"))
        if method == "nuclei":
            source = ("segmented outlines of nuclei (--shape auto): a nuclei image gives positions, not "
                      "footprints; the cells are larger than these radii (give --cell-radius-um)")
            return Footprints(radii, source, warning=source)
        return Footprints(radii, f"segmented outlines ({method}, --shape auto: equal-area radius)")
    from cellmap.core.scene import shape_preset

    preset = shape_preset(shape)
    return Footprints(np.full(n, preset.max_radius_um), f"shape preset {preset.name}")


@dataclasses.dataclass(frozen=True)
class PsiResult:
    """ψ of every cell (:func:`cellmap.models.layer.layer_psi`) and the Reynolds numbers behind it."""

    layer: Any  # cellmap.models.layer.LayerPsi
    #: Each cell's Re = ρ·γ̇·r²/μ at its modelled footprint, in the scene's flow.
    reynolds_cell: np.ndarray
    #: The Re of the pair data read for it (one map: the map's Re at its own footprint, read in units of r).
    reynolds_pair_data: np.ndarray
    #: Overlapping neighbours (no ψ, left out of the products) within the map's reach of each cell.
    n_unmodelled: np.ndarray
    notes: tuple[str, ...] = ()

    @property
    def psi(self) -> np.ndarray:
        return self.layer.psi

    @property
    def answered(self) -> np.ndarray:
        return np.isfinite(self.layer.psi)


def scene_reynolds(wall_shear_stress_pa: float, radius_um):
    """Cell Reynolds number ρ·γ̇·r²/μ of cells of ``radius_um`` in a flow of wall shear stress τ (water, 37 °C)."""
    from cellmap.core.scene import Fluid
    from cellmap.models.family import reynolds_shear

    fluid = Fluid()
    return reynolds_shear(wall_shear_stress_pa, radius_um, density_kg_m3=fluid.density_kg_m3,
                          viscosity_pa_s=fluid.viscosity_pa_s)


def compute_psi(xy_um: np.ndarray, radius_um: np.ndarray, pair_data: PairData, *, bounds_um, flow_angle_deg: float,
                threshold: float, rule: str, wall_shear_stress_pa: float, measurand: str = "psi_mis") -> PsiResult:
    """ψ of every cell at ``xy_um``: the pair rules, crowded footprints where neighbours limit them, the
    density model, and for each cell which model answered (:func:`cellmap.models.layer.layer_psi`)."""
    from cellmap.models import CoverageError, ModelError
    from cellmap.models.layer import layer_psi

    pmap = pair_data.pair_map
    r_map = float(pmap.footprint_radius_um)
    re_scene = float(scene_reynolds(wall_shear_stress_pa, r_map))
    family = pair_data.family.family if pair_data.family is not None else None
    try:
        layer = layer_psi(xy_um, radius_um, pmap if family is None else family, bounds_um=bounds_um, rule=rule,
                          flow_angle_deg=flow_angle_deg, threshold=threshold, measurand=measurand,
                          reynolds=None if family is None else re_scene)
    except (CoverageError, ModelError) as exc:
        raise AnalyzeError(f"the pair data do not cover this layout: {exc}") from None
    n = len(xy_um)
    unmodelled = np.zeros(n, dtype=int)
    if layer.overlapping.any() and (~layer.overlapping).any():
        from scipy.spatial import cKDTree

        keep = np.flatnonzero(~layer.overlapping)
        tree = cKDTree(xy_um[layer.overlapping])
        unmodelled[keep] = np.array([len(h) for h in tree.query_ball_point(xy_um[keep], pmap.d_max_um)])
    re_cell = scene_reynolds(wall_shear_stress_pa, layer.footprint_radius_um)
    if family is None:  # one map answers every size in units of radius, at its own Re
        re_map = float(scene_reynolds(pair_data.record["flow"]["wall_shear_stress_pa"], r_map))
        re_data = np.where(np.isfinite(layer.psi), re_map, np.nan)
    else:  # each cell at its own Re, the end member's beyond the family
        re_data = np.where(np.isfinite(layer.psi), family.covered(re_cell), np.nan)
    return PsiResult(layer=layer, reynolds_cell=re_cell, reynolds_pair_data=re_data, n_unmodelled=unmodelled,
                     notes=layer.notes)


def reynolds_note(result: PsiResult) -> str | None:
    """What the output must say when cells were read from pair data at another Reynolds number."""
    ok = result.answered
    if not ok.any():
        return None
    ratio = result.reynolds_cell[ok] / result.reynolds_pair_data[ok]
    if np.all(np.abs(ratio - 1.0) < 1e-6):
        return None
    return (f"{int((np.abs(ratio - 1.0) >= 1e-6).sum())} cell(s) read from pair data at another cell Reynolds number "
            f"(cell Re / data Re {np.min(ratio):.3g}..{np.max(ratio):.3g}; columns reynolds_cell and "
            "reynolds_pair_data): ψ depends on Re (docs/benchmarks/family.md: in 2D it moves by 0.02-0.03 between "
            "Stokes and Re 0.1-0.3 and by 0.2 at Re 3), so these ψ are the pair data's, not this flow's")


# ----------------------------------------------------------------------------------------------------
# table, summary, run record
# ----------------------------------------------------------------------------------------------------


def cell_table(image, cells: FoundCells, feet: Footprints, result: PsiResult, pair_data: PairData, critical,
               settings: AnalysisSettings, wall_shear_stress_pa: float):
    """The output table: the measured cells with border flags, footprints, ψ, state and effective stress (of
    the settings' measurand, in the scene's flow of wall shear stress ``wall_shear_stress_pa``)."""
    from cellmap.measure import flag_uncertain
    from cellmap.stress import isolated_stress_in_family_pa, isolated_stress_pa, stress_kind, stress_unit

    pmap = pair_data.pair_map
    crit_radius = critical.d_crit_max_um if math.isfinite(critical.d_crit_max_um) else pmap.d_max_um
    table = flag_uncertain(cells.table, image_shape=image.data.shape, pixel_size_um=image.pixel_size_um,
                           critical_radius_um=crit_radius)
    psi, rule, layer = result.psi, settings.rule, result.layer
    answered = result.answered
    table["footprint_radius_um"] = layer.footprint_radius_um
    table["preset_footprint_radius_um"] = layer.preset_radius_um
    table["footprint_source"] = np.where(layer.clipped, "limited by the nearest neighbour",
                                         np.where(layer.overlapping, "none: overlaps a neighbour", feet.source))
    table["nearest_neighbour_um"] = layer.nearest_um
    table["psi"] = psi
    table[f"psi_{rule}"] = psi
    table["psi_model"] = layer.psi_model
    table["state"] = np.where(~answered, "no-psi", np.where(layer.influenced, "influenced", "isolated"))
    table["n_relevant"] = layer.n_relevant
    table["n_unmodelled_neighbours"] = result.n_unmodelled
    table["density_per_mm2"] = layer.density_per_mm2
    table["density_at_border"] = layer.density_at_border
    table["psi_density"] = layer.psi_density
    table["reynolds_cell"] = result.reynolds_cell
    table["reynolds_pair_data"] = result.reynolds_pair_data
    kind, (factor, unit_text) = stress_kind(settings.measurand), stress_unit(settings.stress_unit)
    if pair_data.family is None:
        iso_pa = isolated_stress_pa(pair_data.record, settings.measurand, wall_shear_stress_pa)
    else:  # each cell at the Re it was read at
        iso_pa = isolated_stress_in_family_pa(pair_data.family.records, pair_data.family.family.reynolds,
                                              settings.measurand, wall_shear_stress_pa, result.reynolds_pair_data,
                                              interpolation=pair_data.family.family.interpolation)
    table[f"effective_{kind.name}_{settings.stress_unit}"] = psi * iso_pa * factor
    table[f"isolated_{kind.name}_{settings.stress_unit}"] = iso_pa * factor
    table.attrs.update(image.metadata())
    table.attrs.update({"method": cells.method, "reason": cells.reason, "flow_angle_deg": settings.flow_angle_deg,
                        "rule": rule, "threshold": settings.threshold, "footprint_source": feet.source,
                        "pair_data": str(pair_data.source),
                        "measurand": settings.measurand,
                        "effective_stress": f"psi x the isolated cell's {kind.description} ({unit_text}), in this "
                                            "flow: the calibrated value carried in proportion to the wall shear "
                                            "stress",
                        "crowded_model": f"footprints limited to the nearest-neighbour distance / {layer.contact_ratio:.4g} "
                                         "(the pair data's closest distance in units of radius), scaled preset shape; "
                                         "pairs read in units of their mean radius",
                        "density_model": "local density = 1 / (mean distance of the 4 nearest neighbours)²; "
                                         "psi_density = the square-grid model's arbitrary cell at that density "
                                         "(SPEC §5), crowded footprints"})
    return table


def summarize(image_path, image, cells: FoundCells, table, feet: Footprints, result: PsiResult,
              pair_data: PairData, settings: AnalysisSettings, warnings: Sequence[str]) -> dict[str, Any]:
    """The summary of ``run.json`` (and of ``cellmap analyze --json``)."""
    from cellmap.stress import stress_kind, stress_unit

    psi, layer = result.psi, result.layer
    answered, influenced = result.answered, layer.influenced
    any_psi = bool(answered.any())
    kind, (factor, unit_text) = stress_kind(settings.measurand), stress_unit(settings.stress_unit)
    effective = table[f"effective_{kind.name}_{settings.stress_unit}"]
    isolated = float(np.nanmedian(table[f"isolated_{kind.name}_{settings.stress_unit}"])) if any_psi else \
        float(table[f"isolated_{kind.name}_{settings.stress_unit}"].iloc[0])
    effective_median = float(np.nanmedian(effective)) if any_psi else None
    return {
        "image": str(image_path), "n_cells": int(len(table)), "method": cells.method, "method_reason": cells.reason,
        "pixel_size_um": image.pixel_size_um, "pixel_size_source": image.pixel_size_source,
        "flow_angle_deg": settings.flow_angle_deg, "rule": settings.rule, "threshold": settings.threshold,
        "footprint_source": feet.source,
        "n_without_psi": int((~answered).sum()), "psi_models": layer.counts(),
        "n_footprints_limited": int(layer.clipped.sum()),
        "n_with_unmodelled_neighbours": int((result.n_unmodelled > 0).sum()),
        "n_influenced": int((influenced & answered).sum()), "n_isolated": int((~influenced & answered).sum()),
        "n_uncertain_border": int(table["uncertain"].sum()),
        "psi_median": float(np.nanmedian(psi)) if any_psi else None,
        "measurand": settings.measurand,
        "stress": {"kind": kind.name, "description": kind.description, "unit": unit_text},
        "effective_stress_median": effective_median, "isolated_stress": isolated,
        "effective_stress_median_pa": None if effective_median is None else effective_median / factor,
        "isolated_stress_pa": isolated / factor, "warnings": list(warnings),
        "notes": list(result.notes),
    }


def run_record(image_path, image, cells: FoundCells, pair_data: PairData, wanted, settings: AnalysisSettings,
               summary: Mapping[str, Any], argv: Sequence[str] | None) -> dict[str, Any]:
    """``run.json`` without the timings: inputs, scene, pair data, segmentation, summary, versions."""
    from cellmap import __version__

    pmap, record = pair_data.pair_map, pair_data.record
    return {
        "cellmap": __version__, "command": list(argv) if argv is not None else None,
        "inputs": {"image": str(Path(image_path).resolve()), "image_sha256": image.sha256,
                   "image_shape": list(image.data.shape), "pixel_size_um": image.pixel_size_um,
                   "pixel_size_source": image.pixel_size_source,
                   "pair_map_csv_sha256": pair_data.source.csv_sha256()},
        "scene": {"flow": wanted.flow_record(), "flow_angle_deg": settings.flow_angle_deg, "shape": settings.shape,
                  "pair_shape": wanted.shape, "young_pa": settings.young_pa,
                  "cell_radius_um": settings.cell_radius_um},
        "pair_data": {"source": str(pair_data.source), "mismatch": dict(pair_data.mismatch),
                      "coverage": pmap.describe_coverage(), "produced_by": pmap.produced_by,
                      "calibration_command": record.get("command"), "spec": record.get("spec"),
                      "rung": record.get("spec", {}).get("fidelity"),
                      "rung_why": (record.get("rung_choice") or {}).get("why", "recorded with the map"),
                      "calibration_keys": record.get("point_keys"), "isolated_key": record.get("isolated_key"),
                      "physics_schema_version": record.get("physics_schema_version"),
                      "interpolation_error": record.get("interpolation_error"),
                      "computed_points_now": pair_data.computed_points,
                      "family": None if pair_data.family is None else {
                          "index": Path(pair_data.family.path).name,
                          "members": list(pair_data.family.index["members"]),
                          "reynolds_range": [pair_data.family.family.reynolds[0], pair_data.family.family.reynolds[-1]],
                          "interpolation": pair_data.family.family.interpolation,
                          "read": "each pair at its own Re = ρ·γ̇·r_pair²/μ, between the members; the end member's "
                                  "beyond them (reynolds_pair_data says which)"}},
        "segmentation": {"method": cells.method, "reason": cells.reason, "settings": to_jsonable(cells.settings)},
        "settings": to_jsonable(dataclasses.asdict(settings)),  # all that was asked (batches compare it to resume)
        "summary": summary,
        "versions": _versions(),
    }


# ----------------------------------------------------------------------------------------------------
# the analysis
# ----------------------------------------------------------------------------------------------------


class _Stopwatch:
    """Wall time of consecutive stages (``<stage>_s``) and in total."""

    def __init__(self) -> None:
        self.started = self._clock = time.perf_counter()
        self.timings: dict[str, float] = {}

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.timings[name + "_s"] = round(now - self._clock, 4)
        self._clock = now

    def total(self) -> dict[str, float]:
        return self.timings | {"total_s": round(time.perf_counter() - self.started, 4)}


def analyze(image_path: str | os.PathLike, out_dir: str | os.PathLike, settings: AnalysisSettings | None = None, *,
            argv: Sequence[str] | None = None, say: Callable[[str], None] | None = None,
            **overrides: Any) -> dict[str, Any]:
    """Run the whole analysis and write OUTDIR; return the summary (also in ``run.json``).

    Parameters
    ----------
    image_path : path
    out_dir : path
        Created or replaced as a whole, only when everything succeeded.
    settings : AnalysisSettings, optional
        What is asked for (default: :class:`AnalysisSettings` defaults).
    argv : sequence of str, optional
        The command line, recorded in ``run.json``.
    say : callable, optional
        Receives progress lines (default: stderr).
    **overrides
        Fields of :class:`AnalysisSettings` that replace those of ``settings``.
    """
    from cellmap.imageio import read_image
    from cellmap.models import critical_area

    settings = dataclasses.replace(settings or AnalysisSettings(), **overrides)
    say = say or (lambda line: print(line, file=sys.stderr))
    # matplotlib takes about as long to import as the image takes to segment: import it beside, in a forked
    # process, once pandas is imported (both need it; the child inherits it)
    import pandas  # noqa: F401

    from cellmap.plotting_process import PlottingProcess

    plotter = PlottingProcess(_import_plotting)
    try:
        clock = _Stopwatch()

        out_dir = check_output_folder(out_dir)
        check_settings_before_work(settings)
        wanted = pair_data_request(settings)
        image = read_image(image_path, channel=settings.channel, z=settings.z, frame=settings.frame,
                           pixel_size_um=settings.pixel_size_um)
        clock.lap("read")
        cells = find_cells(image, method=settings.method, name=Path(image_path).name, model=settings.model,
                           import_path=settings.import_path)
        clock.lap("segment_measure")
        pair_data = find_pair_data(wanted, settings, say=say)
        warnings = [w for w in [pair_data_warning(pair_data)] if w]
        for warning in warnings:
            say("warning: " + warning)
        clock.lap("pair_data")

        feet = footprints(cells.table, shape=settings.shape, cell_radius_um=settings.cell_radius_um,
                          method=cells.method)
        warnings += [feet.warning] if feet.warning else []
        critical = critical_area(pair_data.pair_map, threshold=settings.threshold, measurand=settings.measurand)
        px = image.pixel_size_um
        n_rows, n_cols = image.data.shape[:2]
        tau_pa = wanted.flow_record()["wall_shear_stress_pa"]
        result = compute_psi(cells.table[["x_um", "y_um"]].to_numpy(float), feet.radius_um, pair_data,
                             bounds_um=(-px / 2, -px / 2, (n_cols - 0.5) * px, (n_rows - 0.5) * px),
                             flow_angle_deg=settings.flow_angle_deg, threshold=settings.threshold, rule=settings.rule,
                             wall_shear_stress_pa=tau_pa, measurand=settings.measurand)
        clock.lap("psi")
        if not result.answered.any():
            raise AnalyzeError(f"no cell got a ψ ({'; '.join(f'{k}: {v}' for k, v in result.layer.counts().items())})")
        if not result.answered.all():
            lacking = {k: v for k, v in result.layer.counts().items() if k.startswith("none")}
            warnings.append(f"{int((~result.answered).sum())} of {len(result.psi)} cells have no ψ (" +
                            "; ".join(f"{v} {k[len('none: '):]}" for k, v in lacking.items()) + "): see psi_model")
            say("warning: " + warnings[-1])
        note = reynolds_note(result)
        if note:
            warnings.append(note)
            say("warning: " + note)

        table = cell_table(image, cells, feet, result, pair_data, critical, settings, tau_pa)
        summary = summarize(image_path, image, cells, table, feet, result, pair_data, settings, warnings)
        run = run_record(image_path, image, cells, pair_data, wanted, settings, summary, argv)
        run["timings"] = write_analysis(out_dir, image, cells, table, settings, run, clock=clock,
                                        plot=plotter.call)
        summary["timings"] = run["timings"]
        summary["written"] = [str(out_dir / n) for n in OUTPUT_FILES]
        return summary
    finally:  # a process never called (an error before the overlay) ends; a warm-up thread is joined
        plotter.close()


def write_analysis(out_dir: Path, image, cells: FoundCells, table, settings: AnalysisSettings,
                   run: Mapping[str, Any], *, clock: _Stopwatch | None = None,
                   plot: Callable[..., None] | None = None) -> dict[str, float]:
    """Write ``cells.csv`` (+ sidecar), the overlay and ``run.json`` (with the timings) into a temporary
    sibling of ``out_dir`` that replaces ``out_dir`` only when all succeeded; return the timings.

    ``plot(function, *args)`` runs the overlay's drawing (default: here; :func:`analyze` passes
    :meth:`cellmap.plotting_process.PlottingProcess.call`)."""
    from cellmap.measure import write_cells_csv

    clock = clock or _Stopwatch()
    from cellmap.outdir import temporary_folder

    tmp = temporary_folder(out_dir)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes it private; the output folder is an ordinary one
        write_cells_csv(table, tmp / "cells.csv")
        clock.lap("table")
        (plot or _call)(_write_overlay, image.data, cells.labels, table, image.pixel_size_um,
                        settings.flow_angle_deg, settings.rule, tmp, settings.measurand)
        clock.lap("overlay")
        timings = clock.total()
        record = dict(run) | {"timings": timings}
        (tmp / "run.json").write_text(json.dumps(to_jsonable(record), indent=1, sort_keys=True) + "\n",
                                      encoding="utf-8")
        _replace_dir(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return timings


def _call(function: Callable[..., None], *args: Any) -> None:
    function(*args)


def _import_plotting() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.backends.backend_svg  # noqa: F401
    import matplotlib.pyplot  # noqa: F401
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from PIL import Image, PngImagePlugin  # noqa: F401  (the PNG writer)

    import cellmap.overlay  # noqa: F401
    import cellmap.overlay_image  # noqa: F401

    # the first text drawn loads the fonts and builds the glyph caches: do it here, off the main thread's
    # path (a private figure, no pyplot state)
    fig = Figure(figsize=(1, 1))
    FigureCanvasAgg(fig)
    fig.text(0.5, 0.5, r"$\psi_\mathrm{Mis}$ ψ 50 µm 0.5 1.0 flow")  # mathtext too: the colour-bar label
    fig.canvas.draw()


def _write_overlay(image, labels, cells, px, flow_angle_deg, rule, folder: Path, measurand: str = "psi_mis") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cellmap.overlay import plot_overlay, psi_column_label, save_figure

    # the colour rule, map and label of `cellmap overlay` for ψ columns (cellmap.overlay.psi_range)
    cells = cells.assign(crowded_model=cells["psi_model"] == "crowded")
    fig = plot_overlay(image, labels, cells, column="psi", pixel_size_um=px, flow_angle_deg=flow_angle_deg,
                       colorbar_label=psi_column_label("psi", rule=rule, measurand=measurand),
                       title=f"ψ per cell ({rule} rule)",
                       marks=(("crowded_model", "crowded model (footprint limited by its neighbours)"),))
    _save_png_and_svg(fig, folder / "overlay.png", save_figure)
    plt.close(fig)


def _save_png_and_svg(fig, path: Path, save_figure) -> None:
    """PNG and SVG of one figure, the SVG in a forked copy of this process where there is fork.

    The two renderings are independent and each takes about half a second: on two cores, side by side.
    """
    if not hasattr(os, "fork") or threading.active_count() > 1:
        save_figure(fig, path, formats=("png", "svg"))
        return
    pid = os.fork()
    if pid == 0:  # the child writes the SVG and leaves without running any cleanup of the parent's
        code = 1
        try:
            save_figure(fig, path, formats=("svg",))
            code = 0
        finally:
            os._exit(code)
    try:
        save_figure(fig, path, formats=("png",))
    finally:
        _, status = os.waitpid(pid, 0)
    if os.waitstatus_to_exitcode(status) != 0:
        raise AnalyzeError(f"writing {path.with_suffix('.svg').name} failed")


def _replace_dir(new: Path, target: Path) -> None:
    """Put folder ``new`` at ``target`` (an existing target is swapped out, then removed)."""
    from cellmap.outdir import old_folder_name

    old = None
    if target.exists():
        old = old_folder_name(target)
        os.replace(target, old)
    os.replace(new, target)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _versions() -> dict[str, str]:
    import importlib.metadata as md

    out = {"python": platform.python_version()}
    for name in ("numpy", "scipy", "pandas", "scikit-image", "matplotlib", "tifffile"):
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            pass
    return out
