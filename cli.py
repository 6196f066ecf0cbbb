"""The ``cellmap`` command line: argument parsing and wiring only.

Every subcommand lives in one of the sections below (models, images, solver, pipeline). Handlers import
their packages lazily so that ``cellmap --help`` and the image path never import dolfinx or gmsh.
Errors are one line on stderr and a non-zero exit; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import os
import signal
import sys
import threading
from collections.abc import Callable, Sequence

EXIT_ERROR = 1
EXIT_USAGE = 2


class CellmapArgumentParser(argparse.ArgumentParser):
    """argparse with a one-line error message (its default already exits with code 2)."""

    def error(self, message: str) -> None:  # noqa: D401 - argparse API
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def _float_list(text: str) -> list[float]:
    """Parse ``"1,2.5,3"`` into floats (for flags such as ``--densities-per-mm2``)."""
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def _rule_list(text: str) -> tuple[str, ...]:
    """Parse ``"critical,product"`` (or ``"all"``) into pair-rule names (for ``psi --rules``)."""
    if text.strip() == "all":
        return ("product", "nearest", "critical")
    names = tuple(v.strip() for v in text.split(",") if v.strip())
    unknown = [v for v in names if v not in ("product", "nearest", "critical")]
    if not names or unknown:
        raise argparse.ArgumentTypeError(f"expected comma-separated rules among product, nearest, critical, got "
                                         f"{text!r}")
    return names


def _xy_pair(text: str) -> tuple[float, float]:
    """Parse ``"X,Y"`` (µm) into a pair of floats."""
    parts = text.split(",")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected X,Y in µm, got {text!r}")
    try:
        return float(parts[0]), float(parts[1])
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y in µm, got {text!r}") from None


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text}")
    return value


def add_command(sub, name: str, help_text: str, handler, **kwargs) -> argparse.ArgumentParser:
    """Add subcommand ``name`` running ``handler(args)``; it also accepts ``--debug`` after its name."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="show tracebacks instead of one-line errors")
    parser = sub.add_parser(name, help=help_text, description=help_text, parents=[common], **kwargs)
    parser.set_defaults(handler=handler, command_parser=parser)
    return parser


@contextlib.contextmanager
def progress_bar(desc: str, unit: str, *, enabled: bool = True, leave: bool = True, **tqdm_options):
    """A tqdm bar on stderr behind the :class:`cellmap.core.progress.Progress` protocol: the one place cellmap draws
    progress (libraries only report it). Yields the callable ``progress(done, total, what)``; ``total`` 0 is
    an unknown amount of work, ``what`` other than ``unit`` is shown after the bar."""
    from tqdm import tqdm

    if not enabled:
        yield lambda done, total, what: None
        return
    with tqdm(total=None, desc=desc, unit=unit, file=sys.stderr, leave=leave, dynamic_ncols=True,
              **tqdm_options) as bar:
        def progress(done: int, total: int, what: str) -> None:
            before = bar.n
            grown = bool(total) and total != bar.total
            if grown:
                bar.total = total
            if what != unit:
                bar.set_postfix_str(what, refresh=False)
            bar.update(done - before)
            if grown or done == before:  # update() redraws only when the count moved
                bar.refresh()

        yield progress


#: Library parameters that a command offers under a flag of another name.
FLAG_OF_PARAMETER = {"pair_map_path": "pair_map", "ground_truth_path": "evaluate", "root": "cache_dir",
                     "render_path": "render", "vtk_dir": "vtk"}


def _in_flag_terms(message: str, exc: Exception, command_parser: argparse.ArgumentParser | None) -> str:
    """A library message names parameters (``height_um``); say them as the command's flags (``--height-um``)."""
    import re

    parameters = getattr(exc, "parameters", ())
    if not parameters or command_parser is None:
        return message
    flags = {a.dest: max(a.option_strings, key=len) for a in command_parser._actions if a.option_strings}
    for name in parameters:
        flag = flags.get(FLAG_OF_PARAMETER.get(name, name))
        if flag:
            # a word of its own, never part of a path or a name (a cache under /root stays /root)
            message = re.sub(rf"(?<![\w\-/.$]){re.escape(name)}(?![\w\-/])", flag, message)
    return message


# ----------------------------------------------------------------------------------------------------
# models: psi, density, bench psi
# ----------------------------------------------------------------------------------------------------


def _add_models_commands(sub, bench_sub) -> None:
    """Register the commands backed by :mod:`cellmap.models` (issue 2)."""
    p = add_command(sub, "psi", "per-cell influence factor psi of a cell layout from a pair map (product and "
                    "neighbourhood rules)", _run_psi)
    p.add_argument("cells", metavar="CELLS.csv", help="cell table with x_um,y_um (optional id,radius_um)")
    p.add_argument("--pair-map", required=True, metavar="MAP.csv",
                   help="pair map d_um,alpha_deg,psi_mis[,psi_sz_ap,psi_sz_bp] with MAP.json beside it")
    p.add_argument("--rule", choices=("product", "nearest", "critical"), default="critical",
                   help="the rule that must answer and whose counted neighbours fill n_relevant/relevant_ids "
                   "(the other psi columns are written where the map can answer them; default: critical)")
    p.add_argument("--threshold", type=_positive_float, default=0.95,
                   help="psi threshold of the critical area (default 0.95)")
    p.add_argument("--flow-angle-deg", type=float, default=0.0,
                   help="flow direction, counterclockwise from the +x axis, degrees (default 0)")
    p.add_argument("--measurand", choices=("psi_mis", "psi_sz_ap", "psi_sz_bp"), default="psi_mis",
                   help="which measurand of the map (default psi_mis)")
    p.add_argument("--rules", type=_rule_list, default=None, metavar="RULE[,RULE...]",
                   help="further rules whose psi_<rule> columns are computed besides --rule, or all (default: "
                   "--rule alone; on large crowded layers the product rule costs several times the others)")
    p.add_argument("--first-shell", choices=("gabriel", "delaunay"), default="gabriel",
                   help="first shell of the nearest rule: Delaunay edges with no cell on their diametral circle "
                   "(gabriel, default) or every Delaunay edge")
    p.add_argument("--cell-radius-um", type=_positive_float, default=None,
                   help="footprint radius of a cell alone (µm; default: the map's); cells whose neighbours are "
                   "closer get footprints limited by them (the crowded model)")
    p.add_argument("-o", "--output", metavar="OUT.csv", help="write the table here, CSV or (OUT.parquet) Parquet, "
                   "and OUT.json with the parameters; default: CSV on stdout")
    p.add_argument("--json", action="store_true", help="print the rows as a JSON list on stdout")
    p.add_argument("--links-out", metavar="LINKS.csv", help="also write the neighbours that counted for --rule, "
                   "one row per pair: id_a,id_b,d_um,alpha_deg,psi_pair (for cellmap overlay --links)")
    p.add_argument("--critical-area-out", metavar="CRIT.csv", help="also write d_crit(alpha) of the map at the "
                   "threshold as alpha_deg,d_crit_um over 0..360 deg (for cellmap overlay --critical-areas)")

    d = add_command(sub, "density", "square-grid density model: spacings, pair counts, mean distance and psi "
                    "per density", _run_density)
    d.add_argument("--densities-per-mm2", type=_float_list, default=[100, 400, 900, 1600, 2500, 3600, 4900, 6400,
                                                                        8100, 10000],
                   help="comma-separated square numbers of cells per mm² (default 100,400,...,10000)")
    d.add_argument("--diag-count", choices=("paper", "exact"), default="paper",
                   help="diagonal pair count: the source study's formula (paper, default) or 2(k-1)^2 (exact)")
    d.add_argument("--pair-map", metavar="MAP.csv", help="add psi at d_mean (alpha 0, 90, 180 deg) and the "
                   "arbitrary-cell psi from this pair map")
    d.add_argument("--threshold", type=_positive_float, default=0.95,
                   help="psi threshold of the critical area for the arbitrary cell (default 0.95)")
    d.add_argument("--flow-angle-deg", type=float, default=0.0,
                   help="flow direction against the grid's x axis, degrees (default 0)")
    d.add_argument("-o", "--output", metavar="OUT.csv", help="write the table here; default: CSV on stdout")
    d.add_argument("--json", action="store_true", help="print the rows as a JSON list on stdout")
    d.add_argument("--plot", metavar="OUT.png", help="write a chart of the table")

    b = add_command(bench_sub, "psi", "speed and memory of the psi rules for 1e3..1e6 cells at confluent density",
                    _run_bench_psi)
    b.add_argument("--out-dir", default="bench-out/psi", help="output folder (default bench-out/psi)")
    b.add_argument("--max-cells", type=float, default=1e6, help="largest layout (default 1e6)")
    b.add_argument("--repeats", type=int, default=3, help="repeats per size and rule; the median is kept")

    dense = add_command(bench_sub, "dense", "crowded layouts (rows, a 3 x 3 patch, a real cluster): the rules and "
                        "the density model against direct 3D simulations, error against spacing", _run_bench_dense)
    dense.add_argument("--results", default="docs/benchmarks/dense",
                       help="folder of the layouts' simulation results NAME.json (default docs/benchmarks/dense)")
    dense.add_argument("--simulate", action="store_true",
                       help="solve the layouts whose result is missing first (3D coarse mesh, 5-15 min a solve)")
    dense.add_argument("--layouts", type=lambda t: [v for v in t.split(",") if v], default=None,
                       metavar="NAME[,NAME...]", help="with --simulate: only these layouts")
    dense.add_argument("--out-dir", default="bench-out/dense", help="output folder (default bench-out/dense)")


