"""Median wall/CPU of segment_learned on held-out set1 (1022 x 1024), n_jobs=2: the shipped version-1 model
against the fold-0 networks of recipes A and B with and without 4 test-time flips, interleaved in one command
(one warm-up, then 3 repeats each). Timing only: nothing is scored."""
import json, os, sys, time
import numpy as np
from pathlib import Path
from cellmap.imageio import read_image
from cellmap.segmentation_cnn import CnnModel, resolve_cnn_settings
from cellmap.segmentation_learned import load_model, segment_learned
image = read_image("/work/shared/data/usiigaci/set1/raw.tif", pixel_size_um=0.87).data
def fit(name, flips):
    meta = json.loads(Path(f"/tmp/cnn2/fits/{name}.json").read_text())
    return CnnModel(onnx=Path(f"/tmp/cnn2/fits/{name}.onnx").read_bytes(),
                    settings=resolve_cnn_settings({**meta["settings"], "test_time_flips": flips}))
models = {"v1 shipped (1.5 µm, no flips)": load_model(sys.argv[1]), "A (1.5 µm) + 4 flips": fit("A_pct", 4),
          "B (1.0 µm), no flips": fit("B_fine", 0), "B (1.0 µm) + 4 flips": fit("B_fine", 4)}
times = {k: [] for k in models}
for m in models.values():
    segment_learned(image, pixel_size_um=0.87, model=m, n_jobs=2)
for _ in range(3):
    for name, m in models.items():
        t, c = time.perf_counter(), time.process_time()
        segment_learned(image, pixel_size_um=0.87, model=m, n_jobs=2)
        times[name].append((time.perf_counter() - t, time.process_time() - c, os.getloadavg()[0]))
base = np.median(np.array(times["v1 shipped (1.5 µm, no flips)"])[:, 1])
print("model,wall_s_median,cpu_s_median,cpu_ratio_to_v1,load_1min")
for name, v in times.items():
    v = np.array(v)
    print(f"{name},{np.median(v[:, 0]):.2f},{np.median(v[:, 1]):.2f},{np.median(v[:, 1]) / base:.2f},{np.median(v[:, 2]):.1f}")
