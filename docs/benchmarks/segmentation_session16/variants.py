"""Alternative instance extraction on out-of-fold maps: Cellpose-style seeds (local maxima of the end-point
histogram, grown over well-visited bins) and the flow-error filter."""
import itertools, sys
from pathlib import Path
from multiprocessing import Pool
import numpy as np
import cv2
from scipy import ndimage as ndi
from skimage.segmentation import watershed
from cellmap.segmentation_flows import resolve_flow_settings, follow_flows, labels_from_flows
from cellmap.segmentation_learned import resample_labels
from cellmap.training_flows import heat_flows
from cellmap.metrics import evaluate
cv2.setNumThreads(1)
PX = 1.5

def seeded(maps, fg, ends, *, min_count, grow, reach=5):
    shape = fg.shape
    py, px = ends
    by, bx = np.rint(py).astype(int), np.rint(px).astype(int)
    counts = np.bincount(by * shape[1] + bx, minlength=shape[0] * shape[1]).reshape(shape).astype(float)
    hmax = ndi.maximum_filter(counts, size=5)
    seeds = (counts >= hmax) & (counts > min_count)
    markers, n = ndi.label(seeds, structure=np.ones((3, 3)))
    near = ndi.distance_transform_edt(~seeds) <= reach
    region = watershed(-counts, markers, mask=(counts > grow) & near | seeds)
    lab = np.zeros(shape, np.int32)
    ys, xs = np.nonzero(fg)
    lab[ys, xs] = region[by, bx]
    return lab

def label_stats(maps, lab):
    n = lab.max() + 1
    area = np.bincount(lab.ravel(), minlength=n)
    mp = np.bincount(lab.ravel(), weights=maps[0].ravel(), minlength=n) / np.maximum(area, 1)
    err = np.zeros(n)
    if n > 1:
        mf = heat_flows(lab)
        for c in range(2):
            err += np.bincount(lab.ravel(), weights=((mf[c] - maps[1 + c]) ** 2).ravel(), minlength=n)
        err /= np.maximum(area, 1)
    return area, mp, err

def keep_only(lab, keep):
    keep = keep.copy(); keep[0] = False
    new = np.zeros(len(keep), np.int32); new[keep] = np.arange(1, keep.sum() + 1)
    return new[lab]

CLUSTER = [("dilate", r) for r in (1, 2)] + [("seeds", (mc, g)) for mc in (3, 10) for g in (1, 2)]
FG = (0.4, 0.5)
AREA = (100.0, 200.0, 300.0, 400.0)
MEAN = (0.0, 0.7)
FE = (None, 0.4, 0.8)

def one(path):
    d = np.load(path); maps, truth, fold = d["maps"], d["truth"], int(d["fold"])
    rows = []
    small = resample_labels(truth, maps.shape[1:])
    for fgt in FG:
        fg = maps[0] > fgt
        ends = follow_flows(maps[1:], fg, 200)
        for kind, p in CLUSTER:
            if kind == "dilate":
                raw = labels_from_flows(maps, resolve_flow_settings(dict(foreground_threshold=fgt, cluster_radius_px=p, min_area_um2=0)), ends=ends)
            else:
                raw = seeded(maps, fg, ends, min_count=p[0], grow=p[1])
            a, mp, err = label_stats(maps, raw)
            for area, mean, fe in itertools.product(AREA, MEAN, FE):
                keep = (a >= area / PX ** 2) & (mp >= mean) & ((err <= fe) if fe is not None else True)
                sc = evaluate(keep_only(raw, keep), small)
                rows.append(dict(image=Path(path).stem, fold=fold, fg=fgt, cluster=f"{kind}{p}", area=area, mean=mean,
                                 fe=-1 if fe is None else fe, f1=sc["centroid_f1"], ap=sc["ap50"], n_pred=sc["n_pred"], n_true=sc["n_true"]))
    return rows

if __name__ == "__main__":
    import pandas as pd
    paths = sorted(Path(sys.argv[1]).glob("*.npz"))
    with Pool(2) as pool:
        rows = sum(pool.map(one, paths), [])
    pd.DataFrame(rows).to_csv(sys.argv[2], index=False)
