"""Benchmark of the psi rules (``cellmap bench psi``): time and memory against the number of cells.

Layouts of 1e3 … 1e6 cells at confluent-like density (SPEC §5: 2500 cells/mm², a square grid of 20 µm
spacing with each cell jittered uniformly by up to ±25 % of the spacing), evaluated with the synthetic
full-circle pair map of :func:`cellmap.models.pair_map.synthetic_pair_map` (reach 60 µm, so about 28 partners per
cell for the product rule). Each (size, rule) runs in its own subprocess so that its peak resident memory
(``ru_maxrss``) is its own; the wall time is the median of the repeats. Writes ``psi_bench.csv``,
``psi_bench.png`` (time against n, log-log, with an n log n guide) and ``psi_bench.json`` (machine and
settings) to the output folder.
"""

from __future__ import annotations

import json
import math
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from cellmap.core.progress import Progress, report

RULES = ("product", "nearest", "critical", "all")
"""Benchmarked runs: each rule alone (``nearest`` without the critical-area state, which it does not need;
product and critical get the state from the same pass) and ``all``: the three rules, the state and the
counted neighbours of the critical rule, i.e. what ``cellmap psi`` computes."""
SIZES = (1_000, 10_000, 100_000, 300_000, 1_000_000)
DENSITY_PER_MM2 = 2500.0
JITTER_FRACTION = 0.25
GOAL_SECONDS = 5.0
GOAL_MEMORY_MB = 2048.0
COLUMNS = ("n_cells", "rule", "repeats", "wall_s_median", "wall_s_min", "cpu_s_median", "peak_rss_mb",
           "baseline_rss_mb", "n_influenced", "mean_psi", "load_avg_1min")


def confluent_layout(n_cells: int, *, density_per_mm2: float = DENSITY_PER_MM2,
                     jitter_fraction: float = JITTER_FRACTION, seed: int = 0) -> np.ndarray:
    """``n_cells`` positions (µm) on a jittered square grid of the given density.

    Examples
    --------
    >>> confluent_layout(4, jitter_fraction=0.0).tolist()
    [[0.0, 0.0], [20.0, 0.0], [0.0, 20.0], [20.0, 20.0]]
    """
    spacing = 1000.0 / math.sqrt(density_per_mm2)
    side = int(math.ceil(math.sqrt(n_cells)))
    grid = np.stack(np.meshgrid(np.arange(side), np.arange(side), indexing="xy"), axis=-1).reshape(-1, 2)[:n_cells]
    rng = np.random.default_rng(seed)
    return grid * spacing + rng.uniform(-jitter_fraction, jitter_fraction, grid.shape) * spacing


def _child(n_cells: int, rule: str, repeats: int) -> dict:
    """One (size, rule) measurement; runs inside its own process."""
    from cellmap.models.pair_map import synthetic_pair_map
    from cellmap.models.rules import influence

    pair_map = synthetic_pair_map()
    positions = confluent_layout(n_cells)
    baseline = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    walls, cpus = [], []
    result = None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        if rule == "all":
            result = influence(positions, pair_map, neighbours_for=("critical",))
        else:
            result = influence(positions, pair_map, rules=(rule,), state=rule != "nearest")
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    psi = result.psi["nearest" if rule == "all" else rule]
    return {"n_cells": n_cells, "rule": rule, "repeats": repeats, "wall_s_median": float(np.median(walls)),
            "wall_s_min": float(np.min(walls)), "cpu_s_median": float(np.median(cpus)), "peak_rss_mb": peak,
            "baseline_rss_mb": baseline,
            "n_influenced": -1 if result.influenced is None else int(result.influenced.sum()),
            "mean_psi": float(np.nanmean(psi)), "load_avg_1min": os.getloadavg()[0]}


def fitted_exponent(n: np.ndarray, seconds: np.ndarray) -> float:
    """Slope of log(time) against log(n) (least squares)."""
    return float(np.polyfit(np.log(n), np.log(seconds), 1)[0])


