"""Two phase models against each other, in one command: held-out accuracy and inference time (issue 13).

    python docs/benchmarks/segmentation_ship_check.py OLD.onnx NEW.onnx [--data-dir ../shared/data]
        [--repeats 5] [--out docs/benchmarks/segmentation_ship_check.json]

Accuracy: each model segments the three held-out Usiigaci sets (``DATA_DIR/usiigaci``) once with its own
stored settings, scored by the bench's scorer (centroid F1, AP@0.5, DSB mean). Nothing is chosen here: the
models come in trained and tuned on usiigaci-train only, so this is the one held-out figure of each.

Speed: held-out set1 (1022 x 1024) reflected to 1024 x 1024; one warm-up per model, then ``--repeats``
rounds that run OLD then NEW (2 threads), so that the load of a shared machine falls on both; medians of
wall and CPU time (all threads of this process), their ratio NEW / OLD and the 1-minute load.
"""

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from cellmap.bench.segmentation import _score_learned, load_datasets
from cellmap.core.atomicio import write_text_atomic
from cellmap.segmentation_learned import load_model, segment_learned


def held_out_scores(model, items: list[dict]) -> dict:
    """Per-image rows and means of one model on the held-out images."""
    rows = _score_learned(model, items)
    means = {k: round(float(np.mean([r[k] for r in rows])), 4) for k in ("centroid_f1", "ap50", "dsb_mean")}
    return {"images": [{k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()} for r in rows],
            "mean": means}


def interleaved_times(models: dict, image: np.ndarray, *, pixel_size_um: float, repeats: int) -> dict:
    """Median wall / CPU seconds of :func:`segment_learned` per model, the models run in turn each round."""
    for model in models.values():   # warm-up: the network is parsed on first use
        segment_learned(image, pixel_size_um=pixel_size_um, model=model, n_jobs=2)
    samples = {name: [] for name in models}
    for _ in range(repeats):
        for name, model in models.items():
            start, start_cpu = time.perf_counter(), time.process_time()
            segment_learned(image, pixel_size_um=pixel_size_um, model=model, n_jobs=2)
            samples[name].append((time.perf_counter() - start, time.process_time() - start_cpu,
                                  os.getloadavg()[0]))
    return {name: {"wall_s_median": round(float(np.median([s[0] for s in v])), 3),
                   "cpu_s_median": round(float(np.median([s[1] for s in v])), 3),
                   "load_1min_median": round(float(np.median([s[2] for s in v])), 2), "repeats": repeats}
            for name, v in samples.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("old")
    parser.add_argument("new")
    parser.add_argument("--data-dir", default="../shared/data")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", default=str(Path(__file__).with_name("segmentation_ship_check.json")))
    args = parser.parse_args()
    models = {"old": load_model(args.old), "new": load_model(args.new)}
    items = [i for i in load_datasets(Path(args.data_dir)) if i["dataset"] == "usiigaci"]
    if not items:
        sys.exit(f"error: no held-out Usiigaci images under {args.data_dir}/usiigaci")
    result = {"models": {name: {"path": args.old if name == "old" else args.new,
                                "sha256": m.metadata.get("model_sha256"), "version": m.metadata.get("version"),
                                "settings": m.settings} for name, m in models.items()}}
    result["held_out"] = {name: held_out_scores(m, items) for name, m in models.items()}
    set1 = next(i for i in items if i["image"] == "set1")
    rows, cols = set1["data"].shape
    image = np.pad(set1["data"], ((0, max(1024 - rows, 0)), (0, max(1024 - cols, 0))), mode="reflect")
    result["speed_1024"] = {"image": f"set1 reflected to {image.shape[0]} x {image.shape[1]}",
                            **interleaved_times(models, image, pixel_size_um=set1["pixel_size_um"],
                                                repeats=args.repeats)}
    speed = result["speed_1024"]
    result["speed_1024"]["new_over_old"] = {
        "wall": round(speed["new"]["wall_s_median"] / speed["old"]["wall_s_median"], 2),
        "cpu": round(speed["new"]["cpu_s_median"] / speed["old"]["cpu_s_median"], 2)}
    write_text_atomic(args.out, json.dumps(result, indent=2) + "\n")
    for name in models:
        m = result["held_out"][name]["mean"]
        s = speed[name]
        print(f"{name}: held-out centroid F1 {m['centroid_f1']:.3f}, AP@0.5 {m['ap50']:.3f}, DSB {m['dsb_mean']:.3f}; "
              f"1024 x 1024: {s['wall_s_median']:.2f} s wall, {s['cpu_s_median']:.2f} s CPU (load {s['load_1min_median']})")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