def _psi_params_path(output):
    from pathlib import Path

    out = Path(output)
    return out.with_suffix(".json") if out.suffix != ".json" else out.with_name(out.name + ".params.json")


def _read_csv_quickly(path):
    """pandas.read_csv; a large file by Arrow's multithreaded reader when pyarrow is installed (a file it
    cannot read goes to pandas' own reader, whose errors name the problem)."""
    import importlib.util
    import os

    import pandas as pd

    from cellmap.tables import exact_float_reading

    try:
        large = os.path.getsize(path) > 4_000_000
    except OSError:
        large = False
    if large and importlib.util.find_spec("pyarrow") is not None:
        try:
            return pd.read_csv(path, engine="pyarrow")
        except Exception:  # noqa: BLE001 - pandas' reader below says what is wrong, or reads it
            pass
    return pd.read_csv(path, **exact_float_reading())


def _models_read_cells(path):
    """CELLS.csv -> (ids, positions (n, 2) in µm), checked; one clear error line otherwise."""
    from cellmap.tables import read_cell_layout_by_arrow

    quick = read_cell_layout_by_arrow(path)  # a large clean table: Arrow alone, no pandas
    if quick is not None:
        return quick
    import numpy as np
    import pandas as pd

    try:
        table = _read_csv_quickly(path)
    except FileNotFoundError:
        raise FileNotFoundError(f"cell table not found: {path}") from None
    except (OSError, UnicodeDecodeError, pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
        raise ValueError(f"cannot read cell table {path}: {str(exc).splitlines()[0]}") from None
    missing = [c for c in ("x_um", "y_um") if c not in table.columns]
    if missing:
        got = ",".join(repr(str(c))[1:-1] for c in table.columns)  # escaped: one line whatever the names
        raise ValueError(f"cell table {path} lacks column(s) {','.join(missing)}; expected x_um,y_um "
                         f"(optional id,radius_um), got {got[:200]}")
    if len(table) == 0:
        raise ValueError(f"cell table {path} has no rows")
    coords = table[["x_um", "y_um"]].apply(pd.to_numeric, errors="coerce").to_numpy(float)
    bad = ~np.isfinite(coords).all(axis=1)
    if bad.any():
        raise ValueError(f"cell table {path}: x_um/y_um is empty, NaN or not a number in data row "
                         f"{int(np.flatnonzero(bad)[0]) + 1}")
    if "radius_um" in table.columns:
        radius = pd.to_numeric(table["radius_um"], errors="coerce").to_numpy(float)
        if not (np.isfinite(radius) & (radius > 0)).all():
            raise ValueError(f"cell table {path}: radius_um must be a number > 0 in every row")
    if "id" in table.columns:
        ids = table["id"]
        if ids.isna().any():
            raise ValueError(f"cell table {path}: id is empty in some row")
        if ids.duplicated().any():
            raise ValueError(f"cell table {path}: id {ids[ids.duplicated()].iloc[0]} appears twice (ids must be unique)")
        ids = ids.to_numpy()  # an array: a million ids as Python objects cost a second in the table
    else:
        ids = np.arange(1, len(table) + 1)
    return ids, coords


def _run_psi(args) -> int:
    from cellmap.tables import large_table

    if large_table(args.cells):  # numba's start-up (most of a second) while the table is read
        from cellmap.models.grid_search import load_in_background

        # and the compiled CSV writer's kernel (from numba's cache, some 30 ms) for a CSV output
        writes_csv = bool(args.output) and str(args.output).lower().endswith(".csv")
        load_in_background(also=("cellmap._csv_numba",) if writes_csv else ())
    import itertools
    import json
    from pathlib import Path

    import numpy as np
    from cellmap.psi_table import layout_psi, links_table, psi_arrow_table, psi_table, relevant_id_lists
    from cellmap.tables import arrow_csv_writes, table_format, write_arrow_csv_exact, write_csv_exact, write_table
    from cellmap.core.atomicio import atomic_paths
    from cellmap.models import PairMap
    from cellmap.models.rules import INFLUENCE_STAGES, RULES

    _check_output_folders(args.output, args.critical_area_out, args.links_out,
                          _psi_params_path(args.output) if args.output else None)
    out_format = table_format(args.output) if args.output else "csv"
    if args.links_out:
        table_format(args.links_out)
    if not args.threshold <= 1:
        raise ValueError(f"--threshold must lie in (0, 1], got {args.threshold}")
    ids, positions = _models_read_cells(args.cells)
    pair_map = PairMap.load(args.pair_map)
    crit_text = _models_critical_area_csv(pair_map, args.threshold, args.measurand) if args.critical_area_out else None
    # a progress bar for layouts that take seconds; silent for small ones
    with progress_bar("cellmap psi", "stage", enabled=len(ids) >= 50_000) as progress:
        stages = itertools.count(1)  # the rules name each of their stages as they pass it
        result = layout_psi(positions, pair_map, rule=args.rule, threshold=args.threshold,
                            flow_angle_deg=args.flow_angle_deg, measurand=args.measurand, first_shell=args.first_shell,
                            cell_radius_um=args.cell_radius_um, rules=args.rules or (args.rule,),
                            progress=lambda stage: progress(min(next(stages), INFLUENCE_STAGES), INFLUENCE_STAGES,
                                                            stage))
    # a large table for a CSV is built and written by Arrow alone (no pandas import), the rest by pandas
    quick = args.output and out_format == "csv" and not args.json and arrow_csv_writes(len(ids))
    table = psi_arrow_table(ids, positions, result) if quick else None
    if table is None:
        table = psi_table(ids, positions, result)
    asked = result.psi_by_rule[args.rule]
    answered = np.isfinite(asked) if asked is not None else np.zeros(len(ids), dtype=bool)
    if not answered.any():
        raise ValueError(f"no cell got a ψ by the {args.rule} rule: " + "; ".join(result.notes or ("no notes",)))
    for note in result.notes:
        print(f"cellmap psi: note: {note}", file=sys.stderr)
    files: dict = {}  # every output file, written together at the end or not at all
    if args.output:
        params = {"command": "psi", "cells": str(args.cells), "pair_map": str(args.pair_map),
                  "pair_map_metadata": pair_map.metadata(), "rule": args.rule,
                  "rules_computed": [r for r in RULES if r in result.psi_by_rule],
                  "threshold": args.threshold,
                  "flow_angle_deg": args.flow_angle_deg, "measurand": args.measurand,
                  "first_shell": args.first_shell, "cell_radius_um": args.cell_radius_um,
                  "n_without_psi": int((~answered).sum()), "notes": list(result.notes)}
        files[_psi_params_path(args.output)] = json.dumps(params, indent=2) + "\n"
        files[Path(args.output)] = (out_format, table)
    elif not args.json:
        sys.stdout.write(table.to_csv(index=False, lineterminator="\n"))
    if args.links_out:
        links = links_table(ids, positions, result, pair_map, flow_angle_deg=args.flow_angle_deg,
                            measurand=args.measurand)
        files[Path(args.links_out)] = (table_format(args.links_out), links)
    if crit_text is not None:
        files[Path(args.critical_area_out)] = crit_text
    with atomic_paths(list(files)) as temps:
        for tmp, content in zip(temps, files.values()):
            if isinstance(content, str):
                tmp.write_text(content, encoding="utf-8")
            elif content[0] == "csv" and not hasattr(content[1], "to_csv"):  # an Arrow table
                write_arrow_csv_exact(content[1], tmp)
            elif content[0] == "csv":  # floats as repr: they read back exactly
                write_csv_exact(content[1], tmp)
            else:
                frame = content[1]
                if frame is table:  # relevant_ids as a real list column in Parquet
                    frame = frame.assign(relevant_ids=relevant_id_lists(ids, result.neighbours.indptr,
                                                                        result.neighbours.rows))
                write_table(frame, tmp, fmt=content[0])
    if args.json:
        records = table.astype(object).where(table.notna(), None).to_dict("records")
        for record in records:
            record["relevant_ids"] = json.loads(record["relevant_ids"])
        print(json.dumps(records, default=lambda v: v.item() if hasattr(v, "item") else str(v)))
    n_missing = int((~answered).sum())
    if n_missing:
        print(f"cellmap psi: warning: {n_missing} of {len(answered)} cells have no ψ by the {args.rule} rule "
              "(psi_model says why)", file=sys.stderr)
    return 0


def _models_critical_area_csv(pair_map, threshold: float, measurand: str) -> str:
    """d_crit(alpha) over the full circle (mirrored from 0..180 deg) as CSV text alpha_deg,d_crit_um."""
    import numpy as np

    from cellmap.models import critical_area

    area = critical_area(pair_map, threshold=threshold, measurand=measurand)
    alpha = np.concatenate([area.alpha_deg, 360.0 - area.alpha_deg[::-1][1:-1]]) if area.alpha_deg[-1] == 180 \
        and area.alpha_deg[0] == 0 else area.alpha_deg
    d_crit = np.concatenate([area.d_crit_um, area.d_crit_um[::-1][1:-1]]) if alpha.size > area.alpha_deg.size \
        else area.d_crit_um
    return "alpha_deg,d_crit_um\n" + "".join(f"{a!r},{d!r}\n" for a, d in zip(alpha.tolist(), d_crit.tolist()))


def _run_density(args) -> int:
    import csv
    import io
    import json
    from pathlib import Path

    from cellmap.core.atomicio import atomic_path, write_text_atomic
    from cellmap.models import CoverageError, PairMap, arbitrary_cell, density_table

    _check_output_folders(args.output, args.plot)
    if not args.threshold <= 1:
        raise ValueError(f"--threshold must lie in (0, 1], got {args.threshold}")
    if not args.densities_per_mm2:
        raise ValueError("--densities-per-mm2 is empty")
    table = density_table(args.densities_per_mm2, diag_count=args.diag_count)
    pair_map = PairMap.load(args.pair_map) if args.pair_map else None
    rows, notes = [], []
    for g in table:
        row = {"n_per_mm2": g.n_per_mm2, "d_grid_um": g.d_grid_um, "d_diag_um": g.d_diag_um, "n_grid": g.n_grid,
               "n_diag": g.n_diag, "d_mean_um": g.d_mean_um}
        if pair_map is not None:
            for alpha in (0, 90, 180):
                try:
                    row[f"psi_alpha{alpha}_at_d_mean"] = float(pair_map(g.d_mean_um, alpha))
                except CoverageError as exc:
                    row[f"psi_alpha{alpha}_at_d_mean"] = None
                    notes.append(f"{g.n_per_mm2:g}/mm², alpha {alpha}°: {exc}")
            try:
                cell = arbitrary_cell(g.n_per_mm2, pair_map, threshold=args.threshold,
                                      flow_angle_deg=args.flow_angle_deg)
                row.update(psi_arbitrary_cell=cell.psi, n_counted_arbitrary_cell=int(cell.counted.sum()),
                           counted_offsets=" ".join(f"{dx}:{dy}" for dx, dy in cell.counted_offsets))
            except CoverageError as exc:
                row.update(psi_arbitrary_cell=None, n_counted_arbitrary_cell=None, counted_offsets="")
                notes.append(str(exc))
        rows.append(row)
    for note in notes:
        print(f"cellmap density: note: {note}", file=sys.stderr)
    if args.plot:
        fig = _density_figure(rows, diag_count=args.diag_count)
        with atomic_path(args.plot) as tmp:
            fig.savefig(tmp, dpi=120)
    if args.output or not args.json:
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=list(rows[0]), lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ("" if v is None else v) for k, v in row.items()})
        if args.output:
            write_text_atomic(Path(args.output), buffer.getvalue())
        else:
            sys.stdout.write(buffer.getvalue())
    if args.json:
        print(json.dumps(rows))
    return 0


