"""Session 11: a kept fold fit run at several inference grids on every usiigaci-train image, with each image's
cell size as estimated by a quick first pass of the same network (1.5 µm, no flips: median object area).

    nice -n 19 .venv/bin/python docs/benchmarks/segmentation_session11/scale_table.py FIT_DIR NAME OUT.csv [GRIDS]

GRIDS: comma-separated working pixel sizes in µm (default 1.5,1.2). Rows are marked ``train`` or ``test``
for the fit, so that a rule can be chosen on the training rows and scored on the test rows
(``scale_rules.py``); the training rows are the 16 evenly spread training images that ``cellmap train``
chooses its seeds on (``TUNING_IMAGES``). Only usiigaci-train is read.
"""
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from cellmap.bench.segmentation import _scores, learned_fits, load_training_set
from cellmap.segmentation_cnn import CnnModel
from cellmap.segmentation_learned import segment_learned
from cellmap.training_cnn import TUNING_IMAGES

fit_dir, name, out = Path(sys.argv[1]), sys.argv[2], Path(sys.argv[3])
grids = [float(v) for v in (sys.argv[4] if len(sys.argv) > 4 else "1.5,1.2").split(",")]
meta = json.loads((fit_dir / f"{name}.json").read_text())
onnx = (fit_dir / f"{name}.onnx").read_bytes()
items = load_training_set(Path("/work/shared/data"))
train, test = learned_fits(len(items))[meta["fit"]] if meta["fit"] != "all" else (list(range(len(items))), [])
spread = np.unique(np.linspace(0, len(train) - 1, min(TUNING_IMAGES, len(train))).round().astype(int))
rows = []
for k in sorted([train[j] for j in spread] + test):
    item = items[k]
    quick = segment_learned(item["data"], pixel_size_um=0.87, n_jobs=1,
                            model=CnnModel(onnx=onnx, settings={**meta["settings"], "test_time_flips": 0}))
    areas = np.bincount(quick.ravel())[1:]
    estimate = float(np.median(areas[areas > 0])) * 0.87 ** 2 if (areas > 0).any() else 0.0
    truth_um2 = float(np.median(np.bincount(item["truth"].ravel())[1:])) * 0.87 ** 2
    for grid in grids:
        model = CnnModel(onnx=onnx, settings={**meta["settings"], "working_pixel_um": grid})
        sc = _scores(segment_learned(item["data"], pixel_size_um=0.87, model=model, n_jobs=1), item["truth"])
        rows.append(dict(name=name, fit=meta["fit"], role="test" if k in test else "train", image=item["image"],
                         truth_median_cell_um2=round(truth_um2), estimated_median_cell_um2=round(estimate),
                         grid_um=grid, **sc))
        print(rows[-1], flush=True)
pd.DataFrame(rows).to_csv(out, index=False)
