"""Session 11 diagnosis: a kept fit at the given inference grids on its test (or training) images only.

    .venv/bin/python docs/benchmarks/segmentation_session11/scale_diag.py FIT_DIR NAME test 1.2,1.0

(made scale_S2400_fold0_test.csv; printed rows: name, grid, image, true median cell µm², F1, AP@0.5, found, true)
"""
import json, sys  # noqa: E401
from pathlib import Path
import numpy as np
from cellmap.bench.segmentation import learned_fits, load_training_set, _scores
from cellmap.segmentation_cnn import CnnModel
from cellmap.segmentation_learned import segment_learned
fit_dir = Path(sys.argv[1]); name = sys.argv[2]; which = sys.argv[3]
meta = json.loads((fit_dir / f"{name}.json").read_text())
items = load_training_set(Path("/work/shared/data"))
train, test = learned_fits(len(items))[meta["fit"]]
idx = test if which == "test" else train
for wp in [float(v) for v in sys.argv[4].split(",")]:
    model = CnnModel(onnx=(fit_dir / f"{name}.onnx").read_bytes(), settings={**meta["settings"], "working_pixel_um": wp})
    for k in idx:
        sc = _scores(segment_learned(items[k]["data"], pixel_size_um=0.87, model=model, n_jobs=1), items[k]["truth"])
        area = np.median(np.bincount(items[k]["truth"].ravel())[1:]) * 0.87**2
        print(name, wp, items[k]["image"], round(float(area)), round(sc["centroid_f1"], 4), round(sc["ap50"], 4), sc["n_pred"], sc["n_true"], flush=True)
