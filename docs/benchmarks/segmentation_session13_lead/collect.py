"""Session 13 (lead): the two-seed ensemble of the shipped recipe (S1200) over all five cross-validation folds of
usiigaci-train. Folds 0-1 are session 12's fits (``../segmentation_session12_lead``); folds 2-4 were fitted this
session, seeds 0 and 1 by session 9's ``trial.py`` and the ensemble by session 12's ``ensemble.py``:

    TRIAL_SEED=S nice -n 19 .venv/bin/python docs/benchmarks/segmentation_session9/trial.py S1200_foldF_seedS foldF '{"steps": 1200}'
    nice -n 19 .venv/bin/python docs/benchmarks/segmentation_session12_lead/ensemble.py /tmp/seg9/fits ens_foldF.csv S1200_foldF_seed0,S1200_foldF_seed1

One row per fold and fit (seed 0, seed 1, their ensemble), centroid F1 and AP@0.5 over the fold's test images,
its small-cell fields (true median cell area below 1600 µm², as in session 11) and its large-cell fields, then
the mean over the five folds (each fold's images weighted alike, as ``segmentation_learned_cv.csv`` is read).
Session 9's seed-0 fits of folds 2-4 (the same command, another machine) are rows of their own: the training is
deterministic on one machine (same inputs, seed and thread count), not across machines (other CPU kernels:
this session's CPU has AVX2 and no AVX-512), so they are a third sample of the spread. Writes ``summary.csv`` here; only usiigaci-train is read.

    .venv/bin/python docs/benchmarks/segmentation_session13_lead/collect.py
"""
from pathlib import Path

import numpy as np
import pandas as pd

from cellmap.bench.segmentation import load_training_set

HERE = Path(__file__).resolve().parent
BENCH = HERE.parent
items = load_training_set(HERE.parents[3] / "shared" / "data")
area = {}
for item in items:
    counts = np.bincount(item["truth"].ravel())[1:]
    area[item["image"]] = float(np.median(counts[counts > 0])) * 0.87 ** 2
S12 = BENCH / "segmentation_session12_lead"
FITS = {("fold0", "seed 0"): S12 / "S1200_fold0_scores_session9.csv", ("fold0", "seed 1"): S12 / "S1200_seed1_scores.csv",
        ("fold0", "ensemble 0 + 1"): S12 / "ens_S1200_seed01.csv",
        ("fold1", "seed 0"): S12 / "S1200_fold1_scores_session9.csv", ("fold1", "seed 1"): S12 / "S1200_fold1_seed1_scores.csv",
        ("fold1", "ensemble 0 + 1"): S12 / "ens_S1200_fold1_seed01.csv"}
for f in (2, 3, 4):
    FITS[(f"fold{f}", "seed 0")] = HERE / f"S1200_fold{f}_seed0_scores.csv"
    FITS[(f"fold{f}", "seed 1")] = HERE / f"S1200_fold{f}_seed1_scores.csv"
    FITS[(f"fold{f}", "ensemble 0 + 1")] = HERE / f"ens_fold{f}.csv"
    FITS[(f"fold{f}", "seed 0, session 9's machine")] = BENCH / "segmentation_session9" / "fits" / f"S1200_fold{f}_scores.csv"
rows = []
for (fold, fit), path in FITS.items():
    scores = pd.read_csv(path)
    small = (scores.image.map(area) < 1600).to_numpy()
    row = {"fold": fold, "fit": fit, "n_test": len(scores), "n_small": int(small.sum())}
    for part, mask in (("all", np.ones(len(scores), bool)), ("small", small), ("large", ~small)):
        row[f"{part}_f1"] = round(float(scores.centroid_f1[mask].mean()), 3)
        row[f"{part}_ap50"] = round(float(scores.ap50[mask].mean()), 3)
    rows.append(row)
table = pd.DataFrame(rows)
means = table[table.fit != "seed 0, session 9's machine"].groupby("fit", sort=False)[[c for c in table.columns if c.endswith(("_f1", "_ap50"))]].mean().round(3)
means = means.reset_index().assign(fold="mean of 5", n_test=43,
                                   n_small=int(table[table.fit == "seed 0"].n_small.sum()))
table = pd.concat([table, means], ignore_index=True)
table.to_csv(HERE / "summary.csv", index=False)
print(table.to_string(index=False))