def _density_figure(rows, *, diag_count: str):
    """Chart of the density table: distances against density and, with a map, psi against density."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    with_psi = "psi_arbitrary_cell" in rows[0]
    fig = Figure(figsize=(10 if with_psi else 5.5, 4), layout="constrained")
    axes = fig.subplots(1, 2 if with_psi else 1, squeeze=False)[0]
    n = [r["n_per_mm2"] for r in rows]
    for key, label in (("d_grid_um", "d_grid"), ("d_diag_um", "d_diag"), ("d_mean_um", f"d_mean ({diag_count})")):
        axes[0].plot(n, [r[key] for r in rows], marker="o", label=label)
    axes[0].set(xscale="log", yscale="log", xlabel="cells per mm²", ylabel="distance (µm)",
                title="square-grid distances")
    axes[0].legend()
    if with_psi:
        nan = float("nan")
        for key, label in (("psi_alpha0_at_d_mean", "pair, α = 0° at d_mean"),
                           ("psi_alpha90_at_d_mean", "pair, α = 90° at d_mean"),
                           ("psi_alpha180_at_d_mean", "pair, α = 180° at d_mean"),
                           ("psi_arbitrary_cell", "arbitrary cell (NR, critical area)")):
            axes[1].plot(n, [nan if r[key] is None else r[key] for r in rows], marker="o", label=label)
        axes[1].set(xscale="log", xlabel="cells per mm²", ylabel="ψ", title="influence factor")
        axes[1].legend()
    return fig


def _run_bench_psi(args) -> int:
    from cellmap.bench.psi import run_benchmark

    if args.max_cells < 1e3:
        raise ValueError(f"--max-cells must be at least 1000, got {args.max_cells:g}")
    if args.repeats < 1:
        raise ValueError(f"--repeats must be at least 1, got {args.repeats}")
    with progress_bar("bench psi", "run") as progress:
        summary = run_benchmark(out_dir=args.out_dir, max_cells=int(args.max_cells), repeats=args.repeats,
                                progress=progress)
    for line in summary:
        print(line)
    return 0


# ----------------------------------------------------------------------------------------------------
# images: segment, overlay, bench segmentation
# ----------------------------------------------------------------------------------------------------


def _add_image_commands(sub, bench_sub) -> None:
    """Register the commands backed by :mod:`cellmap` images, measurements and overlays (issue 3)."""
    seg = add_command(sub, "segment", "find the cells of a microscopy image and measure them in µm",
                      _run_segment)
    seg.add_argument("image", metavar="IMAGE", help="TIFF (ImageJ, OME, MetaMorph), PNG or JPEG")
    seg.add_argument("--method", choices=["auto", "nuclei", "phase", "phase-classical", "labels", "points"],
                     default="auto", help="auto picks nuclei or phase and says why; phase is the learned "
                     "phase-contrast model (--model), phase-classical the texture threshold; labels/points "
                     "import --import FILE (default auto)")
    seg.add_argument("--model", metavar="MODEL",
                     help="for --method phase or auto: a model made by `cellmap train` (default: the shipped "
                     "Usiigaci model)")
    seg.add_argument("--import", dest="import_path", metavar="FILE",
                     help="for --method labels: an instance label image (Cellpose, StarDist, Fiji, napari); "
                     "for --method points: a CSV with x_um,y_um or x_px,y_px [,id, radius_um|radius_px]")
    _add_plane_arguments(seg)
    seg.add_argument("-o", "--output", metavar="CELLS.csv",
                     help="cell table to write, CSV or (CELLS.parquet, needs pyarrow) Parquet, and CELLS.csv.json "
                     "with its metadata")
    seg.add_argument("--labels-out", metavar="LABELS.tif",
                     help="write the instance labels as a uint16/uint32 TIFF of the image's shape")
    seg.add_argument("--evaluate", metavar="GT_LABELS",
                     help="ground-truth instance labels: report AP@0.5, the DSB mean AP and the centroid F1")
    seg.add_argument("--critical-radius-um", type=_positive_float, metavar="D",
                     help="flag cells within D µm of the border as uncertain (column 'uncertain')")
    seg.add_argument("--json", action="store_true", help="print the summary as JSON")

    ov = add_command(sub, "overlay", "draw cells coloured by a column over the image (PNG 300 dpi, SVG, PDF)",
                     _run_overlay)
    ov.add_argument("cells", metavar="CELLS.csv", help="cell table (from segment or analyze)")
    ov.add_argument("image", metavar="IMAGE", help="the image the cells were found in")
    ov.add_argument("--column", required=True, help="the column that colours the cells, e.g. psi_critical")
    ov.add_argument("-o", "--output", required=True, metavar="FIG.png",
                    help="figure path; FIG.png, FIG.svg and FIG.pdf are written")
    ov.add_argument("--labels", metavar="LABELS.tif",
                    help="instance labels (segment --labels-out) for true outlines; default: fitted ellipses")
    _add_plane_arguments(ov)
    ov.add_argument("--flow-angle-deg", type=float, default=None,
                    help="flow direction, counterclockwise from the image's rightward axis as displayed "
                    "(default: the table's, else 0)")
    ov.add_argument("--style", choices=["fill", "outline"], default="fill", help="cell fills or outlines")
    ov.add_argument("--cmap", help="matplotlib colour map (default: coolwarm centred on 1 for psi columns, as "
                    "analyze draws them, else viridis)")
    ov.add_argument("--vmin", type=float, help="lower end of the colour scale (default: psi 0.5, or the column's "
                    "minimum)")
    ov.add_argument("--vmax", type=float, help="upper end of the colour scale (default: psi 1.1, or the column's "
                    "maximum); psi ranges keep 1 at the centre of the map")
    ov.add_argument("--colorbar-label", help="colour bar label (default: the column with its unit)")
    ov.add_argument("--title", help="figure title")
    ov.add_argument("--scale-bar-um", type=_positive_float, help="scale bar length (default: a round fifth)")
    ov.add_argument("--links", metavar="PAIRS.csv", help="neighbour pairs to draw: CSV with id_a,id_b")
    ov.add_argument("--critical-areas", metavar="DCRIT.csv",
                    help="critical areas to draw: CSV with alpha_deg,d_crit_um (one shape for all cells) "
                    "or id,alpha_deg,d_crit_um")
    ov.add_argument("--json", action="store_true", help="print the files written as JSON")
    _add_segmentation_bench(bench_sub)
    _add_train_command(sub)


def _add_train_command(sub) -> None:
    """Register ``cellmap train``: a phase-contrast pixel classifier from the user's annotated images."""
    tr = add_command(sub, "train", "train the learned phase-contrast segmenter on annotated images "
                     "(instance masks from napari, Fiji, Cellpose): MODEL and MODEL.json", _run_train)
    tr.add_argument("images", nargs="+", metavar="IMAGE", help="phase-contrast images (TIFF, PNG, JPEG)")
    tr.add_argument("--labels", nargs="+", required=True, metavar="MASK",
                    help="instance label images, one per IMAGE and in the same order (0 = background)")
    tr.add_argument("--pixel-size-um", type=_positive_float, metavar="U",
                    help="pixel size of every image in µm (default: each file's calibration)")
    tr.add_argument("-o", "--output", required=True, metavar="MODEL",
                    help="model file to write (MODEL.json beside it records the command, data hashes, metrics)")
    tr.add_argument("--kind", choices=["flows", "unet", "forest"], default="flows",
                    help="flows: the small network that cellmap ships, predicting where each cell pixel flows "
                    "(Cellpose-style); unet: the same network predicting each cell's distance ridge, split by a "
                    "watershed (both ONNX; training needs torch, pip install 'cellmap[train]'); forest: a pixel "
                    "classifier on multi-scale features (default flows)")
    tr.add_argument("--seed", type=int, default=0, help="seed of the sample, the augmentation and the weights "
                    "(default 0)")
    tr.add_argument("--steps", type=_positive_int, help="unet, flows: training steps (default 600 for unet, "
                    "1200 for flows)")
    tr.add_argument("--base-channels", type=_positive_int, metavar="C",
                    help="unet, flows: channels of the network's first level, doubling per level (default 8); "
                    "more follow thinner cells but take longer to train and to run")
    tr.add_argument("--members", type=_positive_int, metavar="N",
                    help="unet: N networks (seeds SEED, SEED+1, ...) in one model file that gives the mean of "
                    "their maps (default 1)")
    tr.add_argument("--trees", type=_positive_int, help="forest: number of trees (default 24)")
    tr.add_argument("--samples-per-image", type=_positive_int, help="forest: training pixels per image "
                    "(default 6000)")
    tr.add_argument("--jobs", type=_positive_int, default=1, help="threads for training (default 1)")
    tr.add_argument("--channel", type=int, metavar="C", help="channel (or RGB sample) index, from 0")
    tr.add_argument("--json", action="store_true", help="print the summary as JSON")


