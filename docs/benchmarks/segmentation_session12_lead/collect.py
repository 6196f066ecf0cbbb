"""Session 12 (lead): one row per fit or ensemble (fold 0 and fold 1), centroid F1 and AP@0.5 over the fold's test
images, its small-cell fields (true median cell area below 1600 µm²) and its large-cell fields. Reads the
``*_scores.csv`` here and writes ``summary.csv``; the true areas come from usiigaci-train's masks.

    .venv/bin/python docs/benchmarks/segmentation_session12_lead/collect.py
"""
from pathlib import Path

import numpy as np
import pandas as pd

from cellmap.bench.segmentation import load_training_set

HERE = Path(__file__).resolve().parent
items = load_training_set(HERE.parents[3] / "shared" / "data")
area = {}
for item in items:
    counts = np.bincount(item["truth"].ravel())[1:]
    area[item["image"]] = float(np.median(counts[counts > 0])) * 0.87 ** 2
FITS = {"S1200_fold0_scores_session9.csv": ("fold0", "S1200 (seed 0)"), "S1200_seed1_scores.csv": ("fold0", "S1200 seed 1"),
        "S2400_fold0_scores_session10.csv": ("fold0", "S2400 (seed 0)"), "B12_S1200_scores.csv": ("fold0", "B12_S1200: 12 base channels"),
        "ens_S1200_seed01.csv": ("fold0", "ensemble S1200 seeds 0 + 1"), "ens_S1200_S2400.csv": ("fold0", "ensemble S1200 + S2400"),
        "ens_S1200_S2400_B12.csv": ("fold0", "ensemble S1200 + S2400 + B12_S1200"),
        "S1200_fold1_scores_session9.csv": ("fold1", "S1200 (seed 0)"), "S1200_fold1_seed1_scores.csv": ("fold1", "S1200 seed 1"),
        "ens_S1200_fold1_seed01.csv": ("fold1", "ensemble S1200 seeds 0 + 1")}
rows = []
for name, (fold, label) in FITS.items():
    scores = pd.read_csv(HERE / name)
    small = scores.image.map(area) < 1600
    row = {"fold": fold, "fit": label, "n_test": len(scores), "n_small": int(small.sum())}
    for part, mask in (("all", np.ones(len(scores), bool)), ("small", small.to_numpy()), ("large", ~small.to_numpy())):
        row[f"{part}_f1"] = round(float(scores.centroid_f1[mask].mean()), 3)
        row[f"{part}_ap50"] = round(float(scores.ap50[mask].mean()), 3)
    rows.append(row)
table = pd.DataFrame(rows)
table.to_csv(HERE / "summary.csv", index=False)
print(table.to_string(index=False))