def plot_benchmark(rows: list[dict]):
    """Time (wall: solid, CPU: dashed) and peak memory against the number of cells, log-log, with an
    n log n guide and the goals."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4.5), layout="constrained")
    ax, ax_mem = fig.subplots(1, 2)
    all_n = sorted({r["n_cells"] for r in rows})
    for k, rule in enumerate(RULES):
        sel = [r for r in rows if r["rule"] == rule]
        if not sel:
            continue
        n = [r["n_cells"] for r in sel]
        ax.plot(n, [r["wall_s_median"] for r in sel], marker="o", color=f"C{k}", label=f"{rule}, wall")
        ax.plot(n, [r["cpu_s_median"] for r in sel], marker=".", ls="--", color=f"C{k}", label=f"{rule}, CPU")
        ax_mem.plot(n, [r["peak_rss_mb"] for r in sel], marker="o", color=f"C{k}", label=rule)
    if all_n:
        ref = [r for r in rows if r["rule"] == "product" and r["n_cells"] == all_n[-1]] or rows[-1:]
        n_ref, t_ref = ref[0]["n_cells"], ref[0]["cpu_s_median"]
        guide = np.array(all_n, dtype=float)
        ax.plot(guide, t_ref * guide * np.log(guide) / (n_ref * np.log(n_ref)), "k:", lw=1,
                label="n log n guide")
    ax.axhline(GOAL_SECONDS, color="grey", lw=1, ls="-.", label=f"goal {GOAL_SECONDS:g} s at 1e6 (per rule)")
    load = max((r["load_avg_1min"] for r in rows), default=float("nan"))
    ax.set(xscale="log", yscale="log", xlabel="number of cells", ylabel="median time per run (s)",
           title=f"psi rules at 2500 cells/mm² (2 cores, load avg up to {load:.1f})")
    ax.legend(fontsize=7, ncol=2)
    ax_mem.axhline(GOAL_MEMORY_MB, color="grey", lw=1, ls="-.", label="goal 2 GB")
    ax_mem.set(xscale="log", yscale="log", xlabel="number of cells", ylabel="peak resident memory (MB)",
               title="memory (whole process, incl. ~90 MB of imports)")
    ax_mem.legend(fontsize=8)
    return fig


def run_benchmark(*, out_dir: str | os.PathLike = "bench-out/psi", max_cells: int = 1_000_000,
                  repeats: int = 3, progress: Progress | None = None) -> list[str]:
    """Measure every rule at every size up to ``max_cells``; write CSV, PNG and JSON; return summary lines.

    ``progress`` (:class:`cellmap.core.progress.Progress`) is told of every finished run (one size and rule).
    """
    from cellmap.core.atomicio import atomic_path, write_text_atomic

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sizes = [n for n in SIZES if n <= max_cells] or [max_cells]
    rows = []
    runs = [(n, rule) for n in sizes for rule in RULES]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).resolve().parents[2]),
                                                      os.environ.get("PYTHONPATH", "")]))
    for k, (n, rule) in enumerate(runs):
        report(progress, k, len(runs), f"{n} cells, {rule}")
        proc = subprocess.run([sys.executable, "-m", "cellmap.bench.psi", "--child", str(n), rule, str(repeats)],
                              capture_output=True, text=True, env=env)
        if proc.returncode != 0:
            raise RuntimeError(f"benchmark run n={n} rule={rule} failed: "
                               f"{(proc.stderr.strip().splitlines() or ['no output'])[-1]}")
        rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    report(progress, len(runs), len(runs), "done")
    lines = ["n_cells  rule      wall_s  cpu_s  peak_MB"]
    lines += [f"{r['n_cells']:>8d} {r['rule']:<9s} {r['wall_s_median']:7.3f} {r['cpu_s_median']:6.2f} "
              f"{r['peak_rss_mb']:8.0f}" for r in rows]
    fits = {}
    for rule in RULES:
        sel = [r for r in rows if r["rule"] == rule and r["n_cells"] >= 100_000]
        if len(sel) >= 2:
            n = np.array([r["n_cells"] for r in sel], dtype=float)
            fits[rule] = {}
            for key in ("wall_s_median", "cpu_s_median"):
                t = np.array([r[key] for r in sel])
                ratio = (t[-1] / (n[-1] * np.log(n[-1]))) / (t[0] / (n[0] * np.log(n[0])))
                fits[rule][key] = {"exponent": fitted_exponent(n, t), "nlogn_ratio": float(ratio)}
            f = fits[rule]
            lines.append(f"{rule}: for n >= 1e5 wall ~ n^{f['wall_s_median']['exponent']:.2f}, CPU ~ "
                         f"n^{f['cpu_s_median']['exponent']:.2f}; CPU (t / n log n) at {int(n[-1]):d} over "
                         f"{int(n[0]):d}: {f['cpu_s_median']['nlogn_ratio']:.2f} (1 = exactly n log n)")
    with atomic_path(out / "psi_bench.csv") as tmp:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(",".join(COLUMNS) + "\n")
            for r in rows:
                fh.write(",".join(str(r[c]) for c in COLUMNS) + "\n")
    fig = plot_benchmark(rows)
    with atomic_path(out / "psi_bench.png") as tmp:
        fig.savefig(tmp, dpi=110)
    meta = {"density_per_mm2": DENSITY_PER_MM2, "jitter_fraction": JITTER_FRACTION, "repeats": repeats,
            "pair_map": "cellmap.models.pair_map.synthetic_pair_map() (reach 60 µm, 7 angle nodes, 11 distance nodes)",
            "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()},
            "goals": {"seconds_at_1e6": GOAL_SECONDS, "memory_mb": GOAL_MEMORY_MB}, "fits": fits}
    write_text_atomic(out / "psi_bench.json", json.dumps(meta, indent=2) + "\n")
    lines.append(f"wrote {out / 'psi_bench.csv'}, {out / 'psi_bench.png'}, {out / 'psi_bench.json'}")
    return lines


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "--child":
        print(json.dumps(_child(int(sys.argv[2]), sys.argv[3], int(sys.argv[4]))))
    else:
        print("\n".join(run_benchmark()))
