"""``cellmap bench fsi``: the pair problem converged, timed and charted (issue 4).

Measures, then writes (no assertions; the tests assert behaviour):

- ``fsi_convergence.csv``: ψ_Mis of the anterior and the posterior hemisphere of an aligned pair
  (d = 25 µm, 0.2 m/s at the cell top, Navier–Stokes, linear elastic one-way) per dimension and mesh level,
  with dof, wall time of the pair solve and of the whole ψ run (pair + two references), peak memory;
- ``fsi_convergence_summary.csv``: observed order of convergence and Richardson extrapolation from the three
  finest levels, the error of the default level against the extrapolated value and the goal;
- ``fsi_rungs.csv``: wall time, peak memory and ψ_Mis per fidelity rung and mesh (2D; 3D where run), the
  error of each against the top rung (Neo-Hookean two-way at the finest mesh of that dimension);
- ``fsi_mpi.csv``: 3D pair solves (:data:`MPI_CASES`) in one and in two MPI processes, with the speed-up;
- ``fsi_convergence.png`` and ``fsi_speed_accuracy.png``.

Every run is a fresh subprocess (``python -m fsi.bench RUN-JSON``) so that wall time and peak memory
(``ru_maxrss``, summed over MPI ranks) belong to that run alone; forms are JIT-compiled once beforehand.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from cellmap.atomicio import write_bytes_atomic, write_text_atomic
from fsi.parallel import find_mpiexec

PAIR_FIDELITY = "navier-stokes/linear/one-way"
RUNGS = ("stokes/linear/one-way", "navier-stokes/linear/one-way", "navier-stokes/neo-hookean/one-way",
         "navier-stokes/neo-hookean/two-way")
#: 3D cases timed on one process and under ``mpiexec -n 2``: (mesh level, rung).
MPI_CASES = (("coarse", "stokes/linear/one-way"), ("default", PAIR_FIDELITY), ("fine", PAIR_FIDELITY))

GOALS = {
    "default_error_2d": 0.005, "default_error_3d": 0.01, "pair_2d_s": 1.0, "pair_3d_one_way_s": 60.0,
    "pair_3d_memory_mb": 4096.0, "two_way_over_one_way": 3.0, "mpi_speedup": 1.5,
}


# ----------------------------------------------------------------------------------------------------
# one run (in its own process)
# ----------------------------------------------------------------------------------------------------


def _scene(spec: dict[str, Any]):
    from fsi.problem import Cell, Fidelity, Inflow, MeshLevel, Scene

    d = spec["distance_um"]
    return Scene(cells=(Cell(0.0, 0.0), Cell(d, 0.0)), dim=spec["dim"], inflow=Inflow("at-height", 0.2, 10.0),
                 fidelity=Fidelity.parse(spec["fidelity"]), mesh=MeshLevel.named(spec["level"], spec["dim"]))


def run_one(spec: dict[str, Any]) -> dict[str, Any]:
    """Solve one benchmark case; ``spec["psi"]`` adds the reference runs (else the pair solve only)."""
    import resource

    from mpi4py import MPI

    from fsi.scene import simulate, solve_scene

    scene = _scene(spec)
    if spec.get("warm", False):
        solve_scene(scene)  # load the compiled forms and warm the caches before timing
    started = time.perf_counter()
    if spec.get("psi", True):
        result = simulate(scene, progress=False)
        run = result["run"]
        cells = result["cells"]
        out = {"psi_mis_ante": cells[0]["psi_mis"], "psi_mis_post": cells[1]["psi_mis"],
               "psi_sz_ap_post": cells[1]["psi_sz_ap"], "psi_sz_bp_ante": cells[0]["psi_sz_bp"],
               "pair_wall_time_s": run["pair_wall_time_s"], "total_wall_time_s": time.perf_counter() - started}
    else:
        solution = solve_scene(scene)
        run = solution.run
        out = {"pair_wall_time_s": run["wall_time_s"], "total_wall_time_s": time.perf_counter() - started}
    out.update({k: run[k] for k in ("fluid_dofs", "solid_dofs", "mesh_elements", "mesh_time_s", "flow_time_s",
                                    "solid_time_s", "coupling_iterations", "mpi_processes")})
    peak_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    out["peak_memory_mb"] = MPI.COMM_WORLD.allreduce(peak_kb, op=MPI.SUM) / 1024.0
    # the 2 cores are shared: the load average tells how much of the wall time was waiting
    out["load_average_1min"] = os.getloadavg()[0]
    return spec | out


def _spawn(spec: dict[str, Any], *, processes: int = 1, timeout_s: float = 3600.0) -> dict[str, Any]:
    """Run :func:`run_one` in a fresh process (under ``mpiexec -n`` when ``processes > 1``)."""
    command = [sys.executable, "-m", "fsi.bench", json.dumps(spec)]
    if processes > 1:
        mpiexec = find_mpiexec()
        if mpiexec is None:
            raise RuntimeError("mpiexec not found next to the Python executable nor on PATH")
        command = [mpiexec, "-n", str(processes)] + command
    env = dict(os.environ, OMP_NUM_THREADS="1")
    done = subprocess.run(command, capture_output=True, text=True, timeout=timeout_s, env=env)
    lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
    if done.returncode != 0 or not lines:
        last = (done.stderr.strip().splitlines() or ["no output"])[-1]
        raise RuntimeError(f"benchmark run {spec} failed: {last}")
    return json.loads(lines[-1])


# ----------------------------------------------------------------------------------------------------
# analysis
# ----------------------------------------------------------------------------------------------------


def richardson(h: list[float], values: list[float]) -> dict[str, float]:
    """Observed order and Richardson extrapolation from the three finest of (h, value), h decreasing.

    With a non-constant refinement ratio the order solves (v₂−v₁)/(v₃−v₂) = (h₁ᵖ−h₂ᵖ)/(h₂ᵖ−h₃ᵖ) by
    bisection. Non-monotone convergence yields NaN order and the finest value as the estimate.
    """
    (h1, h2, h3), (v1, v2, v3) = h[-3:], values[-3:]
    e21, e32 = v2 - v1, v3 - v2
    if e32 == 0:
        return {"order": math.inf, "extrapolated": v3}
    ratio = e21 / e32
    if ratio <= 1.0:  # oscillating or not in the asymptotic range
        return {"order": math.nan, "extrapolated": v3}

    def f(p: float) -> float:
        return (h1**p - h2**p) / (h2**p - h3**p) - ratio

    lo, hi = 1e-3, 12.0
    if f(lo) * f(hi) > 0:
        return {"order": math.nan, "extrapolated": v3}
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if f(lo) * f(mid) > 0 else (lo, mid)
    p = 0.5 * (lo + hi)
    return {"order": p, "extrapolated": v3 + e32 * h3**p / (h2**p - h3**p)}


def _csv_text(rows: list[dict[str, Any]]) -> str:
    keys: list[str] = []
    for row in rows:
        keys += [k for k in row if k not in keys]
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=keys, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buffer.getvalue()


def plot_convergence(rows: list[dict[str, Any]], summary: list[dict[str, Any]]):
    """ψ_Mis against the cell element size, and its distance to the extrapolated value (log–log)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), constrained_layout=True)
    for s in summary:
        pts = [r for r in rows if r["dim"] == s["dim"]]
        h = np.array([r["cell_size_um"] for r in pts])
        v = np.array([r[s["quantity"]] for r in pts])
        label = f"{s['dim']}D {s['quantity'].replace('psi_mis_', '')}"
        line, = axes[0].plot(h, v, "o-", label=label)
        axes[0].axhline(s["extrapolated"], color=line.get_color(), ls=":", lw=1)
        err = np.abs(v - s["extrapolated"]) / abs(s["extrapolated"])
        keep = err > 0
        how = f"order {s['order']:.2f}" if math.isfinite(s["order"]) else "not monotone: vs the finest level"
        axes[1].loglog(h[keep], err[keep], "o-", color=line.get_color(), label=f"{label} ({how})")
    for goal, ls in ((GOALS["default_error_2d"], "--"), (GOALS["default_error_3d"], "-.")):
        axes[1].axhline(goal, color="grey", ls=ls, lw=1)
    axes[0].set(xscale="log", xlabel="element size at the cells (µm)", ylabel="ψ_Mis",
                title="pair at d = 25 µm, 0.2 m/s at the cell top")
    axes[1].set(xlabel="element size at the cells (µm)", ylabel="|ψ − ψ_est| / ψ_est",
                title="distance to the estimate (goals dashed)")
    sizes = sorted({r["cell_size_um"] for r in rows})
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        _plain_ticks(ax)
        ax.set_xticks(sizes, [f"{h:g}" for h in sizes])  # the levels themselves
    return fig