def _run_train(args) -> int:
    import json

    from cellmap.training import train_from_files

    # The command as parsed (canonical flags), so that the sidecar can be replayed as is.
    argv = ["cellmap", "train", *args.images, "--labels", *args.labels, "-o", args.output, "--kind", args.kind,
            "--seed", str(args.seed), "--jobs", str(args.jobs)]
    for flag, value in (("--pixel-size-um", args.pixel_size_um), ("--steps", args.steps),
                        ("--base-channels", args.base_channels), ("--members", args.members),
                        ("--trees", args.trees),
                        ("--samples-per-image", args.samples_per_image), ("--channel", args.channel)):
        if value is not None:
            argv += [flag, f"{value:g}" if isinstance(value, float) else str(value)]
    with contextlib.ExitStack() as stack:
        bar = {}

        def progress(done: int, total: int, what: str) -> None:
            # the bar opens with the first step, after every input check (a bad input prints one line only)
            if "bar" not in bar:
                bar["bar"] = stack.enter_context(progress_bar("cellmap train", "step"))
            bar["bar"](done, total, what)

        summary = train_from_files(args.images, args.labels, args.output, pixel_size_um=args.pixel_size_um,
                                   seed=args.seed, kind=args.kind, trees=args.trees, steps=args.steps,
                                   samples_per_image=args.samples_per_image, jobs=args.jobs, channel=args.channel,
                                   argv=argv, progress=progress, members=args.members,
                                   base_channels=args.base_channels)
    if args.json:
        print(json.dumps(summary))
    else:
        metrics = summary["metrics_on_training_images"]
        print(f"trained on {summary['n_images']} images ({summary['n_cells']} cells) in "
              f"{summary['train_seconds']:.0f} s; on the training images (not a held-out estimate): centroid F1 "
              f"{metrics['centroid_f1']:.3f}, AP@0.5 {metrics['ap50']:.3f}")
        for path in summary["written"]:
            print(f"wrote {path}")
    return 0


def _add_segmentation_bench(bench_sub) -> None:
    """Register ``cellmap bench segmentation`` (speed against accuracy, stability)."""
    bench = add_command(bench_sub, "segmentation",
                        "accuracy against time of every segmentation method and setting on the real images, "
                        "and stability under noise, blur, uneven illumination and density",
                        _run_segmentation_bench)
    bench.add_argument("--data-dir", default="../shared/data", metavar="DIR",
                       help="folder with bbbc039/ and usiigaci/ (default ../shared/data)")
    bench.add_argument("--out-dir", default="bench-out/segmentation", metavar="DIR",
                       help="where the CSVs, charts and summary.json go (default bench-out/segmentation)")
    bench.add_argument("--repeats", type=int, default=3, metavar="N",
                       help="timing repeats per image; the median is reported (default 3)")
    bench.add_argument("--large", action="store_true",
                       help="also segment a 16384 x 16384 image in tiles and record its peak memory")
    bench.add_argument("--no-stability", dest="stability", action="store_false",
                       help="skip the stability sweeps")
    bench.add_argument("--no-learned", dest="learned", action="store_false",
                       help="skip the learning curve and the cross-validation of the learned phase model "
                       "(on usiigaci-train)")
    bench.add_argument("--learned-only", action="store_true",
                       help="only the learning curve, cross-validation and held-out result of the learned model")
    bench.add_argument("--learned-fits", metavar="NAMES",
                       help="with --learned-only: train just these fits (comma-separated: fold0..fold4, curve3, "
                       "curve10) into OUT_DIR/fits and stop; a later --learned-only run reuses them")
    bench.add_argument("--learned-kept-only", action="store_true",
                       help="with --learned-only: score only the fits kept in OUT_DIR/fits, train none")
    bench.add_argument("--learned-kind", choices=["unet", "flows"],
                       help="with --learned-only: the network trained in the folds and the learning curve "
                       "(default: the shipped model's kind)")
    bench.add_argument("--json", action="store_true", help="print the summary as JSON")


def _run_segmentation_bench(args) -> int:
    import json

    from cellmap.bench.segmentation import run, run_learned

    if (args.learned_fits or args.learned_kept_only or args.learned_kind) and not args.learned_only:
        raise ValueError("--learned-fits, --learned-kept-only and --learned-kind go with --learned-only")
    if args.learned_only:
        only = {name.strip() for name in args.learned_fits.split(",") if name.strip()} if args.learned_fits else None
        summary = run_learned(args.data_dir, args.out_dir, only=only, kept_only=args.learned_kept_only,
                              kind=args.learned_kind)
    else:
        summary = run(args.data_dir, args.out_dir, repeats=args.repeats, large=args.large,
                      stability=args.stability, learned=args.learned)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        for key, values in summary.items():
            if key == "settings":
                continue
            if isinstance(values, dict):
                print(f"{key}: " + ", ".join(f"{k}={v}" for k, v in values.items()))
            else:
                print(f"{key}: {values}")
        print(f"written to {args.out_dir}")
    return 0


def _frame_or_all(text: str):
    if text == "all":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a frame index or all, got {text!r}") from None


def _add_plane_arguments(parser, *, frame_all: bool = False) -> None:
    parser.add_argument("--channel", type=int, metavar="C", help="channel (or RGB sample) index, from 0")
    parser.add_argument("--z", type=int, metavar="Z", help="z-slice index, from 0")
    if frame_all:
        parser.add_argument("--frame", type=_frame_or_all, metavar="T",
                            help="time point (or page) index, from 0, or all: every frame of a time-lapse (a batch)")
    else:
        parser.add_argument("--frame", type=int, metavar="T", help="time point (or page) index, from 0")
    parser.add_argument("--pixel-size-um", type=float, metavar="U",
                        help="pixel size in µm; overrides the file's calibration")


def _run_segment(args) -> int:
    import json
    import time

    from cellmap.cells import evaluate_cells, find_cells, segment_table, write_labels_tiff
    from cellmap.imageio import read_image
    from cellmap.measure import write_cells_csv

    started = time.perf_counter()
    _check_output_folders(args.output, args.labels_out, args.output and args.output + ".json")
    if args.output:
        from cellmap.tables import table_format

        table_format(args.output)  # CSV or Parquet by the name, or refused before any work
    image = read_image(args.image, channel=args.channel, z=args.z, frame=args.frame,
                       pixel_size_um=args.pixel_size_um)
    if args.model and args.method not in ("auto", "phase"):
        raise ValueError(f"--model is for --method phase or auto, not {args.method}")
    found = find_cells(image, method=args.method, import_path=args.import_path, model=args.model)
    seconds = time.perf_counter() - started
    cells = segment_table(image, found, critical_radius_um=args.critical_radius_um, seconds=seconds)
    evaluation = evaluate_cells(found, args.evaluate) if args.evaluate else None
    written = []
    if args.labels_out:
        if found.labels is None:
            raise ValueError("--labels-out needs instance labels; the points have no radius to draw them")
        write_labels_tiff(args.labels_out, found.labels, image.pixel_size_um)
        written.append(args.labels_out)
    if args.output:
        written += [args.output, str(write_cells_csv(cells, args.output))]
    summary = _segment_summary(args.image, image, found, cells, seconds, written, evaluation)
    if args.json:
        print(json.dumps(summary, default=float))
    else:
        _print_segment_summary(summary)
    return 0


