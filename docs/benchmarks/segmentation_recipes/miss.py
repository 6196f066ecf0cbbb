import sys, numpy as np
from pathlib import Path
from cellmap.imageio import read_image
from cellmap.bench.segmentation import read_ground_truth
from cellmap.segmentation_learned import load_model, resample_labels
from cellmap.segmentation_cnn import predict_maps, labels_from_maps, network_input
model = load_model()
for s in sys.argv[1:]:
    ds, name = s.split("/")
    p = Path("/work/shared/data", ds, name, "raw.tif")
    im = read_image(p, pixel_size_um=0.87).data
    t = read_ground_truth(p.parent / "instances_ids.png")
    maps = predict_maps(im, pixel_size_um=0.87, model=model)
    lab = labels_from_maps(maps, settings=model.settings)
    ts = resample_labels(t, maps.shape[1:])
    fg = maps[0] > 0.5
    rows = []
    for k in range(1, ts.max() + 1):
        m = ts == k
        if not m.any(): continue
        ids, cnt = np.unique(lab[m], return_counts=True)
        best = cnt[ids > 0].max() / m.sum() if (ids > 0).any() else 0
        if best < 0.5:
            rows.append((k, m.sum() * 1.5**2, fg[m].mean(), maps[1][m].max()))
    rows = np.array(rows)
    print(s, "missed", len(rows), "area µm² median", np.median(rows[:, 1]), "fg frac median", np.round(np.median(rows[:, 2]), 2),
          "in fg >50%:", int((rows[:, 2] > 0.5).sum()), "ridge max median", np.round(np.median(rows[:, 3]), 2), "ridge>0.4:", int((rows[:, 3] > 0.4).sum()))
