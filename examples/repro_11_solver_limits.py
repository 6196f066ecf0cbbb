"""Solver limits (issue 15): the smallest gap between two cells, and how far two-way coupling converges (2D).

Three sweeps on the aligned 2D hemisphere pair (default mesh), each from a safe value towards the limit:

* gap between the footprints, 2 µm down to 0.05 µm (Navier–Stokes, linear, one-way, 0.2 m/s at 10 µm).
  cellmap refuses gaps below :data:`cellmap.fsi.problem.MIN_GAP_UM` before meshing; below it the sweep lowers that
  guard *in this process only* to see whether gmsh and the solver would in fact fail there, and whether ψ
  still behaves (the guard's value is then checked against a measurement, not a guess);
* velocity at 10 µm height for two-way coupling (Neo-Hookean) at E = 10 kPa, 0.2 m/s upwards, doubling;
* Young's modulus for two-way coupling at 0.2 m/s, 625 Pa downwards, halving.

Each point solves the pair scene once (:func:`cellmap.fsi.scene.solve_scene`) and records whether it converged, the
coupling iterations, the largest displacement, the wall time, or the first line of the error. A sweep stops
after its first two failures. ``--quick``: the coarse mesh and three points per sweep. ``--check-3d`` adds a
3D coarse pair at the guard's 0.5 µm gap and at 0.25 µm (guard lowered): rows ``gap-3d`` of the CSV, not drawn;
``--only-3d`` runs those alone into ``repro_11_solver_limits_3d.csv``.

Run: ``python examples/repro_11_solver_limits.py [--quick] [--check-3d | --only-3d] [--out DIR]``
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from repro_common import figure_style, parse_args, resolution_label, save_figure, save_record, save_rows, say  # noqa: E402

STEM = "repro_11_solver_limits"
GAPS_UM = (2.0, 1.0, 0.5, 0.4, 0.25, 0.1, 0.05)
VELOCITIES_M_S = (0.2, 0.4, 0.8, 1.6, 3.2, 6.4)
YOUNGS_PA = (625.0, 312.5, 156.25, 78.125, 39.0625, 19.53125)
GAPS_3D_UM = (0.5, 0.25)
QUICK = {"gap": (1.0, 0.5, 0.25), "velocity": (0.2, 0.8, 3.2), "young": (625.0, 156.25, 39.0625)}
TWO_WAY = "navier-stokes/neo-hookean/two-way"
ONE_WAY = "navier-stokes/linear/one-way"


def pair_scene(*, gap_um: float = 5.0, velocity_m_s: float = 0.2, young_pa: float = 10e3, fidelity: str, mesh: str,
               dim: int = 2):
    from cellmap.core.scene import Fidelity, Inflow, Material, MeshLevel
    from cellmap.fsi.problem import Cell, Scene

    d = 20.0 + gap_um
    return Scene(cells=(Cell(0.0, 0.0), Cell(d, 0.0)), dim=dim, inflow=Inflow("at-height", velocity_m_s, 10.0),
                 material=Material(young_pa, 0.49), fidelity=Fidelity.parse(fidelity), mesh=MeshLevel.named(mesh, dim))


def try_solve(build, **record) -> dict:
    """Build the scene and solve it; the record of what happened (never raises for a solver or mesh failure)."""
    from cellmap.fsi.errors import FsiError
    from cellmap.fsi.scene import solve_scene, unit_keys

    started = time.perf_counter()
    row = dict(record, converged=False, coupling_iterations=0, displacement_max_um=math.nan,
               mises_surface_integral_pa_m_cell1=math.nan, error="")
    try:
        solution = solve_scene(build())
    except (FsiError, RuntimeError, ValueError, IndexError) as exc:  # what a user would see, first line
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        row["error"] = f"{type(exc).__name__}: {text}"
    else:
        row.update(converged=True, coupling_iterations=solution.run["coupling_iterations"],
                   displacement_max_um=1e6 * max(m["displacement_max_m"] for m in solution.measurands),
                   # per metre of depth in 2D, the integral itself (Pa·m²) in 3D
                   mises_surface_integral_pa_m_cell1=solution.measurands[1][
                       unit_keys(solution.scene.dim)["mises_surface_integral"]])
    row["wall_time_s"] = time.perf_counter() - started
    say(f"{record}: {'ok' if row['converged'] else row['error']}")
    return row


def gap_sweep(gaps, mesh: str, dim: int = 2) -> list[dict]:
    """Pairs at shrinking gaps; below the guard the guard is lowered in this process to measure the real limit."""
    import cellmap.fsi.problem as problem

    guard = problem.MIN_GAP_UM
    rows, failures = [], 0
    for gap in gaps:
        below = gap < guard
        sweep = "gap" if dim == 2 else "gap-3d"
        refused = try_solve(lambda: pair_scene(gap_um=gap, fidelity=ONE_WAY, mesh=mesh, dim=dim), sweep=sweep,
                            gap_um=gap, guard="on") if below else None
        problem.MIN_GAP_UM = min(guard, 0.5 * gap) if below else guard
        try:
            row = try_solve(lambda: pair_scene(gap_um=gap, fidelity=ONE_WAY, mesh=mesh, dim=dim), sweep=sweep,
                            gap_um=gap, guard="lowered" if below else "on")
        finally:
            problem.MIN_GAP_UM = guard
        row["refused_with_guard"] = refused["error"] if refused else ""
        rows.append(row)
        failures += not row["converged"]
        if failures >= 2:
            break
    return rows


def coupling_sweep(name: str, values, mesh: str) -> list[dict]:
    """Two-way coupling at increasing load (velocity) or decreasing stiffness (E), until two failures."""
    rows, failures = [], 0
    for value in values:
        kwargs = {"velocity_m_s": value} if name == "velocity" else {"young_pa": value}
        row = try_solve(lambda: pair_scene(fidelity=TWO_WAY, mesh=mesh, **kwargs), sweep=name,
                        **({"velocity_at_10um_m_s": value, "young_pa": 10e3} if name == "velocity"
                           else {"velocity_at_10um_m_s": 0.2, "young_pa": value}))
        rows.append(row)
        failures += not row["converged"]
        if failures >= 2:
            break
    return rows


def limits(rows: list[dict]) -> dict:
    """The last converged and first failed value of each sweep."""
    out = {}
    for sweep, key, better in (("gap", "gap_um", max), ("velocity", "velocity_at_10um_m_s", min),
                               ("young", "young_pa", max)):
        mine = [r for r in rows if r["sweep"] == sweep]
        ok = [r[key] for r in mine if r["converged"]]
        bad = [r[key] for r in mine if not r["converged"]]
        out[sweep] = {"last_converged": (min(ok) if sweep in ("gap", "young") else max(ok)) if ok else None,
                      "first_failed": better(bad) if bad else None,
                      "first_error": next((r["error"] for r in mine if not r["converged"]), "")}
    return out


def read_rows(path: Path) -> list[dict]:
    """The rows of a CSV this script wrote, with numbers and flags typed again (for ``--replot``)."""
    import csv

    def typed(key, value):
        if key == "converged":
            return value == "True"
        if key in ("sweep", "guard", "error", "refused_with_guard"):
            return value
        return float(value) if value != "" else math.nan

    with open(path, newline="", encoding="utf-8") as fh:
        return [{k: typed(k, v) for k, v in row.items()} for row in csv.DictReader(fh)]


def limits_figure(rows: list[dict], note: str):
    """Per sweep: a response that grows towards the limit against the swept value; failures marked, limit shaded."""
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter, NullLocator

    fig, axes = plt.subplots(1, 3, figsize=(7.4, 2.7))
    specs = (("gap", "gap_um", "footprint gap (µm), 0.2 m/s, 10 kPa", "mises_surface_integral_mpa_m_cell1",
              "∫σ_Mis over cell 2 (mPa·m)"),
             ("velocity", "velocity_at_10um_m_s", "velocity at 10 µm (m/s), E = 10 kPa", "displacement_max_um",
              "largest displacement (µm)"),
             ("young", "young_pa", "Young's modulus E (Pa), 0.2 m/s", "displacement_max_um",
              "largest displacement (µm)"))
    rows = [dict(r, mises_surface_integral_mpa_m_cell1=1e3 * r["mises_surface_integral_pa_m_cell1"]) for r in rows]
    for ax, (sweep, key, xlabel, ykey, ylabel) in zip(axes, specs):
        mine = sorted((r for r in rows if r["sweep"] == sweep), key=lambda r: r[key])
        ok = [r for r in mine if r["converged"]]
        bad = [r for r in mine if not r["converged"]]
        ax.plot([r[key] for r in ok], [r[ykey] for r in ok], "o-", color="tab:blue", label="converged")
        if bad:
            y0 = min([r[ykey] for r in ok], default=1.0)
            ax.plot([r[key] for r in bad], [y0] * len(bad), "x", color="tab:red", markersize=7,
                    label="failed (solver error)")
            failed = [r[key] for r in bad]  # beyond the limit: upwards in velocity, downwards in E
            span = (min(failed), 1.25 * max(failed)) if sweep == "velocity" else (0.8 * min(failed), max(failed))
            ax.axvspan(*span, color="tab:red", alpha=0.08)
        if sweep == "gap":
            ax.axvline(0.5, color="0.4", linestyle="--", linewidth=0.8, label="guard (refused below)")
        ax.set_xscale("log")
        values = [r[key] for r in mine if not (sweep == "gap" and r[key] == 0.4)]  # 0.4 would overprint 0.5
        ax.xaxis.set_minor_locator(NullLocator())
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xticks(values, [f"{v:.3g}" for v in values], rotation=45, fontsize=6.5)
        if sweep != "gap":
            ax.set_yscale("log")
        ax.set_xlabel(xlabel, fontsize=8)
        ax.set_ylabel(ylabel, fontsize=8)
        ax.legend(fontsize=6, loc="upper left" if sweep == "gap" else "best")
    fig.text(0.01, -0.06, note, fontsize=6, color="0.3")
    fig.tight_layout()
    return fig


#: The columns of the CSV, one row per solve.
COLUMNS = ("sweep", "gap_um", "velocity_at_10um_m_s", "young_pa", "guard", "converged", "coupling_iterations",
           "displacement_max_um", "mises_surface_integral_pa_m_cell1", "wall_time_s", "error", "refused_with_guard")


def main(argv=None) -> int:
    args = parse_args(__doc__.splitlines()[0], argv, replot=True, check_3d=True, only_3d=True)
    figure_style()
    mesh = "coarse" if args.quick else "default"
    note = resolution_label(args.quick, f"2D {mesh} mesh, aligned hemisphere pair (d = 25 µm unless swept)")
    if args.replot:
        save_figure(limits_figure(read_rows(args.out / f"{STEM}.csv"), note), args.out, STEM)
        return 0
    import cellmap.fsi.jit  # noqa: F401  (dolfinx_solver before dolfinx)

    if args.only_3d:  # the 3D gap rows alone, beside the 2D run's outputs
        rows = gap_sweep(GAPS_3D_UM, "coarse", dim=3)
        save_rows([{c: r.get(c, "") for c in COLUMNS} for r in rows], args.out, STEM + "_3d")
        return 0
    grid = QUICK if args.quick else {"gap": GAPS_UM, "velocity": VELOCITIES_M_S, "young": YOUNGS_PA}
    rows = gap_sweep(grid["gap"], mesh)
    rows += coupling_sweep("velocity", grid["velocity"], mesh)
    rows += coupling_sweep("young", grid["young"], mesh)
    if args.check_3d:  # one 3D coarse look at the gap guard: at it, and below it with the guard lowered
        rows += gap_sweep(GAPS_3D_UM, "coarse", dim=3)
    table = [{c: r.get(c, "") for c in COLUMNS} for r in rows]
    found = limits(rows)
    save_rows(table, args.out, STEM)
    save_figure(limits_figure(rows, note), args.out, STEM)
    save_record({"item": "solver-limits", "mesh": mesh, "quick": args.quick, "limits": found}, args.out, STEM)
    for sweep, lim in found.items():
        say(f"{sweep}: last converged {lim['last_converged']}, first failed {lim['first_failed']} {lim['first_error']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
