"""Session 11 diagnosis: per test image of a kept fit, how many true cells have a seed of their own, share one
with a touching neighbour, have only a seed below the smallest seed area, or none (working grid).

    .venv/bin/python docs/benchmarks/segmentation_session11/seeds_diag.py FIT_DIR NAME
"""
import json, sys
from pathlib import Path
import numpy as np, cv2
from cellmap.bench.segmentation import learned_fits, load_training_set
from cellmap.segmentation_cnn import CnnModel, predict_maps, resolve_cnn_settings
from cellmap.segmentation_learned import resample_labels
from scipy import ndimage as ndi
fit_dir = Path(sys.argv[1]); name = sys.argv[2]
meta = json.loads((fit_dir / f"{name}.json").read_text())
model = CnnModel(onnx=(fit_dir / f"{name}.onnx").read_bytes(), settings=meta["settings"])
s = resolve_cnn_settings(meta["settings"])
items = load_training_set(Path("/work/shared/data"))
_, test = learned_fits(len(items))[meta["fit"]]
for k in test:
    maps = predict_maps(items[k]["data"], pixel_size_um=0.87, model=model)
    truth = resample_labels(items[k]["truth"], maps.shape[1:])
    fg = maps[0] > 0.5
    seeds = (maps[1] > s["seed_threshold"]) & fg
    if s["contact_threshold"] > 0:   # session 12: a network with a contact map cuts its seeds along it
        seeds &= maps[2] < s["contact_threshold"]
    n, comp, stats, _ = cv2.connectedComponentsWithStats(seeds.astype(np.uint8), connectivity=8)
    keep = stats[:, cv2.CC_STAT_AREA] >= s["min_seed_area_um2"] / 1.5**2
    # per true cell: how many kept seed comps have most of their pixels in it; how many comps touch it and others
    nt = truth.max(); own = np.zeros(nt + 1, int); shared = np.zeros(nt + 1, int); small = np.zeros(nt + 1, int)
    for c in range(1, n):
        t = truth[comp == c]
        vals, cnt = np.unique(t[t > 0], return_counts=True)
        if not len(vals): continue
        if not keep[c]:
            small[vals[np.argmax(cnt)]] += 1; continue
        big = vals[cnt >= 0.2 * cnt.sum()]
        if len(big) == 1: own[big[0]] += 1
        else: shared[big] += 1
    peak = ndi.maximum(maps[1], truth, np.arange(1, nt + 1))
    cells = np.arange(1, nt + 1)
    print(items[k]["image"], "cells", nt, "own seed", int((own[1:] >= 1).sum()), "several own", int((own[1:] >= 2).sum()),
          "seed shared w/ neighbour only", int(((own[1:] == 0) & (shared[1:] > 0)).sum()),
          "too-small seed only", int(((own[1:] == 0) & (shared[1:] == 0) & (small[1:] > 0)).sum()),
          "no seed", int(((own[1:] == 0) & (shared[1:] == 0) & (small[1:] == 0)).sum()),
          "median ridge peak of no-own-seed cells", round(float(np.median(peak[own[1:] == 0])) if (own[1:]==0).any() else -1, 2))
