"""train_fold.py with crops drawn in proportion to each training image's number of cells (crowded fields more)."""
import runpy, sys
import numpy as np
import cellmap.training_flows as tf

original = tf.fit_flow_network
def weighted(pairs, **kw):
    counts = [len(np.unique(p[2])) - 1 for p in pairs]
    return original(pairs, draw_weights=counts, **kw)
tf.fit_flow_network = weighted
sys.argv = ["train_fold.py"] + sys.argv[1:]
runpy.run_path(str(__import__("pathlib").Path(__file__).with_name("train_fold.py")), run_name="__main__")
