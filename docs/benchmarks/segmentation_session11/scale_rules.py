"""Session 11: the small-cell rule chosen on a fit's training rows of ``scale_table.py`` and scored on its test
rows, by the function ``cellmap train`` uses (``choose_small_cell_rule``).

    .venv/bin/python docs/benchmarks/segmentation_session11/scale_rules.py TABLE.csv [TABLE.csv ...]

Prints, per table: the rule chosen on the training rows, the table of every rule on the training rows, and
the test rows' means (all, large-cell fields, small-cell fields; the kind of field from its true median cell
area, below or above 1600 µm², used only to report) without and with the rule.
"""
import sys

import numpy as np
import pandas as pd

from cellmap.training_cnn import choose_small_cell_rule

for path in sys.argv[1:]:
    df = pd.read_csv(path)
    grids = sorted(df["grid_um"].unique(), reverse=True)
    base, fine = grids[0], tuple(grids[1:])
    wide = {}
    for (role, image), group in df.groupby(["role", "image"]):
        row = {"role": role, "image": image, "estimated_median_cell_um2": group["estimated_median_cell_um2"].iloc[0],
               "truth_median_cell_um2": group["truth_median_cell_um2"].iloc[0]}
        for _, r in group.iterrows():
            row[f"f1@{r['grid_um']:g}"], row[f"ap50@{r['grid_um']:g}"] = r["centroid_f1"], r["ap50"]
        wide[(role, image)] = row
    train = [r for r in wide.values() if r["role"] == "train"]
    test = [r for r in wide.values() if r["role"] == "test"]
    rule, table = choose_small_cell_rule(train, base_grid_um=base, grids_um=fine)
    print(path, "chosen on", len(train), "training images:", rule)
    print(pd.DataFrame(table).to_string(index=False))
    for r in test:
        small = 0 < r["estimated_median_cell_um2"] < rule["small_cell_area_um2"]
        grid = rule["small_cell_pixel_um"] if small else base
        r["f1_rule"], r["ap50_rule"], r["grid_used"] = r[f"f1@{grid:g}"], r[f"ap50@{grid:g}"], grid
    t = pd.DataFrame(test)
    t["kind"] = np.where(t["truth_median_cell_um2"] < 1600, "small", "large")
    cols = [f"f1@{base:g}", f"ap50@{base:g}", "f1_rule", "ap50_rule"]
    print(t[["image", "kind", "truth_median_cell_um2", "estimated_median_cell_um2", "grid_used", *cols]].to_string(index=False))
    print("test means\n", t.groupby("kind")[cols].mean().round(4).to_string(), "\nall", t[cols].mean().round(4).to_dict())
