"""Session 9, trial (2): which seed setting each choice rule takes from the training rows of ``seeds.py``'s
table, and what that setting scores on the fold's test images: docs/benchmarks/segmentation_session9_seeds.csv.

Rules (training images only; "small-cell field": median true cell area < 1600 µm², the session-2 split):
shipped (16 evenly spread training images, mean of F1 + AP@0.5), all 34 images, cells pooled (each image
weighted by its number of cells), small-cell fields only, and per kind (one setting for each kind of field,
applied to a test image by its kind; an oracle of the kind, so an upper bound for a rule that must guess it).
"""
import sys
from pathlib import Path

import numpy as np
import pandas as pd

HERE = Path(__file__).resolve().parent
table = pd.read_csv(sys.argv[1])
OUT = Path(sys.argv[2]) if len(sys.argv) > 2 else HERE.parent / "segmentation_session9_seeds.csv"   # session 10: its own
keys = ["seed_threshold", "min_seed_area_um2", "seed_prominence"]
table["small"] = table.median_area_um2 < 1600
table["score"] = table.centroid_f1 + table.ap50
train, test = table[table.role == "train"], table[table.role == "test"]
images = sorted(train.image.unique(), key=lambda name: int(name.removeprefix("set")))
spread = [images[k] for k in np.unique(np.linspace(0, len(images) - 1, min(16, len(images))).round().astype(int))]


def best(rows: pd.DataFrame, weight=None) -> tuple:
    rows = rows.assign(w=1.0 if weight is None else rows[weight])
    mean = rows.groupby(keys).apply(lambda g: np.average(g.score, weights=g.w), include_groups=False)
    return tuple(float(v) for v in mean.idxmax())


def scored(choice_of_kind) -> dict:
    picked = pd.concat([test[(test.small == small) & (test[keys] == pd.Series(dict(zip(keys, choice_of_kind(small))))).all(axis=1)]
                        for small in (False, True)])
    out = {}
    for label, part in (("all", picked), ("large", picked[~picked.small]), ("small", picked[picked.small])):
        out[f"{label}_centroid_f1"] = round(float(part.centroid_f1.mean()), 4)
        out[f"{label}_ap50"] = round(float(part.ap50.mean()), 4)
    return out


rules = {"shipped: 16 spread training images": best(train[train.image.isin(spread)]),
         "all 34 training images": best(train),
         "cells pooled (weighted by cells)": best(train, "n_cells"),
         "small-cell training fields only": best(train[train.small])}
rows = [dict(rule=name, setting=str(choice), **scored(lambda small, c=choice: c)) for name, choice in rules.items()]
per_kind = {False: best(train[~train.small]), True: best(train[train.small])}
rows.append(dict(rule="per kind of field (kind known)", setting=f"large {per_kind[False]}, small {per_kind[True]}",
                 **scored(lambda small: per_kind[small])))
out = pd.DataFrame(rows)
out.to_csv(OUT, index=False)
print(out.to_string(index=False))
