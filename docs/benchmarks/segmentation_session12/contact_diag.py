"""Session 12: does a kept fit's contact map fire on the contacts? Per fourth training image of its fold (never
its test images, never the held-out sets): the share of pixels in the contact target, the contact probability
on the target's pixels and elsewhere, and on the target's pixels that lie on the seed ridge (where a cut
would have to fall). Working grid, 4 test-time flips as the model's settings.

    .venv/bin/python docs/benchmarks/segmentation_session12/contact_diag.py FIT_DIR NAME > OUT.txt
"""
import json
import sys
from pathlib import Path

import numpy as np

from cellmap.bench.segmentation import learned_fits, load_training_set
from cellmap.segmentation_cnn import CnnModel, predict_maps
from cellmap.segmentation_learned import resample_labels
from cellmap.training_cnn import contact_zone

fit_dir, name = Path(sys.argv[1]), sys.argv[2]
meta = json.loads((fit_dir / f"{name}.json").read_text())
s = meta["settings"]
reach_px = float(meta["train_settings"].get("contact_reach_um", 0.0)) / s["working_pixel_um"]
model = CnnModel(onnx=(fit_dir / f"{name}.onnx").read_bytes(), settings=s)
items = load_training_set(Path("/work/shared/data"))
train, _ = learned_fits(len(items))[meta["fit"]]
print(f"{name}: contact target reach {reach_px:g} px; seed threshold {s['seed_threshold']}, "
      f"contact threshold {s['contact_threshold']}")
for k in train[::4]:
    maps = predict_maps(items[k]["data"], pixel_size_um=0.87, model=model)
    truth = resample_labels(items[k]["truth"], maps.shape[1:])
    target = contact_zone(truth, reach_px=reach_px)
    contact = maps[2]
    ridge = (maps[1] > s["seed_threshold"]) & (maps[0] > s["foreground_threshold"])
    on_ridge = contact[ridge & target]
    print(f"{items[k]['image']}: target {target.mean():.4f} of pixels; p(contact) on target median "
          f"{np.median(contact[target]):.2f}, p90 {np.percentile(contact[target], 90):.2f}; elsewhere p99 "
          f"{np.percentile(contact[~target], 99):.2f}; on target and seed ridge n {on_ridge.size}, median "
          f"{np.median(on_ridge) if on_ridge.size else float('nan'):.2f}, max "
          f"{on_ridge.max() if on_ridge.size else float('nan'):.2f}; map max {contact.max():.2f}")
