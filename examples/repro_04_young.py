"""Item 4 of issue 15: ψ against Young's modulus, 625-40 000 Pa, aligned pair at 25 µm, two-way coupling.

10 µm hemispheres at d = 25 µm, aligned with the flow (α = 0: both cells are reported, the upstream one is the
anterior cell, the downstream one the posterior cell, in the lee), the source's flow (0.2 m/s at 10 µm height,
cell Re 3.1). Each E is solved at the top rung of the fidelity ladder, Navier–Stokes / Neo-Hookean / two-way
(steady ALE, :class:`cellmap.fsi.coupling.SteadyFsi`): the only rung at which the deformation feeds back into
the flow, which is how E can enter ψ (SPEC §7). Beside it, the one-way rungs for comparison: Neo-Hookean
one-way (the same material, the flow on the undeformed cells: the difference is the coupling alone) and linear
one-way (the rung of the embedded maps; E-independent by construction, solved once). Every point is one pair
solve and two single-cell references on the pair's mesh (:func:`cellmap.fidelity.measure_points`), through
the result cache (``$CELLMAP_CACHE_DIR`` or the user cache). A point where the solver fails (two-way coupling
of a soft cell: inverted fluid mesh, diverged Newton) is recorded with the solver's one-line reason, never a
number.

Full run: 3D on the *coarse* mesh (2 µm at the cells; the source's dimension, the coarse level for cost on a
shared 2-core machine) at the E values of ``--youngs-3d-pa`` (default all seven), and the 2D default mesh at
all seven as a cheap companion curve. ``--quick``: 2D coarse mesh only, three E values (for the slow tests).

``--mesh-check-pa E``: instead, the two-way point at E and the linear one-way point (E's stiff limit) on the 3D
*default* mesh (1.4 µm at the cells) beside the coarse ones, into ``repro_04_young_mesh_check.csv``/``.json``
(the sweep's outputs are left alone): is the coarse mesh enough where the cell deforms most? With ``--quick``
the same in 2D (coarse against default mesh).

Run: ``python examples/repro_04_young.py [--quick] [--out DIR] [--cache-dir DIR] [--youngs-3d-pa 625,2500,...]
[--mesh-check-pa 625]``
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from repro_common import DEFAULT_OUT, figure_style, resolution_label, save_figure, save_record, save_rows, say  # noqa: E402

STEM = "repro_04_young"
GAP_UM = 5.0  # d = 25 µm for 10 µm hemispheres
D_UM = 25.0
VELOCITY_AT_10UM_M_S = 0.2
YOUNGS_PA = (625.0, 1250.0, 2500.0, 5000.0, 10000.0, 20000.0, 40000.0)
QUICK_YOUNGS_PA = (625.0, 10000.0, 40000.0)
TWO_WAY, NH_ONE_WAY, LINEAR_ONE_WAY = ("navier-stokes/neo-hookean/two-way", "navier-stokes/neo-hookean/one-way",
                                       "navier-stokes/linear/one-way")
RUNGS = (TWO_WAY, NH_ONE_WAY, LINEAR_ONE_WAY)
#: ψ of the measurands reported, and their figure labels
MEASURANDS = {"psi_sz_ap": r"$\psi_{\sigma_{zz},\mathrm{AP}}$", "psi_sz_bp": r"$\psi_{\sigma_{zz},\mathrm{BP}}$",
              "psi_mis": r"$\psi_\mathrm{Mis}$"}
#: the two cells of the aligned pair: which side of measure_points' result each one is
CELLS = {"upstream": "psi_observed", "downstream": "psi_neighbour"}


def parse(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2D coarse mesh, three E values (for the slow tests)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})")
    parser.add_argument("--cache-dir", help="result cache (default: $CELLMAP_CACHE_DIR or the user cache)")
    parser.add_argument("--youngs-3d-pa", default=",".join(f"{e:g}" for e in YOUNGS_PA),
                        help="E values (Pa) of the 3D coarse sweep, comma-separated (default all seven; "
                             "'none' for the 2D companion only)")
    parser.add_argument("--mesh-check-pa", type=float, metavar="E",
                        help="only the two-way point at E (Pa) and the linear one-way point on the 3D default mesh "
                             "beside the coarse ones, into "
                             f"{STEM}_mesh_check.csv/.json (3D default at 625 Pa: two-way 27 min, 3.2 GB at nice 19; "
                             "with --quick 2D)")
    args = parser.parse_args(argv)
    if args.mesh_check_pa is not None and not (math.isfinite(args.mesh_check_pa) and args.mesh_check_pa > 0):
        parser.error(f"--mesh-check-pa must be a positive Young's modulus in Pa, got {args.mesh_check_pa:g}")
    if args.youngs_3d_pa.strip().lower() == "none":
        args.youngs_3d = ()
    else:
        try:
            args.youngs_3d = tuple(sorted(float(v) for v in args.youngs_3d_pa.split(",") if v.strip()))
        except ValueError:
            parser.error(f"--youngs-3d-pa must be comma-separated numbers in Pa, got {args.youngs_3d_pa!r}")
        if not all(math.isfinite(e) and e > 0 for e in args.youngs_3d):
            parser.error(f"--youngs-3d-pa values must be positive, got {args.youngs_3d_pa!r}")
    args.out.mkdir(parents=True, exist_ok=True)
    return args


def sweep(dim: int, mesh: str, youngs_pa, cache, rungs=RUNGS) -> list[dict]:
    """Solve every (E, rung) of one dimension and mesh; one row per (E, rung, cell), failures as rows too."""
    from cellmap.calibration import CalibrationSpec
    from cellmap.fidelity import measure_points, scene_load
    from cellmap.core.scene import Inflow

    rows = []
    for e in youngs_pa:  # E by E, so that a run stopped early keeps whole loads in the cache
        for rung in rungs:
            started = time.perf_counter()  # the E-invariant linear rung is one cached point for every E
            point = measure_points([(VELOCITY_AT_10UM_M_S, e)], gaps_um=(GAP_UM,), rungs=(rung,), dim=dim,
                                   mesh=mesh, cache=cache)[(VELOCITY_AT_10UM_M_S, e, rung, GAP_UM)]
            say(f"{dim}D {mesh} E = {e:g} Pa {rung}: {'failed: ' + point['failed'] if 'failed' in point else 'ok'} "
                f"({time.perf_counter() - started:.0f} s here, solver {point.get('wall_time_s', math.nan):.0f} s)")
            load = scene_load(CalibrationSpec(dim=dim, young_pa=e, inflow=Inflow("at-height", VELOCITY_AT_10UM_M_S,
                                                                                   10.0)))
            ok = "failed" not in point
            run = point.get("solver_run", {})
            lone = point.get("isolated", {})
            for cell, side in CELLS.items():
                row = {"dim": dim, "mesh": mesh, "young_pa": e, "rung": rung, "cell": cell, "d_um": D_UM,
                       "velocity_at_10um_m_s": VELOCITY_AT_10UM_M_S, "reynolds_cell": load["reynolds_cell"],
                       "strain_estimate": load["strain_estimate"]}
                row.update({m: point[side][m] if ok else math.nan for m in MEASURANDS})
                row.update({
                    # the upstream (observed) cell alone at its own position: the deformation and stresses
                    # that ψ divides by, solved at solved_at_young_pa (10 kPa for the E-invariant linear rung)
                    "solved_at_young_pa": point["load"]["young_pa"] if ok else e,
                    "lone_displacement_max_um": 1e6 * lone["displacement_max_m"] if ok else math.nan,
                    "lone_sigma_zz_ap_pa": lone.get("sigma_zz_ap_pa", math.nan),
                    "lone_sigma_zz_bp_pa": lone.get("sigma_zz_bp_pa", math.nan),
                    "coupling_iterations": run.get("coupling_iterations", math.nan) if ok else math.nan,
                    "wall_time_s": point.get("wall_time_s", math.nan), "failed": point.get("failed", "")})
                rows.append(row)
    return rows


def summary(rows: list[dict]) -> dict:
    """Per dimension, rung, cell and measurand: ψ at the softest and stiffest solved E and the change; and the
    largest |two-way − one-way (Neo-Hookean)| with the E where it occurs."""
    out: dict = {}
    for dim in sorted({r["dim"] for r in rows}):
        mine = [r for r in rows if r["dim"] == dim and not r["failed"]]
        block: dict = {"failed": [{"young_pa": r["young_pa"], "rung": r["rung"], "reason": r["failed"]}
                                  for r in rows if r["dim"] == dim and r["failed"] and r["cell"] == "upstream"]}
        for rung in RUNGS:
            for cell in CELLS:
                series = sorted((r for r in mine if r["rung"] == rung and r["cell"] == cell),
                                key=lambda r: r["young_pa"])
                if not series:
                    continue
                soft, stiff = series[0], series[-1]
                block[f"{rung} {cell}"] = {
                    m: {"softest_pa": soft["young_pa"], "stiffest_pa": stiff["young_pa"], "at_softest": soft[m],
                        "at_stiffest": stiff[m], "soft_minus_stiff": soft[m] - stiff[m]} for m in MEASURANDS}
        for cell in CELLS:
            by_e = {r["young_pa"]: r for r in mine if r["rung"] == NH_ONE_WAY and r["cell"] == cell}
            diffs = {m: [(r[m] - by_e[r["young_pa"]][m], r["young_pa"]) for r in mine
                         if r["rung"] == TWO_WAY and r["cell"] == cell and r["young_pa"] in by_e] for m in MEASURANDS}
            block[f"two-way minus one-way {cell}"] = {
                m: ({"largest_abs": max(d, key=lambda t: abs(t[0]))[0], "at_young_pa": max(d, key=lambda t: abs(t[0]))[1]}
                    if d else None) for m, d in diffs.items()}
        out[f"{dim}D"] = block
    return out


def plot(rows: list[dict], notes: dict[int, str]):
    """Rows of panels per dimension (3D first): ψ_σzz,AP, ψ_σzz,BP, ψ_Mis and the lone cell's deformation
    against E, two-way solid, one-way dashed (Neo-Hookean) and dotted (linear); failed points as crosses."""
    import matplotlib.pyplot as plt

    dims = sorted({r["dim"] for r in rows}, reverse=True)
    fig, axes = plt.subplots(len(dims), 4, figsize=(7.4, 2.35 * len(dims) + 0.5), squeeze=False)
    colours = {"upstream": "tab:blue", "downstream": "tab:red"}
    styles = {TWO_WAY: ("-", "o", "two-way (Neo-Hookean)"), NH_ONE_WAY: ("--", "s", "one-way, Neo-Hookean"),
              LINEAR_ONE_WAY: (":", None, "one-way, linear (E-independent)")}
    for axrow, dim in zip(axes, dims):
        mine = [r for r in rows if r["dim"] == dim]
        for ax, m in zip(axrow, MEASURANDS):
            for cell, colour in colours.items():
                for rung, (ls, marker, label) in styles.items():
                    series = sorted((r for r in mine if r["rung"] == rung and r["cell"] == cell and not r["failed"]),
                                    key=lambda r: r["young_pa"])
                    ax.plot([r["young_pa"] for r in series], [r[m] for r in series], ls=ls, marker=marker,
                            color=colour, markersize=3, linewidth=1.0 if rung != TWO_WAY else 1.4,
                            label=f"{cell} cell, {label}")
            ax.set_ylabel(f"{MEASURANDS[m]} (1)", labelpad=1)
        ax = axrow[3]
        for rung, (ls, marker, label) in styles.items():
            series = sorted((r for r in mine if r["rung"] == rung and r["cell"] == "upstream" and not r["failed"]),
                            key=lambda r: r["young_pa"])
            if rung != LINEAR_ONE_WAY:  # solved at 10 kPa for every E: its displacement is not at E
                ax.plot([r["young_pa"] for r in series], [r["lone_displacement_max_um"] for r in series], ls=ls,
                        marker=marker, color="0.25", markersize=3, label=label.split(" (")[0].replace(", Neo-Hookean", " NH"))
        ax.set_yscale("log")
        ax.set_ylabel("lone cell's largest\ndisplacement (µm)")
        ax.legend(fontsize=5.5, loc="upper right")
        failed = sorted({(r["young_pa"], r["rung"]) for r in mine if r["failed"]})
        for a in axrow:
            a.set_xscale("log")
            a.set_xlabel("Young's modulus E (kPa)", fontsize=8)
            a.set_xticks([625, 2500, 10000, 40000], ["0.625", "2.5", "10", "40"])
            a.minorticks_off()
            for e, rung in failed:  # a cross at the bottom edge: solved, failed, no number
                a.plot([e], [0.0], "x", color="k", markersize=6, transform=a.get_xaxis_transform(), clip_on=False)
    handles, labels = axes[0][0].get_legend_handles_labels()
    if any(r["failed"] for r in rows):
        handles.append(plt.Line2D([], [], ls="", marker="x", color="k"))
        labels.append("solver failed (reason in the CSV)")
    fig.tight_layout(rect=(0, 0.1 if len(dims) > 1 else 0.16, 1, 0.97), w_pad=0.4, h_pad=2.0)
    for axrow, dim in zip(axes, dims):  # after the layout: a long title would squeeze the panels
        box = axrow[0].get_position()
        fig.text(box.x0, box.y1 + 0.012, f"{dim}D: {notes[dim]}", fontsize=7, va="bottom")
    fig.legend(handles, labels, loc="lower center", ncol=3, fontsize=6.2, frameon=False)
    return fig


def mesh_check(args, cache) -> int:
    """The two-way point at one E on the coarse and the default mesh, beside the E-independent linear one-way
    point (the stiff limit: two-way at 40 kPa is within 0.0002 of it) on both: ψ of both cells, the change with
    the mesh, and E's effect (two-way minus linear one-way) on each mesh; the solver's time of each point and
    this run's peak memory (points read from the cache cost nothing here)."""
    import resource

    dim, e = (2 if args.quick else 3), args.mesh_check_pa
    rows = []
    for rung in (TWO_WAY, LINEAR_ONE_WAY):
        for mesh in ("coarse", "default"):
            say(f"mesh check: {dim}D {mesh} mesh, E = {e:g} Pa, {rung}")
            rows += sweep(dim, mesh, (e,), cache, rungs=(rung,))
    by = {(r["mesh"], r["rung"], r["cell"]): r for r in rows}
    for row in rows:
        other = by[("default" if row["mesh"] == "coarse" else "coarse", row["rung"], row["cell"])]
        sign = 1.0 if row["mesh"] == "default" else -1.0
        row.update({f"default_minus_coarse_{m}": sign * (row[m] - other[m]) for m in MEASURANDS})
    change = {f"{rung} {cell}": {m: by[("default", rung, cell)][m] - by[("coarse", rung, cell)][m]
                                 for m in MEASURANDS} for rung in (TWO_WAY, LINEAR_ONE_WAY) for cell in CELLS}
    e_effect = {f"{mesh} {cell}": {m: by[(mesh, TWO_WAY, cell)][m] - by[(mesh, LINEAR_ONE_WAY, cell)][m]
                                   for m in MEASURANDS} for mesh in ("coarse", "default") for cell in CELLS}
    stem = f"{STEM}_mesh_check"
    save_rows(rows, args.out, stem)
    save_record({"item": 4, "check": "mesh", "quick": args.quick, "dim": dim, "young_pa": e,
                 "rungs": [TWO_WAY, LINEAR_ONE_WAY], "d_um": D_UM, "velocity_at_10um_m_s": VELOCITY_AT_10UM_M_S,
                 "psi": {f"{r['mesh']} {r['rung']} {r['cell']}": {m: r[m] for m in MEASURANDS} for r in rows},
                 "default_minus_coarse": change, "two_way_minus_linear_one_way": e_effect,
                 "wall_time_s": {f"{r['mesh']} {r['rung']}": r["wall_time_s"] for r in rows},
                 "peak_rss_mb_this_run": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                 "command": f"python examples/repro_04_young.py --mesh-check-pa {e:g}" + (" --quick" if args.quick else "")},
                args.out, stem)
    for key, ch in change.items():
        rung, cell = key.rsplit(" ", 1)
        say(f"{rung} {cell}: " + ", ".join(f"{m} {by[('coarse', rung, cell)][m]:.4f} -> "
                                           f"{by[('default', rung, cell)][m]:.4f} ({ch[m]:+.4f})" for m in MEASURANDS))
    for key, eff in e_effect.items():
        say(f"two-way at {e:g} Pa minus linear one-way, {key}: " + ", ".join(f"{m} {eff[m]:+.4f}" for m in MEASURANDS))
    for r in rows:
        if r["failed"] and r["cell"] == "upstream":
            say(f"{r['mesh']} mesh {r['rung']} failed: {r['failed']}")
    say(f"wrote {args.out / stem}.csv/.json")
    return 0


