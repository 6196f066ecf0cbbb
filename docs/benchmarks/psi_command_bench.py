"""The whole ``cellmap psi`` command on 1e6 crowded cells (issue 12 goal: ≤ 10 s, < 2 GB), as a user runs it.

Layout: the jittered square grid of ``psi_crowded_bench.py`` (10 000 cells/mm², 10 µm spacing, ±2.5 µm jitter),
written once as ``CELLS.csv``; every cell a 10 µm hemisphere that the crowded model limits by its nearest
neighbour, the embedded 3D map. Each run is a fresh process (start-up, reading, ψ, the table and the output
file included); wall time by the clock around it, peak memory from ``wait4``. Variants: the critical rule
alone to CSV and to Parquet (``--rules critical``), all three rules to CSV (the default), and, with
``--baseline TREE``, that tree's default command (the code before ``--rules``), run alternately with the others
so that the load of a shared machine falls on all alike. Writes ``psi_command_bench.csv`` here.

Run from the project root: ``.venv/bin/python docs/benchmarks/psi_command_bench.py [--baseline TREE] [--repeats 3]``
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT))

from cellmap.core.atomicio import write_rows_csv_atomic  # noqa: E402

PAIR_MAP = ROOT / "cellmap" / "data" / "pair_map_3d_hemisphere_default.csv"


def write_layout(path: Path, n: int) -> None:
    import numpy as np
    import pandas as pd

    from cellmap.bench.psi import confluent_layout

    pts = confluent_layout(n, density_per_mm2=10_000.0)
    pd.DataFrame({"id": np.arange(len(pts)), "x_um": pts[:, 0], "y_um": pts[:, 1]}).to_csv(path, index=False)


def timed(command: list[str], cwd: Path) -> dict:
    start = time.perf_counter()
    proc = subprocess.Popen(command, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    err = proc.stderr.read().decode(errors="replace")
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} failed: {(err.strip().splitlines() or ['no output'])[-1]}")
    return {"wall_s": round(wall, 3), "cpu_s": round(usage.ru_utime + usage.ru_stime, 3),
            "peak_rss_mb": round(usage.ru_maxrss / 1024, 1), "load_1min": round(os.getloadavg()[0], 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-cells", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--baseline", type=Path, help="a checkout of older code (its `python -m cli psi` default)")
    args = parser.parse_args()
    import numpy as np

    with tempfile.TemporaryDirectory() as tmp:
        cells = Path(tmp) / "cells.csv"
        write_layout(cells, args.n_cells)
        py = sys.executable
        variants = {
            "critical, CSV": ([py, "-m", "cellmap.cli", "psi", str(cells), "--pair-map", str(PAIR_MAP), "--rules",
                               "critical", "-o", f"{tmp}/a.csv"], ROOT),
            "critical, Parquet": ([py, "-m", "cellmap.cli", "psi", str(cells), "--pair-map", str(PAIR_MAP),
                                   "--rules", "critical", "-o", f"{tmp}/b.parquet"], ROOT),
            "all rules, CSV": ([py, "-m", "cellmap.cli", "psi", str(cells), "--pair-map", str(PAIR_MAP), "-o",
                                f"{tmp}/c.csv"], ROOT),
        }
        if args.baseline:
            variants["baseline default (all rules, CSV)"] = (
                [py, "-m", "cli", "psi", str(cells), "--pair-map", str(PAIR_MAP), "-o", f"{tmp}/d.csv"],
                args.baseline.resolve())
        rows = []
        for rep in range(args.repeats):
            for name, (command, cwd) in variants.items():
                row = {"variant": name, "n_cells": args.n_cells, "repeat": rep} | timed(command, cwd)
                rows.append(row)
                print(f"{name:36s} wall {row['wall_s']:7.2f} s  cpu {row['cpu_s']:7.2f} s  peak "
                      f"{row['peak_rss_mb']:6.0f} MB  load {row['load_1min']:.1f}", file=sys.stderr)
    write_rows_csv_atomic(HERE / "psi_command_bench.csv", rows)
    base = "baseline default (all rules, CSV)"
    for name in variants:
        wall = np.median([r["wall_s"] for r in rows if r["variant"] == name])
        peak = max(r["peak_rss_mb"] for r in rows if r["variant"] == name)
        ratio = ""
        if base in variants and name != base:
            ratio = f", {wall / np.median([r['wall_s'] for r in rows if r['variant'] == base]):.2f} of the baseline"
        print(f"{name}: median wall {wall:.2f} s, peak {peak:.0f} MB{ratio}")


if __name__ == "__main__":
    main()
