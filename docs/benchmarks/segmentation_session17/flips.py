"""Out-of-fold F1 / AP@0.5 of kept fold fits at 0, 2, 4 and 8 test-time flips, each fit's own stored
post-processing (chosen at its own flips), on usiigaci-train only.

    python flips.py FITS_DIR OUT.csv [FOLD ...]
"""
import csv, json, os, sys
from pathlib import Path
from cellmap.bench.segmentation import load_training_set, cross_validation_folds
from cellmap.segmentation_flows import FlowModel, resolve_flow_settings, predict_flow_maps, labels_from_flows
from cellmap.segmentation_learned import resample_labels
from cellmap.metrics import evaluate

fits, out = Path(sys.argv[1]), Path(sys.argv[2])
items = load_training_set(Path(os.environ.get("CELLMAP_DATA", "../shared/data")))
folds = cross_validation_folds(len(items))
chosen = [int(f) for f in sys.argv[3:]] or range(len(folds))
rows = []
for k in chosen:
    meta = json.loads((fits / f"fold{k}.json").read_text())
    model = FlowModel(onnx=(fits / f"fold{k}.onnx").read_bytes(), settings=resolve_flow_settings(meta["settings"]))
    for i in folds[k]:
        it = items[i]
        for flips in (0, 2, 4, 8):
            maps = predict_flow_maps(it["data"], pixel_size_um=it["pixel_size_um"], model=model, test_time_flips=flips)
            sc = evaluate(resample_labels(labels_from_flows(maps, model.settings), it["truth"].shape), it["truth"])
            rows.append(dict(fold=k, image=it["image"], flips=flips, centroid_f1=round(sc["centroid_f1"], 4),
                             ap50=round(sc["ap50"], 4)))
        print(k, it["image"], [r["centroid_f1"] for r in rows[-4:]], flush=True)
with out.open("w", newline="") as fh:
    w = csv.DictWriter(fh, fieldnames=list(rows[0])); w.writeheader(); w.writerows(rows)
