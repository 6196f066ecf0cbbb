"""Session 14 (lead): the flow fits' scores by kind of field beside the shipped recipe's (S1200) fits of the same
folds and seeds (kept per-image scores of sessions 9, 12 and 13), and per image: summary.csv, per_image.csv.

    .venv/bin/python docs/benchmarks/segmentation_session14_lead/collect.py [FITS_DIR, default /tmp/flow14; kept: fits]
"""
import json
import sys
from pathlib import Path

import pandas as pd

HERE = Path(__file__).resolve().parent
BENCH = HERE.parent
FITS = Path(sys.argv[1]) if len(sys.argv) > 1 else Path("/tmp/flow14")
S12 = BENCH / "segmentation_session12_lead"
# the shipped recipe's fits of folds 0-1 that segmentation_session13_lead/summary.csv reads
SHIPPED = {("fold0", 0): S12 / "S1200_fold0_scores_session9.csv", ("fold0", 1): S12 / "S1200_seed1_scores.csv",
           ("fold1", 0): S12 / "S1200_fold1_scores_session9.csv", ("fold1", 1): S12 / "S1200_fold1_seed1_scores.csv"}
for f in (2, 3, 4):   # session 13 (lead)'s fits on this machine
    for seed in (0, 1):
        SHIPPED[(f"fold{f}", seed)] = BENCH / "segmentation_session13_lead" / f"S1200_fold{f}_seed{seed}_scores.csv"
# small-cell fields: true median cell area below 1600 µm² (sessions 11-13)
from cellmap.bench.segmentation import load_training_set  # noqa: E402
import numpy as np  # noqa: E402

AREA = {}
for item in load_training_set(Path("/work/shared/data")):
    counts = np.bincount(item["truth"].ravel())[1:]
    AREA[item["image"]] = float(np.median(counts[counts > 0])) * 0.87 ** 2


def summary(scores):
    small = scores.image.map(AREA) < 1600
    row = {"n_test": len(scores), "n_small": int(small.sum())}
    for label, part in (("all", scores), ("small", scores[small]), ("large", scores[~small])):
        row[f"{label}_f1"] = round(float(part.centroid_f1.mean()), 3)
        row[f"{label}_ap50"] = round(float(part.ap50.mean()), 3)
    row["n_pred"], row["n_true"] = int(scores.n_pred.sum()), int(scores.n_true.sum())
    return row


rows, images = [], []
for (fold, seed), path in SHIPPED.items():
    scores = pd.read_csv(path)
    rows.append(dict(fold=fold, method="shipped recipe (S1200, distance + watershed)", seed=seed, **summary(scores),
                     train_wall_s="", train_cpu_s="", settings=""))
    images.append(scores.assign(method="shipped", seed=seed))
for meta_path in sorted(FITS.glob("F*.json")):
    meta = json.loads(meta_path.read_text())
    if meta_path.stem.endswith("_narrow"):   # the narrow grid chose what the wide grid chose (same scores)
        continue
    wide = meta_path.stem.endswith("_wide")   # post-processing grid without the area / faint-object filter
    scores = pd.read_csv(FITS / f"{meta_path.stem}_scores.csv")
    s = {"min_mean_foreground": 0.0, **meta["settings"]}
    method = f"flows ({meta['steps']} steps)" + (", grid without area/faint filter" if wide else "")
    rows.append(dict(fold=meta["fit"], method=method, seed=meta["seed"], **summary(scores),
                     train_wall_s=round(meta["wall_s"]) if meta["wall_s"] else "",
                     train_cpu_s=round(meta["cpu_s"]) if meta["cpu_s"] else "",
                     settings=json.dumps({k: s[k] for k in ("foreground_threshold", "cluster_radius_px", "min_bin_count", "flow_steps",
                                                     "min_area_um2", "min_mean_foreground")})))
    images.append(scores.assign(method="flows, no area/faint filter" if wide else "flows", seed=meta["seed"]))
table = pd.DataFrame(rows).sort_values(["fold", "method", "seed"])
table.to_csv(HERE / "summary.csv", index=False)
per = pd.concat(images)[["fit", "image", "method", "seed", "centroid_f1", "ap50", "n_pred", "n_true"]]
per.round(3).to_csv(HERE / "per_image.csv", index=False)
print(table.drop(columns=["settings"]).to_string(index=False))
