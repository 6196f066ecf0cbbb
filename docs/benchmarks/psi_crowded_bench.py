"""ψ of crowded layers of 1e5 … 1e6 cells (issue 12): this tree against a baseline tree, in one command.

Layouts: a jittered square grid at 10 000 cells/mm² (10 µm spacing, each cell moved by up to ±2.5 µm), every
cell a 10 µm hemisphere whose footprint the crowded model limits by its nearest neighbour
(:func:`cellmap.models.layer.layer_psi`, the critical rule, the embedded 3D map). Each run is a fresh process (its peak
resident memory is its own); trees alternate run by run so that the load of a shared machine falls on both
alike. Writes ``psi_crowded_bench.csv`` and ``psi_crowded_bench.png`` here.

Run from the project root (the baseline: a checkout of an older commit, e.g. ``git worktree add /tmp/base
71c64fe``): ``.venv/bin/python docs/benchmarks/psi_crowded_bench.py --baseline /tmp/base --repeats 3``
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT))

from cellmap.core.atomicio import write_rows_csv_atomic  # noqa: E402

CHILD = r"""
import json, os, resource, sys, time
import numpy as np
from importlib.resources import files
from cellmap.bench.psi import confluent_layout
from cellmap.models.layer import layer_psi, layout_bounds
from cellmap.models.pair_map import PairMap
n = int(sys.argv[1])
pm = PairMap.load(files("cellmap.data") / "pair_map_3d_hemisphere_default.csv")
pts = confluent_layout(n, density_per_mm2=10_000.0)
t0 = time.perf_counter(); c0 = time.process_time()
r = layer_psi(pts, pm.footprint_radius_um, pm, bounds_um=layout_bounds(pts))
wall, cpu = time.perf_counter() - t0, time.process_time() - c0
print(json.dumps({"wall_s": wall, "cpu_s": cpu, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "psi_median": float(np.nanmedian(r.psi)), "n_crowded": int((r.psi_model == "crowded").sum()),
                  "load_1min": os.getloadavg()[0]}))
"""


def run_child(tree: Path, n: int) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree))
    proc = subprocess.run([sys.executable, "-c", CHILD, str(n)], cwd=tree, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{tree} n={n}: {(proc.stderr.strip().splitlines() or ['no output'])[-1]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", type=Path, required=True, help="a checkout of the code to compare with")
    parser.add_argument("--sizes", default="100000,300000,1000000")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    import numpy as np

    trees = {"this": ROOT, "baseline": args.baseline.resolve()}
    rows = []
    for n in [int(v) for v in args.sizes.split(",")]:
        for rep in range(args.repeats):
            for name, tree in trees.items():
                row = {"tree": name, "n_cells": n, "repeat": rep} | run_child(tree, n)
                rows.append(row)
                print(f"{name:8s} n={n:>8d} wall {row['wall_s']:7.2f} s  peak {row['peak_rss_mb']:6.0f} MB  "
                      f"load {row['load_1min']:.1f}", file=sys.stderr)
    write_rows_csv_atomic(HERE / "psi_crowded_bench.csv", rows)
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.5, 4.2), layout="constrained")
    ax = fig.subplots()
    for k, name in enumerate(trees):
        sizes = sorted({r["n_cells"] for r in rows})
        med = [np.median([r["wall_s"] for r in rows if r["tree"] == name and r["n_cells"] == n]) for n in sizes]
        ax.plot(sizes, med, marker="o", color=f"C{k}", label=f"{name} (median wall)")
    ax.axhline(10, color="grey", ls="-.", lw=1, label="goal 10 s at 1e6")
    ax.set(xscale="log", yscale="log", xlabel="cells (10 000 / mm², crowded footprints)", ylabel="layer_psi wall (s)",
           title=f"crowded ψ, 2 cores, load up to {max(r['load_1min'] for r in rows):.1f}")
    ax.legend()
    fig.savefig(HERE / "psi_crowded_bench.png", dpi=120)
    for n in sorted({r["n_cells"] for r in rows}):
        t = {name: np.median([r["wall_s"] for r in rows if r["tree"] == name and r["n_cells"] == n]) for name in trees}
        m = {name: max(r["peak_rss_mb"] for r in rows if r["tree"] == name and r["n_cells"] == n) for name in trees}
        print(f"n={n}: this {t['this']:.2f} s, baseline {t['baseline']:.2f} s, ratio {t['this'] / t['baseline']:.2f}; "
              f"peak {m['this']:.0f} / {m['baseline']:.0f} MB")


if __name__ == "__main__":
    main()
