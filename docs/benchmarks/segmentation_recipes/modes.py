"""Failure modes: per true cell, the predicted object covering most of it; merges = predicted objects that are
the main cover (>50 % of the true cell) of >= 2 true cells; splits = true cells with >= 2 predicted objects each
covering > 25 % of it; misses = true cells < 50 % covered by any one predicted object."""
import sys, numpy as np
from pathlib import Path
from cellmap.imageio import read_image
from cellmap.bench.segmentation import read_ground_truth
from cellmap.segmentation_learned import load_model, segment_learned
model = load_model(sys.argv[1]) if len(sys.argv) > 1 and sys.argv[1].endswith(".onnx") else load_model()
sets = [a for a in sys.argv[1:] if not a.endswith(".onnx")]
for s in sets:
    ds, name = s.split("/")
    p = Path("/work/shared/data", ds, name, "raw.tif")
    im = read_image(p, pixel_size_um=0.87).data
    t = read_ground_truth(p.parent / "instances_ids.png")
    lab = segment_learned(im, pixel_size_um=0.87, model=model, n_jobs=1)
    nt, npred = t.max() + 1, lab.max() + 1
    joint = np.bincount(t.ravel().astype(np.int64) * npred + lab.ravel(), minlength=nt * npred).reshape(nt, npred)
    area_t = joint.sum(1)
    cover = joint[1:, 1:] / np.maximum(area_t[1:, None], 1)
    main = cover.argmax(1); main_frac = cover.max(1)
    misses = int((main_frac < 0.5).sum())
    covered = main[main_frac >= 0.5]
    merges = int((np.bincount(covered, minlength=npred - 1) >= 2).sum())
    merged_cells = int(sum(c for c in np.bincount(covered) if c >= 2))
    splits = int(((cover > 0.25).sum(1) >= 2).sum())
    fg_pred_no_truth = int(((joint[0, 1:] / np.maximum(joint[:, 1:].sum(0), 1)) > 0.7).sum())
    print(f"{s:22s} true {nt-1:4d} pred {npred-1:4d} misses {misses:3d} merged-objects {merges:3d} (cells in them {merged_cells:3d}) splits {splits:3d} false {fg_pred_no_truth:3d}")
