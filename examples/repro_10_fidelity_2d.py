"""Where the approximations fail (issue 15), the 2D planes: each cheaper rung against the next one up.

The aligned 2D hemisphere pair at d = 25 µm (the embedded maps' geometry), α = 0, is solved at every rung of
the fidelity ladder (SPEC §7) over a grid of loads, the velocity at 10 µm height v and Young's modulus E:

* Stokes against Navier–Stokes over the cell Reynolds number (linear elastic, one-way);
* one-way against two-way coupling over E and v (Neo-Hookean);
* linear elastic against Neo-Hookean over the strain estimate τ/E (Navier–Stokes, one-way).

The error of a rung is max |ψ_Mis(rung) − ψ_Mis(next rung up)| over both cells (ψ_ante and ψ_post); where it
leaves 1 % and 5 % is found by log-linear interpolation between measured loads and charted. The same points
(cached) give the rows of ``cellmap/data/fidelity_errors.csv`` (each rung against the top rung), from which
``--fidelity auto`` chooses: the full run rewrites that table's 2D rows (``--write-table``).

``--quick``: the coarse mesh and two loads; full: the default mesh and the loads of
:data:`cellmap.fidelity.TABLE_VELOCITIES_AT_10UM_M_S` × :data:`~cellmap.fidelity.TABLE_YOUNG_PA`, plus extra
velocities for the Reynolds plane. Results go through the cache (``--cache-dir``, default the user cache).

Run: ``python examples/repro_10_fidelity_2d.py [--quick] [--out DIR] [--cache-dir DIR] [--write-table]``
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from repro_common import DEFAULT_OUT, figure_style, resolution_label, save_figure, save_record, save_rows, say  # noqa: E402

STEM = "repro_10_fidelity_2d"
GAP_UM = 5.0  # d = 25 µm for the 10 µm hemisphere
STOKES, NS_LINEAR, NS_NH, TOP = ("stokes/linear/one-way", "navier-stokes/linear/one-way",
                                 "navier-stokes/neo-hookean/one-way", "navier-stokes/neo-hookean/two-way")
#: the planes: (name, cheaper rung, richer rung, load axis)
PLANES = (("Stokes vs Navier-Stokes", STOKES, NS_LINEAR, "reynolds_cell"),
          ("linear vs Neo-Hookean", NS_LINEAR, NS_NH, "strain_estimate"),
          ("one-way vs two-way", NS_NH, TOP, "strain_estimate"))
#: extra velocities (m/s at 10 µm) of the Reynolds plane, linear one-way rungs only (E-independent: cheap)
REYNOLDS_EXTRA_V = (0.003, 0.02, 0.1, 0.8)
QUICK_VELOCITIES, QUICK_YOUNGS = (0.01, 0.2), (2500.0,)
LEVELS = (0.01, 0.05)


def parse(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="coarse mesh, two loads (for the slow tests)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})")
    parser.add_argument("--cache-dir", help="result cache (default: $CELLMAP_CACHE_DIR or the user cache)")
    parser.add_argument("--write-table", action="store_true",
                        help="rewrite the 2D rows of cellmap/data/fidelity_errors.csv from these measurements")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    return args


def point_rows(results: dict, loads_by_rung: dict, *, dim: int = 2) -> list[dict]:
    """One row per measured (rung, v, E): ψ_ante, ψ_post, load numbers, wall time, or the failure."""
    from cellmap.calibration import CalibrationSpec
    from cellmap.fidelity import scene_load
    from cellmap.core.scene import Inflow

    rows = []
    for (v, e, rung, _gap), point in sorted(results.items()):
        load = scene_load(CalibrationSpec(dim=dim, young_pa=e, inflow=Inflow("at-height", v, 10.0)))
        ok = "psi_observed" in point
        rows.append({"rung": rung, "velocity_at_10um_m_s": v, "young_pa": e, "reynolds_cell": load["reynolds_cell"],
                     "strain_estimate": load["strain_estimate"],
                     "psi_ante": point["psi_observed"]["psi_mis"] if ok else math.nan,
                     "psi_post": point["psi_neighbour"]["psi_mis"] if ok else math.nan,
                     "wall_time_s": point.get("wall_time_s", math.nan), "failed": "" if ok else point["failed"]})
    return rows


def plane_errors(rows: list[dict], cheap: str, rich: str) -> list[dict]:
    """|ψ(cheap) − ψ(rich)| (largest of ante, post) at every load where both were solved.

    A rung that is provably load-invariant (Stokes: v and E; linear one-way: E) was solved once for all the
    loads it covers; it is matched by the loads it is invariant in.
    """
    from cellmap.calibration import load_invariance

    def key(rung, r):
        inv = load_invariance(rung)
        return (None if inv["velocity"] else r["velocity_at_10um_m_s"], None if inv["young"] else r["young_pa"])

    cheap_by = {key(cheap, r): r for r in rows if r["rung"] == cheap and not r["failed"]}
    out = []
    for r in rows:
        if r["rung"] != rich or r["failed"]:
            continue
        c = cheap_by.get(key(cheap, r))
        if c is None:
            continue
        err = max(abs(c["psi_ante"] - r["psi_ante"]), abs(c["psi_post"] - r["psi_post"]))
        out.append({"cheap": cheap, "rich": rich, "velocity_at_10um_m_s": r["velocity_at_10um_m_s"],
                    "young_pa": r["young_pa"], "reynolds_cell": r["reynolds_cell"],
                    "strain_estimate": r["strain_estimate"], "error": err})
    return out


def crossing(x, y, level: float) -> float:
    """The smallest x (log-linear interpolation) where y, sorted by x, first reaches ``level``; NaN if never."""
    order = np.argsort(x)
    x, y = np.asarray(x, float)[order], np.asarray(y, float)[order]
    for i in range(len(x)):
        if y[i] >= level:
            if i == 0:
                return float(x[0]) if y[0] == level else math.nan  # already above at the least load measured
            t = (level - y[i - 1]) / (y[i] - y[i - 1])
            return float(np.exp(np.log(x[i - 1]) + t * (np.log(x[i]) - np.log(x[i - 1]))))
    return math.nan


def boundaries(errors_by_plane: dict) -> list[dict]:
    """Where each plane's error reaches 1 % and 5 %: along its load axis, per E (or over all for Stokes)."""
    out = []
    for name, _cheap, _rich, axis in PLANES:
        errs = errors_by_plane[name]
        groups = {"all E": errs} if axis == "reynolds_cell" else {
            f"E = {e:g} Pa": [r for r in errs if r["young_pa"] == e] for e in sorted({r["young_pa"] for r in errs})}
        if axis != "reynolds_cell":
            groups["all loads"] = errs
        for group, mine in groups.items():
            if not mine:
                continue
            x = [r[axis] for r in mine]
            y = [r["error"] for r in mine]
            for level in LEVELS:
                out.append({"plane": name, "group": group, "axis": axis, "level": level,
                            "boundary": crossing(x, y, level), "max_error": max(y),
                            "at_max_load": max(x), "n_loads": len(mine)})
    return out


