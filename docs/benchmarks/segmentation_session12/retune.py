"""Session 12: choose a kept fit's seeds and contact cut again with the present grid of
``tune_post_processing`` (on the fold's training images, as ``fit_network`` does), then score its test
images as trial.py does. Writes FIT_DIR/NAME_retuned.json and NAME_retuned_scores.csv; usiigaci-train only.

    nice -n 19 .venv/bin/python docs/benchmarks/segmentation_session12/retune.py FIT_DIR NAME
"""
import json
import sys
from pathlib import Path

import pandas as pd

from cellmap.bench.segmentation import _scores, learned_fits, load_training_set
from cellmap.segmentation_cnn import CnnModel
from cellmap.segmentation_learned import segment_learned
from cellmap.training_cnn import CONTACT_THRESHOLDS, prepare_pair, tune_post_processing

fit_dir, name = Path(sys.argv[1]), sys.argv[2]
meta = json.loads((fit_dir / f"{name}.json").read_text())
onnx = (fit_dir / f"{name}.onnx").read_bytes()
base = {**meta["settings"], "seed_threshold": 0.5, "min_seed_area_um2": 20.0, "seed_prominence": 0.0,
        "contact_threshold": 0.0}
items = load_training_set(Path("/work/shared/data"))
train, test = learned_fits(len(items))[meta["fit"]]
pairs = [prepare_pair(items[k]["data"], items[k]["truth"], pixel_size_um=0.87, settings=base) for k in train]
settings, table = tune_post_processing(CnnModel(onnx=onnx, settings=base), pairs)
model = CnnModel(onnx=onnx, settings=settings)
out = {**meta, "name": f"{name}_retuned", "settings": settings, "retuned_contact_thresholds": CONTACT_THRESHOLDS,
       "metadata": {**meta["metadata"], "post_processing_tuning": {"on": "the training images (working grid)",
                                                                  "table": table}}}
(fit_dir / f"{name}_retuned.json").write_text(json.dumps(out, indent=1, default=str))
rows = [dict(name=f"{name}_retuned", fit=meta["fit"], image=items[k]["image"],
             **_scores(segment_learned(items[k]["data"], pixel_size_um=0.87, model=model, n_jobs=1), items[k]["truth"]))
        for k in test]
df = pd.DataFrame(rows)
df.to_csv(fit_dir / f"{name}_retuned_scores.csv", index=False)
print({k: settings[k] for k in ("seed_threshold", "min_seed_area_um2", "seed_prominence", "contact_threshold")})
print(df[["centroid_f1", "ap50", "dsb_mean"]].mean().round(4).to_string())
