"""Session 11: small-cell fields shown to the network on a finer grid, in training and at inference.

    nice -n 19 .venv/bin/python docs/benchmarks/segmentation_session11/trial_small_grid.py NAME FIT '{"steps": 1200}' [FINE_UM] [double|replace]

Training ("double", the default): the fit's training images at the shipped 1.5 µm grid, plus each small-cell
field (true median cell area < 1600 µm², read from its mask) once more at FINE_UM (default 1.0), so the
network also learns the small cells at about the size of the large ones (and sees the small-cell fields more
often: crops are drawn in proportion to the pixels). "replace": each small-cell field at FINE_UM only, drawn
as often as it would be at 1.5 µm, so the large-cell fields keep their share of the crops. Seeds are chosen by ``fit_network`` as usual; then the small-cell rule (a quick
pass at 1.5 µm, no flips: median object area below a threshold -> the field is segmented at FINE_UM) is
chosen on 16 spread training images by ``tune_small_cell_rule`` with FINE_UM as its only fine grid, and the
test images are scored with and without the rule. Fits and scores go to /tmp/seg9/fits; only usiigaci-train
is read.
"""
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

import cellmap.training_cnn as training_cnn
from cellmap.bench.segmentation import _scores, learned_fits, load_training_set
from cellmap.segmentation_cnn import CNN_DEFAULTS, CnnModel
from cellmap.segmentation_learned import segment_learned
from cellmap.training_cnn import fit_network, prepare_pair

name, fit = sys.argv[1], sys.argv[2]
train_settings = json.loads(sys.argv[3]) if len(sys.argv) > 3 else {}
fine_um = float(sys.argv[4]) if len(sys.argv) > 4 else 1.0
# "double": small-cell fields at both grids, drawn by pixels; "replace": small-cell fields at fine_um only,
# each field drawn as often as at 1.5 µm (so the large-cell fields keep their share of the crops)
mode = sys.argv[5] if len(sys.argv) > 5 else "double"
SMALL_FIELD_UM2 = 1600.0
items = load_training_set(Path("/work/shared/data"))
train, test = learned_fits(len(items))[fit]
settings = dict(CNN_DEFAULTS)
pairs, small_fields, draw = [], [], []
for k in train:
    base_pair = prepare_pair(items[k]["data"], items[k]["truth"], pixel_size_um=0.87, settings=settings)
    median_um2 = float(np.median(np.bincount(items[k]["truth"].ravel())[1:])) * 0.87 ** 2
    if median_um2 < SMALL_FIELD_UM2:
        small_fields.append(items[k]["image"])
        fine_pair = prepare_pair(items[k]["data"], items[k]["truth"], pixel_size_um=0.87,
                                 settings={**settings, "working_pixel_um": fine_um})
        if mode == "double":
            pairs += [base_pair, fine_pair]
            draw += [base_pair[0].size, fine_pair[0].size]
        else:
            pairs.append(fine_pair)
            draw.append(base_pair[0].size)
    else:
        pairs.append(base_pair)
        draw.append(base_pair[0].size)
print(len(small_fields), "small-cell training fields", mode, "at", fine_um, "µm:", small_fields, flush=True)
loads = []


def progress(done, total, msg=""):
    loads.append(os.getloadavg()[0])
    print(f"{time.strftime('%H:%M:%S')} {done}/{total} {msg}", flush=True)


t0, c0 = time.perf_counter(), time.process_time()
model = fit_network(pairs, settings=settings, seed=0, train_settings=train_settings, threads=1, progress=progress,
                    draw_weights=draw)
out = Path("/tmp/seg9/fits")
out.mkdir(parents=True, exist_ok=True)
(out / f"{name}.onnx").write_bytes(model.onnx)   # kept before the rule's choice
# the rule is chosen as tune_small_cell_rule does (16 spread training images), with fine_um as its fine grid
chosen = [train[j] for j in np.unique(np.linspace(0, len(train) - 1, min(training_cnn.TUNING_IMAGES, len(train)))
                                      .round().astype(int))]
rows = training_cnn.small_cell_rows(model, [items[k]["data"] for k in chosen], [items[k]["truth"] for k in chosen],
                                    [0.87] * len(chosen), grids_um=(fine_um,))
rule, rule_table = training_cnn.choose_small_cell_rule(rows, base_grid_um=1.5, grids_um=(fine_um,))
wall, cpu = time.perf_counter() - t0, time.process_time() - c0
meta = {"name": name, "fit": fit, "train_settings": train_settings, "settings": model.settings, "train": train,
        "small_fields": small_fields, "mode": mode, "fine_um": fine_um, "rule_chosen": rule, "rule_table": rule_table,
        "rule_rows": rows, "wall_s": wall, "cpu_s": cpu,
        "load_median": float(np.median(loads)) if loads else None, "metadata": model.metadata}
(out / f"{name}.json").write_text(json.dumps(meta, indent=1, default=str))
print("trained", name, f"wall {wall:.0f} s cpu {cpu:.0f} s", "rule", rule, flush=True)
with_rule = CnnModel(onnx=model.onnx, settings={**model.settings, **rule})
forced = CnnModel(onnx=model.onnx, settings={**model.settings, "small_cell_area_um2": SMALL_FIELD_UM2,
                                             "small_cell_pixel_um": fine_um})
score_rows = []
for k in test:
    for variant, m in (("no rule", model), ("rule chosen", with_rule), ("rule at 1600", forced)):
        if variant != "no rule" and m.settings["small_cell_area_um2"] == 0:
            continue
        score_rows.append(dict(name=name, fit=fit, variant=variant, image=items[k]["image"],
                               **_scores(segment_learned(items[k]["data"], pixel_size_um=0.87, model=m, n_jobs=1),
                                         items[k]["truth"])))
        print(score_rows[-1], flush=True)
df = pd.DataFrame(score_rows)
df.to_csv(out / f"{name}_scores.csv", index=False)
print(df.groupby("variant")[["centroid_f1", "ap50", "dsb_mean"]].mean().round(4).to_string())
