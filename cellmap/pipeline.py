"""``cellmap analyze``: image → cells → pair data → ψ per cell → effective stress → table, overlay, run record.

Order of work: read the image (pixel size and its source) → segment → measure → footprints (from the user,
the segmented outlines or the shape preset, and the output says which) → the pair data the scene needs (a
calibrated map: embedded, given, or calibrated now through the cache) → pairs closer than the pair data reach
are flagged, never extrapolated → ψ by the chosen rule (:func:`models.influence`) → effective stress =
ψ × the isolated-cell value for that flow (Pa) → ``cells.csv``, ``overlay.png``, ``overlay.svg`` and
``run.json`` in OUTDIR, all written into a temporary sibling folder that replaces OUTDIR only when everything
succeeded (a failure leaves no partial OUTDIR content).

The warm path (a map is at hand) never imports dolfinx: the solver is imported only to compute a missing
point (:func:`cellmap.calibration.solve_point`).
"""

from __future__ import annotations

import json
import math
import os
import platform
import shutil
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cellmap.jsonable import to_jsonable

DATA_DIR = Path(__file__).with_name("data")
RULE_NAMES = {"critical": "critical", "nearest": "nearest", "product": "product"}
#: Relative difference of two loads or stiffnesses below which a map counts as made for the scene.
MATCH_RTOL = 1e-6


class AnalyzeError(ValueError):
    """An analysis that cannot be run as asked (inputs, pair data, outputs)."""


# ----------------------------------------------------------------------------------------------------
# pair data at hand
# ----------------------------------------------------------------------------------------------------


def embedded_maps() -> list[Path]:
    """The pair maps shipped with the package (each with its ``.calibration.json``)."""
    return sorted(p for p in DATA_DIR.glob("pair_map_*.csv") if _record_path(p).exists())


def _record_path(csv_path: Path) -> Path:
    return csv_path.with_name(csv_path.stem + ".calibration.json")


def load_calibrated_map(csv_path: str | os.PathLike) -> tuple[Any, dict]:
    """A pair map and its calibration record (isolated-cell values, spec, command)."""
    from models.pair_map import PairMap

    csv_path = Path(csv_path)
    record_path = _record_path(csv_path)
    if not record_path.exists():
        raise AnalyzeError(f"{csv_path.name} has no {record_path.name} beside it: the isolated-cell values for the "
                           "effective stress come from `cellmap calibrate`")
    return PairMap.load(csv_path), json.loads(record_path.read_text(encoding="utf-8"))


def mismatch(record: Mapping[str, Any], wanted: Mapping[str, Any]) -> dict[str, str]:
    """How a calibrated map differs from the scene: ``{parameter: "map X vs scene Y"}`` (empty: a match)."""
    spec, flow = record["spec"], record["flow"]
    out = {}
    if spec["shape"] != wanted["shape"]:
        out["shape"] = f"map {spec['shape']} vs scene {wanted['shape']}"
    invariant = record.get("load_invariance", {})
    if not invariant.get("young") and not math.isclose(spec["young_pa"], wanted["young_pa"], rel_tol=MATCH_RTOL):
        out["young_pa"] = f"map {spec['young_pa']:g} Pa vs scene {wanted['young_pa']:g} Pa"
    v_map, v_scene = flow["velocity_mean_m_s"], wanted["velocity_mean_m_s"]
    if not invariant.get("velocity") and not math.isclose(v_map, v_scene, rel_tol=MATCH_RTOL):
        out["velocity_mean_m_s"] = (f"map {v_map:.4g} m/s vs scene {v_scene:.4g} m/s mean inlet velocity "
                                    f"({v_scene / v_map:.3g}x)")
    return out


def _distance(record, wanted) -> float:
    """Order maps by closeness to the scene: shape first, then log load and log stiffness."""
    spec, flow = record["spec"], record["flow"]
    return ((spec["shape"] != wanted["shape"]) * 100.0
            + abs(math.log(flow["velocity_mean_m_s"] / wanted["velocity_mean_m_s"]))
            + abs(math.log(spec["young_pa"] / wanted["young_pa"])) + (spec["dim"] != 3) * 1000.0)