def plot_speed_accuracy(rows: list[dict[str, Any]]):
    """Error of ψ_Mis (posterior) against the top rung, over wall time, per rung and mesh."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 5), constrained_layout=True)
    markers = dict(zip(RUNGS, "osD^"))
    for dim, colour_map in ((2, plt.cm.Blues), (3, plt.cm.Oranges)):
        for k, rung in enumerate(RUNGS):
            pts = [r for r in rows if r["dim"] == dim and r["fidelity"] == rung and r.get("error_vs_top") is not None]
            if not pts:
                continue
            pts = [r for r in pts if r["error_vs_top"] > 0]  # the reference itself has no error
            if not pts:
                continue
            t = [r["pair_wall_time_s"] for r in pts]
            e = [r["error_vs_top"] for r in pts]
            ax.loglog(t, e, marker=markers[rung], ls="-", color=colour_map(0.45 + 0.15 * k),
                      label=f"{dim}D {rung}")
            for r, ti, ei in zip(pts, t, e):
                ax.annotate(r["level"], (ti, ei), fontsize=6, xytext=(3, 3), textcoords="offset points")
    ax.set(xlabel="wall time of the pair solve (s), 2 shared cores",
           ylabel="|ψ_Mis,post − top rung| / top rung",
           title="speed against accuracy (top rung: NS / Neo-Hookean / two-way, finest mesh)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    _plain_ticks(ax)
    return fig


def _plain_ticks(ax) -> None:
    from matplotlib.ticker import FormatStrFormatter, NullFormatter

    ax.xaxis.set_major_formatter(FormatStrFormatter("%g"))
    ax.xaxis.set_minor_formatter(NullFormatter())


def _figure_bytes(fig) -> bytes:
    import matplotlib.pyplot as plt

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=130)
    plt.close(fig)
    return buffer.getvalue()


# ----------------------------------------------------------------------------------------------------
# the benchmark
# ----------------------------------------------------------------------------------------------------


def run_fsi_bench(out_dir: str | os.PathLike, *, dims=(2, 3), levels_2d=("coarse", "default", "fine", "finer",
                  "finest"), levels_3d=("coarsest", "coarse", "default", "fine"), distance_um: float = 25.0,
                  rung_levels_2d=("coarse", "default", "fine", "finer"), rung_levels_3d=("coarse",),
                  run_mpi: bool = True):
    """Run the benchmark, write CSVs and charts into ``out_dir``; yields one progress line per run."""
    from fsi.problem import MeshLevel

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    base = {"distance_um": distance_um}
    # compile every form once, so that no timed run pays the JIT
    for rung in RUNGS:
        _spawn(base | {"dim": 2, "level": "coarse", "fidelity": rung, "psi": False})
    rows, rung_rows, summary, mpi_rows = [], [], [], []
    for dim in dims:
        levels = list(levels_2d if dim == 2 else levels_3d)
        for level in levels:
            r = _spawn(base | {"dim": dim, "level": level, "fidelity": PAIR_FIDELITY, "psi": True,
                               "warm": dim == 2})
            r["cell_size_um"] = MeshLevel.named(level, dim).cell_size_um
            rows.append(r)
            yield (f"{dim}D {level:8s} psi_mis ante {r['psi_mis_ante']:.5f} post {r['psi_mis_post']:.5f} "
                   f"dof {r['fluid_dofs'] + r['solid_dofs']} pair {r['pair_wall_time_s']:.2f} s "
                   f"peak {r['peak_memory_mb']:.0f} MB")
            write_text_atomic(out / "fsi_convergence.csv", _csv_text(rows))
        pts = [r for r in rows if r["dim"] == dim]
        if len(pts) >= 3:
            for quantity in ("psi_mis_post", "psi_mis_ante"):
                est = richardson([r["cell_size_um"] for r in pts], [r[quantity] for r in pts])
                default = next((r[quantity] for r in pts if r["level"] == "default"), math.nan)
                goal = GOALS["default_error_2d" if dim == 2 else "default_error_3d"]
                error = abs(default - est["extrapolated"]) / abs(est["extrapolated"])
                summary.append({"dim": dim, "quantity": quantity, "levels": len(pts), "order": est["order"],
                                "extrapolated": est["extrapolated"], "default": default,
                                "default_rel_error": error, "goal_rel_error": goal, "meets_goal": error <= goal})
                yield (f"{dim}D {quantity}: order {est['order']:.2f}, Richardson {est['extrapolated']:.5f}, "
                       f"default off by {100 * error:.3f} % (goal {100 * goal:.1f} %)")
            write_text_atomic(out / "fsi_convergence_summary.csv", _csv_text(summary))
        # the rungs: at every level in 2D, at the coarse level(s) in 3D
        # (3D: timing of the pair solve only, the psi runs of every rung do not fit the machine's time)
        rung_levels = [lv for lv in levels if lv in rung_levels_2d] if dim == 2 else list(rung_levels_3d)
        for level in rung_levels:
            for rung in RUNGS:
                r = _spawn(base | {"dim": dim, "level": level, "fidelity": rung, "psi": dim == 2,
                                   "warm": dim == 2})
                rung_rows.append(r)
                post = f"post {r['psi_mis_post']:.5f} " if "psi_mis_post" in r else ""
                yield (f"{dim}D {level:8s} {rung:36s} {post}pair {r['pair_wall_time_s']:.2f} s "
                       f"peak {r['peak_memory_mb']:.0f} MB")
        top_level = rung_levels[-1]
        top = next(r for r in rung_rows if r["dim"] == dim and r["level"] == top_level and r["fidelity"] == RUNGS[-1])
        for r in rung_rows:
            if r["dim"] == dim and "psi_mis_post" in top:
                r["error_vs_top"] = abs(r["psi_mis_post"] - top["psi_mis_post"]) / abs(top["psi_mis_post"])
                one_way = next(x for x in rung_rows if x["dim"] == dim and x["level"] == r["level"]
                               and x["fidelity"] == RUNGS[2])
                r["time_over_nh_one_way"] = r["pair_wall_time_s"] / one_way["pair_wall_time_s"]
            elif r["dim"] == dim:
                one_way = next(x for x in rung_rows if x["dim"] == dim and x["level"] == r["level"]
                               and x["fidelity"] == RUNGS[2])
                r["time_over_nh_one_way"] = r["pair_wall_time_s"] / one_way["pair_wall_time_s"]
        write_text_atomic(out / "fsi_rungs.csv", _csv_text(rung_rows))
    if run_mpi and 3 in dims:
        for level, fidelity in MPI_CASES:
            serial = None
            for processes in (1, 2):
                r = _spawn(base | {"dim": 3, "level": level, "fidelity": fidelity, "psi": False},
                           processes=processes)
                serial = serial or r
                r["speedup"] = serial["pair_wall_time_s"] / r["pair_wall_time_s"]
                mpi_rows.append(r)
                yield (f"3D {level} {fidelity} pair on {processes} process(es): {r['pair_wall_time_s']:.2f} s "
                       f"(speed-up {r['speedup']:.2f})")
        write_text_atomic(out / "fsi_mpi.csv", _csv_text(mpi_rows))
    if summary:
        write_bytes_atomic(out / "fsi_convergence.png", _figure_bytes(plot_convergence(rows, summary)))
    if rung_rows:
        write_bytes_atomic(out / "fsi_speed_accuracy.png", _figure_bytes(plot_speed_accuracy(rung_rows)))
    yield f"wrote {out}"


def _read_csv(path: Path) -> list[dict[str, Any]]:
    def parse(value: str):
        if value in ("True", "False"):
            return value == "True"
        try:
            number = float(value)
        except ValueError:
            return value if value != "" else None
        return int(number) if number.is_integer() and "." not in value and "e" not in value else number

    with open(path, newline="", encoding="utf-8") as handle:
        return [{k: parse(v) for k, v in row.items()} for row in csv.DictReader(handle)]


def replot(out_dir: str | os.PathLike) -> list[Path]:
    """Redraw the charts from the CSVs of an earlier run (no solving)."""
    out = Path(out_dir)
    written = []
    if (out / "fsi_convergence_summary.csv").exists():
        rows, summary = _read_csv(out / "fsi_convergence.csv"), _read_csv(out / "fsi_convergence_summary.csv")
        write_bytes_atomic(out / "fsi_convergence.png", _figure_bytes(plot_convergence(rows, summary)))
        written.append(out / "fsi_convergence.png")
    if (out / "fsi_rungs.csv").exists():
        rows = _read_csv(out / "fsi_rungs.csv")
        if any(r.get("error_vs_top") is not None for r in rows):
            write_bytes_atomic(out / "fsi_speed_accuracy.png", _figure_bytes(plot_speed_accuracy(rows)))
            written.append(out / "fsi_speed_accuracy.png")
    return written


if __name__ == "__main__":
    from fsi.parallel import abort_all_ranks, rank_label

    try:
        result = run_one(json.loads(sys.argv[1]))
    except Exception as exc:
        print(f"fsi.bench: error: {exc}{rank_label()}", file=sys.stderr)
        abort_all_ranks(1)
        raise
    from mpi4py import MPI

    if MPI.COMM_WORLD.rank == 0:
        print(json.dumps(result), flush=True)
