"""session 16's train_fold.py with a U-Net of LEVELS poolings (the package's has 3) and inputs padded to a
multiple of 2**LEVELS.

    python train_fold_levels.py LEVELS FOLD SETTINGS_JSON TRAIN_JSON OUT [SEED]

The package's U-Net and padding take the levels and the multiple as arguments (3 and 8 by default).
"""
import functools, runpy, sys
from pathlib import Path
import cellmap.training_cnn as tc
import cellmap.segmentation_flows as sf

levels = int(sys.argv[1])
multiple = 2 ** levels
tc._build_unet = functools.partial(tc._build_unet, levels=levels)
tc.export_onnx = functools.partial(tc.export_onnx, size_multiple=multiple)
sf.run_flow_network = functools.partial(sf.run_flow_network, size_multiple=multiple)
sys.argv = ["train_fold.py"] + sys.argv[2:]
runpy.run_path(str(Path(__file__).parents[1] / "segmentation_session16" / "train_fold.py"), run_name="__main__")
