"""The whole ``cellmap psi`` command on 1e6 cells, as a user runs it (issue 14 goal ≤ 5 s; issue 12 goal with
the crowded model ≤ 10 s, < 2 GB).

Two layouts of 1e6 cells, each written once as a CSV:

* ``crowded``: the jittered square grid of ``psi_crowded_bench.py`` (10 000 cells/mm², 10 µm spacing, ±2.5 µm
  jitter) with the embedded 3D map: every cell a 10 µm hemisphere that the crowded model limits by its
  neighbours;
* ``sparse``: the layout of ``cellmap bench psi`` (2500 cells/mm², ±25 % jitter) with the synthetic pair map of
  :func:`cellmap.models.pair_map.synthetic_pair_map` (smallest distance 10 µm: the rules as calibrated).

Each run is a fresh process (start-up, reading, ψ, the table and the output file included); wall time by the
clock around it, CPU and peak memory from ``wait4``. As in ``analyze_bench.py``, one untimed run of each
variant comes first and the runs may write bytecode (``PYTHONDONTWRITEBYTECODE`` is dropped from their
environment): a user's second run finds cellmap compiled (pip compiles an installed package) and numba's kernels
in its cache; without it every run compiles the changed modules again. Variants: the default (``--rule critical``, which now
computes that rule alone) to CSV and to Parquet, ``--rules all`` to CSV, and with ``--baseline TREE`` that
tree's command for the same work (``--rules critical``), run alternately with the others so that the load of a
shared machine falls on all alike. Writes ``psi_command_bench.csv`` here.

Run from the project root: ``.venv/bin/python docs/benchmarks/psi_command_bench.py [--baseline TREE] [--repeats 3]``
(TREE: a checkout with ``cellmap/models``, ``cellmap/core``, ``cellmap/fsi`` linked to its top-level folders, so
that ``python -m cellmap.cli`` run inside it imports its own code).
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
from machine_probe import cpu_model, probe_s  # noqa: E402

PAIR_MAP = ROOT / "cellmap" / "data" / "pair_map_3d_hemisphere_default.csv"


def write_layout(path: Path, n: int, density_per_mm2: float) -> None:
    import numpy as np
    import pandas as pd

    from cellmap.bench.psi import confluent_layout

    if density_per_mm2 == 10_000.0:
        pts = confluent_layout(n, density_per_mm2=density_per_mm2)
    else:
        pts = confluent_layout(n)
    pd.DataFrame({"id": np.arange(len(pts)), "x_um": pts[:, 0], "y_um": pts[:, 1]}).to_csv(path, index=False)


ENV = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}


def timed(command: list[str], cwd: Path) -> dict:
    probe = probe_s()  # the machine's speed this minute (machine_probe.py)
    start = time.perf_counter()
    proc = subprocess.Popen(command, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=ENV)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    err = proc.stderr.read().decode(errors="replace")
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} failed: {(err.strip().splitlines() or ['no output'])[-1]}")
    return {"wall_s": round(wall, 3), "cpu_s": round(usage.ru_utime + usage.ru_stime, 3),
            "peak_rss_mb": round(usage.ru_maxrss / 1024, 1), "load_1min": round(os.getloadavg()[0], 2),
            "probe_s": round(probe, 3)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-cells", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--baseline", type=Path, help="a checkout of older code (its `python -m cellmap.cli psi --rules critical`)")
    parser.add_argument("--only", default="", help="run only the variants whose name contains one of these "
                        "texts, separated by ';' (e.g. 'default (critical), CSV;baseline')")
    parser.add_argument("--out", type=Path, default=HERE / "psi_command_bench.csv", help="the CSV written")
    args = parser.parse_args()
    import numpy as np

    from cellmap.models.pair_map import synthetic_pair_map

    with tempfile.TemporaryDirectory() as tmp:
        synthetic = Path(tmp) / "synthetic.csv"
        synthetic_pair_map().save(synthetic)
        layouts = {"crowded": (Path(tmp) / "crowded.csv", 10_000.0, PAIR_MAP),
                   "sparse": (Path(tmp) / "sparse.csv", 2500.0, synthetic)}
        py = sys.executable
        variants = {}
        for layout, (cells, density, pair_map) in layouts.items():
            write_layout(cells, args.n_cells, density)
            psi = [py, "-m", "cellmap.cli", "psi", str(cells), "--pair-map", str(pair_map)]
            variants[f"{layout}: default (critical), CSV"] = ([*psi, "-o", f"{tmp}/{layout}_a.csv"], ROOT)
            variants[f"{layout}: default (critical), Parquet"] = ([*psi, "-o", f"{tmp}/{layout}_b.parquet"], ROOT)
            variants[f"{layout}: --rules all, CSV"] = ([*psi, "--rules", "all", "-o", f"{tmp}/{layout}_c.csv"], ROOT)
            if args.baseline:
                variants[f"{layout}: baseline --rules critical, CSV"] = (
                    [*psi, "--rules", "critical", "-o", f"{tmp}/{layout}_d.csv"], args.baseline.resolve())
        wanted = [w for w in args.only.split(";") if w] or [""]
        variants = {name: v for name, v in variants.items() if any(w in name for w in wanted)}
        rows = []
        for name, (command, cwd) in variants.items():  # untimed: bytecode and numba's cache as after a first run
            timed(command, cwd)
        for rep in range(args.repeats):
            for name, (command, cwd) in variants.items():
                row = {"variant": name, "n_cells": args.n_cells, "repeat": rep} | timed(command, cwd)
                rows.append(row)
                print(f"{name:42s} wall {row['wall_s']:7.2f} s  cpu {row['cpu_s']:7.2f} s  peak "
                      f"{row['peak_rss_mb']:6.0f} MB  load {row['load_1min']:.1f}", file=sys.stderr)
    write_rows_csv_atomic(args.out, rows)
    print(cpu_model())
    for name in variants:
        wall = np.median([r["wall_s"] for r in rows if r["variant"] == name])
        cpu = np.median([r["cpu_s"] for r in rows if r["variant"] == name])
        peak = max(r["peak_rss_mb"] for r in rows if r["variant"] == name)
        base = name.split(":")[0] + ": baseline --rules critical, CSV"
        ratio = ""
        if base in variants and name != base:
            ratio = f", {wall / np.median([r['wall_s'] for r in rows if r['variant'] == base]):.2f} of the baseline"
        probe = np.median([r["probe_s"] for r in rows if r["variant"] == name])
        print(f"{name}: median wall {wall:.2f} s, CPU {cpu:.2f} s, peak {peak:.0f} MB{ratio} (machine probe "
              f"median {probe:.3f} s)")


if __name__ == "__main__":
    main()
