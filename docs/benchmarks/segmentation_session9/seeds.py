"""Session 9, trial (2): post-processing (seed) choices that do not favour the large-cell fields, on a kept
fold-0 network without retraining. Every seed setting of ``tune_post_processing``'s grid is scored on each of
the network's own 34 training images (flipped maps, working grid) and on the fold's 9 test images (as the
bench scores them); the choice rules below pick a setting from the training rows only, and the test rows
say what that choice gives.

    nice -n 19 .venv/bin/python docs/benchmarks/segmentation_session9/seeds.py FIT.onnx FIT.json OUT.csv
"""
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from cellmap.bench.segmentation import _scores, learned_fits, load_training_set
from cellmap.metrics import evaluate
from cellmap.segmentation_cnn import CnnModel, flipped_maps, labels_from_maps, predict_maps, resolve_cnn_settings
from cellmap.segmentation_learned import resample_labels
from cellmap.training_cnn import (PROMINENCE_THRESHOLDS, SEED_AREAS_UM2, SEED_PROMINENCES, SEED_THRESHOLDS,
                                  prepare_pair)

onnx, meta, out = Path(sys.argv[1]), json.loads(Path(sys.argv[2]).read_text()), Path(sys.argv[3])
# flips as the shipped recipe infers (session 2 kept its fits with the flips off in their settings)
model = CnnModel(onnx=onnx.read_bytes(), settings=resolve_cnn_settings({**meta["settings"], "test_time_flips": 4}))
items = load_training_set(Path("/work/shared/data"))
train, test = learned_fits(len(items))["fold0"]
trials = ([(t, a, 0.0) for t in SEED_THRESHOLDS for a in SEED_AREAS_UM2]
          + [(t, a, p) for p in SEED_PROMINENCES for t in PROMINENCE_THRESHOLDS for a in SEED_AREAS_UM2])
rows = []
for k in train:
    x, _, truth = prepare_pair(items[k]["data"], items[k]["truth"], pixel_size_um=0.87, settings=model.settings)
    maps = flipped_maps(model, x, int(model.settings["test_time_flips"]))
    area_um2 = np.bincount(truth.ravel())[1:] * model.settings["working_pixel_um"] ** 2
    for t, a, p in trials:
        trial = {**model.settings, "seed_threshold": t, "min_seed_area_um2": a, "seed_prominence": p}
        sc = evaluate(labels_from_maps(maps, settings=trial), truth)
        rows.append(dict(role="train", image=items[k]["image"], n_cells=len(area_um2),
                         median_area_um2=float(np.median(area_um2[area_um2 > 0])), seed_threshold=t,
                         min_seed_area_um2=a, seed_prominence=p, centroid_f1=sc["centroid_f1"], ap50=sc["ap50"]))
    print("train", items[k]["image"], flush=True)
for k in test:   # as segment_learned scores them (images < one tile), the maps computed once
    truth_area = np.bincount(items[k]["truth"].ravel())[1:] * 0.87 ** 2
    maps = predict_maps(items[k]["data"], pixel_size_um=0.87, model=model)
    for t, a, p in trials:
        trial = {**model.settings, "seed_threshold": t, "min_seed_area_um2": a, "seed_prominence": p}
        labels = resample_labels(labels_from_maps(maps, settings=trial), items[k]["data"].shape)
        rows.append(dict(role="test", image=items[k]["image"], n_cells=int((truth_area > 0).sum()),
                         median_area_um2=float(np.median(truth_area[truth_area > 0])), seed_threshold=t,
                         min_seed_area_um2=a, seed_prominence=p, **_scores(labels, items[k]["truth"])))
    print("test", items[k]["image"], flush=True)
pd.DataFrame(rows).to_csv(out, index=False)
