"""Session 9: one row per trial (fold-0 scores by kind of field, wall and CPU time of the fit) from the kept
fits in /tmp/seg9/fits, with the shipped recipe's fold-0 row (session 2's network A, re-tuned on its flipped
maps: ``segmentation_recipes/A_pct_retuned.csv``) as the baseline: docs/benchmarks/segmentation_session9.csv."""
import json
import sys
from pathlib import Path

import pandas as pd

HERE = Path(__file__).resolve().parent
FITS = Path(sys.argv[1]) if len(sys.argv) > 1 else HERE / "fits"   # kept copies of /tmp/seg9/fits
OUT = Path(sys.argv[2]) if len(sys.argv) > 2 else HERE.parent / "segmentation_session9.csv"   # session 10: its own
SMALL_CELL_FIELDS = {13, 14, 15, 16, 19, 30, 31, 32, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43, 44, 45, 46, 48, 49, 20, 50}


def summary(scores: pd.DataFrame) -> dict:
    small = scores.image.str.removeprefix("set").astype(int).isin(SMALL_CELL_FIELDS)
    row = {}
    for label, part in (("all", scores), ("large", scores[~small]), ("small", scores[small])):
        row[f"{label}_centroid_f1"] = round(float(part.centroid_f1.mean()), 4)
        row[f"{label}_ap50"] = round(float(part.ap50.mean()), 4)
    row["n_images"] = len(scores)
    return row


rows = [dict(trial="baseline (shipped recipe, session 2 network A)", fit="fold0", changes="none",
             **summary(pd.read_csv(HERE.parent / "segmentation_recipes" / "A_pct_retuned.csv")),
             wall_s=1613, cpu_s=267, load_median=9.1, seed_threshold=0.4, min_seed_area_um2=50, seed_prominence=0)]
for meta_path in sorted(FITS.glob("*.json")):
    meta = json.loads(meta_path.read_text())
    scores_path = FITS / f"{meta['name']}_scores.csv"
    if not scores_path.is_file():
        continue
    s = meta["settings"]
    rows.append(dict(trial=meta["name"], fit=meta["fit"],
                     changes=json.dumps({**meta["train_settings"], **{k: v for k, v in meta.get("model_overrides", {}).items()}}),
                     **summary(pd.read_csv(scores_path)), wall_s=round(meta["wall_s"]), cpu_s=round(meta["cpu_s"]),
                     load_median=round(meta["load_median"], 1), seed_threshold=s["seed_threshold"],
                     min_seed_area_um2=s["min_seed_area_um2"], seed_prominence=s["seed_prominence"],
                     contact_threshold=s.get("contact_threshold", 0.0)))   # session 12: the contact cut
table = pd.DataFrame(rows)
table.to_csv(OUT, index=False)
print(table.to_string(index=False))
