"""Session 11: one row per trial and per (network, rule) from the kept fits and scale tables of
``segmentation_session11/`` -> docs/benchmarks/segmentation_session11.csv.

    .venv/bin/python docs/benchmarks/segmentation_session11/collect.py

The kind of field (small-cell: true median cell area below 1600 µm², from the masks) is used only to report.
"""
import json
from pathlib import Path

import pandas as pd

from cellmap.training_cnn import choose_small_cell_rule

HERE = Path(__file__).resolve().parent


def summary(scores: pd.DataFrame, small) -> dict:
    row = {}
    for label, part in (("all", scores), ("large", scores[~small]), ("small", scores[small])):
        for key in ("centroid_f1", "ap50", "dsb_mean"):
            row[f"{label}_{key}"] = round(float(part[key].mean()), 4)
    row["n_images"] = len(scores)
    return row


def small_of(scores, areas):
    return scores.image.map(areas) < 1600


rows = []
tables = sorted(HERE.glob("scale_*_fold?.csv"))
areas = {}
for path in tables:
    t = pd.read_csv(path)
    areas.update(dict(zip(t.image, t.truth_median_cell_um2)))
for path in tables:   # the rule chosen on the training rows, scored on the test rows
    t = pd.read_csv(path)
    grids = sorted(t.grid_um.unique(), reverse=True)
    wide = {}
    for (role, image), g in t.groupby(["role", "image"]):
        w = {"role": role, "image": image, "estimated_median_cell_um2": g.estimated_median_cell_um2.iloc[0]}
        for _, r in g.iterrows():
            w[f"f1@{r.grid_um:g}"], w[f"ap50@{r.grid_um:g}"] = r.centroid_f1, r.ap50
        wide[image] = w
    rule, _ = choose_small_cell_rule([w for w in wide.values() if w["role"] == "train"], base_grid_um=grids[0],
                                     grids_um=tuple(grids[1:]))
    test = t[t.role == "test"].copy()
    test["use"] = [rule["small_cell_pixel_um"] if 0 < e < rule["small_cell_area_um2"] else grids[0]
                   for e in test.estimated_median_cell_um2]
    for label, part in (("no rule", test[test.grid_um == grids[0]]), ("rule chosen", test[test.grid_um == test.use]),
                        (f"all at {grids[1]:g} um", test[test.grid_um == grids[1]])):
        part = part.reset_index(drop=True)
        rows.append(dict(trial=f"{t.name.iloc[0]} {label}", fit=t.fit.iloc[0], changes=json.dumps(rule) if label == "rule chosen" else "",
                         **summary(part, small_of(part, areas))))
for meta_path in sorted((HERE / "fits").glob("*.json")):
    meta = json.loads(meta_path.read_text())
    scores = pd.read_csv(HERE / "fits" / f"{meta['name']}_scores.csv")
    if "variant" not in scores:
        scores["variant"] = ""
    for variant, part in scores.groupby("variant"):
        part = part.reset_index(drop=True)
        s = meta["settings"]
        rows.append(dict(trial=f"{meta['name']} {variant}".strip(), fit=meta["fit"],
                         changes=json.dumps({**meta["train_settings"], **({"rule": meta["rule_chosen"]} if "rule_chosen" in meta else {})}),
                         **summary(part, small_of(part, areas)), final_loss=meta["metadata"]["final_loss"],
                         wall_s=round(meta["wall_s"]), cpu_s=round(meta["cpu_s"]), load_median=round(meta["load_median"], 1),
                         seed_threshold=s["seed_threshold"], min_seed_area_um2=s["min_seed_area_um2"],
                         seed_prominence=s["seed_prominence"]))
table = pd.DataFrame(rows)
table.to_csv(HERE.parent / "segmentation_session11.csv", index=False)
print(table.drop(columns=["changes"]).to_string(index=False))
