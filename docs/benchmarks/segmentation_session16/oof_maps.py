"""Out-of-fold maps: each usiigaci-train image through the fold network that never saw it (4 flips)."""
import json, sys
from pathlib import Path
import numpy as np
from cellmap.bench.segmentation import load_training_set, cross_validation_folds
from cellmap.segmentation_flows import FlowModel, resolve_flow_settings, predict_flow_maps

fits = Path(sys.argv[1]); out = Path(sys.argv[2]); out.mkdir(exist_ok=True)
items = load_training_set(Path(__import__('os').environ.get('CELLMAP_DATA', '../shared/data')))
folds = cross_validation_folds(len(items))
for k, test in enumerate(folds):
    meta = json.loads((fits / f"flows-fold{k}.json").read_text())
    model = FlowModel(onnx=(fits / f"flows-fold{k}.onnx").read_bytes(), settings=resolve_flow_settings(meta["settings"]))
    for i in test:
        it = items[i]
        maps = predict_flow_maps(it["data"], pixel_size_um=it["pixel_size_um"], model=model)
        np.savez_compressed(out / f"{it['image']}.npz", maps=maps.astype(np.float32), truth=it["truth"], fold=k)
        print(k, it["image"], flush=True)
