"""Model no more than the scene needs: choose the lowest fidelity rung whose measured error is in tolerance.

The rungs (SPEC §7), from the cheapest: ``stokes/linear/one-way`` → ``navier-stokes/linear/one-way`` →
``navier-stokes/neo-hookean/one-way`` → ``navier-stokes/neo-hookean/two-way`` (the top rung, the reference).

The choice rests on a measured error table (:data:`ERROR_TABLE`, made by :func:`measure_error_table` with the
real solver and committed as data): for each rung and load (cell Reynolds number, strain estimate), the largest
|ψ_Mis(rung) − ψ_Mis(top rung)| over aligned pairs at the closest and at a moderate distance, anterior and
posterior. A scene's error at a rung is read conservatively: from the measured load that is at least as
severe in both Reynolds number and strain (errors grow with inertia and deformation); a scene beyond every
measured load gets the top rung. Every choice comes back with the reason, which outputs record.

The strain estimate is τ/E with τ = μ·u(h)/h, the shear-stress scale of the flow at the cell top (h the cell
height): an order of magnitude for the deformation, enough to order loads, not a measured strain.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

from cellmap.calibration import RUNG_ORDER, CalibrationSpec, compute_point
from cellmap.core.progress import Progress, report
from cellmap.core.scene import Inflow

ERROR_TABLE = Path(__file__).with_name("data") / "fidelity_errors.csv"
TOP_RUNG = RUNG_ORDER[-1]
#: Loads of the measured table: velocity at 10 µm height (m/s) and Young's modulus (Pa).
TABLE_VELOCITIES_AT_10UM_M_S = (0.001, 0.02, 0.2)
TABLE_YOUNG_PA = (1e3, 10e3)
#: Aligned-pair distances of the table as footprint gaps (µm): the closest pair and a moderate one.
TABLE_GAPS_UM = (1.0, 10.0)
COLUMNS = ("rung", "dim", "shape", "mesh", "velocity_at_10um_m_s", "young_pa", "reynolds_cell", "strain_estimate",
           "psi_mis_error_max", "psi_mis_top_min", "wall_time_s_per_point")


class FidelityError(ValueError):
    """A rung request that is not a rung, or an error table that cannot be read."""


def scene_load(spec: CalibrationSpec) -> dict[str, float]:
    """Cell Reynolds number and strain estimate of a calibration's flow and stiffness."""
    flow = spec.flow_record()
    h = spec.cell_shape().height_um
    tau = spec.fluid().viscosity_pa_s * flow["velocity_at_cell_top_m_s"] / (h * 1e-6)
    return {"reynolds_cell": flow["reynolds_cell"], "strain_estimate": tau / spec.young_pa}


def read_error_table(path: str | Path = ERROR_TABLE) -> list[dict[str, Any]]:
    """Rows of the measured error table (numbers as floats)."""
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as exc:
        raise FidelityError(f"cannot read the fidelity error table {path}: {exc.strerror or exc}") from None
    out = []
    for row in rows:
        out.append({k: (v if k in ("rung", "shape", "mesh") else float(v)) for k, v in row.items()})
    return out


