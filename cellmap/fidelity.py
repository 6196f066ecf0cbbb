"""Model no more than the scene needs: choose the lowest fidelity rung whose measured error is in tolerance.

The rungs (SPEC §7), from the cheapest: ``stokes/linear/one-way`` → ``navier-stokes/linear/one-way`` →
``navier-stokes/neo-hookean/one-way`` → ``navier-stokes/neo-hookean/two-way`` (the top rung, the reference).

The choice rests on a measured error table (:data:`ERROR_TABLE`, made by :func:`measure_error_table` with the
real solver and committed as data): for each rung and load (cell Reynolds number, strain estimate), the largest
|ψ_Mis(rung) − ψ_Mis(top rung)| over the aligned pair at d = 25 µm (the embedded maps' geometry), anterior
and posterior. A scene's error at a rung is read conservatively: from the measured load that is at least as
severe in both Reynolds number and strain (errors grow with inertia and deformation); a scene beyond every
measured load gets the top rung. Every choice comes back with the reason, which outputs record.

The strain estimate is τ/E with τ = μ·u(h)/h, the shear-stress scale of the flow at the cell top (h the cell
height): an order of magnitude for the deformation, enough to order loads, not a measured strain.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from collections.abc import Sequence
from typing import Any

from cellmap.calibration import RUNG_ORDER, CalibrationSpec, compute_point
from cellmap.core.progress import Progress, report
from cellmap.core.scene import Inflow

ERROR_TABLE = Path(__file__).with_name("data") / "fidelity_errors.csv"
TOP_RUNG = RUNG_ORDER[-1]
#: Loads of the measured table: velocity at 10 µm height (m/s) and Young's modulus (Pa); Re 0.014-5.7 and
#: strain estimates 7e-6 to 0.04 (examples/repro_10_fidelity_2d.py measures them and charts the boundaries).
TABLE_VELOCITIES_AT_10UM_M_S = (0.001, 0.01, 0.05, 0.2, 0.4)
TABLE_YOUNG_PA = (625.0, 2500.0, 10e3)
#: Aligned-pair distance of the table as a footprint gap (µm): the embedded maps' pair at d = 25 µm.
TABLE_GAPS_UM = (5.0,)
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
    for rung in RUNG_ORDER[:-1]:
        covering = [r for r in rows if r["rung"] == rung
                    and r["reynolds_cell"] >= load["reynolds_cell"] * (1 - 1e-9)
                    and r["strain_estimate"] >= load["strain_estimate"] * (1 - 1e-9)]
        if not covering:
            continue
        # the least severe measured load that still bounds the scene's, from the rows of either dimension (the 2D
        # errors bound the 3D ones wherever both were measured: examples/repro_13_fidelity_3d.py); at one load
        # the scene's own dimension
        bound = min(covering, key=lambda r: (r["reynolds_cell"], r["strain_estimate"], int(r["dim"]) != spec.dim))
        if bound["psi_mis_error_max"] <= tolerance:
            source = f"{int(bound['dim'])}D rows" + ("" if int(bound["dim"]) == spec.dim else
                                                     f", which bound the {spec.dim}D errors")
            return {"rung": rung, "estimated_error": bound["psi_mis_error_max"], "load": load,
                    "table": str(ERROR_TABLE.name),
                    "why": (f"lowest rung within tolerance {tolerance:g}: measured |psi_mis - top| <= "
                            f"{bound['psi_mis_error_max']:.2g} at Re {bound['reynolds_cell']:.3g} >= "
                            f"{load['reynolds_cell']:.3g} and strain {bound['strain_estimate']:.2g} >= "
                            f"{load['strain_estimate']:.2g} ({source} of the table)")}
    return {"rung": TOP_RUNG, "estimated_error": 0.0, "load": load, "table": str(ERROR_TABLE.name),
            "why": (f"no lower rung is measured within tolerance {tolerance:g} at Re {load['reynolds_cell']:.3g}, "
                    f"strain {load['strain_estimate']:.2g}: the top rung")}


def measure_points(loads: Sequence[tuple[float, float]], *, gaps_um: Sequence[float] = TABLE_GAPS_UM,
                   rungs: Sequence[str] = RUNG_ORDER, dim: int = 2, mesh: str = "default",
                   shape: str = "hemisphere", cache=None, progress: Progress | None = None
                   ) -> dict[tuple[float, float, str, float], dict[str, Any]]:
    """Solve the aligned pair (α = 0) of every load ``(velocity at 10 µm in m/s, E in Pa)``, rung and gap.

    Returns ``{(v, e, rung, gap_um): point}`` with ``point`` the cached result of
    :func:`cellmap.calibration.compute_point`, or ``{"failed": reason}`` where the solver failed (divergence,
    inverted elements: nothing is cached for it). Every point goes through the cache, so the table's points
    also serve later calibrations.
    """
    from cellmap.cache import ResultCache

    cache = cache or ResultCache()
    jobs = [(v, e, rung, gap) for v, e in loads for rung in rungs for gap in gaps_um]
    results: dict[tuple[float, float, str, float], dict[str, Any]] = {}
    for v, e, rung, gap in jobs:
        spec = CalibrationSpec(dim=dim, shape=shape, young_pa=e, inflow=Inflow("at-height", v, 10.0),
                               fidelity=rung, mesh=mesh)
        d = 2 * spec.cell_shape().max_radius_um + gap
        point = compute_point(spec.to_dict(), d, 0.0, str(cache.root))
        results[(v, e, rung, gap)] = point.get("result", point)
        report(progress, len(results), len(jobs), "point")
    return results


def error_rows(results: dict[tuple[float, float, str, float], dict[str, Any]], *, dim: int = 2,
               mesh: str = "default", shape: str = "hemisphere") -> list[dict[str, Any]]:
    """Rows of the error table from :func:`measure_points`' results: each rung against the top rung.

    The error of a rung at a load is the largest |ψ_Mis(rung) − ψ_Mis(top rung)| over the gaps and both cells
    (anterior and posterior). A load whose top rung failed at any gap gives no rows; a rung that failed there
    gives none either (the table then has no claim for it, and :func:`choose_rung` looks further).
    """
    loads = sorted({(v, e) for v, e, _, _ in results})
    gaps = sorted({g for _, _, _, g in results})
    rungs = [r for r in RUNG_ORDER if any(k[2] == r for k in results)]
    rows = []
    for v, e in loads:
        tops = [results.get((v, e, TOP_RUNG, g), {}) for g in gaps]
        if any("psi_observed" not in t for t in tops):
            continue
        spec = CalibrationSpec(dim=dim, shape=shape, young_pa=e, inflow=Inflow("at-height", v, 10.0),
                               fidelity=TOP_RUNG, mesh=mesh)
        load = scene_load(spec)
        for rung in rungs:
            mine = [results.get((v, e, rung, g), {}) for g in gaps]
            if any("psi_observed" not in m for m in mine):
                continue
            err, top_min = 0.0, math.inf
            for top, point in zip(tops, mine):
                for side in ("psi_observed", "psi_neighbour"):
                    err = max(err, abs(point[side]["psi_mis"] - top[side]["psi_mis"]))
                    top_min = min(top_min, top[side]["psi_mis"])
            rows.append({"rung": rung, "dim": dim, "shape": shape, "mesh": mesh, "velocity_at_10um_m_s": v,
                         "young_pa": e, "reynolds_cell": load["reynolds_cell"],
                         "strain_estimate": load["strain_estimate"], "psi_mis_error_max": err,
                         "psi_mis_top_min": top_min,
                         # the solver's time, even when cached
                         "wall_time_s_per_point": sum(m["wall_time_s"] for m in mine) / len(mine)})
    return rows


def write_error_table(rows: Sequence[dict[str, Any]], out_path: str | Path = ERROR_TABLE, *,
                      keep_other_dims: bool = True) -> None:
    """Write ``rows`` as the error table (atomically); rows of other dimensions already there are kept."""
    from cellmap.core.atomicio import write_text_atomic

    dims = {int(r["dim"]) for r in rows}
    kept = []
    if keep_other_dims and Path(out_path).is_file():
        kept = [r for r in read_error_table(out_path) if int(r["dim"]) not in dims]
    lines = [",".join(COLUMNS)] + [",".join(str(int(r[c]) if c == "dim" else r[c]) for c in COLUMNS)
                                   for r in [*kept, *rows]]
    write_text_atomic(Path(out_path), "\n".join(lines) + "\n")


def measure_error_table(out_path: str | Path = ERROR_TABLE, *, velocities_at_10um_m_s=TABLE_VELOCITIES_AT_10UM_M_S,
                        youngs_pa=TABLE_YOUNG_PA, gaps_um: Sequence[float] = TABLE_GAPS_UM, dim: int = 2,
                        mesh: str = "default", shape: str = "hemisphere", cache=None,
                        progress: Progress | None = None) -> list[dict[str, Any]]:
    """Solve aligned pairs at every rung and load of the table and write the errors against the top rung.

    ``progress`` (:class:`cellmap.core.progress.Progress`) is told of every finished point.
    """
    loads = [(v, e) for v in velocities_at_10um_m_s for e in youngs_pa]
    results = measure_points(loads, gaps_um=gaps_um, dim=dim, mesh=mesh, shape=shape, cache=cache,
                             progress=progress)
    rows = error_rows(results, dim=dim, mesh=mesh, shape=shape)
    write_error_table(rows, out_path)
    return rows


if __name__ == "__main__":  # python -m cellmap.fidelity [OUT.csv]: remeasure the table
    import sys

    measure_error_table(sys.argv[1] if len(sys.argv) > 1 else ERROR_TABLE,
                        progress=lambda done, total, what: print(f"{done}/{total} {what}s", file=sys.stderr))