def find_pair_data(wanted: Mapping[str, Any], *, pair_map_path: str | None, no_simulate: bool,
                   cache_dir: str | None, tolerance: float, fidelity: str, mesh: str | None,
                   workers: int | None, say: Callable[[str], None]) -> dict[str, Any]:
    """The map for the scene: given, embedded (exact, or nearest with ``no_simulate``), or calibrated now."""
    if pair_map_path:
        pmap, record = load_calibrated_map(pair_map_path)
        diff = mismatch(record, wanted)
        return {"pair_map": pmap, "record": record, "source": f"given: {pair_map_path}", "mismatch": diff,
                "computed_points": 0}
    candidates = []
    for path in embedded_maps():
        pmap, record = load_calibrated_map(path)
        if pmap.covers_full_circle:  # an image layout has pairs at every angle
            candidates.append((path, pmap, record))
    exact = [c for c in candidates if not mismatch(c[2], wanted)]
    if exact:
        path, pmap, record = exact[0]
        return {"pair_map": pmap, "record": record, "source": f"embedded: {path.name}", "mismatch": {},
                "computed_points": 0}
    if no_simulate:
        if not candidates:
            raise AnalyzeError("no embedded full-circle pair map to fall back on with --no-simulate")
        path, pmap, record = min(candidates, key=lambda c: _distance(c[2], wanted))
        diff = mismatch(record, wanted)
        return {"pair_map": pmap, "record": record, "source": f"embedded (nearest, --no-simulate): {path.name}",
                "mismatch": diff, "computed_points": 0}
    return calibrate_for_scene(wanted, cache_dir=cache_dir, tolerance=tolerance, fidelity=fidelity, mesh=mesh,
                               workers=workers, say=say)


def calibrate_for_scene(wanted, *, cache_dir, tolerance, fidelity, mesh, workers, say) -> dict[str, Any]:
    """Calibrate the 3D map the scene needs through the cache, saying first what it costs."""
    from cellmap.cache import ResultCache
    from cellmap.calibration import CalibrationSpec, calibrate, estimate_points
    from cellmap.fidelity import choose_rung

    flow = dict(wanted["flow"])
    probe = CalibrationSpec(dim=3, shape=wanted["shape"], young_pa=wanted["young_pa"], mesh=mesh or "coarse", **flow)
    choice = choose_rung(probe, tolerance=tolerance, requested=fidelity)
    spec = CalibrationSpec(dim=3, shape=wanted["shape"], young_pa=wanted["young_pa"], mesh=mesh or "coarse",
                           fidelity=choice["rung"], **flow)
    cache = ResultCache(cache_dir)
    need = estimate_points(spec, cache=cache)
    per_point = seconds_per_point(spec)
    say(f"no pair data for this scene ({', '.join(f'{k}={v}' for k, v in flow.items() if v is not None)}, "
        f"{wanted['shape']}, E {wanted['young_pa']:g} Pa): calibrating 3D {choice['rung']} on the "
        f"{spec.mesh} mesh; at least {need['missing_at_most']} of {need['points_at_most']} points to compute, "
        f"about {need['missing_at_most'] * per_point / 60:.0f} min at {per_point:.0f} s per point "
        f"(plus any angle refinement); finished points are cached. Use --no-simulate to use the nearest "
        f"embedded map instead.")
    result = calibrate(spec, tolerance=tolerance, workers=workers, cache=cache, log=say)
    record = dict(result.record) | {"isolated": result.isolated, "rung_choice": choice}
    return {"pair_map": result.pair_map, "record": record, "source": "calibrated now (cache)", "mismatch": {},
            "computed_points": result.record["computed"]}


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


# ----------------------------------------------------------------------------------------------------
# footprints and dense layers
# ----------------------------------------------------------------------------------------------------


def footprints(cells, *, shape: str, cell_radius_um: float | None, method: str) -> tuple[np.ndarray, str]:
    """Footprint radius per cell (µm) and where it came from."""
    n = len(cells)
    if cell_radius_um is not None:
        return np.full(n, float(cell_radius_um)), "user (--cell-radius-um)"
    if shape == "auto":
        radii = cells["radius_um"].to_numpy(float)
        if method == "nuclei":
            return radii, ("segmented outlines of nuclei (--shape auto): a nuclei image gives positions, not "
                           "footprints; the cells are larger than these radii (give --cell-radius-um)")
        return radii, f"segmented outlines ({method}, --shape auto: equal-area radius)"
    from fsi.problem import shape_preset  # pure Python

    return np.full(n, shape_preset(shape).max_radius_um), f"shape preset {shape_preset(shape).name}"