def choose_rung(spec: CalibrationSpec, *, tolerance: float = 0.01, requested: str = "auto",
                table: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    """The rung for ``spec`` and why.

    Parameters
    ----------
    spec : CalibrationSpec
        The scene's calibration (its ``fidelity`` is ignored).
    tolerance : float
        Allowed error of ψ_Mis against the top rung.
    requested : str
        ``"auto"`` or a rung name (then that rung, and the reason says it was asked for).

    Returns
    -------
    dict
        ``{"rung", "why", "estimated_error", "load", "table"}``.
    """
    from cellmap.core.scene import Fidelity

    load = scene_load(spec)
    if requested != "auto":
        rung = Fidelity.parse(requested).name
        return {"rung": rung, "why": f"asked for as fidelity {requested}", "estimated_error": None,
                "load": load, "table": None}
    rows = table if table is not None else read_error_table()
    rows = [r for r in rows if int(r["dim"]) == spec.dim] or rows  # a 3D scene falls back on the 2D table
    dims = sorted({int(r["dim"]) for r in rows})
    for rung in RUNG_ORDER[:-1]:
        mine = [r for r in rows if r["rung"] == rung]
        covering = [r for r in mine if r["reynolds_cell"] >= load["reynolds_cell"] * (1 - 1e-9)
                    and r["strain_estimate"] >= load["strain_estimate"] * (1 - 1e-9)]
        if not covering:
            continue
        # the least severe measured load that still bounds the scene's
        bound = min(covering, key=lambda r: (r["reynolds_cell"], r["strain_estimate"]))
        if bound["psi_mis_error_max"] <= tolerance:
            return {"rung": rung, "estimated_error": bound["psi_mis_error_max"], "load": load,
                    "table": str(ERROR_TABLE.name),
                    "why": (f"lowest rung within tolerance {tolerance:g}: measured |psi_mis - top| <= "
                            f"{bound['psi_mis_error_max']:.2g} at Re {bound['reynolds_cell']:.3g} >= "
                            f"{load['reynolds_cell']:.3g} and strain {bound['strain_estimate']:.2g} >= "
                            f"{load['strain_estimate']:.2g} ({int(bound['dim'])}D table, dims {dims})")}
    return {"rung": TOP_RUNG, "estimated_error": 0.0, "load": load, "table": str(ERROR_TABLE.name),
            "why": (f"no lower rung is measured within tolerance {tolerance:g} at Re {load['reynolds_cell']:.3g}, "
                    f"strain {load['strain_estimate']:.2g}: the top rung")}


def measure_error_table(out_path: str | Path = ERROR_TABLE, *, dim: int = 2, mesh: str = "default",
                        shape: str = "hemisphere", cache=None, progress: Progress | None = None
                        ) -> list[dict[str, Any]]:
    """Solve aligned pairs at every rung and load of the table and write the errors against the top rung.

    Every point goes through the cache, so the table's points also serve later calibrations. ``progress``
    (:class:`cellmap.core.progress.Progress`) is told of every finished point.
    """
    from cellmap.core.atomicio import write_text_atomic
    from cellmap.cache import ResultCache

    cache = cache or ResultCache()
    loads = [(v, e) for v in TABLE_VELOCITIES_AT_10UM_M_S for e in TABLE_YOUNG_PA]
    jobs = [(v, e, rung) for v, e in loads for rung in RUNG_ORDER]
    results: dict[tuple, dict] = {}
    times: dict[tuple, list[float]] = {}
    total = len(jobs) * len(TABLE_GAPS_UM)
    for v, e, rung in jobs:
        spec = CalibrationSpec(dim=dim, shape=shape, young_pa=e, inflow=Inflow("at-height", v, 10.0),
                               fidelity=rung, mesh=mesh)
        for gap in TABLE_GAPS_UM:
            d = 2 * spec.cell_shape().max_radius_um + gap
            res = compute_point(spec.to_dict(), d, 0.0, str(cache.root))["result"]
            results[(v, e, rung, gap)] = res
            times.setdefault((v, e, rung), []).append(res["wall_time_s"])  # the solver's, even when cached
            report(progress, len(results), total, "point")
    rows = []
    for v, e in loads:
        spec = CalibrationSpec(dim=dim, shape=shape, young_pa=e, inflow=Inflow("at-height", v, 10.0), fidelity=TOP_RUNG,
                               mesh=mesh)
        load = scene_load(spec)
        for rung in RUNG_ORDER:
            err, top_min = 0.0, math.inf
            for gap in TABLE_GAPS_UM:
                top, mine = results[(v, e, TOP_RUNG, gap)], results[(v, e, rung, gap)]
                for side in ("psi_observed", "psi_neighbour"):
                    err = max(err, abs(mine[side]["psi_mis"] - top[side]["psi_mis"]))
                    top_min = min(top_min, top[side]["psi_mis"])
            rows.append({"rung": rung, "dim": dim, "shape": shape, "mesh": mesh, "velocity_at_10um_m_s": v,
                         "young_pa": e, "reynolds_cell": load["reynolds_cell"],
                         "strain_estimate": load["strain_estimate"], "psi_mis_error_max": err,
                         "psi_mis_top_min": top_min,
                         "wall_time_s_per_point": sum(times[(v, e, rung)]) / len(times[(v, e, rung)])})
    lines = [",".join(COLUMNS)] + [",".join(str(r[c]) for c in COLUMNS) for r in rows]
    write_text_atomic(Path(out_path), "\n".join(lines) + "\n")
    return rows


if __name__ == "__main__":  # python -m cellmap.fidelity [OUT.csv]: remeasure the table
    import sys

    measure_error_table(sys.argv[1] if len(sys.argv) > 1 else ERROR_TABLE,
                        progress=lambda done, total, what: print(f"{done}/{total} {what}s", file=sys.stderr))
