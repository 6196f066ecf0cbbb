"""Write a fit of /tmp/cnn2 as a kept bench fit (same images, seed and recipe as the bench's own fit of that name:
the network is the deterministic result of the recipe; settings = the post-processing chosen on its own training
images by the shipped tuning)."""
import json, sys
import pandas as pd
from pathlib import Path
from cellmap.bench.segmentation import load_training_set, learned_fits, _fit_key
from cellmap.segmentation_cnn import CNN_DEFAULTS
name, fit, out = sys.argv[1], sys.argv[2], Path(sys.argv[3])
meta = json.loads(Path(f"/tmp/cnn2/fits/{name}.json").read_text())
tuned = pd.read_csv(f"/tmp/cnn2/fits/{name}_retuned.csv").iloc[0]
items = load_training_set(Path("/work/shared/data"))
train, _ = learned_fits(len(items))[fit]
assert train == meta["train"]
settings = {**CNN_DEFAULTS, **{k: v for k, v in meta["settings"].items() if k in ("working_pixel_um", "flatten_um", "input_percentile")}}
assert settings == {**CNN_DEFAULTS}, (settings, CNN_DEFAULTS)   # the recipe is the shipped one
settings.update(seed_threshold=float(tuned.seed_threshold), min_seed_area_um2=float(tuned.min_seed_area_um2),
                seed_prominence=float(tuned.seed_prominence), test_time_flips=4.0)
out.mkdir(parents=True, exist_ok=True)
(out / f"{fit}.onnx").write_bytes(Path(f"/tmp/cnn2/fits/{name}.onnx").read_bytes())
(out / f"{fit}.json").write_text(json.dumps({"key": _fit_key(train, items, seed=0), "train_s": meta["wall_s"],
    "train_cpu_s": meta["cpu_s"], "settings": settings, "n_train_images": len(train)}, indent=1) + "\n")
print("kept", fit, settings)
