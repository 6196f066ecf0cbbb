"""Faint-object criteria on out-of-fold maps: mean foreground (shipped) against a high percentile of it."""
import itertools, sys
from pathlib import Path
from multiprocessing import Pool
import numpy as np, cv2
from scipy import ndimage as ndi
from cellmap.segmentation_flows import resolve_flow_settings, follow_flows, labels_from_flows
from cellmap.segmentation_learned import resample_labels
from cellmap.metrics import evaluate
cv2.setNumThreads(1)
PX = 1.5
CRIT = [("mean", 0.0), ("mean", 0.7), ("mean", 0.8)] + [(f"q{q}", t) for q in (75, 90) for t in (0.8, 0.9, 0.95)] + [("max", t) for t in (0.9, 0.95, 0.98)]

def stats(p, lab, n):
    out = {}
    idx = np.arange(1, n)
    out["mean"] = np.concatenate([[0], ndi.mean(p, lab, idx)])
    out["max"] = np.concatenate([[0], ndi.maximum(p, lab, idx)])
    for q in (75, 90):
        out[f"q{q}"] = np.concatenate([[0], ndi.labeled_comprehension(p, lab, idx, lambda v: np.percentile(v, q), float, 0)])
    return out

def one(path):
    d = np.load(path); maps, truth, fold = d["maps"], d["truth"], int(d["fold"])
    small = resample_labels(truth, maps.shape[1:])
    rows = []
    for fgt in (0.4, 0.5):
        ends = follow_flows(maps[1:], maps[0] > fgt, 200)
        for r in (1.0, 2.0):
            raw = labels_from_flows(maps, resolve_flow_settings(dict(foreground_threshold=fgt, cluster_radius_px=r, min_area_um2=0)), ends=ends)
            n = raw.max() + 1
            area = np.bincount(raw.ravel(), minlength=n)
            st = stats(maps[0], raw, n)
            for a, (c, t) in itertools.product((100.0, 200.0, 300.0, 400.0), CRIT):
                keep = (area >= a / PX ** 2) & (st[c] >= t); keep[0] = False
                new = np.zeros(n, np.int32); new[keep] = np.arange(1, keep.sum() + 1)
                sc = evaluate(new[raw], small)
                rows.append(dict(image=Path(path).stem, fold=fold, fg=fgt, radius=r, area=a, crit=c, t=t, f1=sc["centroid_f1"], ap=sc["ap50"]))
    return rows

if __name__ == "__main__":
    import pandas as pd
    with Pool(1) as pool:
        rows = sum(pool.map(one, sorted(Path(sys.argv[1]).glob("*.npz"))), [])
    pd.DataFrame(rows).to_csv(sys.argv[2], index=False)
