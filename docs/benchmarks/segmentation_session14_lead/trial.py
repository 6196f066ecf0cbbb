"""Session 14 (lead): one fit of a CV fold with the flow representation (flows.py), its post-processing chosen on
its own training images, scored on the fold's test images as the bench scores (full-size labels, ``_scores``).

    TRIAL_SEED=0 nice -n 19 .venv/bin/python docs/benchmarks/segmentation_session14_lead/trial.py NAME fold0 [STEPS]

Only /work/shared/data/usiigaci-train is read (the bench's folds: ``learned_fits``, as session 9's trial.py).
Writes /tmp/flow14/NAME.onnx, NAME.json (times, loss, the tuning table, the chosen settings), NAME_scores.csv.
"""
import itertools
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parent))
from flows import FLOW_DEFAULTS, flow_maps, follow_flows, labels_from_flows, prepare_flow_pair  # noqa: E402

from cellmap.bench.segmentation import _scores, learned_fits, load_training_set  # noqa: E402
from cellmap.metrics import evaluate  # noqa: E402
from cellmap.segmentation_cnn import CNN_DEFAULTS  # noqa: E402
from cellmap.segmentation_learned import resample_labels  # noqa: E402

cv2.setNumThreads(1)
name, fit = sys.argv[1], sys.argv[2]
steps = int(sys.argv[3]) if len(sys.argv) > 3 else 1200
seed = int(os.environ.get("TRIAL_SEED", "0"))
out = Path("/tmp/flow14")
out.mkdir(parents=True, exist_ok=True)
items = load_training_set(Path("/work/shared/data"))
train, test = learned_fits(len(items))[fit]
t0 = time.perf_counter()
cache = out / f"pairs_{fit}.npz"   # the targets of a fold, made once (they depend on the images only)
if cache.is_file():
    with np.load(cache) as z:
        pairs = [(z[f"x{j}"], z[f"y{j}"], z[f"l{j}"]) for j in range(len(train))]
else:
    pairs = [prepare_flow_pair(items[k]["data"], items[k]["truth"], pixel_size_um=0.87, settings=CNN_DEFAULTS) for k in train]
    tmp = out / f"pairs_{fit}.{os.getpid()}.npz"
    np.savez(tmp, **{f"{c}{j}": a for j, p in enumerate(pairs) for c, a in zip("xyl", p)})
    os.replace(tmp, cache)
prep_s = time.perf_counter() - t0
print(f"targets of {len(pairs)} images: {prep_s:.0f} s", flush=True)
loads = []


def progress(done, total, msg=""):
    loads.append(os.getloadavg()[0])
    print(f"{time.strftime('%H:%M:%S')} {done}/{total} {msg}", flush=True)


onnx_path = out / f"{name}.onnx"
if onnx_path.is_file() and os.environ.get("REUSE"):   # re-tune / re-score a kept fit
    kept = json.loads((out / f"{name}.json").read_text())   # the fit's own record (times, loss)
    onnx, loss, diff, wall, cpu = (onnx_path.read_bytes(), kept["final_loss"], kept["onnx_max_abs_difference"],
                                   kept["wall_s"], kept["cpu_s"])
    loads = [kept["load_median"]]
else:
    from flows import fit_flow_network

    t1, c1 = time.perf_counter(), time.process_time()
    onnx, loss, diff = fit_flow_network(pairs, seed=seed, steps=steps, threads=1, progress=progress)
    wall, cpu = time.perf_counter() - t1, time.process_time() - c1
    onnx_path.write_bytes(onnx)
    print(f"trained {name}: wall {wall:.0f} s cpu {cpu:.0f} s loss {loss:.4f}", flush=True)
net = cv2.dnn.readNetFromONNX(str(onnx_path))

# post-processing chosen on (up to) 16 evenly spread training images, on the working grid, as tune_post_processing
t2, c2 = time.perf_counter(), time.process_time()
chosen = np.unique(np.linspace(0, len(pairs) - 1, min(16, len(pairs))).round().astype(int))
tune_maps = [(flow_maps(net, pairs[k][0], 4), pairs[k][2]) for k in chosen]
# GRID=narrow: the first grid (radii 1-3; both fold-0 fits chose 3, its edge); GRID=wide: radii up to 6 (the
# same choice); default ("area"): with the smallest object area and mean foreground probability
if os.environ.get("GRID") == "narrow":
    grid = {"foreground_threshold": (0.4, 0.5, 0.6), "cluster_radius_px": (1, 2, 3), "min_bin_count": (1, 3),
            "flow_steps": (200,)}
elif os.environ.get("GRID") == "wide":
    grid = {"foreground_threshold": (0.4, 0.5, 0.6), "cluster_radius_px": (2, 3, 4, 5, 6), "min_bin_count": (1, 3),
            "flow_steps": (200,)}
else:   # "area": the objects' smallest area and mean foreground probability too (the flows' false positives)
    grid = {"foreground_threshold": (0.4, 0.5, 0.6), "cluster_radius_px": (2, 3, 4), "min_bin_count": (1,),
            "flow_steps": (200,), "min_area_um2": (100.0, 200.0, 300.0), "min_mean_foreground": (0.0, 0.7, 0.8)}
table = []
ends_cache = {}
for values in itertools.product(*grid.values()):
    trial = {**FLOW_DEFAULTS, **dict(zip(grid, values))}
    scores = []
    for j, (maps, truth) in enumerate(tune_maps):
        key = (j, trial["foreground_threshold"], trial["flow_steps"])
        if key not in ends_cache:
            ends_cache[key] = follow_flows(maps[1:], maps[0] > trial["foreground_threshold"], trial["flow_steps"])
        scores.append(evaluate(labels_from_flows(maps, trial, ends=ends_cache[key]), truth))
    table.append({**dict(zip(grid, values)), "centroid_f1": round(float(np.mean([s["centroid_f1"] for s in scores])), 4),
                  "ap50": round(float(np.mean([s["ap50"] for s in scores])), 4)})
best = max(table, key=lambda row: row["centroid_f1"] + row["ap50"])
settings = {**FLOW_DEFAULTS, **{k: best[k] for k in grid}}
tune_wall, tune_cpu = time.perf_counter() - t2, time.process_time() - c2
print("chosen", settings, best, f"tuning {tune_wall:.0f} s", flush=True)

rows = []
for k in test:
    from cellmap.segmentation_cnn import network_input

    x = network_input(items[k]["data"], pixel_size_um=0.87, settings=CNN_DEFAULTS)
    labels = labels_from_flows(flow_maps(net, x, 4), settings)
    found = resample_labels(labels, items[k]["truth"].shape).astype(np.int32)
    rows.append(dict(name=name, fit=fit, image=items[k]["image"], **_scores(found, items[k]["truth"])))
df = pd.DataFrame(rows)
df.to_csv(out / f"{name}_scores.csv", index=False)
meta = {"name": name, "fit": fit, "seed": seed, "steps": steps, "train": train, "test": test, "targets_s": prep_s,
        "wall_s": wall, "cpu_s": cpu, "final_loss": loss, "onnx_max_abs_difference": diff,
        "load_median": float(np.median(loads)) if loads else None, "tuning_wall_s": tune_wall,
        "tuning_cpu_s": tune_cpu, "settings": settings, "tuning_table": table}
(out / f"{name}.json").write_text(json.dumps(meta, indent=1, default=str))
print(df[["image", "centroid_f1", "ap50", "n_pred", "n_true"]].to_string(index=False))
print(df[["centroid_f1", "ap50", "dsb_mean"]].mean().round(4).to_string())
