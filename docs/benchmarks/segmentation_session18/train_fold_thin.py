"""session 16's train_fold.py with crops drawn more often from fields of thin cells: each training image's
weight is its number of pixels times (1 + 4 x the fraction of its cells with solidity below 0.7), from its
own labels (on usiigaci-train 0.03-0.50; set49, set48 and set19 highest).

    python train_fold_thin.py FOLD SETTINGS_JSON TRAIN_JSON OUT [SEED]
"""
import runpy, sys
from pathlib import Path
import numpy as np
from skimage.measure import regionprops
import cellmap.training_flows as tf

original = tf.fit_flow_network


def thin_weighted(pairs, **kw):
    weights = []
    for x, _, labels in pairs:
        solidity = np.array([p.solidity for p in regionprops(labels)])
        weights.append(x.size * (1.0 + 4.0 * float(np.mean(solidity < 0.7))))
    return original(pairs, draw_weights=weights, **kw)


tf.fit_flow_network = thin_weighted
sys.argv = ["train_fold.py"] + sys.argv[1:]
runpy.run_path(str(Path(__file__).parents[1] / "segmentation_session16" / "train_fold.py"), run_name="__main__")
