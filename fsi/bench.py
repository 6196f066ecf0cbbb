"""``cellmap bench fsi``: the pair problem converged, timed and charted (issue 4).

Measures, then writes (no assertions; the tests assert behaviour):

- ``fsi_convergence.csv``: ψ_Mis of the anterior and the posterior hemisphere of an aligned pair
  (d = 25 µm, 0.2 m/s at the cell top, Navier–Stokes, linear elastic one-way) per dimension, mesh level and
  mesh sample (the pair moved by less than an element), with dof, wall time of the pair solve and of the
  whole ψ run (pair + two references), peak memory; ``fsi_convergence_levels.csv``: the means per level
  with their standard errors;
- ``fsi_convergence_summary.csv``: observed order of convergence and Richardson extrapolation of the level
  means (three finest levels), a least-squares fit ψ∞ + C·hᵖ over all levels, the error of the default
  level against the estimate (with a two-standard-error bound) and the goal;
- ``fsi_mesh_scatter.csv``: the 3D pair at several sub-element placements, the reference runs on the
  pair's own mesh and on meshes of their own;
- ``fsi_rungs.csv``: wall time, peak memory and ψ_Mis per fidelity rung and mesh (2D; 3D where run), the
  error of each against the top rung (Neo-Hookean two-way at the finest mesh of that dimension);
- ``fsi_mpi.csv``: 3D pair solves (:data:`MPI_CASES`) in one and in two MPI processes, with the speed-up;
- ``fsi_convergence.png``, ``fsi_mesh_scatter.png`` and ``fsi_speed_accuracy.png``.

Every run is a fresh subprocess (``python -m cellmap.fsi.bench RUN-JSON``) so that wall time and peak memory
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

from cellmap.core.atomicio import write_bytes_atomic, write_text_atomic
from cellmap.fsi.parallel import find_mpiexec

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
    """The benchmark pair; ``spec["offset_um"]`` moves it off the middle of the box (another mesh sample)."""
    import dataclasses

    from cellmap.fsi.problem import Cell, Fidelity, Inflow, MeshLevel, Scene

    d = spec["distance_um"]
    scene = Scene(cells=(Cell(0.0, 0.0), Cell(d, 0.0)), dim=spec["dim"], inflow=Inflow("at-height", 0.2, 10.0),
                  fidelity=Fidelity.parse(spec["fidelity"]), mesh=MeshLevel.named(spec["level"], spec["dim"]),
                  reference_mesh=spec.get("reference_mesh", "shared"))
    dx, dy = spec.get("offset_um", (0.0, 0.0))
    if dx or dy:
        first = scene.placed_cells()[0]
        scene = dataclasses.replace(scene, origin_um=(first.x_um + dx, first.y_um + dy))
    return scene


def mesh_sample_offsets(samples: int, cell_size_um: float, dim: int) -> list[tuple[float, float]]:
    """Where to move the pair for each mesh sample (µm): sub-element shifts from a Halton sequence.

    Sample 0 is the pair in the middle of the box (the placement users get). The others move it by less
    than one element size, which changes the unstructured mesh around the cells but not the physics (the
    walls are ~90 µm away), so their spread measures the mesh-to-mesh scatter of a level.
    """
    def halton(k: int, base: int) -> float:
        value, scale = 0.0, 1.0
        while k:
            scale /= base
            value += scale * (k % base)
            k //= base
        return value

    return [(0.0, 0.0)] + [(round(cell_size_um * halton(k, 2), 4),
                            round(cell_size_um * halton(k, 3), 4) if dim == 3 else 0.0)
                           for k in range(1, samples)]


def run_one(spec: dict[str, Any]) -> dict[str, Any]:
    """Solve one benchmark case; ``spec["psi"]`` adds the reference runs (else the pair solve only)."""
    import resource

    from mpi4py import MPI

    from cellmap.fsi.scene import simulate, solve_scene

    scene = _scene(spec)
    if spec.get("warm", False):
        solve_scene(scene)  # load the compiled forms and warm the caches before timing
    started = time.perf_counter()
    if spec.get("psi", True):
        result = simulate(scene)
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
    command = [sys.executable, "-m", "cellmap.fsi.bench", json.dumps(spec)]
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


def _spawn_sample(spec: dict[str, Any], sample: int, offset: tuple[float, float]) -> dict[str, Any]:
    """:func:`_spawn` one mesh sample: the pair moved by ``offset`` (µm), recorded in the row."""
    r = _spawn(spec | {"offset_um": list(offset)})
    r.pop("offset_um", None)
    return r | {"mesh_sample": sample, "offset_x_um": offset[0], "offset_y_um": offset[1]}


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


def fit_power_law(h: list[float], values: list[float], sem: list[float] | None = None) -> dict[str, float]:
    """Least squares ψ(h) = ψ∞ + C·hᵖ over all levels, weighted by the standard errors ``sem`` if given.

    Returns the limit and the order with their standard errors (from the covariance; with measured
    ``sem`` the weights are absolute), and the χ² of the fit with its degrees of freedom.
    """
    from scipy.optimize import curve_fit

    h_arr, v_arr = np.asarray(h, float), np.asarray(values, float)
    sigma = None if sem is None else np.asarray(sem, float)
    if sigma is not None and not (np.all(np.isfinite(sigma)) and np.all(sigma > 0)):
        sigma = None
    nan = {"limit": math.nan, "limit_se": math.nan, "order": math.nan, "order_se": math.nan,
           "chi2": math.nan, "dof": len(h_arr) - 3}
    if len(h_arr) < 4:
        return nan

    def model(x, limit, c, p):
        return limit + c * x**p

    finest = int(np.argmin(h_arr))
    coarsest = int(np.argmax(h_arr))
    c0 = (v_arr[coarsest] - v_arr[finest]) / h_arr[coarsest] ** 1.5
    try:
        popt, pcov = curve_fit(model, h_arr, v_arr, p0=(v_arr[finest], c0, 1.5), sigma=sigma,
                               absolute_sigma=sigma is not None, bounds=([-np.inf, -np.inf, 0.2], [np.inf, np.inf, 8.0]),
                               maxfev=20000)
    except (RuntimeError, ValueError):
        return nan
    residual = (v_arr - model(h_arr, *popt)) / (sigma if sigma is not None else 1.0)
    se = np.sqrt(np.diag(pcov))
    return {"limit": float(popt[0]), "limit_se": float(se[0]), "order": float(popt[2]), "order_se": float(se[2]),
            "chi2": float(residual @ residual) if sigma is not None else math.nan, "dof": len(h_arr) - 3}


CONVERGENCE_QUANTITIES = ("psi_mis_post", "psi_mis_ante")


def level_means(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (dim, level), in the order met: mean, standard error and range of ψ over the mesh
    samples, median dof and wall times, largest peak memory."""
    groups: dict[tuple[int, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["dim"], r["level"]), []).append(r)
    out = []
    for (dim, level), runs in groups.items():
        row: dict[str, Any] = {"dim": dim, "level": level, "cell_size_um": runs[0]["cell_size_um"],
                               "mesh_samples": len(runs)}
        for q in CONVERGENCE_QUANTITIES:
            v = np.array([r[q] for r in runs], float)
            row[q] = float(v.mean())
            row[f"{q}_sem"] = float(v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else math.nan
            row[f"{q}_min"], row[f"{q}_max"] = float(v.min()), float(v.max())
            row[f"{q}_sample0"] = float(runs[0][q])
        for key in ("fluid_dofs", "solid_dofs", "pair_wall_time_s", "total_wall_time_s"):
            row[key] = float(np.median([r[key] for r in runs]))
        row["peak_memory_mb"] = max(r["peak_memory_mb"] for r in runs)
        out.append(row)
    return out


def convergence_summary(levels: list[dict[str, Any]], dim: int, quantity: str) -> dict[str, Any]:
    """Observed order, extrapolated value and the default level's error for one dimension and cell.

    The estimate is the Richardson extrapolation of the level means (three finest levels) when they
    converge monotonically, else the least-squares fit over all levels. The error of the default level is
    given for its mean over the mesh samples, for the sample users get (the pair in the middle of the box),
    and as a bound: the mean's error plus two standard errors of the default mean and of the estimate.
    """
    pts = [r for r in levels if r["dim"] == dim]
    h = [r["cell_size_um"] for r in pts]
    v = [r[quantity] for r in pts]
    sem = [r[f"{quantity}_sem"] for r in pts]
    rich = richardson(h, v)
    fit = fit_power_law(h, v, sem)
    if math.isfinite(rich["order"]):
        estimate, how, estimate_se = rich["extrapolated"], "richardson", fit["limit_se"]
    elif math.isfinite(fit["limit"]):
        estimate, how, estimate_se = fit["limit"], "least-squares fit", fit["limit_se"]
    else:
        estimate, how, estimate_se = v[-1], "finest level", math.nan
    default = next((r for r in pts if r["level"] == "default"), None)
    goal = GOALS["default_error_2d" if dim == 2 else "default_error_3d"]
    row: dict[str, Any] = {"dim": dim, "quantity": quantity, "levels": len(pts),
                           "mesh_samples": min(r["mesh_samples"] for r in pts),
                           "order": rich["order"], "richardson": rich["extrapolated"],
                           "fit_order": fit["order"], "fit_order_se": fit["order_se"], "fit_limit": fit["limit"],
                           "fit_limit_se": fit["limit_se"], "fit_chi2": fit["chi2"], "fit_dof": fit["dof"],
                           "extrapolated": estimate, "estimate_from": how, "goal_rel_error": goal}
    if default is not None:
        error = abs(default[quantity] - estimate) / abs(estimate)
        spread = math.sqrt(np.nansum([default[f"{quantity}_sem"] ** 2, estimate_se**2]))
        row.update({"default": default[quantity], "default_sem": default[f"{quantity}_sem"],
                    "default_rel_error": error,
                    "default_sample0_rel_error": abs(default[f"{quantity}_sample0"] - estimate) / abs(estimate),
                    "default_rel_error_bound": error + 2.0 * spread / abs(estimate),
                    "meets_goal": error <= goal})
    return row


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
    """ψ_Mis against the cell element size, relative to the estimate (every mesh sample, and the level
    means with their standard errors), and the distance of the means to the estimate (log–log)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    levels = level_means(rows)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), constrained_layout=True)
    for s in summary:
        q = s["quantity"]
        pts = [r for r in levels if r["dim"] == s["dim"]]
        h = np.array([r["cell_size_um"] for r in pts])
        v = np.array([r[q] for r in pts])
        sem = np.nan_to_num(np.array([r[f"{q}_sem"] for r in pts], float))
        label = f"{s['dim']}D {q.replace('psi_mis_', '')}"
        est = s["extrapolated"]
        line = axes[0].errorbar(h, 100 * (v - est) / est, yerr=100 * sem / abs(est), fmt="o-", capsize=3,
                                label=label).lines[0]
        samples = [r for r in rows if r["dim"] == s["dim"]]
        axes[0].plot([r["cell_size_um"] for r in samples], [100 * (r[q] - est) / est for r in samples], ".", ms=4,
                     alpha=0.5, color=line.get_color())
        err = np.abs(v - s["extrapolated"]) / abs(s["extrapolated"])
        keep = err > 0
        if math.isfinite(s["order"]):
            how = f"order {s['order']:.2f}"
        elif math.isfinite(s.get("fit_order", math.nan)):
            how = f"fit order {s['fit_order']:.2f}"
        else:
            how = "not monotone: vs the finest level"
        axes[1].errorbar(h[keep], err[keep], yerr=sem[keep] / abs(s["extrapolated"]), fmt="o-", capsize=3,
                         color=line.get_color(), label=f"{label} ({how})")
    axes[1].set(xscale="log", yscale="log")
    for goal, ls in ((GOALS["default_error_2d"], "--"), (GOALS["default_error_3d"], "-.")):
        axes[1].axhline(goal, color="grey", ls=ls, lw=1)
    samples = max((r["mesh_samples"] for r in levels), default=1)
    axes[0].axhline(0.0, color="grey", lw=1)
    axes[0].set(xscale="log", xlabel="element size at the cells (µm)", ylabel="(ψ_Mis − ψ_est) / ψ_est (%)",
                title=f"pair at d = 25 µm, 0.2 m/s at the cell top ({samples} meshes per level)")
    axes[1].set(xlabel="element size at the cells (µm)", ylabel="|ψ − ψ_est| / ψ_est",
                title="level means: distance to the estimate (goals dashed)")
    sizes = sorted({r["cell_size_um"] for r in rows})
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        _plain_ticks(ax)
        ax.set_xticks(sizes, [f"{h:g}" for h in sizes])  # the levels themselves
    return fig


def plot_mesh_scatter(rows: list[dict[str, Any]]):
    """ψ_Mis of the same pair at several sub-element placements, reference runs on the pair's mesh or on
    meshes of their own."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.8), constrained_layout=True)
    modes = ["own", "shared"]
    for ax, q in zip(axes, CONVERGENCE_QUANTITIES):
        for k, mode in enumerate(modes):
            v = np.array([r[q] for r in rows if r.get("reference_mesh", "shared") == mode], float)
            if not len(v):
                continue
            ax.plot(np.full(len(v), k) + np.linspace(-0.12, 0.12, len(v)), v, "o", ms=5)
            spread = 100 * (v.max() - v.min()) / v.mean()
            ax.annotate(f"range {spread:.2f} %", (k, v.max()), xytext=(0, 6), textcoords="offset points",
                        ha="center", fontsize=8)
        ax.set_xticks(range(len(modes)), [f"reference on\n{m} mesh" for m in modes])
        ax.set_xlim(-0.6, len(modes) - 0.4)
        ax.set(ylabel=q.replace("psi_mis_", "ψ_Mis "), title=f"{q.replace('psi_mis_', '')}: same pair, moved < 1 element")
        ax.grid(True, axis="y", alpha=0.3)
    level = rows[0]["level"] if rows else "?"
    fig.suptitle(f"3D {level} mesh: scatter of ψ over {len(rows) // 2} placements", fontsize=10)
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
                  run_mpi: bool = True, mesh_samples: int = 3, scatter_level_3d: str = "coarse",
                  scatter_samples: int = 5):
    """Run the benchmark, write CSVs and charts into ``out_dir``; yields one progress line per run.

    Each convergence level is solved ``mesh_samples`` times, the pair moved by less than an element
    (:func:`mesh_sample_offsets`), and the order is observed on the means. ``scatter_samples`` placements
    of the 3D pair at ``scatter_level_3d``, with the reference runs on the pair's mesh and on meshes of
    their own, measure how much of that scatter the shared reference mesh removes.
    """
    from cellmap.fsi.problem import MeshLevel

    if mesh_samples < 1:
        raise ValueError(f"mesh_samples must be at least 1, got {mesh_samples}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    base = {"distance_um": distance_um}
    # compile every form once, so that no timed run pays the JIT
    for rung in RUNGS:
        _spawn(base | {"dim": 2, "level": "coarse", "fidelity": rung, "psi": False})
    rows, rung_rows, summary, mpi_rows, scatter_rows = [], [], [], [], []
    for dim in dims:
        levels = list(levels_2d if dim == 2 else levels_3d)
        for level in levels:
            cell_size_um = MeshLevel.named(level, dim).cell_size_um
            for sample, offset in enumerate(mesh_sample_offsets(mesh_samples, cell_size_um, dim)):
                r = _spawn_sample(base | {"dim": dim, "level": level, "fidelity": PAIR_FIDELITY, "psi": True,
                                          "warm": dim == 2}, sample, offset)
                r["cell_size_um"] = cell_size_um
                rows.append(r)
                yield (f"{dim}D {level:8s} sample {sample} psi_mis ante {r['psi_mis_ante']:.5f} "
                       f"post {r['psi_mis_post']:.5f} dof {r['fluid_dofs'] + r['solid_dofs']} "
                       f"pair {r['pair_wall_time_s']:.2f} s peak {r['peak_memory_mb']:.0f} MB")
                write_text_atomic(out / "fsi_convergence.csv", _csv_text(rows))
        levels_table = level_means(rows)
        write_text_atomic(out / "fsi_convergence_levels.csv", _csv_text(levels_table))
        if sum(1 for r in levels_table if r["dim"] == dim) >= 3:
            for quantity in CONVERGENCE_QUANTITIES:
                row = convergence_summary(levels_table, dim, quantity)
                summary.append(row)
                yield (f"{dim}D {quantity}: order {row['order']:.2f} (fit {row['fit_order']:.2f}), estimate "
                       f"{row['extrapolated']:.5f} ({row['estimate_from']}), default off by "
                       f"{100 * row.get('default_rel_error', math.nan):.3f} % "
                       f"(bound {100 * row.get('default_rel_error_bound', math.nan):.3f} %, "
                       f"goal {100 * row['goal_rel_error']:.1f} %)")
            write_text_atomic(out / "fsi_convergence_summary.csv", _csv_text(summary))
        if dim == 3 and scatter_samples > 1:
            # the same level, the pair moved by less than an element: reference runs on the pair's mesh
            # against meshes of their own
            h = MeshLevel.named(scatter_level_3d, 3).cell_size_um
            for reference_mesh in ("own", "shared"):
                for sample, offset in enumerate(mesh_sample_offsets(scatter_samples, h, 3)):
                    r = _spawn_sample(base | {"dim": 3, "level": scatter_level_3d, "fidelity": PAIR_FIDELITY,
                                              "psi": True, "reference_mesh": reference_mesh}, sample, offset)
                    scatter_rows.append(r)
                    yield (f"3D {scatter_level_3d} reference mesh {reference_mesh:6s} sample {sample} psi_mis ante "
                           f"{r['psi_mis_ante']:.5f} post {r['psi_mis_post']:.5f}")
            write_text_atomic(out / "fsi_mesh_scatter.csv", _csv_text(scatter_rows))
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
        if rung_levels:
            top = next(r for r in rung_rows if r["dim"] == dim and r["level"] == rung_levels[-1]
                       and r["fidelity"] == RUNGS[-1])
            for r in (r for r in rung_rows if r["dim"] == dim):
                if "psi_mis_post" in top:
                    r["error_vs_top"] = abs(r["psi_mis_post"] - top["psi_mis_post"]) / abs(top["psi_mis_post"])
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
    if scatter_rows:
        write_bytes_atomic(out / "fsi_mesh_scatter.png", _figure_bytes(plot_mesh_scatter(scatter_rows)))
    yield f"wrote {out}"


if __name__ == "__main__":
    from cellmap.fsi.parallel import abort_all_ranks, rank_label

    try:
        result = run_one(json.loads(sys.argv[1]))
    except Exception as exc:
        print(f"cellmap.fsi.bench: error: {exc}{rank_label()}", file=sys.stderr)
        abort_all_ranks(1)
        raise
    from mpi4py import MPI

    if MPI.COMM_WORLD.rank == 0:
        print(json.dumps(result), flush=True)
