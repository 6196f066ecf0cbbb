"""Where the time of a warm ``cellmap analyze`` goes: each step alone, in order, in one process and one thread.

Imports are timed where they first happen (numpy, pandas and pyarrow, scipy.ndimage and scikit-image for the
segmentation, matplotlib for the overlay); the overlay is built once and written as PNG, SVG and (for
comparison; analyze does not write it) PDF one after the other. ``analyze`` itself runs the matplotlib import
and the SVG in other processes (cellmap.plotting_process, cellmap.pipeline._save_png_and_svg); this script
shows what each step costs, not what overlaps. Writes ``analyze_steps.csv`` (median over ``--repeats`` fresh
processes of wall and CPU seconds per step). Run from the project root:
``.venv/bin/python docs/benchmarks/analyze_steps.py [--image K12_s7.tif] [--repeats 5]``
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
IMAGES = ROOT.parent / "shared" / "data" / "bbbc039" / "images"

CHILD = r'''
import json, sys, time
rows = []
clock = [time.perf_counter(), time.process_time()]
def lap(name):
    wall, cpu = time.perf_counter(), time.process_time()
    rows.append((name, wall - clock[0], cpu - clock[1]))
    clock[:] = [wall, cpu]
import numpy as np; lap("import numpy")
import pandas; lap("import pandas (and pyarrow)")
import cellmap.cli
from cellmap import pipeline as P
from cellmap.imageio import read_image; lap("import cellmap.cli, pipeline, imageio")
import cellmap.cells, cellmap.segmentation, cellmap.measure; lap("import segmentation (scipy.ndimage, scikit-image)")
import cellmap.models.layer; lap("import models (scipy.spatial)")
P._import_plotting(); lap("import matplotlib and warm its fonts")
from pathlib import Path
image_path, out = sys.argv[1], Path(sys.argv[2])
s = P.AnalysisSettings(no_simulate=True)
out = P.check_output_folder(out); P.check_settings_before_work(s); wanted = P.pair_data_request(s)
lap("check settings and output folder")
image = read_image(image_path); lap("read image")
cells = P.find_cells(image, method=s.method, name=Path(image_path).name); lap("segment and measure")
pair_data = P.find_pair_data(wanted, s, say=print); lap("pair data (embedded)")
from cellmap.models import critical_area
feet = P.footprints(cells.table, shape=s.shape, cell_radius_um=None, method=cells.method)
critical = critical_area(pair_data.pair_map, threshold=s.threshold, measurand=s.measurand)
px = image.pixel_size_um; n_rows, n_cols = image.data.shape[:2]
tau = wanted.flow_record()["wall_shear_stress_pa"]
result = P.compute_psi(cells.table[["x_um", "y_um"]].to_numpy(float), feet.radius_um, pair_data,
                       bounds_um=(-px / 2, -px / 2, (n_cols - 0.5) * px, (n_rows - 0.5) * px), flow_angle_deg=0.0,
                       threshold=s.threshold, rule=s.rule, wall_shear_stress_pa=tau, measurand=s.measurand)
lap("footprints, critical area, psi")
table = P.cell_table(image, cells, feet, result, pair_data, critical, s, tau)
summary = P.summarize(image_path, image, cells, table, feet, result, pair_data, s, [])
run = P.run_record(image_path, image, cells, pair_data, wanted, s, summary, sys.argv); lap("table, summary, run record")
from cellmap.measure import write_cells_csv
out.mkdir()
write_cells_csv(table, out / "cells.csv"); lap("write cells.csv")
from cellmap.overlay import plot_overlay, psi_column_label, save_figure
marked = table.assign(crowded_model=table["psi_model"] == "crowded")
fig = plot_overlay(image.data, cells.labels, marked, column="psi", pixel_size_um=px,
                   colorbar_label=psi_column_label("psi", rule=s.rule, measurand=s.measurand),
                   title=f"ψ per cell ({s.rule} rule)", marks=(("crowded_model", "crowded model"),))
lap("overlay: build the figure")
for fmt in ("png", "svg", "pdf"):
    save_figure(fig, out / "overlay.png", formats=(fmt,)); lap(f"overlay: write {fmt.upper()}")
from cellmap.core.jsonable import to_jsonable
(out / "run.json").write_text(json.dumps(to_jsonable(run), indent=1, sort_keys=True)); lap("write run.json")
print(json.dumps(rows))
'''


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--image", default="K12_s7.tif")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from cellmap.core.atomicio import write_text_atomic

    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}  # a user's run has bytecode
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeats + 1):  # the first fills the caches
            out = subprocess.run([sys.executable, "-c", CHILD, str(IMAGES / args.image), f"{tmp}/out{i}"], cwd=ROOT,
                                 env=env, check=True, capture_output=True, text=True).stdout
            if i:
                runs.append(json.loads(out.strip().splitlines()[-1]))
    names = [name for name, _, _ in runs[0]]
    lines = ["step,wall_s,cpu_s"]
    for k, name in enumerate(names):
        wall = statistics.median(r[k][1] for r in runs)
        cpu = statistics.median(r[k][2] for r in runs)
        lines.append(f"{name},{wall:.3f},{cpu:.3f}")
    total_wall = statistics.median(sum(w for _, w, _ in r) for r in runs)
    total_cpu = statistics.median(sum(c for _, _, c in r) for r in runs)
    lines.append(f"total (after interpreter start-up),{total_wall:.3f},{total_cpu:.3f}")
    write_text_atomic(HERE / "analyze_steps.csv", "\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"{args.image}, {args.repeats} runs, 1-min load {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