def _segment_summary(image_path, image, found, cells, seconds: float, written, evaluation) -> dict:
    summary = {
        "image": str(image_path), "n_cells": int(len(cells)),
        "n_touching_border": int(cells["touches_border"].sum()),
        "method": found.method, "reason": found.reason, "pixel_size_um": image.pixel_size_um,
        "pixel_size_source": image.pixel_size_source, "seconds": round(seconds, 4), "written": written,
    }
    if "uncertain" in cells:
        summary["n_uncertain"] = int(cells["uncertain"].sum())
    if evaluation is not None:
        summary["evaluation"] = evaluation
    return summary


def _print_segment_summary(summary: dict) -> None:
    print(f"{summary['n_cells']} cells ({summary['n_touching_border']} touching the border) by "
          f"{summary['method']}: {summary['reason']}")
    print(f"pixel size {summary['pixel_size_um']:g} µm ({summary['pixel_size_source']}); {summary['seconds']:.2f} s")
    for key, value in (summary.get("evaluation") or {}).items():
        if isinstance(value, dict):
            value = ", ".join(f"{k}: {v:.3g}" for k, v in value.items())
        print(f"{key}: {value:.4g}" if isinstance(value, float) else f"{key}: {value}")
    for path in summary["written"]:
        print(f"wrote {path}")


def _check_output_folders(*paths) -> None:
    """Every output can be written (its folder exists, it is not a folder), before any work."""
    from pathlib import Path

    from cellmap.core.atomicio import check_output_target

    for path in paths:
        if path is not None and not Path(path).resolve().parent.is_dir():
            raise FileNotFoundError(f"output folder does not exist: {Path(path).resolve().parent}")
        if path is not None:
            check_output_target(path)


def _run_overlay(args) -> int:
    import json
    import sys
    from pathlib import Path

    import numpy as np
    import pandas as pd

    from cellmap.imageio import PixelSizeError, read_image
    from cellmap.measure import read_cells_csv
    from cellmap.overlay import plot_overlay, save_figure

    from cellmap.overlay import figure_paths

    _check_output_folders(args.output, *figure_paths(args.output))
    cells = read_cells_csv(args.cells)
    table_px = cells.attrs.get("pixel_size_um")
    plane = {"channel": args.channel, "z": args.z, "frame": args.frame}
    try:
        image = read_image(args.image, pixel_size_um=args.pixel_size_um, **plane)
    except PixelSizeError:
        if table_px is None:
            raise
        image = read_image(args.image, pixel_size_um=table_px, **plane)
    px = image.pixel_size_um
    if table_px is not None and not np.isclose(table_px, px, rtol=1e-6):
        raise ValueError(f"the table was measured at {table_px:g} µm/px, the image reads {px:g} µm/px "
                         f"({image.pixel_size_source}); pass the matching image or --pixel-size-um")
    table_shape = cells.attrs.get("image_shape")
    if table_shape is not None and tuple(table_shape) != image.data.shape:
        raise ValueError(f"the table was measured on a {tuple(table_shape)} image, {Path(args.image).name} "
                         f"is {image.data.shape}")
    if cells.attrs.get("image_sha256") not in (None, image.sha256):
        print(f"cellmap overlay: warning: {Path(args.image).name} is not the file the table was measured on",
              file=sys.stderr)
    labels = None
    if args.labels:
        from cellmap.importers import import_labels

        labels = import_labels(args.labels, shape=image.data.shape)
    links = None
    if args.links:
        pairs = pd.read_csv(args.links)
        if not {"id_a", "id_b"} <= set(pairs.columns):
            raise ValueError(f"{Path(args.links).name} needs columns id_a,id_b")
        links = list(zip(pairs["id_a"].astype(int), pairs["id_b"].astype(int)))
    radii = angles = None
    if args.critical_areas:
        radii, angles = _read_critical_areas(args.critical_areas, cells)
    flow = args.flow_angle_deg if args.flow_angle_deg is not None else float(cells.attrs.get("flow_angle_deg", 0.0))
    fig = plot_overlay(image.data, labels, cells, column=args.column, pixel_size_um=px, flow_angle_deg=flow,
                       critical_radii_um=radii, critical_angles_deg=angles, links=links, style=args.style,
                       cmap=args.cmap, vmin=args.vmin, vmax=args.vmax, colorbar_label=args.colorbar_label,
                       title=args.title, scale_bar_um=args.scale_bar_um)
    written = [str(p) for p in save_figure(fig, args.output)]
    if args.json:
        print(json.dumps({"written": written, "column": args.column, "flow_angle_deg": flow}))
    else:
        for path in written:
            print(f"wrote {path}")
    return 0


def _read_critical_areas(path, cells):
    """d_crit(α) from CSV: one shape for all cells, or per cell id (same angles for each)."""
    from pathlib import Path

    import numpy as np
    import pandas as pd

    from cellmap.tables import exact_float_reading

    table = pd.read_csv(path, **exact_float_reading())
    if not {"alpha_deg", "d_crit_um"} <= set(table.columns):
        raise ValueError(f"{Path(path).name} needs columns alpha_deg,d_crit_um (and optionally id)")
    if "id" not in table.columns:
        table = table.sort_values("alpha_deg")
        return table["d_crit_um"].to_numpy(float), table["alpha_deg"].to_numpy(float)
    wide = table.pivot(index="id", columns="alpha_deg", values="d_crit_um")
    missing = set(cells["id"]) - set(wide.index)
    if missing or wide.isna().any().any():
        raise ValueError(f"{Path(path).name} must give d_crit at the same angles for every cell id")
    return wide.loc[cells["id"]].to_numpy(float), np.asarray(wide.columns, dtype=float)


# ----------------------------------------------------------------------------------------------------
# solver: validate, simulate, bench fsi
# ----------------------------------------------------------------------------------------------------


def _add_solver_commands(sub, bench_sub) -> None:
    """Register the commands backed by :mod:`cellmap.fsi` (issue 4)."""
    _add_validate_command(sub)
    _add_cell_solver_commands(sub, bench_sub)


def _add_validate_command(sub) -> None:
    """Register ``validate``: the public benchmarks of SPEC 8 against their reference values (issue 4 A)."""
    from cellmap.core.validation_names import BENCHMARKS, MESH_LEVEL_NAMES  # nothing of fsi: the solver is optional

    parser = add_command(sub, "validate", "run a public FSI benchmark and compare with its reference values",
                         _run_validate)
    parser.add_argument("name", choices=BENCHMARKS, metavar="NAME", help=f"one of {', '.join(BENCHMARKS)}")
    parser.add_argument("--mesh", choices=MESH_LEVEL_NAMES, default="default",
                        help="mesh level (default: the mesh that meets every goal; coarse: the CI tests)")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def _run_validate(args) -> int:
    import json

    from cellmap.core.extras import require

    require("solver", "cellmap validate")
    import dolfinx_solver  # noqa: F401  (locates the MPI library before mpi4py loads it)
    from mpi4py import MPI

    from cellmap.fsi.validation import run_benchmark

    with progress_bar(f"validate {args.name}", "stage", bar_format="{desc}: {elapsed} {postfix}",
                      enabled=MPI.COMM_WORLD.rank == 0, leave=False) as progress:
        result = run_benchmark(args.name, mesh=args.mesh, progress=progress)
    if MPI.COMM_WORLD.rank != 0:
        return 0
    print(json.dumps(result.to_dict(), indent=2) if args.json else result.to_text())
    return 0


def _add_cell_solver_commands(sub, bench_sub) -> None:
    """Register ``simulate`` (cells in the flow box: measurands and psi) and ``bench fsi`` (issue 4 B)."""
    shapes = ["sphere", "hemisphere", "high-ellipsoid", "flat-ellipsoid", "custom"]
    sim = add_command(sub, "simulate", "solve cells in the flow box: every measurand and psi per cell "
                      "(positions in um, flow along +x)", _run_simulate)
    sim.add_argument("--dim", type=int, choices=[2, 3], default=2, help="2: the x-z section; 3: the box")
    sim.add_argument("--shape", choices=shapes, default="hemisphere", help="cell shape preset (SPEC 6)")
    sim.add_argument("--cell-footprint-radius-um", type=_positive_float,
                     help="footprint radius of a --shape custom cap (um)")
    sim.add_argument("--cell-height-um", type=_positive_float, help="height of a --shape custom cap (um)")
    sim.add_argument("--cells", type=_xy_pair, nargs="+", required=True, metavar="X,Y",
                     help="cell centres in um (relative: the scene is centred in the box)")
    sim.add_argument("--origin-um", type=_xy_pair, metavar="X,Y",
                     help="box position (um from the inlet corner) of the scene's (0, 0)")
    sim.add_argument("--reference-mesh", choices=("shared", "own"), default="shared",
                     help="mesh of the single-cell reference runs: the scene's own mesh with the other cells "
                          "filled with fluid (default; its mesh scatter cancels in psi) or a mesh of their own")
    _add_flow_arguments(sim)
    sim.add_argument("--young-pa", type=_positive_float, default=10e3, help="cell Young's modulus (Pa)")
    sim.add_argument("--poisson-ratio", type=float, default=0.49, help="cell Poisson ratio")
    sim.add_argument("--fidelity", default="navier-stokes/linear/one-way", metavar="FLOW/SOLID/COUPLING",
                     help="rung: FLOW stokes|ns, SOLID linear|nh, COUPLING one-way|two-way "
                     "(default navier-stokes/linear/one-way)")
    sim.add_argument("--mesh", choices=["coarsest", "coarse", "default", "fine", "finer", "finest"],
                     default="default",
                     help="mesh level")
    sim.add_argument("--json", action="store_true", help="print the result as JSON")
    sim.add_argument("--vtk", metavar="DIR", help="write the fields for ParaView (XDMF) into DIR")
    sim.add_argument("--render", metavar="PNG", help="draw sigma_zz on the cells and a velocity slice")

    bench = add_command(bench_sub, "fsi", "pair problem: mesh convergence of psi_Mis, wall time and memory "
                        "per rung and mesh, speed against accuracy", _run_bench_fsi)
    bench.add_argument("--out", default="bench-out/fsi", help="output folder (default bench-out/fsi)")
    bench.add_argument("--dims", type=_float_list, default=[2.0, 3.0], help="dimensions to run, e.g. 2,3")
    bench.add_argument("--levels-2d", default="coarse,default,fine,finer,finest",
                       help="2D mesh levels (comma-separated, coarse to fine)")
    bench.add_argument("--levels-3d", default="coarsest,coarse,default,fine",
                       help="3D mesh levels (comma-separated, coarse to fine)")
    bench.add_argument("--distance-um", type=_positive_float, default=25.0, help="pair distance d (um)")
    bench.add_argument("--skip-mpi", action="store_true", help="skip the mpiexec -n 2 speed-up run")
    bench.add_argument("--mesh-samples", type=int, default=3,
                       help="meshes per convergence level: the pair moved by less than an element (default 3)")


