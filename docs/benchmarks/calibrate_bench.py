"""Calibration time per point per rung, from the solver wall times stored in a cellmap cache.

Every cached point records the wall time of its solver run (pair + single-cell references). This script
collects them per (dimension, mesh level, rung), writes ``calibrate_point_times.csv``, a chart
``calibrate_point_times.png`` and the medians to ``cellmap/data/point_times.json`` (which ``cellmap analyze``
uses to say how long a cold calibration will take before it starts).

Run: ``CELLMAP_CACHE_DIR=$HOME/.cache/cellmap .venv/bin/python docs/benchmarks/calibrate_bench.py`` (one or
more cache folders, separated by ``:``). A (dimension, mesh, rung) found in the caches replaces its row of
the CSV; the others keep the row measured before.
"""

from __future__ import annotations

import json
import os
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT))

from cellmap.core.atomicio import write_text_atomic  # noqa: E402
from cellmap.cache import ResultCache  # noqa: E402
from cellmap.calibration import RUNG_ORDER, physics_schema_version  # noqa: E402


def collect(cache: ResultCache) -> dict[tuple[int, str, str], list[float]]:
    times: dict[tuple[int, str, str], list[float]] = defaultdict(list)
    for entry in cache.entries():
        p = entry.parameters
        if p.get("kind") != "pair-point":
            continue
        if entry.schema_version != physics_schema_version(p["fidelity"]):
            continue  # solved by an earlier solver: its time is not what a calibration costs now
        times[(int(p["dim"]), p["mesh"]["name"], p["fidelity"])].append(float(entry.result["wall_time_s"]))
    return times


def main() -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # several caches may be given, separated by os.pathsep (e.g. an older one and the user cache)
    roots = [r for r in os.environ.get("CELLMAP_CACHE_DIR", "").split(os.pathsep) if r] or [None]
    times: dict[tuple[int, str, str], list[float]] = defaultdict(list)
    for root in roots:
        for key, values in collect(ResultCache(root)).items():
            times[key] += values
    # rows of (dim, mesh, rung) not in the given caches stay as measured before (solver changes make old
    # points slower than new ones, so a rung measured again replaces its old row instead of mixing with it)
    rows = {}
    csv_path = HERE / "calibrate_point_times.csv"
    if csv_path.exists():
        for line in csv_path.read_text(encoding="utf-8").splitlines()[1:]:
            d, m, r, *_ = line.split(",")
            rows[(int(d), m, r)] = line
    for key, values in times.items():
        t = np.array(values)
        rows[key] = f"{key[0]},{key[1]},{key[2]},{t.size},{np.median(t):.3f},{t.min():.3f},{t.max():.3f}"
    order = sorted(rows, key=lambda k: (k[0], k[1], RUNG_ORDER.index(k[2]) if k[2] in RUNG_ORDER else 9))
    lines = ["dim,mesh,rung,points,wall_time_s_median,wall_time_s_min,wall_time_s_max"]
    medians = {}
    for key in order:
        lines.append(rows[key])
        medians[f"{key[0]}d/{key[1]}/{key[2]}"] = float(rows[key].split(",")[4])
    write_text_atomic(HERE / "calibrate_point_times.csv", "\n".join(lines) + "\n")
    write_text_atomic(ROOT / "cellmap" / "data" / "point_times.json", json.dumps(medians, indent=1) + "\n")
    fig, ax = plt.subplots(figsize=(8, 0.45 * len(order) + 1.8))
    labels = [f"{d}D {m} {r}" for d, m, r in order]
    y = np.arange(len(order))
    for i, key in enumerate(order):
        if key in times:
            ax.scatter(times[key], np.full(len(times[key]), i), s=12, color="0.5", zorder=2)
        ax.scatter([medians[f"{key[0]}d/{key[1]}/{key[2]}"]], [i], marker="|", s=300, color="C3", zorder=3)
    ax.set_yticks(y, labels, fontsize=8)
    ax.set_xscale("log")
    ax.set_xlabel("wall time per point (s): pair + 2 references; red: median\n"
                  "(grey: single points; rows without them kept from an earlier run)", fontsize=8)
    ax.set_title("cellmap calibrate: solver time per point per rung", fontsize=10)
    fig.tight_layout()
    from io import BytesIO

    buf = BytesIO()
    fig.savefig(buf, format="png", dpi=150)
    from cellmap.core.atomicio import write_bytes_atomic

    write_bytes_atomic(HERE / "calibrate_point_times.png", buf.getvalue())
    speed_accuracy_chart(plt)
    print("\n".join(lines))
    return 0


def speed_accuracy_chart(plt) -> None:
    """Error against the top rung vs time per point, per rung and load (cellmap/data/fidelity_errors.csv)."""
    from io import BytesIO

    from cellmap.core.atomicio import write_bytes_atomic
    from cellmap.fidelity import read_error_table

    rows = read_error_table()
    fig, ax = plt.subplots(figsize=(9.5, 4.2))
    markers = dict(zip(RUNG_ORDER, "os^D"))
    loads = sorted({(r["velocity_at_10um_m_s"], r["young_pa"]) for r in rows})
    colours = {load: f"C{i}" for i, load in enumerate(loads)}
    for r in rows:
        err = max(r["psi_mis_error_max"], 1e-6)  # the top rung is its own reference: drawn at the floor
        ax.scatter(r["wall_time_s_per_point"], err, marker=markers[r["rung"]],
                   color=colours[(r["velocity_at_10um_m_s"], r["young_pa"])], s=36)
    for rung, m in markers.items():
        ax.scatter([], [], marker=m, color="0.3", label=rung)
    for load, c in colours.items():
        ax.scatter([], [], marker="s", color=c, label=f"{load[0]:g} m/s at 10 µm, E {load[1]:g} Pa")
    ax.axhline(0.01, color="C3", lw=0.8, ls="--")
    ax.text(ax.get_xlim()[0], 0.011, " default tolerance 0.01", color="C3", fontsize=7)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("wall time per point (s), 2D coarse mesh, pair + references")
    ax.set_ylabel("max |psi_Mis - psi_Mis(top rung)|")
    ax.set_title("rungs of the fidelity ladder: speed against accuracy (1e-6: the top rung itself)", fontsize=9)
    ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    buf = BytesIO()
    fig.savefig(buf, format="png", dpi=150)
    write_bytes_atomic(HERE / "calibrate_rungs_speed_accuracy.png", buf.getvalue())


if __name__ == "__main__":
    sys.exit(main())
