"""Per-image scores of the kept fold fits (train_fold.py records) as one table, and one row per fit (its
chosen post-processing, objects found and true, training time) beside it as OUT_fits.csv.

    python collect.py OUT.csv LABEL=FIT_DIR [LABEL=FIT_DIR ...]
"""
import csv, json, sys
from pathlib import Path

rows, fits = [], []
for spec in sys.argv[2:]:
    label, folder = spec.split("=", 1)
    for record in sorted(Path(folder).glob("fold*.json")):
        fit = json.loads(record.read_text())
        fits.append(dict(trial=label, fold=fit["fold"], seed=fit.get("seed", 0),
                         **{k: fit["settings"][k] for k in ("foreground_threshold", "cluster_radius_px",
                                                            "min_area_um2", "min_mean_foreground", "test_time_flips")},
                         n_pred=sum(r["n_pred"] for r in fit["rows"]), n_true=sum(r["n_true"] for r in fit["rows"]),
                         fit_s=round(fit["fit_s"]), final_loss=round(fit["final_loss"], 4)))
        for r in fit["rows"]:
            rows.append(dict(trial=label, fold=fit["fold"], seed=fit.get("seed", 0), image=r["image"],
                             centroid_f1=round(r["f1"], 4), ap50=round(r["ap"], 4), fit_s=round(fit["fit_s"])))
with open(sys.argv[1], "w", newline="") as fh:
    w = csv.DictWriter(fh, fieldnames=list(rows[0])); w.writeheader(); w.writerows(rows)
with open(sys.argv[1].removesuffix(".csv") + "_fits.csv", "w", newline="") as fh:
    w = csv.DictWriter(fh, fieldnames=list(fits[0])); w.writeheader(); w.writerows(fits)
