"""Train one fit of the bench (fold or 'all') with a recipe; keep it; score its test images with flips 0 and 4."""
import json, os, sys, time, resource
import numpy as np
from pathlib import Path
name, fit, wp, pct, steps = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4]), int(sys.argv[5])
base = int(sys.argv[6]) if len(sys.argv) > 6 else 8
from cellmap.bench.segmentation import load_training_set, learned_fits, _scores
from cellmap.segmentation_cnn import CNN_DEFAULTS, CnnModel
from cellmap.training_cnn import prepare_pair, fit_network
from cellmap.segmentation_learned import segment_learned
items = load_training_set(Path("/work/shared/data"))
fits = learned_fits(len(items))
train, test = fits[fit] if fit != "all" else (list(range(len(items))), [])
settings = {**CNN_DEFAULTS, "working_pixel_um": wp, "input_percentile": pct}
pairs = [prepare_pair(items[k]["data"], items[k]["truth"], pixel_size_um=0.87, settings=settings) for k in train]
t0, c0, l0 = time.perf_counter(), time.process_time(), os.getloadavg()[0]
loads = []


def progress(done, total, msg=""):
    loads.append(os.getloadavg()[0])
    print(f"{time.strftime('%H:%M:%S')} {done}/{total} {msg}", flush=True)


settings["test_time_flips"] = 0.0   # the seed threshold chosen on plain maps, as in these runs
model = fit_network(pairs, settings=settings, seed=0, train_settings={"steps": steps, "base_channels": base},
                    threads=1, progress=progress)
wall, cpu = time.perf_counter() - t0, time.process_time() - c0
out = Path("/tmp/cnn2/fits"); out.mkdir(exist_ok=True)
(out / f"{name}.onnx").write_bytes(model.onnx)
meta = {"name": name, "fit": fit, "settings": model.settings, "train": train, "wall_s": wall, "cpu_s": cpu,
        "load_start": l0, "load_median": float(np.median(loads)) if loads else None, "metadata": model.metadata}
(out / f"{name}.json").write_text(json.dumps(meta, indent=1, default=str))
print("trained", name, f"wall {wall:.0f} s cpu {cpu:.0f} s", flush=True)
rows = []
for flips in (0, 4):
    for k in test:
        labels = segment_learned(items[k]["data"], pixel_size_um=0.87, model=model, test_time_flips=flips, n_jobs=1)
        rows.append(dict(name=name, fit=fit, flips=flips, image=items[k]["image"], **_scores(labels, items[k]["truth"])))
import pandas as pd
df = pd.DataFrame(rows); df.to_csv(out / f"{name}_scores.csv", index=False)
print(df.groupby("flips")[["centroid_f1", "ap50", "dsb_mean"]].mean())
