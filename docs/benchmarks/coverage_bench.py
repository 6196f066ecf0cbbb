"""How many cells get a ψ (issue 12's coverage goals): `cellmap analyze` on the shared images, as users run it.

Configurations: the defaults, ``--cell-radius-um 25`` (a spread footprint), ``--wall-shear-stress-pa 1`` (a
physiological flow) on the BBBC039 nuclei images, and ``--shape auto`` (each cell's own footprint) on the
Usiigaci phase-contrast sets, and ``--shape auto`` on the 43 other Usiigaci fields of ``usiigaci-train`` (images
the coverage rules were never looked at on: no calibration tag, so ``--pixel-size-um 0.87`` as their README says;
``--only NAME`` runs one configuration and adds its rows to the CSV); all with ``--no-simulate`` (embedded pair data only: a cell the embedded data cannot
answer counts as unanswered). Each run is ``cellmap.pipeline.analyze`` writing a real output folder. Writes
``coverage_bench.csv`` (one row per image and configuration: cells, cells with ψ, the models that answered, the
cells read at another Re than their own) here and prints the totals.

Run from the project root: ``.venv/bin/python docs/benchmarks/coverage_bench.py``
"""

from __future__ import annotations

import csv
import json
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT))
DATA = ROOT.parent / "shared" / "data"

CONFIGS = {
    "defaults": ("bbbc039", {}),
    "cell-radius-um 25": ("bbbc039", {"cell_radius_um": 25.0}),
    "wall-shear-stress-pa 1": ("bbbc039", {"inflow": ("wall-shear-stress", 1.0, None)}),
    "usiigaci shape auto": ("usiigaci", {"shape": "auto"}),
    "usiigaci-train shape auto": ("usiigaci-train", {"shape": "auto", "pixel_size_um": 0.87}),
}


def images(kind: str) -> list[Path]:
    if kind == "bbbc039":
        return sorted((DATA / "bbbc039" / "images").glob("*.tif"))
    return sorted(p for p in (DATA / kind).glob("*/raw.tif"))


def main() -> None:
    import argparse

    import numpy as np
    import pandas as pd

    from cellmap.pipeline import AnalysisSettings, analyze
    from cellmap.core.scene import Inflow

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=list(CONFIGS), help="run this configuration alone; the CSV keeps the "
                        "other configurations' rows")
    args = parser.parse_args()
    if not DATA.exists():
        raise SystemExit(f"the shared images are not at {DATA}")
    configs = {args.only: CONFIGS[args.only]} if args.only else CONFIGS
    rows = []
    if args.only and (HERE / "coverage_bench.csv").exists():
        with open(HERE / "coverage_bench.csv", newline="", encoding="utf-8") as fh:
            rows = [{k: (int(v) if k.startswith("n_") else v) for k, v in r.items()} for r in csv.DictReader(fh)
                    if r["config"] != args.only]
    with tempfile.TemporaryDirectory() as tmp:
        for name, (kind, over) in configs.items():
            over = dict(over)
            if "inflow" in over:
                over["inflow"] = Inflow(*over["inflow"])
            for k, image in enumerate(images(kind)):
                out = Path(tmp) / f"{name.replace(' ', '_')}_{k}"
                summary = analyze(image, out, AnalysisSettings(no_simulate=True, **over), say=lambda line: None)
                cells = pd.read_csv(out / "cells.csv")
                ratio = cells["reynolds_cell"] / cells["reynolds_pair_data"]
                rows.append({"config": name, "image": f"{image.parent.name}/{image.name}", "n_cells": len(cells),
                             "n_with_psi": int(cells["psi"].notna().sum()),
                             "psi_models": json.dumps(summary["psi_models"], sort_keys=True),
                             "n_read_at_other_re": int((np.abs(ratio - 1) > 1e-6).sum()),
                             "reynolds_cell_max": float(cells["reynolds_cell"].max()),
                             "family": (json.loads((out / "run.json").read_text())["pair_data"].get("family") or {})
                             .get("index")})
                print(rows[-1], file=sys.stderr)
    from cellmap.core.atomicio import write_rows_csv_atomic

    write_rows_csv_atomic(HERE / "coverage_bench.csv", rows)
    for name in CONFIGS:
        sel = [r for r in rows if r["config"] == name]
        if not sel:
            continue
        n, ok = sum(r["n_cells"] for r in sel), sum(r["n_with_psi"] for r in sel)
        other = sum(r["n_read_at_other_re"] for r in sel)
        print(f"{name}: {ok} of {n} cells with ψ ({100 * ok / n:.1f} %) on {len(sel)} images; "
              f"{other} read at another Re than their own")


if __name__ == "__main__":
    main()