def too_close_pairs(xy: np.ndarray, radii: np.ndarray, d_min_um: float) -> np.ndarray:
    """Pairs (i, j) closer than the pair data reach: d < max(smallest calibrated d, r_i + r_j)."""
    from scipy.spatial import cKDTree

    if len(xy) < 2:
        return np.empty((0, 2), dtype=int)
    reach = max(d_min_um, 2.0 * float(radii.max()))
    pairs = cKDTree(xy).query_pairs(reach, output_type="ndarray")
    if pairs.size == 0:
        return pairs.reshape(0, 2)
    d = np.linalg.norm(xy[pairs[:, 0]] - xy[pairs[:, 1]], axis=1)
    limit = np.maximum(d_min_um, radii[pairs[:, 0]] + radii[pairs[:, 1]])
    return pairs[d < limit]


# ----------------------------------------------------------------------------------------------------
# the analysis
# ----------------------------------------------------------------------------------------------------


def analyze(image_path: str | os.PathLike, out_dir: str | os.PathLike, *, pixel_size_um: float | None = None,
            flow_angle_deg: float = 0.0, flow: Mapping[str, Any] | None = None, shape: str = "hemisphere",
            cell_radius_um: float | None = None, young_pa: float = 10e3, method: str = "auto",
            model: str | None = None, rule: str = "critical", threshold: float = 0.95, no_simulate: bool = False,
            pair_map_path: str | None = None, tolerance: float = 0.01, fidelity: str = "auto",
            mesh: str | None = None, cache_dir: str | None = None, workers: int | None = None,
            channel: int | None = None, z: int | None = None, frame: int | None = None,
            argv: Sequence[str] | None = None, say: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the whole analysis and write OUTDIR; return the summary (also in ``run.json``).

    Parameters
    ----------
    image_path : path
    out_dir : path
        Created or replaced as a whole, only when everything succeeded.
    pixel_size_um : float, optional
        Overrides the file's calibration.
    flow_angle_deg : float
        Flow direction, counterclockwise from the image's rightward axis as displayed.
    flow : mapping, optional
        ``inflow_given``, ``inflow_value``, ``inflow_height_um`` (default 0.2 m/s at 10 µm).
    shape : str
        A shape preset, or ``"auto"`` (footprints from the segmented outlines; hemisphere pair data).
    cell_radius_um : float, optional
        Footprint radius of every cell (µm) for the dense-layer check.
    young_pa : float
    method : {"auto", "nuclei", "phase", "phase-classical"}
    model : str, optional
        For ``phase`` (and ``auto`` choosing it): a model made by ``cellmap train``; default the shipped one.
    rule : {"critical", "nearest", "product"}
    threshold : float
    no_simulate : bool
        Never run the solver: the nearest embedded map, with a warning that says how far off it is.
    pair_map_path : str, optional
        A map from ``cellmap calibrate`` (with its ``.calibration.json``).
    """
    from cellmap.calibration import CalibrationSpec
    from cellmap.imageio import read_image
    from cellmap.measure import flag_uncertain, measure_cells, write_cells_csv
    from cellmap.segmentation import segment
    from models import CoverageError, critical_area, influence

    say = say or (lambda line: print(line, file=sys.stderr))
    # matplotlib takes about as long to import as the image takes to segment: import it alongside
    prefetch = threading.Thread(target=_import_plotting, daemon=True)
    prefetch.start()
    timings: dict[str, float] = {}
    started = clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[name + "_s"] = round(now - clock, 4)
        clock = now

    if rule not in RULE_NAMES:
        raise AnalyzeError(f"unknown rule {rule!r}; expected critical, nearest or product")
    out_dir = Path(out_dir)
    parent = out_dir.resolve().parent
    if not parent.is_dir():
        raise AnalyzeError(f"output folder's parent does not exist: {parent}")
    if out_dir.exists() and not out_dir.is_dir():
        raise AnalyzeError(f"{out_dir} exists and is not a folder")
    flow = dict(flow or {"inflow_given": "at-height", "inflow_value": 0.2, "inflow_height_um": 10.0})
    pair_shape = "hemisphere" if shape == "auto" else shape
    spec = CalibrationSpec(dim=3, shape=pair_shape, young_pa=young_pa, **flow)  # validates shape and flow
    wanted = {"shape": spec.shape, "young_pa": young_pa, "velocity_mean_m_s": spec.velocity_mean_m_s(),
              "flow": flow}

    image = read_image(image_path, channel=channel, z=z, frame=frame, pixel_size_um=pixel_size_um)
    px = image.pixel_size_um
    lap("read")
    seg = segment(image.data, method=method, pixel_size_um=px, model=model)
    cells = measure_cells(seg.labels, pixel_size_um=px)
    lap("segment_measure")
    if len(cells) == 0:
        raise AnalyzeError(f"no cells found in {Path(image_path).name} by {seg.method} ({seg.reason})")

    data = find_pair_data(wanted, pair_map_path=pair_map_path, no_simulate=no_simulate, cache_dir=cache_dir,
                          tolerance=tolerance, fidelity=fidelity, mesh=mesh, workers=workers, say=say)
    pmap, record = data["pair_map"], data["record"]
    warnings = []
    if data["mismatch"]:
        warnings.append("pair data not made for this scene (" + "; ".join(data["mismatch"].values()) + "): ψ is the "
                        "nearest calibrated data, not this scene's, and the effective stress uses that map's "
                        "isolated-cell value at its own flow; run without --no-simulate to calibrate this scene")
        say("warning: " + warnings[-1])
    lap("pair_data")

    radii, footprint_source = footprints(cells, shape=shape, cell_radius_um=cell_radius_um, method=seg.method)
    if "nuclei" in footprint_source and cell_radius_um is None and shape == "auto":
        warnings.append(footprint_source)
    xy = cells[["x_um", "y_um"]].to_numpy(float)
    close = too_close_pairs(xy, radii, pmap.d_min_um)
    n_close = np.bincount(close.ravel(), minlength=len(cells)) if close.size else np.zeros(len(cells), int)
    outside = n_close > 0
    keep = np.flatnonzero(~outside)
    psi = np.full(len(cells), np.nan)
    n_relevant = np.zeros(len(cells), dtype=int)
    influenced = np.zeros(len(cells), dtype=bool)
    unmodelled = np.zeros(len(cells), dtype=int)
    notes: list[str] = []
    if keep.size:
        try:
            result = influence(xy[keep], pmap, flow_angle_deg=flow_angle_deg, threshold=threshold, rules=(rule,))
        except CoverageError as exc:
            raise AnalyzeError(f"the pair data do not cover this layout: {exc}") from None
        psi[keep] = result.psi[rule]
        n_relevant[keep] = result.n_relevant
        influenced[keep] = result.influenced
        notes += list(result.notes)
        if outside.any():  # neighbours outside every model are missing from the others' products
            from scipy.spatial import cKDTree

            tree = cKDTree(xy[outside])
            counts = np.array([len(h) for h in tree.query_ball_point(xy[keep], pmap.d_max_um)])
            unmodelled[keep] = counts
    lap("psi")

    crit = critical_area(pmap, threshold=threshold)
    crit_radius = crit.d_crit_max_um if math.isfinite(crit.d_crit_max_um) else pmap.d_max_um
    cells = flag_uncertain(cells, image_shape=image.data.shape, pixel_size_um=px, critical_radius_um=crit_radius)
    iso = record["isolated"]
    cells["footprint_radius_um"] = radii
    cells["psi"] = psi
    cells[f"psi_{rule}"] = psi
    cells["state"] = np.where(outside, "outside-pair-data", np.where(influenced, "influenced", "isolated"))
    cells["n_relevant"] = n_relevant
    cells["outside_pair_data"] = outside
    cells["n_too_close"] = n_close
    cells["n_unmodelled_neighbours"] = unmodelled
    cells["effective_stress_pa"] = psi * iso["mises_mean_pa"]
    cells["isolated_stress_pa"] = iso["mises_mean_pa"]
    cells.attrs.update(image.metadata())
    cells.attrs.update({"method": seg.method, "reason": seg.reason, "flow_angle_deg": flow_angle_deg,
                        "rule": rule, "threshold": threshold, "footprint_source": footprint_source,
                        "pair_data": data["source"],
                        "effective_stress": "psi x the isolated cell's mean von Mises stress on its wetted surface "
                                            "(Pa), same flow"})

    summary: dict[str, Any] = {
        "image": str(image_path), "n_cells": int(len(cells)), "method": seg.method, "method_reason": seg.reason,
        "pixel_size_um": px, "pixel_size_source": image.pixel_size_source, "flow_angle_deg": flow_angle_deg,
        "rule": rule, "threshold": threshold, "footprint_source": footprint_source,
        "n_outside_pair_data": int(outside.sum()), "n_too_close_pairs": int(len(close)),
        "n_with_unmodelled_neighbours": int((unmodelled > 0).sum()),
        "n_influenced": int(influenced.sum()), "n_isolated": int((~influenced & ~outside).sum()),
        "n_uncertain_border": int(cells["uncertain"].sum()),
        "psi_median": float(np.nanmedian(psi)) if np.isfinite(psi).any() else None,
        "effective_stress_median_pa": (float(np.nanmedian(cells["effective_stress_pa"]))
                                       if np.isfinite(psi).any() else None),
        "isolated_stress_pa": iso["mises_mean_pa"], "warnings": warnings, "notes": notes,
    }
    run = {
        "cellmap": _version(), "command": list(argv) if argv is not None else None,
        "inputs": {"image": str(Path(image_path).resolve()), "image_sha256": image.sha256,
                   "image_shape": list(image.data.shape), "pixel_size_um": px,
                   "pixel_size_source": image.pixel_size_source,
                   "pair_map_csv_sha256": _sha256_of_map(data["source"], pair_map_path)},
        "scene": {"flow": spec.flow_record(), "flow_angle_deg": flow_angle_deg, "shape": shape,
                  "pair_shape": spec.shape, "young_pa": young_pa, "cell_radius_um": cell_radius_um},
        "pair_data": {"source": data["source"], "mismatch": data["mismatch"],
                      "coverage": pmap.describe_coverage(), "produced_by": pmap.produced_by,
                      "calibration_command": record.get("command"), "spec": record.get("spec"),
                      "rung": record.get("spec", {}).get("fidelity"),
                      "rung_why": (record.get("rung_choice") or {}).get("why", "recorded with the map"),
                      "calibration_keys": record.get("point_keys"), "isolated_key": record.get("isolated_key"),
                      "physics_schema_version": record.get("physics_schema_version"),
                      "interpolation_error": record.get("interpolation_error"),
                      "computed_points_now": data["computed_points"]},
        "segmentation": {"method": seg.method, "reason": seg.reason, "settings": to_jsonable(seg.settings)},
        "summary": summary,
        "versions": _versions(),
    }

    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=parent))
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes it private; the output folder is an ordinary one
        write_cells_csv(cells, tmp / "cells.csv")
        lap("table")
        prefetch.join()
        _write_overlay(image.data, seg.labels, cells, px, flow_angle_deg, rule, tmp)
        lap("overlay")
        run["timings"] = timings | {"total_s": round(time.perf_counter() - started, 4)}
        (tmp / "run.json").write_text(json.dumps(to_jsonable(run), indent=1, sort_keys=True) + "\n", encoding="utf-8")
        _replace_dir(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    summary["timings"] = run["timings"]
    summary["written"] = [str(out_dir / n) for n in ("cells.csv", "cells.csv.json", "overlay.png", "overlay.svg",
                                                   "run.json")]
    return summary


def _import_plotting() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.backends.backend_svg  # noqa: F401
    import matplotlib.pyplot  # noqa: F401
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    import cellmap.overlay  # noqa: F401

    # the first text drawn loads the fonts and builds the glyph caches: do it here, off the main thread's
    # path (a private figure, no pyplot state)
    fig = Figure(figsize=(1, 1))
    FigureCanvasAgg(fig)
    fig.text(0.5, 0.5, "ψ_Mis 50 µm 0.5 1.0 flow")
    fig.canvas.draw()


def _write_overlay(image, labels, cells, px, flow_angle_deg, rule, folder: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cellmap.overlay import plot_overlay, save_figure

    fig = plot_overlay(image, labels, cells, column="psi", pixel_size_um=px, flow_angle_deg=flow_angle_deg,
                       vmin=min(0.5, float(np.nanmin(cells["psi"]))) if np.isfinite(cells["psi"]).any() else 0.5,
                       vmax=1.0, colorbar_label=f"ψ_Mis ({rule} rule)",
                       title=f"ψ per cell ({rule} rule); grey: outside the pair data")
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
    old = None
    if target.exists():
        old = target.with_name(f".{target.name}.old-{os.getpid()}")
        os.replace(target, old)
    os.replace(new, target)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _sha256_of_map(source: str, given: str | None) -> str | None:
    import hashlib

    if given:
        path = Path(given)
    elif source.startswith("embedded"):
        path = DATA_DIR / source.split(": ", 1)[1]
    else:
        return None
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _version() -> str:
    from cellmap import __version__

    return __version__


def _versions() -> dict[str, str]:
    import importlib.metadata as md

    out = {"python": platform.python_version()}
    for name in ("numpy", "scipy", "pandas", "scikit-image", "matplotlib", "tifffile"):
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            pass
    return out
