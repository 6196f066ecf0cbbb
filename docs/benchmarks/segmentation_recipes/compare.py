"""Fold-0 cross-validation (9 usiigaci-train images never trained on) of each network recipe tried, by kind of
field (large / small cells): docs/benchmarks/segmentation_learned_recipes.csv and .png."""
import sys
from pathlib import Path

import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

FITS, DOCS = Path(__file__).resolve().parent, Path(__file__).resolve().parents[1]   # the scores CSVs beside this script (copied from /tmp/cnn2/fits)
SMALL_CELL_FIELDS = {13, 14, 15, 16, 19, 30, 31, 32, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43, 44, 45, 46, 48, 49, 20, 50}
v1 = pd.read_csv(DOCS / "segmentation_learned_cv_v1.csv").query("fold == 0")
frames = [v1.assign(recipe="v1: 1.5 µm, MAD scaling, no flips")]
names = {("A_pct", 0): "A: 1.5 µm, percentile scaling, no flips", ("A_pct", 4): "A + 4 flips",
         ("B_fine", 0): "B: 1.0 µm, MAD scaling, no flips", ("B_fine", 4): "B + 4 flips"}
for (name, flips), label in names.items():
    scores = pd.read_csv(FITS / f"{name}_scores.csv")
    frames.append(scores[scores.flips == flips].assign(recipe=label))
retuned = FITS / "A_pct_retuned.csv"
if retuned.is_file():
    frames.append(pd.read_csv(retuned).assign(recipe="A + 4 flips, seeds chosen on the flipped maps (new default)"))
rows = pd.concat(frames, ignore_index=True)
rows["field"] = np.where(rows.image.str.removeprefix("set").astype(int).isin(SMALL_CELL_FIELDS), "small cells", "large cells")
table = pd.concat([rows.groupby(["recipe", "field"], sort=False)[["centroid_f1", "ap50"]].mean().reset_index(),
                   rows.groupby("recipe", sort=False)[["centroid_f1", "ap50"]].mean().reset_index().assign(field="all 9")])
table = table.round(4)
table.to_csv(DOCS / "segmentation_learned_recipes.csv", index=False)
print(table.to_string(index=False))
fig, axes = plt.subplots(1, 2, figsize=(13, 4.6), sharey=True)
recipes = list(dict.fromkeys(rows.recipe))
for ax, metric, label in zip(axes, ("centroid_f1", "ap50"), ("centroid F1", "AP@0.5")):
    for k, field in enumerate(("large cells", "small cells", "all 9")):
        sub = table[table.field == field].set_index("recipe").reindex(recipes)
        ax.bar(np.arange(len(recipes)) + (k - 1) * 0.27, sub[metric], width=0.27, label=field)
    ax.set_xticks(np.arange(len(recipes)), [r.replace(": ", ":\n").replace(", seeds", ",\nseeds").replace(" on the", "\non the") for r in recipes],
                  fontsize=6.5, rotation=20, ha="right")
    ax.axhline(0.80 if metric == "centroid_f1" else 0.60, color="black", ls=":", lw=1)
    ax.set_ylim(0, 1)
    ax.set_title(f"{label}, CV fold 0 (6 large-cell, 3 small-cell fields)", fontsize=10)
    ax.grid(alpha=0.3, axis="y")
axes[0].set_ylabel("mean over the fold's images")
axes[0].legend(fontsize=8, loc="lower left")
fig.tight_layout()
fig.savefig(DOCS / "segmentation_learned_recipes.png", dpi=110)
