"""Session 14 (lead): self-checks of flows.py (run: python check_flows.py): the heat flow points to one sink per
cell, the turned maps equal the maps of the turned labels, and following the true flow recovers touching cells."""
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from flows import heat_flows, labels_from_flows, transform_maps  # noqa: E402

labels = np.zeros((40, 50), int)
labels[5:15, 3:40] = 1            # elongated
labels[15:30, 10:22] = 2          # touching 1 below
yy, xx = np.mgrid[:40, :50]
labels[(yy - 28) ** 2 + (xx - 38) ** 2 < 49] = 3   # disc
flows = heat_flows(labels)
assert np.allclose(np.hypot(*flows)[labels > 0], 1, atol=1e-4)
for k in range(4):
    for mirror in (False, True):
        moved = np.rot90(labels, k)
        moved = moved[:, ::-1] if mirror else moved
        want = heat_flows(np.ascontiguousarray(moved))
        got = transform_maps(np.concatenate([(labels > 0)[None].astype(np.float32), flows]), k, mirror)[1:]
        agree = float(np.mean(np.sum(want * got, axis=0)[moved > 0] > 0.9))
        assert agree > 0.9, (k, mirror, agree)
maps = np.concatenate([(labels > 0)[None].astype(np.float32), flows])
found = labels_from_flows(maps, {"min_area_um2": 1.0})
from cellmap.metrics import evaluate  # noqa: E402
score = evaluate(found, labels)
assert score["centroid_f1"] == 1.0 and score["ap50"] == 1.0, score
print("flows checks passed", score["n_pred"], "cells")
