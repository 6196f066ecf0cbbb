"""Item 9 of issue 15: per-cell ψ overlays of two real images, and ψ against nearest-neighbour distance.

Runs ``cellmap analyze --no-simulate`` (the embedded 3D hemisphere map, E = 10 kPa, 0.2 m/s at 10 µm,
flow along the image's rightward axis, critical rule) on

* a BBBC039 image of Hoechst-stained U2OS nuclei (``--method nuclei``; 0.645 µm/px from its MetaMorph tag),
* a Usiigaci phase-contrast field of sub-confluent migrating cells (``--method phase``, the shipped learned
  model; 0.87 µm/px; ``--shape auto``: footprints from the segmented outlines, since these cells are far
  larger than the 10 µm hemisphere of the map),

from ``../shared/data`` (beside the project). It keeps each overlay as
``repro_09_<image>_overlay.png`` (analyze's own figure: 300 dpi, colour bar, scale bar, flow arrow) with
``repro_09_<image>_cells.csv``, and draws ``repro_09_overlays.png/.pdf``: ψ of every cell against the distance to
its nearest neighbour for both images, with ``repro_09_overlays.csv`` the per-image summary.

``--quick`` runs the nuclei image only. The script exits with a clear message when the data are absent.

Run: ``python examples/repro_09_overlays.py [--quick] [--out DIR]``
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from repro_common import figure_style, parse_args, resolution_label, save_figure, save_record, save_rows, say  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
STEM = "repro_09_overlays"
#: name -> (image path below DATA, extra analyze flags)
IMAGES = {
    "bbbc039_A02_s1": ("bbbc039/images/A02_s1.tif", ["--method", "nuclei"]),
    "usiigaci_set1": ("usiigaci/set1/raw.tif", ["--method", "phase", "--pixel-size-um", "0.87", "--shape", "auto"]),
}
COMMON_FLAGS = ["--no-simulate", "--flow-angle-deg", "0", "--velocity-at-height-m-s", "0.2", "--height-um", "10",
                "--young-pa", "10000", "--rule", "critical", "--no-progress"]


def data_dir() -> Path:
    """The shared data folder (``CELLMAP_SHARED_DATA`` overrides ``../shared/data``)."""
    import os

    return Path(os.environ.get("CELLMAP_SHARED_DATA", DATA))


def analyze_image(image: Path, flags: list[str], out_dir: Path) -> Path:
    """``cellmap analyze`` of one image into ``out_dir``; the analysis folder."""
    command = [sys.executable, "-m", "cellmap.cli", "analyze", str(image), *flags, *COMMON_FLAGS, "-o", str(out_dir)]
    say("$ cellmap " + " ".join(command[3:]))
    subprocess.run(command, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    return out_dir


def read_cells(path: Path):
    import pandas as pd

    return pd.read_csv(path)


def summary_row(name: str, cells) -> dict:
    psi = cells["psi"].to_numpy(dtype=float)
    inner = ~cells["uncertain"].astype(bool).to_numpy()
    return {"image": name, "n_cells": len(cells), "n_influenced": int((cells["state"] == "influenced").sum()),
            "n_isolated": int((cells["state"] == "isolated").sum()), "n_uncertain_border": int((~inner).sum()),
            "psi_median": float(np.nanmedian(psi)), "psi_min": float(np.nanmin(psi)),
            "psi_median_away_from_border": float(np.nanmedian(psi[inner])) if inner.any() else float("nan"),
            "nearest_neighbour_um_median": float(np.nanmedian(cells["nearest_neighbour_um"])),
            "footprint_radius_um_median": float(np.nanmedian(cells["footprint_radius_um"])),
            "effective_mises_stress_pa_median": float(np.nanmedian(cells["effective_mises_stress_pa"]))}


def psi_distance_figure(tables: dict, note: str):
    """ψ of each cell against its nearest-neighbour distance (in footprint radii), one colour per image."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.6, 3.2))
    colours = ["tab:blue", "tab:orange"]
    for (name, cells), colour in zip(tables.items(), colours):
        gap = cells["nearest_neighbour_um"] / cells["footprint_radius_um"]
        inner = ~cells["uncertain"].astype(bool)
        ax.scatter(gap[inner], cells["psi"][inner], s=9, color=colour, label=f"{name} (away from border)")
        ax.scatter(gap[~inner], cells["psi"][~inner], s=9, facecolors="none", edgecolors=colour, linewidths=0.7,
                   label=f"{name} (critical area past border)")
    ax.set_xlabel("nearest-neighbour distance / footprint radius (1)")
    ax.set_ylabel("ψ_Mis, critical rule (1)")
    ax.set_title("per-cell influence factor in real images")
    ax.legend(loc="lower right")
    fig.text(0.01, -0.04, note, fontsize=6.5, color="0.3")
    fig.tight_layout()
    return fig


def main(argv=None) -> int:
    args = parse_args(__doc__.splitlines()[0], argv)
    figure_style()
    data = data_dir()
    names = list(IMAGES)[:1] if args.quick else list(IMAGES)
    missing = [IMAGES[n][0] for n in names if not (data / IMAGES[n][0]).is_file()]
    if missing:
        print(f"repro_09_overlays: the shared images are missing under {data}: {', '.join(missing)}", file=sys.stderr)
        return 2
    tables, rows = {}, []
    with tempfile.TemporaryDirectory(prefix="repro09-") as tmp:
        for name in names:
            relative, flags = IMAGES[name]
            analysis = analyze_image(data / relative, flags, Path(tmp) / name)
            shutil.copyfile(analysis / "overlay.png", args.out / f"repro_09_{name}_overlay.png")
            shutil.copyfile(analysis / "cells.csv", args.out / f"repro_09_{name}_cells.csv")
            tables[name] = read_cells(analysis / "cells.csv")
            rows.append(summary_row(name, tables[name]))
    note = resolution_label(args.quick, f"{len(names)} image(s); embedded 3D map, --no-simulate")
    save_rows(rows, args.out, STEM)
    save_figure(psi_distance_figure(tables, note), args.out, STEM)
    save_record({"item": 9, "images": {n: IMAGES[n][0] for n in names}, "flags": COMMON_FLAGS,
                 "per_image_flags": {n: IMAGES[n][1] for n in names}, "quick": args.quick}, args.out, STEM)
    for row in rows:
        say(f"{row['image']}: {row['n_cells']} cells, median psi {row['psi_median']:.3f}, "
            f"{row['n_influenced']} influenced")
    return 0


if __name__ == "__main__":
    sys.exit(main())
