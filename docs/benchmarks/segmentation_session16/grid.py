"""Score post-processing settings on out-of-fold maps (full-size truth); leave-one-fold-out choice."""
import itertools, sys, json
from pathlib import Path
from multiprocessing import Pool
import numpy as np
from cellmap.segmentation_flows import resolve_flow_settings, follow_flows, labels_from_flows
from cellmap.segmentation_learned import resample_labels
from cellmap.metrics import evaluate
import cv2
cv2.setNumThreads(1)

GRID = {"foreground_threshold": (0.3, 0.4, 0.5, 0.6), "cluster_radius_px": (1.0, 2.0, 3.0),
        "min_area_um2": (100.0, 200.0, 300.0, 400.0), "min_mean_foreground": (0.0, 0.6, 0.7, 0.8)}

def one(path):
    d = np.load(path); maps, truth, fold = d["maps"], d["truth"], int(d["fold"])
    rows = []; ends = {}
    for values in itertools.product(*GRID.values()):
        s = resolve_flow_settings(dict(zip(GRID, values)))
        key = s["foreground_threshold"]
        if key not in ends:
            ends[key] = follow_flows(maps[1:], maps[0] > key, 200)
        lab = resample_labels(labels_from_flows(maps, s, ends=ends[key]), truth.shape)
        sc = evaluate(lab, truth)
        rows.append(dict(image=Path(path).stem, fold=fold, **dict(zip(GRID, values)),
                         f1=sc["centroid_f1"], ap=sc["ap50"], n_pred=sc["n_pred"], n_true=sc["n_true"]))
    return rows

if __name__ == "__main__":
    import pandas as pd
    paths = sorted(Path(sys.argv[1]).glob("*.npz"))
    with Pool(2) as pool:
        rows = sum(pool.map(one, paths), [])
    df = pd.DataFrame(rows); df.to_csv(sys.argv[2], index=False)
