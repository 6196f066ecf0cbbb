"""Session 9: train one fit of the bench (a fold, or 'all') with the shipped recipe plus named changes, keep it
and score its test images as the bench does (the model's own settings, 4 test-time flips).

    nice -n 19 .venv/bin/python docs/benchmarks/segmentation_session9/trial.py NAME FIT '{"boundary_weight": 10}' ['{"working_pixel_um": 1.0}']

``TRIAL_SEED=N`` sets the training seed (default 0; session 12's second seeds). The second JSON holds training settings (``CNN_TRAIN_DEFAULTS``), the third model settings (``CNN_DEFAULTS``).
Fits and scores go to /tmp/seg9/fits (NAME.onnx, NAME.json, NAME_scores.csv); only usiigaci-train is read.
"""
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from cellmap.bench.segmentation import _scores, learned_fits, load_training_set
from cellmap.segmentation_cnn import CNN_DEFAULTS
from cellmap.segmentation_learned import segment_learned
from cellmap.training_cnn import fit_network, prepare_pair

name, fit = sys.argv[1], sys.argv[2]
train_settings = json.loads(sys.argv[3]) if len(sys.argv) > 3 else {}
settings = {**CNN_DEFAULTS, **(json.loads(sys.argv[4]) if len(sys.argv) > 4 else {})}
items = load_training_set(Path("/work/shared/data"))
train, test = learned_fits(len(items))[fit] if fit != "all" else (list(range(len(items))), [])
pairs = [prepare_pair(items[k]["data"], items[k]["truth"], pixel_size_um=0.87, settings=settings) for k in train]
loads = []


def progress(done, total, msg=""):
    loads.append(os.getloadavg()[0])
    print(f"{time.strftime('%H:%M:%S')} {done}/{total} {msg}", flush=True)


t0, c0 = time.perf_counter(), time.process_time()
model = fit_network(pairs, settings=settings, seed=int(os.environ.get("TRIAL_SEED", "0")), train_settings=train_settings, threads=1, progress=progress)
wall, cpu = time.perf_counter() - t0, time.process_time() - c0
out = Path("/tmp/seg9/fits")
out.mkdir(parents=True, exist_ok=True)
(out / f"{name}.onnx").write_bytes(model.onnx)
meta = {"name": name, "fit": fit, "train_settings": train_settings, "settings": model.settings, "train": train,
        "wall_s": wall, "cpu_s": cpu, "load_median": float(np.median(loads)) if loads else None,
        "metadata": model.metadata}
(out / f"{name}.json").write_text(json.dumps(meta, indent=1, default=str))
print("trained", name, f"wall {wall:.0f} s cpu {cpu:.0f} s", flush=True)
rows = [dict(name=name, fit=fit, image=items[k]["image"],
             **_scores(segment_learned(items[k]["data"], pixel_size_um=0.87, model=model, n_jobs=1), items[k]["truth"]))
        for k in test]
if rows:
    df = pd.DataFrame(rows)
    df.to_csv(out / f"{name}_scores.csv", index=False)
    print(df[["centroid_f1", "ap50", "dsb_mean"]].mean().round(4).to_string())