def _scene_from_args(args):
    """The :class:`cellmap.fsi.problem.Scene` of the ``simulate`` flags."""
    from cellmap.core.scene import Fidelity, Material, MeshLevel, shape_from_arguments
    from cellmap.fsi.problem import Cell, Scene

    shape = shape_from_arguments(args.shape, cell_footprint_radius_um=args.cell_footprint_radius_um,
                                 cell_height_um=args.cell_height_um)
    return Scene(cells=tuple(Cell(x, y, shape) for x, y in args.cells), dim=args.dim, inflow=_inflow_from_args(args),
                 material=Material(args.young_pa, args.poisson_ratio), fidelity=Fidelity.parse(args.fidelity),
                 mesh=MeshLevel.named(args.mesh, args.dim), origin_um=args.origin_um,
                 reference_mesh=args.reference_mesh)


def _run_simulate(args) -> int:
    """scene from the flags → output targets checked → solve (scene, references, ψ) → fields → table or JSON."""
    import json
    from pathlib import Path

    from cellmap.core.extras import require

    require("solver", "cellmap simulate")
    if args.render:
        require("render", "cellmap simulate --render")
    from cellmap.fsi.scene import simulate, summary_table, write_outputs

    scene = _scene_from_args(args)
    if args.render and not Path(args.render).resolve().parent.is_dir():
        raise FileNotFoundError(f"--render folder does not exist: {Path(args.render).resolve().parent}")
    from mpi4py import MPI

    with progress_bar("simulate", "run", enabled=MPI.COMM_WORLD.rank == 0, leave=False) as progress:
        result = simulate(scene, keep_fields=bool(args.vtk or args.render), progress=progress)
    write_outputs(result, vtk_dir=args.vtk, render_path=args.render)
    if MPI.COMM_WORLD.rank == 0:
        result.pop("_solution", None)
        print(json.dumps(result, indent=2) if args.json else summary_table(result))
    return 0


def _run_bench_fsi(args) -> int:
    from cellmap.core.extras import require

    require("solver", "cellmap bench fsi")
    from cellmap.fsi.bench import run_fsi_bench

    dims = [int(d) for d in args.dims]
    if not set(dims) <= {2, 3}:
        raise ValueError(f"--dims must be 2 and/or 3, got {args.dims}")
    for line in run_fsi_bench(args.out, dims=dims, levels_2d=args.levels_2d.split(","),
                              levels_3d=args.levels_3d.split(","), distance_um=args.distance_um,
                              run_mpi=not args.skip_mpi, mesh_samples=args.mesh_samples):
        print(line)
    return 0


def _run_bench_dense(args) -> int:
    from pathlib import Path

    from cellmap.bench.dense import LAYOUTS, run_dense_bench

    unknown = [n for n in args.layouts or () if n not in LAYOUTS]
    if unknown:
        raise ValueError(f"--layouts: unknown layout {unknown[0]!r}; expected some of {', '.join(LAYOUTS)}")
    for line in run_dense_bench(Path(args.results), Path(args.out_dir), simulate=args.simulate, names=args.layouts,
                                say=lambda line: print(line, file=sys.stderr),
                                progress_bar=lambda name: progress_bar(f"bench dense {name}", "run", leave=False)):
        print(line)
    return 0


# ----------------------------------------------------------------------------------------------------
# pipeline: calibrate, analyze, cache
# ----------------------------------------------------------------------------------------------------


def _add_pipeline_commands(sub, bench_sub) -> None:
    """Register the commands that join the three parts (issue 5)."""
    cache = add_command(sub, "cache", "list, show, clear or locate the cache of simulation results",
                        _run_cache)
    cache.add_argument("action", choices=["list", "show", "clear", "path"], help="what to do")
    cache.add_argument("key", nargs="?", help="the entry to show: its key or a unique prefix (6+ hex digits, as "
                       "cache list shows)")
    cache.add_argument("--cache-dir", help="cache folder (default: $CELLMAP_CACHE_DIR or the user cache)")
    cache.add_argument("--json", action="store_true", help="print JSON (list: the full record of every entry)")
    _add_calibrate_command(sub)
    _add_analyze_command(sub)


def _add_flow_arguments(parser) -> None:
    """The load, in one of three ways (default: :data:`cellmap.core.scene.DEFAULT_INFLOW`, 0.2 m/s at 10 µm)."""
    flow = parser.add_mutually_exclusive_group()
    flow.add_argument("--velocity-mean-m-s", type=_positive_float, metavar="V", help="mean inlet velocity (m/s)")
    flow.add_argument("--velocity-at-height-m-s", type=_positive_float, metavar="V",
                      help="inlet velocity at --height-um (m/s; default 0.2 at 10 µm)")
    flow.add_argument("--wall-shear-stress-pa", type=_positive_float, metavar="T",
                      help="wall shear stress of the undisturbed flow (Pa)")
    parser.add_argument("--height-um", type=_positive_float, metavar="H",
                        help="height of --velocity-at-height-m-s (µm; default 10)")


def _inflow_from_args(args):
    """The :class:`cellmap.core.scene.Inflow` of the flow flags of :func:`_add_flow_arguments`."""
    from cellmap.core.scene import inflow_from_arguments

    return inflow_from_arguments(velocity_mean_m_s=args.velocity_mean_m_s,
                                 velocity_at_height_m_s=args.velocity_at_height_m_s,
                                 wall_shear_stress_pa=args.wall_shear_stress_pa, height_um=args.height_um)


def _add_calibrate_command(sub) -> None:
    cal = add_command(sub, "calibrate", "sweep the pair map psi(d, alpha) with the embedded solver (cached, "
                      "resumable)", _run_calibrate)
    cal.add_argument("--dim", type=int, choices=[2, 3], required=True, help="2D x-z section or 3D")
    cal.add_argument("--shape", default="hemisphere",
                     help="sphere, hemisphere, high-ellipsoid or flat-ellipsoid (default hemisphere)")
    cal.add_argument("--young-pa", type=_positive_float, default=10e3, metavar="E",
                     help="Young's modulus of the cells (Pa, default 10000)")
    _add_flow_arguments(cal)
    cal.add_argument("--fidelity", default="auto",
                     help="auto (lowest rung within the tolerance, from measured errors) or FLOW/SOLID/COUPLING")
    cal.add_argument("--mesh", default="default", help="mesh level (coarsest, coarse, default, fine, ...)")
    cal.add_argument("--distances-um", type=_float_list, metavar="D1,D2,...",
                     help="distances to visit (default: from touching + 1 µm outwards until psi reaches 1)")
    cal.add_argument("--angles-deg", type=_float_list, metavar="A1,A2,...",
                     help="fixed map angles in [0, 180] (3D; default: adaptive from 0, 90, 180)")
    cal.add_argument("--tolerance", type=_positive_float, default=0.01,
                     help="allowed psi error (reach of 1, angle refinement, rung choice; default 0.01)")
    cal.add_argument("--workers", type=_positive_int, metavar="N", help="local processes (default: the number of CPUs)")
    cal.add_argument("--scheduler", metavar="ADDRESS", help="Dask distributed scheduler, e.g. tcp://host:8786")
    cal.add_argument("--mpi-processes", type=_positive_int, default=1, metavar="N",
                     help="MPI ranks per point: each point is solved under mpiexec -n N (large 3D cases)")
    cal.add_argument("--cache-dir", help="cache folder (default: $CELLMAP_CACHE_DIR or the user cache)")
    cal.add_argument("-o", "--output", required=True, metavar="MAP.csv",
                     help="pair map (MAP.json and MAP.calibration.json are written beside it)")
    cal.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    cal.add_argument("--json", action="store_true", help="print the summary as JSON")


