"""Session 14 (lead): wall and CPU time of segmenting one 1024 x 1024 image (a usiigaci-train field, reflected to
1024 x 1024) with a flow fit and with the shipped model, in one command, 2 OpenCV threads, median of REPEATS after
a warm-up (INTERLEAVE=1: the two alternated).

    .venv/bin/python docs/benchmarks/segmentation_session14_lead/timing.py /tmp/flow14/F1200_fold0_seed0 [REPEATS]
"""
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from flows import flow_maps, follow_flows, labels_from_flows  # noqa: E402

from cellmap.imageio import read_image  # noqa: E402
from cellmap.segmentation_cnn import CNN_DEFAULTS, network_input  # noqa: E402
from cellmap.segmentation_learned import load_model, resample_labels, segment_learned  # noqa: E402

stem = Path(sys.argv[1])
repeats = int(sys.argv[2]) if len(sys.argv) > 2 else 5
settings = json.loads(stem.with_suffix(".json").read_text())["settings"]
net = cv2.dnn.readNetFromONNX(str(stem.with_suffix(".onnx")))
image = read_image(Path("/work/shared/data/usiigaci-train/set2/raw.tif"), pixel_size_um=0.87).data
image = np.pad(image, [(0, max(0, 1024 - image.shape[0])), (0, max(0, 1024 - image.shape[1]))], mode="reflect")[:1024, :1024]
cv2.setNumThreads(2)
shipped = load_model()


def timed(fn):
    fn()
    walls, cpus = [], []
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return float(np.median(walls)), float(np.median(cpus))


def flow_parts():
    x = network_input(image, pixel_size_um=0.87, settings=CNN_DEFAULTS)
    t = time.perf_counter()
    maps = flow_maps(net, x, 4)
    t_net = time.perf_counter() - t
    t = time.perf_counter()
    ends = follow_flows(maps[1:], maps[0] > settings["foreground_threshold"], settings["flow_steps"])
    t_follow = time.perf_counter() - t
    t = time.perf_counter()
    labels = resample_labels(labels_from_flows(maps, settings, ends=ends), image.shape)
    return t_net, t_follow, time.perf_counter() - t, labels


def flows_all():
    flow_parts()


def ship():
    segment_learned(image, pixel_size_um=0.87, model=shipped, n_jobs=2)


parts = [flow_parts()[:3] for _ in range(repeats)]
if os.environ.get("INTERLEAVE"):   # the two methods alternated, one run each per repeat (the machine's load drifts)
    flows_all(), ship()
    runs = {"flows": [], "shipped": []}
    for _ in range(repeats):
        for key, fn in (("flows", flows_all), ("shipped", ship)):
            w, c = time.perf_counter(), time.process_time()
            fn()
            runs[key].append((time.perf_counter() - w, time.process_time() - c))
    (flow_wall, flow_cpu), (ship_wall, ship_cpu) = (tuple(np.median(np.array(runs[k]), axis=0)) for k in ("flows", "shipped"))
else:
    flow_wall, flow_cpu = timed(flows_all)
    ship_wall, ship_cpu = timed(ship)
net_s, follow_s, group_s = (float(np.median([p[k] for p in parts])) for k in range(3))
print(json.dumps({"image": "usiigaci-train set2 reflected to 1024 x 1024", "threads": 2, "repeats": repeats,
                  "load_1min": os.getloadavg()[0], "flows_wall_s": round(flow_wall, 3), "flows_cpu_s": round(flow_cpu, 3),
                  "flows_network_4_flips_s": round(net_s, 3), "flows_following_s": round(follow_s, 3),
                  "flows_grouping_s": round(group_s, 3), "shipped_wall_s": round(ship_wall, 3),
                  "shipped_cpu_s": round(ship_cpu, 3)}, indent=1))
