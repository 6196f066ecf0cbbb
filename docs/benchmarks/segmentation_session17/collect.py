"""Per-image scores of the kept fold fits (train_fold.py records) as one table.

    python collect.py OUT.csv LABEL=FIT_DIR [LABEL=FIT_DIR ...]
"""
import csv, json, sys
from pathlib import Path

rows = []
for spec in sys.argv[2:]:
    label, folder = spec.split("=", 1)
    for record in sorted(Path(folder).glob("fold*.json")):
        fit = json.loads(record.read_text())
        for r in fit["rows"]:
            rows.append(dict(trial=label, fold=fit["fold"], seed=fit.get("seed", 0), image=r["image"],
                             centroid_f1=round(r["f1"], 4), ap50=round(r["ap"], 4), fit_s=round(fit["fit_s"])))
with open(sys.argv[1], "w", newline="") as fh:
    w = csv.DictWriter(fh, fieldnames=list(rows[0])); w.writeheader(); w.writerows(rows)