def _run_calibrate(args) -> int:
    import dataclasses
    import json
    import shlex
    from pathlib import Path

    from cellmap.core.atomicio import check_output_target
    from cellmap.cache import ResultCache
    from cellmap.calibration import CalibrationSpec, calibrate, calibration_output_paths, check_options
    from cellmap.fidelity import choose_rung

    from cellmap.core.extras import require

    require("solver", "cellmap calibrate")
    if args.scheduler:
        require("cluster", "cellmap calibrate --scheduler")
    _check_output_folders(args.output)
    if not str(args.output).lower().endswith(".csv"):
        raise ValueError(f"the pair map is written as MAP.csv, got {Path(args.output).name}")
    for target in calibration_output_paths(args.output):  # all three outputs writable, before any work
        check_output_target(target)
    check_options(dim=args.dim, mesh=args.mesh, fidelity=args.fidelity, tolerance=args.tolerance,
                  distances_um=args.distances_um)
    cache = ResultCache(args.cache_dir)
    inflow = _inflow_from_args(args)
    probe = CalibrationSpec(dim=args.dim, shape=args.shape, young_pa=args.young_pa, inflow=inflow, mesh=args.mesh)
    choice = choose_rung(probe, tolerance=args.tolerance, requested=args.fidelity)
    spec = dataclasses.replace(probe, fidelity=choice["rung"])
    print(f"rung {choice['rung']}: {choice['why']}", file=sys.stderr)
    with progress_bar(f"calibrate {spec.dim}D {spec.shape}", "point", enabled=args.progress) as progress:
        result = calibrate(spec, distances_um=args.distances_um, angles_deg=args.angles_deg,
                           tolerance=args.tolerance, workers=args.workers, scheduler=args.scheduler, cache=cache,
                           progress=progress, log=lambda line: print(line, file=sys.stderr),
                           mpi_processes=args.mpi_processes)
    result.record["rung_choice"] = choice
    command = "cellmap " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:] else None
    written = [str(p) for p in result.save(args.output, command=command)]
    summary = {"written": written, "rung": choice["rung"], "why": choice["why"],
               "computed": result.record["computed"], "from_cache": result.record["from_cache"],
               "duplicated": result.record["duplicated"], "failed_points": result.record["failed_points"],
               "distances_um": result.record["distances_um"], "angles_deg": result.record["angles_deg"],
               "interpolation_error": {k: v for k, v in result.record["interpolation_error"].items()
                                       if k != "alpha_history"},
               "psi_reaches_one": result.record["psi_reaches_one"],
               "wall_time_s": round(result.record["wall_time_s"], 3)}
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{summary['computed']} points computed, {summary['from_cache']} from the cache, "
              f"{summary['wall_time_s']:.1f} s; map {result.pair_map.describe_coverage()}")
        for path in written:
            print(f"wrote {path}")
    return 0


def _add_analyze_command(sub) -> None:
    an = add_command(sub, "analyze", "image -> cells -> psi per cell and effective stress: cells.csv, overlay.png, "
                     "overlay.svg, run.json", _run_analyze)
    an.add_argument("image", metavar="IMAGE", nargs="+",
                    help="TIFF (ImageJ, OME, MetaMorph), PNG or JPEG; several images, folders or quoted globs make a "
                    "batch: one subfolder per image in OUTDIR plus cells.csv (all cells, with image and frame "
                    "columns), summary.csv and batch.json; images already done with the same settings are skipped")
    _add_plane_arguments(an, frame_all=True)
    an.add_argument("--flow-angle-deg", type=float, default=0.0,
                    help="flow direction, counterclockwise from the image's rightward axis (default 0)")
    _add_flow_arguments(an)
    an.add_argument("--shape", default="hemisphere",
                    help="cell shape preset of the pair data, or auto (footprints from the segmented outlines)")
    an.add_argument("--cell-radius-um", type=_positive_float, metavar="R",
                    help="footprint radius of every cell (µm) for the dense-layer check")
    an.add_argument("--young-pa", type=_positive_float, default=10e3, metavar="E", help="Young's modulus (Pa)")
    an.add_argument("--method", choices=["auto", "nuclei", "phase", "phase-classical", "labels", "points"],
                    default="auto", help="segmentation method (phase: the learned phase-contrast model); labels/points "
                    "take the cells of another tool from --import FILE")
    an.add_argument("--import", dest="import_path", metavar="FILE",
                    help="for --method labels: an instance label image (Cellpose, StarDist, Fiji, napari); "
                    "for --method points: a CSV with x_um,y_um or x_px,y_px [,id, radius_um|radius_px]")
    an.add_argument("--model", metavar="MODEL",
                    help="for --method phase or auto: a model made by `cellmap train` (default: the shipped one)")
    an.add_argument("--rule", choices=["critical", "nearest", "product", "density"], default="critical",
                    help="how pairs combine (default critical: the neighbourhood rule over the critical area; "
                    "density: the square-grid model at each cell's local density)")
    an.add_argument("--threshold", type=float, default=0.95, help="psi threshold of the critical area")
    an.add_argument("--measurand", choices=["psi_mis", "psi_sz_ap", "psi_sz_bp", "psi_wall_shear_stress"],
                    default="psi_mis", help="which stress psi is the ratio of, and the effective stress is: "
                    "psi_mis the mean von Mises stress in the cell (default), psi_sz_ap / psi_sz_bp sigma_zz at the "
                    "anterior / posterior contact point, psi_wall_shear_stress the fluid's wall shear stress on "
                    "the cell")
    an.add_argument("--stress-unit", choices=["pa", "dyn_cm2"], default="pa",
                    help="unit of the stress columns (default pa; dyn_cm2: dyn/cm², 10 per Pa)")
    an.add_argument("--no-simulate", action="store_true",
                    help="never run the solver: the nearest calibrated data, with a warning how far off")
    an.add_argument("--pair-map", metavar="MAP.csv", help="a map from `cellmap calibrate` instead of the embedded")
    an.add_argument("--fidelity", default="auto", help="rung for on-demand calibration (default auto)")
    an.add_argument("--mesh", help="mesh level for on-demand calibration (default coarse)")
    an.add_argument("--tolerance", type=_positive_float, default=0.01, help="allowed psi error (default 0.01)")
    an.add_argument("--workers", type=_positive_int, metavar="N",
                    help="local processes: images analysed in parallel in a batch, and points of an on-demand "
                    "calibration")
    an.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar over images")
    an.add_argument("--cache-dir", help="cache folder (default: $CELLMAP_CACHE_DIR or the user cache)")
    an.add_argument("-o", "--output", default="cellmap-out", metavar="OUTDIR",
                    help="output folder (default cellmap-out); replaced as a whole when it holds only cellmap's own "
                    "outputs, refused when it holds anything else")
    an.add_argument("--json", action="store_true", help="print the summary as JSON")


def _run_analyze(args) -> int:
    import json

    from cellmap.batch import is_batch
    from cellmap.pipeline import AnalysisSettings, analyze

    batch = is_batch(args.image, args.frame)
    settings = AnalysisSettings(
        pixel_size_um=args.pixel_size_um, channel=args.channel, z=args.z,
        frame=None if batch else args.frame, method=args.method,
        import_path=args.import_path, model=args.model, flow_angle_deg=args.flow_angle_deg, inflow=_inflow_from_args(args), shape=args.shape,
        cell_radius_um=args.cell_radius_um, young_pa=args.young_pa, rule=args.rule, threshold=args.threshold,
        measurand=args.measurand, stress_unit=args.stress_unit, no_simulate=args.no_simulate, pair_map_path=args.pair_map, tolerance=args.tolerance, fidelity=args.fidelity,
        mesh=args.mesh, cache_dir=args.cache_dir, workers=args.workers)
    if batch:
        return _run_analyze_batch(args, settings)
    summary = analyze(args.image[0], args.output, settings, argv=sys.argv)
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{summary['n_cells']} cells by {summary['method']}; pixel size {summary['pixel_size_um']:g} µm "
              f"({summary['pixel_size_source']}); footprints: {summary['footprint_source']}")
        med = summary["psi_median"]
        stress, unit = summary["effective_stress_median"], summary["stress"]["unit"]
        print(f"psi ({summary['rule']} rule): median {'n/a' if med is None else f'{med:.3f}'}; "
              f"{summary['n_influenced']} influenced, "
              f"{summary['n_isolated']} isolated, {summary['n_without_psi']} without psi, "
              f"{summary['n_uncertain_border']} uncertain at the border")
        print("answered by: " + ", ".join(f"{k} {v}" for k, v in summary["psi_models"].items()))
        print(f"effective {summary['stress']['kind'].replace('_', ' ')} median "
              f"{'n/a' if stress is None else f'{stress:.4g}'} {unit} (isolated cell {summary['isolated_stress']:.4g} "
              f"{unit}); {summary['timings']['total_s']:.2f} s")
        for path in summary["written"]:
            print(f"wrote {path}")
    return 0


def _run_analyze_batch(args, settings) -> int:
    import json

    from cellmap.batch import plan_batch, run_batch

    items = plan_batch(args.image, frame=args.frame)
    summary = run_batch(items, args.output, settings, workers=args.workers or 1, argv=sys.argv,
                        progress=args.progress)
    if args.json:
        print(json.dumps(summary, default=str))
    else:
        print(f"{summary['n_images']} images: {summary['n_done_now']} analysed now, {summary['n_done_before']} "
              f"done before, {summary['n_failed']} failed; {summary['n_cells']} cells; {summary['seconds']:.1f} s")
        for path in summary["written"]:
            print(f"wrote {path}")
    if summary["n_failed"]:
        raise ValueError(f"{summary['n_failed']} of {summary['n_images']} images failed (see summary.csv; "
                         "rerun to retry them, the others are not redone)")
    return 0


