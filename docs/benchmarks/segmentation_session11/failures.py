"""Session 11: what the errors of a kept fold fit are, per test image (usiigaci-train only).

    .venv/bin/python docs/benchmarks/segmentation_session11/failures.py FIT_DIR NAME [NAME ...] > OUT.csv

Each true cell is put in one class by the predicted objects that overlap it (pixels of the full-size image):
``ok`` (centroid-matched, the metric's TP), ``shape`` (one predicted object holds at least half of it and it
holds at least half of that object, but its centroid lies beyond the metric's radius), ``merged`` (the
object holding most of it also holds at least half of another true cell), ``split`` (no object holds half of
it, two or more hold a quarter each), ``missed`` (under half of it is in predicted foreground) and ``other``.
Predicted objects with under a quarter of their pixels in any true cell count as ``false_pos``.
"""
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from cellmap.bench.segmentation import learned_fits, load_training_set
from cellmap.metrics import _max_matching, evaluate
from cellmap.segmentation_cnn import CnnModel
from cellmap.segmentation_learned import segment_learned
from scipy.spatial import cKDTree
from scipy import ndimage as ndi


def classify(pred, true):
    n_pred, n_true = int(pred.max()), int(true.max())
    key = pred.astype(np.int64) * (n_true + 1) + true
    keys, counts = np.unique(key, return_counts=True)
    p, t = np.divmod(keys, n_true + 1)
    inter = np.zeros((n_pred + 1, n_true + 1))
    inter[p, t] = counts
    area_t = inter.sum(0)
    area_p = inter.sum(1)
    idx_t, idx_p = np.arange(1, n_true + 1), np.arange(1, n_pred + 1)
    ct = np.array(ndi.center_of_mass(np.ones_like(true), true, idx_t)) if n_true else np.zeros((0, 2))
    cp = np.array(ndi.center_of_mass(np.ones_like(pred), pred, idx_p)) if n_pred else np.zeros((0, 2))
    radius = 0.5 * float(np.median(np.sqrt(area_t[1:] / np.pi)))
    d = cKDTree(cp).sparse_distance_matrix(cKDTree(ct), radius, output_type="ndarray")
    close = d["v"] <= radius
    matched = _max_matching(d["i"][close], d["j"][close], 1 - d["v"][close] / radius, n_pred, n_true)
    ok_true = {int(j) + 1 for j in d["j"][close][matched]}
    frac_of_true = inter / np.maximum(area_t, 1)[None]     # share of true cell t in pred p
    frac_of_pred = inter / np.maximum(area_p, 1)[:, None]
    classes = {}
    for j in idx_t:
        col = frac_of_true[1:, j]
        best = int(np.argmax(col)) + 1 if n_pred else 0
        if j in ok_true:
            classes[j] = "ok"
        elif frac_of_true[0, j] > 0.5:
            classes[j] = "missed"
        elif best and col[best - 1] >= 0.5 and (frac_of_true[best, 1:] >= 0.5).sum() >= 2:
            classes[j] = "merged"
        elif best and col[best - 1] >= 0.5 and frac_of_pred[best, j] >= 0.5:
            classes[j] = "shape"
        elif (col >= 0.25).sum() >= 2:
            classes[j] = "split"
        elif best and col[best - 1] >= 0.5:
            classes[j] = "merged_partly"
        else:
            classes[j] = "other"
    fp = int(sum(frac_of_pred[k, 1:].max(initial=0) < 0.25 for k in idx_p))
    out = pd.Series(classes).value_counts().to_dict()
    out["false_pos"] = fp
    out["n_pred"], out["n_true"] = n_pred, n_true
    return out


fit_dir = Path(sys.argv[1])
items = load_training_set(Path("/work/shared/data"))
rows = []
for name in sys.argv[2:]:
    meta = json.loads((fit_dir / f"{name}.json").read_text())
    model = CnnModel(onnx=(fit_dir / f"{name}.onnx").read_bytes(), settings=meta["settings"])
    _, test = learned_fits(len(items))[meta["fit"]]
    for k in test:
        pred = segment_learned(items[k]["data"], pixel_size_um=0.87, model=model, n_jobs=1)
        truth = items[k]["truth"]
        area_um2 = np.median(np.bincount(truth.ravel())[1:]) * 0.87 ** 2
        rows.append(dict(name=name, image=items[k]["image"], median_cell_um2=round(float(area_um2)),
                         centroid_f1=round(evaluate(pred, truth)["centroid_f1"], 4), **classify(pred, truth)))
df = pd.DataFrame(rows).fillna(0)
cols = ["name", "image", "median_cell_um2", "centroid_f1", "n_true", "n_pred", "ok", "shape", "merged",
        "merged_partly", "split", "missed", "other", "false_pos"]
df = df[[c for c in cols if c in df]]
df.to_csv(sys.stdout, index=False)
