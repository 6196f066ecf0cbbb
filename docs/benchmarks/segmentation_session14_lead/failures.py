"""Session 14 (lead): the error classes of session 11's failures.py (ok / merged / split / missed / false_pos ...)
per test image, for flow fits and for the shipped recipe's kept fold-0 fit (session 9's S1200.onnx, seed 0).

    .venv/bin/python docs/benchmarks/segmentation_session14_lead/failures.py /tmp/flow14 F1200_fold0_seed0 F1200_fold0_seed1 > failures_fold0.csv
"""
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
source = (HERE.parent / "segmentation_session11" / "failures.py").read_text()
exec(source[:source.index("fit_dir = Path")])   # classify() of session 11, unchanged
from flows import segment_flows  # noqa: E402

from cellmap.bench.segmentation import learned_fits, load_training_set  # noqa: E402
from cellmap.metrics import evaluate  # noqa: E402
from cellmap.segmentation_cnn import CnnModel  # noqa: E402
from cellmap.segmentation_learned import segment_learned  # noqa: E402

cv2.setNumThreads(1)
fit_dir = Path(sys.argv[1])
items = load_training_set(Path("/work/shared/data"))
runs = []
shipped = json.loads((HERE.parent / "segmentation_session9/fits/S1200.json").read_text())
ship_model = CnnModel(onnx=(HERE.parent / "segmentation_session9/fits/S1200.onnx").read_bytes(), settings=shipped["settings"])
runs.append(("shipped S1200 seed 0", "fold0", lambda image: segment_learned(image, pixel_size_um=0.87, model=ship_model, n_jobs=1)))
for name in sys.argv[2:]:
    meta = json.loads((fit_dir / f"{name}.json").read_text())
    net = cv2.dnn.readNetFromONNX(str(fit_dir / f"{name}.onnx"))
    runs.append((name, meta["fit"], lambda image, net=net, s=meta["settings"]: segment_flows(image, pixel_size_um=0.87, net=net, settings=s)))
rows = []
for name, fit, run in runs:
    for k in learned_fits(len(items))[fit][1]:
        pred, truth = run(items[k]["data"]), items[k]["truth"]
        area_um2 = np.median(np.bincount(truth.ravel())[1:]) * 0.87 ** 2
        rows.append(dict(name=name, image=items[k]["image"], median_cell_um2=round(float(area_um2)),
                         centroid_f1=round(evaluate(pred, truth)["centroid_f1"], 4), **classify(pred, truth)))
df = pd.DataFrame(rows).fillna(0)
cols = ["name", "image", "median_cell_um2", "centroid_f1", "n_true", "n_pred", "ok", "shape", "merged",
        "merged_partly", "split", "missed", "other", "false_pos"]
df[[c for c in cols if c in df]].to_csv(sys.stdout, index=False)