def _run_cache(args) -> int:
    import json

    from cellmap.cache import ResultCache

    cache = ResultCache(args.cache_dir)
    if args.action == "path":
        print(cache.root)
    elif args.action == "clear":
        print(f"deleted {cache.clear()} entries from {cache.root}")
        if cache.problems:  # only entries that prove to be cellmap's own are deleted
            print(f"cellmap cache: kept {len(cache.problems)} file(s) that are not intact cellmap entries "
                  f"(first: {cache.problems[0][1]}); remove them yourself if they are yours to remove",
                  file=sys.stderr)
    elif args.action == "show":
        if not args.key:
            raise ValueError("cache show needs a KEY (see `cellmap cache list`)")
        entry = cache.show(cache.resolve_key(args.key))
        print(json.dumps({"key": entry.key, "schema_version": entry.schema_version,
                          "parameters": entry.parameters, "result": entry.result}, indent=1))
    else:
        from cellmap.cache_table import entry_row, format_table

        rows, table = [], []
        for e in cache.entries():
            info = e.path.stat()
            rows.append({"key": e.key, "schema_version": e.schema_version, "parameters": e.parameters,
                         "path": str(e.path), "size_bytes": info.st_size, "mtime_s": info.st_mtime})
            table.append(entry_row(e.key, e.parameters, mtime_s=info.st_mtime, size_bytes=info.st_size))
        for _path, why in cache.problems:  # the others are listed; a bad file is named, not fatal
            print(f"cellmap cache: warning: {why}", file=sys.stderr)
        if args.json:  # the full record of every entry
            print(json.dumps(rows))
        else:
            for line in format_table(table).splitlines():
                print(line)
    return 0


# ----------------------------------------------------------------------------------------------------
# wiring
# ----------------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = CellmapArgumentParser(
        prog="cellmap",
        description="Per-cell hydrodynamic influence factor psi and effective shear stress for adherent "
        "cells in flow chambers.",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks instead of one-line errors")
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=CellmapArgumentParser)
    bench = sub.add_parser("bench", help="speed and accuracy benchmarks that write CSVs and charts")
    bench_sub = bench.add_subparsers(dest="bench", metavar="BENCHMARK", parser_class=CellmapArgumentParser)
    bench.set_defaults(handler=lambda args: bench.print_help() or EXIT_USAGE)
    _add_models_commands(sub, bench_sub)
    _add_image_commands(sub, bench_sub)
    _add_solver_commands(sub, bench_sub)
    _add_pipeline_commands(sub, bench_sub)
    # List the commands in the order a user meets them (argparse keeps registration order otherwise).
    sub._choices_actions.sort(key=lambda a: HELP_ORDER.index(a.dest) if a.dest in HELP_ORDER else len(HELP_ORDER))
    return parser


HELP_ORDER = ["analyze", "segment", "train", "overlay", "psi", "density", "calibrate", "simulate", "validate", "cache",
              "bench"]


def _version() -> str:
    from cellmap import __version__

    return f"cellmap {__version__}"


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    handler: Callable[[argparse.Namespace], int | None] | None = getattr(args, "handler", None)
    if handler is None:
        parser.print_help()
        return EXIT_USAGE
    previous_handlers = _end_cleanly_on_signals()
    try:
        code = int(handler(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, inside the try, not at exit
        return code
    except BrokenPipeError:  # `cellmap cache list | head`: the reader has all it wanted
        return _stdout_closed()
    except KeyboardInterrupt as exc:  # Ctrl-C or SIGTERM: the cleanup above has run (workers ended)
        return _interrupted(isinstance(exc, Terminated) or signal_received() == "SIGTERM")
    except Exception as exc:  # one clear line for every failure, the traceback only on request
        if "mpi4py.MPI" in sys.modules:  # under mpiexec: name the rank, end the others
            from cellmap.fsi.parallel import abort_all_ranks, rank_label, world_size
        else:  # serial: nothing of the (optional) solver package is needed to say what went wrong
            abort_all_ranks, rank_label, world_size = (lambda code: None), (lambda: ""), (lambda: 1)

        if signal_received() and not getattr(args, "debug", False):
            # the interrupt arrived inside a C callback (a PETSc solve turns it into "error code 101")
            return _interrupted(signal_received() == "SIGTERM")
        if getattr(args, "debug", False):
            if world_size() > 1:
                import traceback

                traceback.print_exc()
                abort_all_ranks(EXIT_ERROR)
            raise

        message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        message = _in_flag_terms(message, exc, getattr(args, "command_parser", None))
        print(f"cellmap {args.command}: error: {message}{rank_label()}", file=sys.stderr)
        abort_all_ranks(EXIT_ERROR)  # under mpiexec the other ranks would wait for this one for ever
        return EXIT_ERROR
    finally:
        _restore_signals(previous_handlers)


def _stdout_closed() -> int:
    """The reader of stdout went away: say nothing (as ``cat`` does), exit as if by SIGPIPE (128 + 13)."""
    import os

    try:  # later writes and the flush at exit go nowhere instead of raising again
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass
    return 141


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread like Ctrl-C so that cleanup runs (workers ended, temporaries removed)."""


_SIGNALS_RECEIVED: list[str] = []


def signal_received() -> str | None:
    """``"SIGINT"`` or ``"SIGTERM"`` once this command was interrupted, else None."""
    return _SIGNALS_RECEIVED[-1] if _SIGNALS_RECEIVED else None


#: Seconds after which a signal that arrived inside a finalizer is raised again (see :func:`_on_signal`).
_RETRY_S = 0.05


def _on_signal(signum, frame) -> None:
    """Raise the signal as an exception in the main thread, but never inside a ``__del__``.

    Python ignores (prints and drops) an exception raised in a finalizer: a Ctrl-C that lands while PETSc objects
    are collected would be lost and the command run on. Such a signal is kept and raised again from a short
    timer (SIGALRM) once the finalizer has returned.
    """
    import signal

    name = signal.Signals(signum).name if signum != signal.SIGALRM else _SIGNALS_RECEIVED[-1]
    if signum != signal.SIGALRM:
        _SIGNALS_RECEIVED.append(name)
    if _in_finalizer(frame):
        signal.signal(signal.SIGALRM, _on_signal)
        signal.setitimer(signal.ITIMER_REAL, _RETRY_S)
        return
    raise Terminated() if name == "SIGTERM" else KeyboardInterrupt()


def _in_finalizer(frame) -> bool:
    while frame is not None:
        if frame.f_code.co_name == "__del__":
            return True
        frame = frame.f_back
    return False


def _end_cleanly_on_signals():
    """SIGTERM and SIGINT raise in Python for this command (SIGTERM's default would skip all cleanup), and
    are remembered, so that an interrupt which reaches us wrapped in another error still reads as one."""
    import signal
    import threading

    _SIGNALS_RECEIVED.clear()
    if threading.current_thread() is not threading.main_thread():
        return None
    previous = {}
    for sig in (signal.SIGTERM, signal.SIGINT):
        if signal.getsignal(sig) in (signal.SIG_IGN, None):  # e.g. SIGINT of a background job: keep ignoring
            continue
        previous[sig] = signal.signal(sig, _on_signal)
    return previous


def _restore_signals(previous) -> None:
    import signal

    for sig, handler in (previous or {}).items():
        signal.signal(sig, handler)
    if previous and signal.getsignal(signal.SIGALRM) is _on_signal:  # a retry of a signal kept in a finalizer
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, signal.SIG_DFL)


def _interrupted(terminated: bool) -> int:
    # objects cut off mid-construction by the interrupt (PETSc solvers) complain when collected
    sys.unraisablehook = _quiet_after_interrupt
    print(f"cellmap: {'terminated' if terminated else 'interrupted'}", file=sys.stderr)
    return 143 if terminated else 130


def _quiet_after_interrupt(unraisable) -> None:
    """After an interrupt, drop the complaints of half-built objects' ``__del__``; show anything else."""
    if unraisable.exc_type is AttributeError or "__del__" in str(getattr(unraisable, "err_msg", "") or ""):
        return
    sys.__unraisablehook__(unraisable)


def run() -> None:
    """The ``cellmap`` command: :func:`main`, then leave without tearing the interpreter down.

    The teardown frees every object of numpy, pandas, numba, pyarrow ... one by one: 0.3 s after ``analyze``,
    0.7 s after ``psi`` of a million cells. The operating system takes the memory back at once. Streams are
    flushed and the atexit handlers run as in a normal exit; with other threads still alive, the normal exit
    (which waits for them), and after the solver (MPI is finalized in the interpreter's own teardown).
    """
    code = main()
    if threading.active_count() > 1 or "mpi4py.MPI" in sys.modules:
        sys.exit(code)
    for name in ("SIGINT", "SIGTERM"):  # the command is over, its outputs written: a late signal changes nothing
        signal.signal(getattr(signal, name), signal.SIG_IGN)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe or stream: nothing more can reach it
            pass
    atexit._run_exitfuncs()
    os._exit(code)


if __name__ == "__main__":
    run()
