"""Shared parts of the reproduction scripts (examples/repro_*.py, issue 15): arguments, figure style, outputs.

Every script writes ``<stem>.csv`` and a figure as ``<stem>.png`` (300 dpi) and ``<stem>.pdf`` into its
output folder (default ``examples/output``), each written atomically. ``--quick`` runs at reduced resolution
(coarser mesh, fewer points) for the slow tests; the figure says which resolution it used.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Sequence

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "output"
FIGURE_DPI = 300


def parse_args(description: str, argv: Sequence[str] | None = None, *, replot: bool = False,
               check_3d: bool = False, only_3d: bool = False) -> argparse.Namespace:
    """``--quick`` and ``--out DIR``: the arguments every reproduction script takes (and the options asked for)."""
    parser = argparse.ArgumentParser(description=description)
    three_d = parser.add_mutually_exclusive_group()
    if check_3d:
        three_d.add_argument("--check-3d", action="store_true", help="add the 3D coarse checks (slow, up to ~7.5 GB)")
    if only_3d:
        three_d.add_argument("--only-3d", action="store_true",
                             help="only the 3D coarse checks, into their own CSV (slow, up to ~7.5 GB)")
    if replot:
        parser.add_argument("--replot", action="store_true",
                            help="redraw the figure from the CSV already in --out (no solving)")
    parser.add_argument("--quick", action="store_true",
                        help="reduced resolution (coarser mesh, fewer points): for the slow tests")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})")
    args = parser.parse_args(argv)
    if not args.out.is_dir():
        args.out.mkdir(parents=True, exist_ok=True)
    return args


def figure_style() -> None:
    """Matplotlib settings for print: Agg backend, serif-free sans text at 8-9 pt, thin lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"font.size": 9, "axes.labelsize": 9, "axes.titlesize": 9, "legend.fontsize": 7.5,
                         "xtick.labelsize": 8, "ytick.labelsize": 8, "lines.linewidth": 1.3,
                         "lines.markersize": 4, "axes.grid": True, "grid.alpha": 0.3, "figure.dpi": 100,
                         "savefig.bbox": "tight", "pdf.fonttype": 42})


def save_figure(fig, out_dir: Path, stem: str) -> list[Path]:
    """Write ``fig`` as ``stem.png`` (300 dpi) and ``stem.pdf`` atomically; close it; return the paths."""
    import matplotlib.pyplot as plt

    from cellmap.core.atomicio import atomic_path

    paths = []
    for ext in ("png", "pdf"):
        path = out_dir / f"{stem}.{ext}"
        with atomic_path(path, suffix=f".{ext}") as tmp:
            fig.savefig(tmp, dpi=FIGURE_DPI, format=ext)
        paths.append(path)
    plt.close(fig)
    return paths


def save_rows(rows: Sequence[dict[str, Any]], out_dir: Path, stem: str) -> Path:
    """Write ``rows`` as ``stem.csv`` atomically (columns of the first row) and return the path."""
    from cellmap.core.atomicio import write_rows_csv_atomic

    path = out_dir / f"{stem}.csv"
    write_rows_csv_atomic(path, rows)
    return path


def save_record(record: dict[str, Any], out_dir: Path, stem: str) -> Path:
    """Write the run's parameters and summary numbers as ``stem.json`` (what reproduces the run)."""
    from cellmap.core.atomicio import write_text_atomic

    path = out_dir / f"{stem}.json"
    write_text_atomic(path, json.dumps(record, indent=2, sort_keys=True, default=float) + "\n")
    return path


def resolution_label(quick: bool, detail: str) -> str:
    """The note a figure carries about its resolution."""
    return f"{'quick (reduced)' if quick else 'full'} resolution: {detail}"


def say(message: str) -> None:
    """Progress line on stderr (the scripts' outputs are files)."""
    print(message, file=sys.stderr, flush=True)
