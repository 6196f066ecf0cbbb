"""What wider flow networks would cost: for 8, 16 and 32 base channels (the package's U-Net, untrained: the
arithmetic does not depend on the weights), the cv2.dnn forward pass on a 1024 x 1024 image's working grid
(1.5 um at 0.87 um/px), and one training step (batch 8, 128 px crops, Adam) with torch; medians of REPEATS
rounds that run every width in turn, and ratios to 8 channels.

    python width_cost.py OUT.csv [--repeats N] [--threads T]
"""
import csv, os, sys, time
import numpy as np
from cellmap.segmentation_flows import FlowModel, run_flow_network
from cellmap.training_cnn import _build_unet, export_onnx, import_torch

args = sys.argv[1:]
repeats = int(args[args.index("--repeats") + 1]) if "--repeats" in args else 5
threads = int(args[args.index("--threads") + 1]) if "--threads" in args else 2
torch = import_torch()
torch.set_num_threads(threads)
torch.manual_seed(0)
side = round(1024 * 0.87 / 1.5)
x = np.random.default_rng(0).normal(size=(side, side)).astype(np.float32)
crops = torch.from_numpy(np.random.default_rng(1).normal(size=(8, 1, 128, 128)).astype(np.float32))
target = torch.zeros(8, 3, 128, 128)
nets, models, optimisers = {}, {}, {}
for base in (8, 16, 32):
    nets[base] = _build_unet(torch, base, 3).eval()
    models[base] = FlowModel(onnx=export_onnx(torch, nets[base], raw=True)[0], settings={})
    nets[base].train()
    optimisers[base] = torch.optim.AdamW(nets[base].parameters(), lr=1e-3)


def step(base):
    out = nets[base](crops)
    loss = torch.nn.functional.mse_loss(out, target)
    optimisers[base].zero_grad(); loss.backward(); optimisers[base].step()


for base in nets:   # warm-up
    run_flow_network(models[base], x); step(base)
forward, train, loads = {b: [] for b in nets}, {b: [] for b in nets}, []
for _ in range(repeats):
    for base in nets:
        t0 = time.perf_counter(); run_flow_network(models[base], x); forward[base].append(time.perf_counter() - t0)
        t0 = time.perf_counter(); step(base); train[base].append(time.perf_counter() - t0)
    loads.append(os.getloadavg()[0])
rows = [dict(base_channels=b, n_parameters=sum(p.numel() for p in nets[b].parameters()),
             forward_1024_s=round(float(np.median(forward[b])), 3),
             forward_ratio_to_8=round(float(np.median(forward[b]) / np.median(forward[8])), 2),
             train_step_s=round(float(np.median(train[b])), 3),
             train_ratio_to_8=round(float(np.median(train[b]) / np.median(train[8])), 2),
             train_1200_steps_min=round(1200 * float(np.median(train[b])) / 60, 1),
             threads=threads, repeats=repeats, load_1min_median=round(float(np.median(loads)), 2)) for b in nets]
with open(args[0], "w", newline="") as fh:
    w = csv.DictWriter(fh, fieldnames=list(rows[0])); w.writeheader(); w.writerows(rows)
for r in rows:
    print(r)
