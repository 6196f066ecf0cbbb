"""Train one CV fold of the flow network with overridden settings; write the fit, its out-of-fold maps and
scores (full-size truth, the fit's own tuned settings).

    python train_fold.py FOLD SETTINGS_JSON TRAIN_JSON OUT [SEED [THREADS]]

SEED (default 0, session 16's fits) is the training seed; other seeds' files are tagged ``-seedS``. THREADS
(default 1, as every recorded fit) is torch's thread count.
"""
import json, sys, time
from pathlib import Path
import numpy as np
from cellmap.bench.segmentation import load_training_set, cross_validation_folds
from cellmap.segmentation_flows import FlowModel, predict_flow_maps, labels_from_flows
from cellmap.segmentation_learned import resample_labels
from cellmap.training_flows import prepare_flow_pair, fit_flow_network, resolve_flow_settings
from cellmap.metrics import evaluate

seed = int(sys.argv[5]) if len(sys.argv) > 5 else 0
threads = int(sys.argv[6]) if len(sys.argv) > 6 else 1
fold = int(sys.argv[1]); settings = json.loads(sys.argv[2]); train = json.loads(sys.argv[3]); out = Path(sys.argv[4])
tag = f"-seed{seed}" if seed else ""
out.mkdir(parents=True, exist_ok=True)
items = load_training_set(Path(__import__('os').environ.get('CELLMAP_DATA', '../shared/data')))
folds = cross_validation_folds(len(items))
test = set(folds[fold].tolist()); idx = [i for i in range(len(items)) if i not in test]
s = resolve_flow_settings(settings)
t0 = time.time()
pairs = [prepare_flow_pair(items[i]["data"], items[i]["truth"], pixel_size_um=items[i]["pixel_size_um"], settings=s) for i in idx]
t1 = time.time()
model = fit_flow_network(pairs, settings=s, seed=seed, train_settings=train, threads=threads)
t2 = time.time()
(out / f"fold{fold}{tag}.onnx").write_bytes(model.onnx)
rows = []
for i in sorted(test):
    it = items[i]
    maps = predict_flow_maps(it["data"], pixel_size_um=it["pixel_size_um"], model=model)
    np.savez_compressed(out / f"{it['image']}{tag}.npz", maps=maps, truth=it["truth"], fold=fold)
    lab = resample_labels(labels_from_flows(maps, model.settings), it["truth"].shape)
    sc = evaluate(lab, it["truth"])
    rows.append(dict(image=it["image"], f1=sc["centroid_f1"], ap=sc["ap50"], n_pred=sc["n_pred"], n_true=sc["n_true"]))
rec = dict(fold=fold, seed=seed, threads=threads, settings=model.settings, train=train, prepare_s=t1 - t0, fit_s=t2 - t1, final_loss=model.metadata["final_loss"],
           rows=rows, f1=float(np.mean([r["f1"] for r in rows])), ap=float(np.mean([r["ap"] for r in rows])))
(out / f"fold{fold}{tag}.json").write_text(json.dumps(rec, indent=1))
print(json.dumps({k: rec[k] for k in ("fold", "f1", "ap", "prepare_s", "fit_s")}))
