"""Calibration time per point per rung, from the solver wall times stored in a cellmap cache.

Every cached point records the wall time of its solver run (pair + single-cell references). This script
collects them per (dimension, mesh level, rung), writes ``calibrate_point_times.csv``, a chart
``calibrate_point_times.png`` and the medians to ``cellmap/data/point_times.json`` (which ``cellmap analyze``
uses to say how long a cold calibration will take before it starts).

Run: ``CELLMAP_CACHE_DIR=/tmp/cm_cache_main .venv/bin/python docs/benchmarks/calibrate_bench.py``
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

from cellmap.atomicio import write_text_atomic  # noqa: E402
from cellmap.cache import ResultCache  # noqa: E402
from cellmap.calibration import RUNG_ORDER  # noqa: E402


def collect(cache: ResultCache) -> dict[tuple[int, str, str], list[float]]:
    times: dict[tuple[int, str, str], list[float]] = defaultdict(list)
    for entry in cache.entries():
        p = entry.parameters
        if p.get("kind") != "pair-point":
            continue
        times[(int(p["dim"]), p["mesh"]["name"], p["fidelity"])].append(float(entry.result["wall_time_s"]))
    return times


def main() -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cache = ResultCache(os.environ.get("CELLMAP_CACHE_DIR"))
    times = collect(cache)
    order = sorted(times, key=lambda k: (k[0], k[1], RUNG_ORDER.index(k[2]) if k[2] in RUNG_ORDER else 9))
    lines = ["dim,mesh,rung,points,wall_time_s_median,wall_time_s_min,wall_time_s_max"]
    medians = {}
    for key in order:
        t = np.array(times[key])
        lines.append(f"{key[0]},{key[1]},{key[2]},{t.size},{np.median(t):.3f},{t.min():.3f},{t.max():.3f}")
        medians[f"{key[0]}d/{key[1]}/{key[2]}"] = round(float(np.median(t)), 3)
    write_text_atomic(HERE / "calibrate_point_times.csv", "\n".join(lines) + "\n")
    write_text_atomic(ROOT / "cellmap" / "data" / "point_times.json", json.dumps(medians, indent=1) + "\n")
    fig, ax = plt.subplots(figsize=(7, 0.45 * len(order) + 1.5))
    labels = [f"{d}D {m} {r}" for d, m, r in order]
    y = np.arange(len(order))
    for i, key in enumerate(order):
        ax.scatter(times[key], np.full(len(times[key]), i), s=12, color="0.5", zorder=2)
        ax.scatter([np.median(times[key])], [i], marker="|", s=300, color="C3", zorder=3)
    ax.set_yticks(y, labels, fontsize=8)
    ax.set_xscale("log")
    ax.set_xlabel("wall time per point (s): pair + two single-cell references; red: median")
    ax.set_title("cellmap calibrate: solver time per point per rung (loaded 2-core machine)")
    fig.tight_layout()
    from io import BytesIO

    buf = BytesIO()
    fig.savefig(buf, format="png", dpi=150)
    from cellmap.atomicio import write_bytes_atomic

    write_bytes_atomic(HERE / "calibrate_point_times.png", buf.getvalue())
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
