"""Session 14 (lead): the same object filter (smallest area 100/200/300 µm², smallest mean foreground probability
0/0.7/0.8) on the shipped recipe's kept fold-0 fit (session 9's S1200.onnx, seed 0; its seed settings kept),
chosen on the same 16 training images the fit chose its seeds on, then scored on fold 0's test images: is the
flows' gain the filter's?

    nice -n 19 .venv/bin/python docs/benchmarks/segmentation_session14_lead/shipped_filter.py
"""
import itertools
import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from cellmap.bench.segmentation import _scores, learned_fits, load_training_set
from cellmap.metrics import evaluate
from cellmap.segmentation_cnn import CNN_DEFAULTS, CnnModel, flipped_maps, labels_from_maps, network_input
from cellmap.segmentation_learned import resample_labels

cv2.setNumThreads(1)
HERE = Path(__file__).resolve().parent
meta = json.loads((HERE.parent / "segmentation_session9/fits/S1200.json").read_text())
model = CnnModel(onnx=(HERE.parent / "segmentation_session9/fits/S1200.onnx").read_bytes(), settings=meta["settings"])
items = load_training_set(Path("/work/shared/data"))
train, test = learned_fits(len(items))["fold0"]
chosen = np.unique(np.linspace(0, len(train) - 1, 16).round().astype(int))


def filtered(maps, area_um2, mean_p):
    labels = labels_from_maps(maps, settings={**model.settings, "min_area_um2": area_um2})
    if mean_p > 0:
        area = np.bincount(labels.ravel())
        p = np.bincount(labels.ravel(), weights=maps[0].ravel(), minlength=len(area)) / np.maximum(area, 1)
        keep = p >= mean_p
        keep[0] = False
        new = np.zeros(len(area), np.int32)
        new[keep] = np.arange(1, int(keep.sum()) + 1)
        labels = new[labels]
    return labels


def maps_of(k):
    x = network_input(items[k]["data"], pixel_size_um=0.87, settings=model.settings)
    return flipped_maps(model, x, 4)


tune = []
for j in chosen:
    k = train[j]
    small = resample_labels(np.asarray(items[k]["truth"]), network_input(items[k]["data"], pixel_size_um=0.87, settings=CNN_DEFAULTS).shape)
    tune.append((maps_of(k), small))
table = []
for area_um2, mean_p in itertools.product((100.0, 200.0, 300.0), (0.0, 0.7, 0.8)):
    s = [evaluate(filtered(m, area_um2, mean_p), t) for m, t in tune]
    table.append({"min_area_um2": area_um2, "min_mean_foreground": mean_p,
                  "train_f1": round(float(np.mean([x["centroid_f1"] for x in s])), 4),
                  "train_ap50": round(float(np.mean([x["ap50"] for x in s])), 4)})
best = max(table, key=lambda r: r["train_f1"] + r["train_ap50"])
test_maps = [(k, maps_of(k)) for k in test]
rows = []
for r in table:
    sc = [_scores(resample_labels(filtered(m, r["min_area_um2"], r["min_mean_foreground"]), items[k]["truth"].shape), items[k]["truth"]) for k, m in test_maps]
    rows.append({**r, "test_f1": round(float(np.mean([x["centroid_f1"] for x in sc])), 4),
                 "test_ap50": round(float(np.mean([x["ap50"] for x in sc])), 4), "chosen": r is best})
out = pd.DataFrame(rows)
out.to_csv(HERE / "shipped_filter_fold0.csv", index=False)
print(out.to_string(index=False))