def fidelity_figure(errors_by_plane: dict, bounds: list[dict], failures: list[dict], note: str):
    """One panel per plane: error against its load axis, the 1 % and 5 % levels, and where they are crossed."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(7.4, 2.8))
    labels = {"reynolds_cell": "cell Reynolds number Re (1)", "strain_estimate": "strain estimate τ/E (1)"}
    for ax, (name, cheap, rich, axis) in zip(axes, PLANES):
        errs = errors_by_plane[name]
        youngs = sorted({r["young_pa"] for r in errs})
        groups = [(None, errs)] if axis == "reynolds_cell" else [(e, [r for r in errs if r["young_pa"] == e])
                                                                   for e in youngs]
        for e, mine in groups:
            mine = sorted(mine, key=lambda r: r[axis])
            ax.plot([r[axis] for r in mine], [max(r["error"], 1e-7) for r in mine], "o-",
                    label="E-independent" if e is None else f"E = {e:g} Pa")
        for level, style in zip(LEVELS, (":", "--")):
            ax.axhline(level, color="0.3", linestyle=style, linewidth=0.8, label=f"{100 * level:g} % level")
            b = [x["boundary"] for x in bounds if x["plane"] == name and x["level"] == level
                 and x["group"] in ("all E", "all loads")]
            if b and math.isfinite(b[0]):
                ax.axvline(b[0], color="0.3", linestyle=style, linewidth=0.8)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(labels[axis])
        ax.set_title(name, fontsize=8.5)
        ax.legend(fontsize=5.5, loc="upper left")
    axes[0].set_ylabel("|Δψ_Mis| against the next rung up (1)")
    if failures:
        note += "; failed points: " + ", ".join(f"{f['rung'].split('/')[-1]} v={f['velocity_at_10um_m_s']:g} "
                                                 f"E={f['young_pa']:g}" for f in failures)
    fig.text(0.01, -0.06, note, fontsize=6, color="0.3", wrap=True)
    fig.tight_layout()
    return fig


def main(argv=None) -> int:
    args = parse(argv)
    figure_style()
    from cellmap.cache import ResultCache
    from cellmap.fidelity import (ERROR_TABLE, RUNG_ORDER, TABLE_VELOCITIES_AT_10UM_M_S, TABLE_YOUNG_PA, error_rows,
                                  measure_points, write_error_table)

    mesh = "coarse" if args.quick else "default"
    velocities = QUICK_VELOCITIES if args.quick else TABLE_VELOCITIES_AT_10UM_M_S
    youngs = QUICK_YOUNGS if args.quick else TABLE_YOUNG_PA
    cache = ResultCache(args.cache_dir)

    def progress(done, total, what):
        say(f"{done}/{total} {what}s")

    loads = [(v, e) for v in velocities for e in youngs]
    say(f"ladder: {len(loads)} loads x {len(RUNG_ORDER)} rungs ({mesh} mesh)")
    results = measure_points(loads, gaps_um=(GAP_UM,), mesh=mesh, cache=cache, progress=progress)
    if not args.quick:
        extra = [(v, TABLE_YOUNG_PA[-1]) for v in REYNOLDS_EXTRA_V]
        say(f"Reynolds plane: {len(extra)} extra velocities, linear one-way rungs")
        results.update(measure_points(extra, gaps_um=(GAP_UM,), rungs=(STOKES, NS_LINEAR), mesh=mesh, cache=cache,
                                      progress=progress))
    rows = point_rows(results, {})
    errors_by_plane = {name: plane_errors(rows, cheap, rich) for name, cheap, rich, _ in PLANES}
    bounds = boundaries(errors_by_plane)
    failures = [r for r in rows if r["failed"]]
    table_rows = error_rows({k: v for k, v in results.items() if (k[0], k[1]) in set(loads)}, mesh=mesh)
    note = resolution_label(args.quick, f"2D {mesh} mesh, aligned hemisphere pair at d = 25 µm; "
                            f"v = {', '.join(f'{v:g}' for v in sorted({k[0] for k in results}))} m/s at 10 µm; "
                            f"E = {', '.join(f'{e:g}' for e in youngs)} Pa")
    save_rows(rows, args.out, STEM + "_points")
    save_rows([r for errs in errors_by_plane.values() for r in errs], args.out, STEM)
    save_rows(bounds, args.out, STEM + "_boundaries")
    write_error_table(table_rows, args.out / f"{STEM}_fidelity_errors.csv", keep_other_dims=False)
    save_figure(fidelity_figure(errors_by_plane, bounds, failures, note), args.out, STEM)
    save_record({"item": "fidelity-2d", "mesh": mesh, "quick": args.quick, "gap_um": GAP_UM,
                 "failures": failures, "boundaries": bounds}, args.out, STEM)
    if args.write_table:
        write_error_table(table_rows, ERROR_TABLE)
        say(f"rewrote the 2D rows of {ERROR_TABLE}")
    for b in bounds:
        say(f"{b['plane']} [{b['group']}]: {100 * b['level']:g} % at {b['axis']} {b['boundary']:.3g} "
            f"(max error {b['max_error']:.3g} at {b['at_max_load']:.3g})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
