"""Where the approximations fail (issue 15), the 3D planes: each cheaper rung against the next one up, in 3D.

The 3D counterpart of ``repro_10_fidelity_2d.py``, on the points the 3D reproductions already solved: the
aligned 10 µm hemisphere pair at d = 25 µm, α = 0, on the coarse 3D mesh (2 µm at the cells, the mesh of
``repro_04_young.py``):

* one-way against two-way coupling and linear against Neo-Hookean over E (625-40 000 Pa) at the source's flow,
  0.2 m/s at 10 µm (cell Re 2.87): the two-way and Neo-Hookean one-way points of ``repro_04_young.py``;
* Stokes against Navier–Stokes over the cell Reynolds number: the linear one-way rung at 0.005, 0.02, 0.065,
  0.2 and 0.45 m/s against one Stokes point (Stokes with a linear one-way cell is load-invariant: one solve
  serves every v and E, and the cache key says so);
* every rung also at 0.05, 0.02, 0.01 and 0.005 m/s for E = 625 and 10 000 Pa (:data:`LOW_VELOCITY_LOADS`),
  below the source's flow (cell Re 0.72, 0.29, 0.14 and 0.072).

The same points give the 3D rows of ``cellmap/data/fidelity_errors.csv`` (``--write-table``), from which
``--fidelity auto`` chooses for a 3D scene; loads they do not cover fall back on the 2D rows, whose errors
bound the 3D ones wherever both were measured (this script prints and records the ratio).

``--quick``: 2D on the coarse mesh, two E and one extra velocity (for the slow tests; seconds a point). Full:
3D coarse; points not in the cache are solved (about 4-13 min each on a shared 2-core machine).

Run: ``python examples/repro_13_fidelity_3d.py [--quick] [--out DIR] [--cache-dir DIR] [--write-table]``
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from repro_10_fidelity_2d import (LEVELS, NS_LINEAR, PLANES, STOKES, boundaries, crossing, fidelity_figure,  # noqa: E402
                                  plane_errors, point_rows)
from repro_common import DEFAULT_OUT, figure_style, resolution_label, save_figure, save_record, save_rows, say  # noqa: E402

STEM = "repro_13_fidelity_3d"
GAP_UM = 5.0  # d = 25 µm for the 10 µm hemisphere
VELOCITY_M_S = 0.2
YOUNGS_PA = (625.0, 1250.0, 2500.0, 5000.0, 10000.0, 20000.0, 40000.0)
REYNOLDS_EXTRA_V = (0.005, 0.02, 0.065, 0.45)
#: Loads below the source's flow with every rung (0.05 m/s: session 10; 0.02-0.005 m/s: session 11): 3D
#: table rows where the 2D rows answered before.
LOW_VELOCITY_LOADS = tuple((v, e) for v in (0.05, 0.02, 0.01, 0.005) for e in (625.0, 10000.0))
QUICK_YOUNGS_PA, QUICK_EXTRA_V = (2500.0, 10000.0), (0.065,)


def parse(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2D coarse mesh, two E, one extra velocity (slow tests)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})")
    parser.add_argument("--cache-dir", help="result cache (default: $CELLMAP_CACHE_DIR or the user cache)")
    parser.add_argument("--write-table", action="store_true",
                        help="rewrite the 3D rows of cellmap/data/fidelity_errors.csv from these measurements")
    args = parser.parse_args(argv)
    if args.quick and args.write_table:
        parser.error("--write-table needs the full 3D run, not --quick")
    args.out.mkdir(parents=True, exist_ok=True)
    return args


def bound_by_2d(table_rows: list[dict], rows_2d: list[dict]) -> list[dict]:
    """Each 3D row's error against the 2D table's row of the same rung at the nearest load that is at least as
    severe (the row ``--fidelity auto`` would read for that load without 3D rows)."""
    out = []
    for row in table_rows:
        covering = [r for r in rows_2d if r["rung"] == row["rung"]
                    and r["reynolds_cell"] >= row["reynolds_cell"] * (1 - 1e-9)
                    and r["strain_estimate"] >= row["strain_estimate"] * (1 - 1e-9)]
        if not covering:
            continue
        bound = min(covering, key=lambda r: (r["reynolds_cell"], r["strain_estimate"]))
        out.append({"rung": row["rung"], "young_pa": row["young_pa"], "reynolds_cell": row["reynolds_cell"],
                    "error_3d": row["psi_mis_error_max"], "error_2d_bound": bound["psi_mis_error_max"],
                    "bounded": row["psi_mis_error_max"] <= bound["psi_mis_error_max"]})
    return out


def stokes_against_top(table_rows: list[dict]) -> list[dict]:
    """Where Stokes leaves 1 % and 5 % against the top rung (not only against Navier–Stokes / linear), along Re
    per E, from the loads with every rung: the whole ladder's error, deformation and coupling included.
    NaN where the least Re measured is already above the level (the crossing lies below it) or none reaches it."""
    out = []
    for e in sorted({r["young_pa"] for r in table_rows}):
        mine = sorted((r for r in table_rows if r["rung"] == STOKES and r["young_pa"] == e),
                      key=lambda r: r["reynolds_cell"])
        if len(mine) < 2:
            continue
        x, y = [r["reynolds_cell"] for r in mine], [r["psi_mis_error_max"] for r in mine]
        for level in LEVELS:
            out.append({"young_pa": e, "level": level, "reynolds_boundary": crossing(x, y, level),
                        "least_reynolds": x[0], "error_at_least_reynolds": y[0], "n_loads": len(mine)})
    return out


def main(argv=None) -> int:
    args = parse(argv)
    figure_style()
    from cellmap.cache import ResultCache
    from cellmap.fidelity import ERROR_TABLE, RUNG_ORDER, error_rows, measure_points, read_error_table, write_error_table

    dim, mesh = (2, "coarse") if args.quick else (3, "coarse")
    youngs = QUICK_YOUNGS_PA if args.quick else YOUNGS_PA
    extra_v = QUICK_EXTRA_V if args.quick else REYNOLDS_EXTRA_V
    cache = ResultCache(args.cache_dir)

    def progress(done, total, what):
        say(f"{done}/{total} {what}s")

    loads = [(VELOCITY_M_S, e) for e in youngs] + ([] if args.quick else list(LOW_VELOCITY_LOADS))
    say(f"ladder: {len(loads)} loads x {len(RUNG_ORDER)} rungs ({dim}D {mesh} mesh; cached points are read)")
    results = measure_points(loads, gaps_um=(GAP_UM,), dim=dim, mesh=mesh, cache=cache, progress=progress)
    extra = [(v, youngs[-1]) for v in extra_v]
    say(f"Reynolds plane: {len(extra)} extra velocities, linear one-way rungs")
    results.update(measure_points(extra, gaps_um=(GAP_UM,), rungs=(STOKES, NS_LINEAR), dim=dim, mesh=mesh,
                                  cache=cache, progress=progress))
    rows = point_rows(results, {}, dim=dim)
    errors_by_plane = {name: plane_errors(rows, cheap, rich) for name, cheap, rich, _ in PLANES}
    bounds = boundaries(errors_by_plane)
    failures = [r for r in rows if r["failed"]]
    table_rows = error_rows({k: v for k, v in results.items() if (k[0], k[1]) in set(loads)}, dim=dim, mesh=mesh)
    checks = bound_by_2d(table_rows, [r for r in read_error_table() if int(r["dim"]) == 2]) if dim == 3 else []
    stokes_top = stokes_against_top(table_rows)
    note = resolution_label(args.quick, f"{dim}D {mesh} mesh, aligned hemisphere pair at d = 25 µm; "
                            f"v = {', '.join(f'{v:g}' for v in sorted({k[0] for k in results}))} m/s at 10 µm; "
                            f"E = {', '.join(f'{e:g}' for e in youngs)} Pa")
    save_rows(rows, args.out, STEM + "_points")
    save_rows([r for errs in errors_by_plane.values() for r in errs], args.out, STEM)
    save_rows(bounds, args.out, STEM + "_boundaries")
    write_error_table(table_rows, args.out / f"{STEM}_fidelity_errors.csv", keep_other_dims=False)
    save_figure(fidelity_figure(errors_by_plane, bounds, failures, note), args.out, STEM)
    save_record({"item": "fidelity-3d", "dim": dim, "mesh": mesh, "quick": args.quick, "gap_um": GAP_UM,
                 "failures": failures, "boundaries": bounds, "bounded_by_2d_table": checks,
                 "stokes_against_top_rung": stokes_top}, args.out, STEM)
    if args.write_table:
        write_error_table(table_rows, ERROR_TABLE)
        say(f"rewrote the 3D rows of {ERROR_TABLE}")
    for b in bounds:
        say(f"{b['plane']} [{b['group']}]: {100 * b['level']:g} % at {b['axis']} {b['boundary']:.3g} "
            f"(max error {b['max_error']:.3g} at {b['at_max_load']:.3g})")
    for b in stokes_top:
        say(f"Stokes vs top rung [E = {b['young_pa']:g} Pa, {b['n_loads']} loads]: {100 * b['level']:g} % at Re "
            f"{b['reynolds_boundary']:.3g} (error {b['error_at_least_reynolds']:.3g} at the least Re, "
            f"{b['least_reynolds']:.3g})")
    if checks:
        say(f"3D errors within the 2D table's bound: {sum(c['bounded'] for c in checks)} of {len(checks)} rows")
    return 0


if __name__ == "__main__":
    sys.exit(main())
