"""For a kept fold fit: choose the post-processing on ITS OWN training images (new grid incl. prominence),
with flips 0 and 4, then score the fold's test images at the chosen settings."""
import json, sys, time
import numpy as np, pandas as pd
from pathlib import Path
import cv2
cv2.setNumThreads(1)
name = sys.argv[1]
from cellmap.bench.segmentation import load_training_set, learned_fits, _scores
from cellmap.segmentation_cnn import CnnModel, resolve_cnn_settings
from cellmap.training_cnn import prepare_pair, tune_post_processing
from cellmap.segmentation_learned import segment_learned
meta = json.loads(Path(f"/tmp/cnn2/fits/{name}.json").read_text())
onnx = Path(f"/tmp/cnn2/fits/{name}.onnx").read_bytes()
items = load_training_set(Path("/work/shared/data"))
train, test = learned_fits(len(items))[meta["fit"]] if meta["fit"] != "all" else (meta["train"], [])
settings = resolve_cnn_settings(meta["settings"])
pairs = [prepare_pair(items[k]["data"], items[k]["truth"], pixel_size_um=0.87, settings=settings) for k in train]
rows = []
for flips in [int(f) for f in sys.argv[2:]] or [0, 4]:
    t0 = time.perf_counter()
    tuned, table = tune_post_processing(CnnModel(onnx=onnx, settings={**settings, "test_time_flips": flips}), pairs)
    print(name, "flips", flips, "chosen", {k: tuned[k] for k in ("seed_threshold", "min_seed_area_um2", "seed_prominence")},
          f"tuning {time.perf_counter() - t0:.0f} s", flush=True)
    model = CnnModel(onnx=onnx, settings=tuned)
    for k in test:
        labels = segment_learned(items[k]["data"], pixel_size_um=0.87, model=model, n_jobs=1)
        rows.append(dict(name=name, flips=flips, image=items[k]["image"], **{k2: tuned[k2] for k2 in ("seed_threshold", "min_seed_area_um2", "seed_prominence")}, **_scores(labels, items[k]["truth"])))
df = pd.DataFrame(rows)
df.to_csv(f"/tmp/cnn2/fits/{name}_retuned.csv", index=False)
print(df.groupby("flips")[["centroid_f1", "ap50", "dsb_mean"]].mean())
