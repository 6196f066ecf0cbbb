"""Session 12 (lead): an ensemble of kept networks of one fold (their maps averaged inside every test-time flip),
seeds chosen on the fold's training images as `cellmap train` chooses them, then the fold's test images scored
as the bench does. Only usiigaci-train is read.

    nice -n 19 .venv/bin/python docs/benchmarks/segmentation_session12_lead/ensemble.py /tmp/seg9/fits OUT.csv NAME1,NAME2[,...]
"""
import json
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

import cellmap.segmentation_cnn as cnn
from cellmap.bench.segmentation import _scores, learned_fits, load_training_set
from cellmap.segmentation_cnn import CnnModel
from cellmap.segmentation_learned import segment_learned
from cellmap.training_cnn import prepare_pair, tune_post_processing

fit_dir, out, names = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3].split(",")
metas = [json.loads((fit_dir / f"{n}.json").read_text()) for n in names]
assert len({m["fit"] for m in metas}) == 1, "members of one fit only"
members = [CnnModel(onnx=(fit_dir / f"{n}.onnx").read_bytes(), settings=m["settings"]) for n, m in zip(names, metas)]
single = cnn.run_network


def ensemble_run(model, x):
    # the first two maps (foreground, distance) of every member, averaged
    return np.mean([single(m, x)[:2] for m in members], axis=0)


cnn.run_network = ensemble_run
items = load_training_set(Path("/work/shared/data"))
train, test = learned_fits(len(items))[metas[0]["fit"]]
base = CnnModel(onnx=members[0].onnx, settings={**metas[0]["settings"], "contact_threshold": 0.0})
pairs = [prepare_pair(items[k]["data"], items[k]["truth"], pixel_size_um=0.87, settings=base.settings) for k in train]
t0 = time.perf_counter()
settings, table = tune_post_processing(base, pairs)
print("chosen", {k: settings[k] for k in ("seed_threshold", "min_seed_area_um2", "seed_prominence")},
      f"{time.perf_counter() - t0:.0f} s", flush=True)
model = CnnModel(onnx=members[0].onnx, settings=settings)
rows = [dict(name="+".join(names), fit=metas[0]["fit"], image=items[k]["image"],
             truth_median_cell_um2=round(float(np.median(np.bincount(items[k]["truth"].ravel())[1:][np.bincount(items[k]["truth"].ravel())[1:] > 0])) * 0.87 ** 2),
             **_scores(segment_learned(items[k]["data"], pixel_size_um=0.87, model=model, n_jobs=1), items[k]["truth"]))
        for k in test]
df = pd.DataFrame(rows)
df.to_csv(out, index=False)
small = df.truth_median_cell_um2 < 1600  # the small-cell fields (session 11)
print("all", df[["centroid_f1", "ap50"]].mean().round(3).tolist(), "small", df[small][["centroid_f1", "ap50"]].mean().round(3).tolist(),
      "large", df[~small][["centroid_f1", "ap50"]].mean().round(3).tolist())
