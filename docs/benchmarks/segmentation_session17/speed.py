"""1024 x 1024 inference wall time of flow networks at 0, 2, 4 and 8 test-time flips: held-out set1 reflected
to 1024 x 1024 (the ship check's image; its pixels only, nothing scored), one warm-up each, then REPEATS rounds
that run every configuration in turn (so a shared machine's load falls on all); medians, and the ratio to the
first model at 4 flips.

    python speed.py OUT.csv LABEL=MODEL.onnx [LABEL=MODEL.onnx ...] [--repeats N]

A MODEL is a file made by ``cellmap train`` (its sidecar beside it) or a fold fit of train_fold.py
(``foldK.onnx`` with ``foldK.json``).
"""
import csv, json, os, sys, time
from pathlib import Path
import numpy as np
from cellmap.bench.segmentation import load_datasets
from cellmap.segmentation_flows import FlowModel, resolve_flow_settings
from cellmap.segmentation_learned import load_model, segment_learned

args = sys.argv[1:]
repeats = 5
if "--repeats" in args:
    k = args.index("--repeats"); repeats = int(args[k + 1]); del args[k:k + 2]
out, specs = Path(args[0]), [a.split("=", 1) for a in args[1:]]


def read(path: str) -> FlowModel:
    fit_record = Path(path).with_suffix(".json")
    if fit_record.exists() and not Path(path + ".json").exists():   # a fold fit of train_fold.py
        return FlowModel(onnx=Path(path).read_bytes(),
                         settings=resolve_flow_settings(json.loads(fit_record.read_text())["settings"]))
    return load_model(path)


item = next(d for d in load_datasets(Path(os.environ.get("CELLMAP_DATA", "../shared/data"))) if d["image"] == "set1")
image = np.pad(item["data"], [(0, 1024 - item["data"].shape[0]), (0, 1024 - item["data"].shape[1])], mode="reflect")
configs = {}
for label, path in specs:
    model = read(path)
    for flips in (0, 2, 4, 8):
        configs[(label, flips)] = FlowModel(onnx=model.onnx, settings={**model.settings, "test_time_flips": float(flips)})
for model in configs.values():
    segment_learned(image, pixel_size_um=item["pixel_size_um"], model=model, n_jobs=2)
times = {key: [] for key in configs}
loads = []
for _ in range(repeats):
    for key, model in configs.items():
        start = time.perf_counter()
        segment_learned(image, pixel_size_um=item["pixel_size_um"], model=model, n_jobs=2)
        times[key].append(time.perf_counter() - start)
    loads.append(os.getloadavg()[0])
base = float(np.median(times[(specs[0][0], 4)]))
rows = [dict(model=label, flips=flips, wall_s_median=round(float(np.median(v)), 3),
             ratio_to_first_at_4_flips=round(float(np.median(v)) / base, 2), repeats=repeats,
             load_1min_median=round(float(np.median(loads)), 2)) for (label, flips), v in times.items()]
with out.open("w", newline="") as fh:
    w = csv.DictWriter(fh, fieldnames=list(rows[0])); w.writeheader(); w.writerows(rows)
for r in rows:
    print(r)