def main(argv=None) -> int:
    args = parse(argv)
    figure_style()
    import cellmap.fsi.jit  # noqa: F401  (dolfinx_solver before dolfinx)
    from cellmap.cache import ResultCache

    cache = ResultCache(args.cache_dir)
    if args.mesh_check_pa is not None:
        return mesh_check(args, cache)
    plan = [(2, "coarse", QUICK_YOUNGS_PA)] if args.quick else (
        [(2, "default", YOUNGS_PA)] + ([(3, "coarse", args.youngs_3d)] if args.youngs_3d else []))
    rows = []
    for dim, mesh, youngs in plan:
        say(f"{dim}D {mesh} mesh: E = {', '.join(f'{e:g}' for e in youngs)} Pa x {len(RUNGS)} rungs")
        rows += sweep(dim, mesh, youngs, cache)
    reynolds = {r["dim"]: r["reynolds_cell"] for r in rows}
    notes = {dim: resolution_label(args.quick, f"{mesh} mesh" + (" (for cost on a shared 2-core machine)" if dim == 3
                                                                 else " (cheap companion)" if not args.quick else "")
                                   + f"; cell Re {reynolds[dim]:.2f}") for dim, mesh, _ in plan}
    caption = (f"10 µm hemispheres, aligned pair at d = {D_UM:g} µm, {VELOCITY_AT_10UM_M_S:g} m/s at 10 µm; "
               "Navier-Stokes throughout; ψ of the cell against the same cell alone")
    save_rows(rows, args.out, STEM)
    fig = plot(rows, notes)
    fig.suptitle(caption, fontsize=7.5, y=1.0)
    save_figure(fig, args.out, STEM)
    record = {"item": 4, "quick": args.quick, "d_um": D_UM, "gap_um": GAP_UM,
              "velocity_at_10um_m_s": VELOCITY_AT_10UM_M_S, "rungs": list(RUNGS), "top_rung": TWO_WAY,
              "runs": [{"dim": dim, "mesh": mesh, "youngs_pa": list(youngs)} for dim, mesh, youngs in plan],
              "resolution": notes, "summary": summary(rows),
              "command": "python examples/repro_04_young.py" + (" --quick" if args.quick else "")
              + ("" if args.quick else f" --youngs-3d-pa {args.youngs_3d_pa}")}
    save_record(record, args.out, STEM)
    say(f"wrote {args.out / STEM}.csv/.png/.pdf/.json")
    for dim, block in record["summary"].items():
        for cell in CELLS:
            two = block.get(f"{TWO_WAY} {cell}", {}).get("psi_mis")
            diff = block[f"two-way minus one-way {cell}"]["psi_mis"]
            if two:
                say(f"{dim} {cell}: psi_Mis two-way {two['at_stiffest']:.4f} at {two['stiffest_pa']:g} Pa -> "
                    f"{two['at_softest']:.4f} at {two['softest_pa']:g} Pa; largest |two-way - one-way| "
                    f"{abs(diff['largest_abs']) if diff else math.nan:.4f}")
        for f in block["failed"]:
            say(f"{dim} failed: E = {f['young_pa']:g} Pa {f['rung']}: {f['reason']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
