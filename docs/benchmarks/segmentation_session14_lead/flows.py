"""Session 14 (lead): a Cellpose-style flow representation for the phase-contrast U-Net (trial code, not the package).

The same U-Net as :mod:`cellmap.training_cnn` (8 base channels, three poolings), the same network input
(:func:`cellmap.segmentation_cnn.network_input`: 1.5 µm grid, flattened, percentile-scaled) and the same
training loop (AdamW, one-cycle schedule, random 128 px crops with flips, rotations, gain, noise and blur),
but three output maps:

* the foreground logit (binary cross-entropy, as the shipped network's first map);
* the flow: per cell pixel, the unit vector (dy, dx) along the gradient of the cell's own heat map, heat
  diffused inside the cell from its medoid (Cellpose, Stringer et al. 2021), times 5, learnt by mean squared
  error (halved, as Cellpose does); 0 in the background.

Why the heat map and not the gradient of the distance transform (Omnipose): the heat flow has one sink per cell
(its medoid), so the end points of the pixels that follow it form one compact cluster per cell, and grouping is
a histogram of end points cut into connected clusters. The distance gradient points at the medial axis, so an
elongated cell's pixels end on a line that must be clustered as a skeleton (Omnipose needs DBSCAN-like
grouping), and the field flips sign across the axis, a discontinuity the small network must learn.

Inference (numpy/OpenCV only; the network through ``cv2.dnn``): the maps averaged over the 4 rotations (the
flow's components rotated back with the maps), foreground = p > ``foreground_threshold``; every foreground
pixel follows the flow by ``flow_steps`` Euler steps (bilinear flow, ``cv2.remap``); end points are binned, the
bins holding at least ``min_bin_count`` end points are dilated by ``cluster_radius_px`` and cut into connected
clusters; each pixel takes its end point's cluster; clusters smaller than ``min_area_um2`` are dropped, and
(``min_mean_foreground`` > 0) those whose mean foreground probability is lower than that.
"""
from __future__ import annotations

import math

import cv2
import numpy as np
from scipy import ndimage as ndi

FLOW_SCALE = 5.0

#: Post-processing settings of a flow model (lengths on the working grid unless said).
FLOW_DEFAULTS = {"foreground_threshold": 0.5, "flow_steps": 200, "cluster_radius_px": 2, "min_bin_count": 1,
                 "min_area_um2": 100.0, "test_time_flips": 4, "working_pixel_um": 1.5,
                 "min_mean_foreground": 0.0}


# ------------------------------------------------------------------------------------------------ targets


def heat_flows(labels: np.ndarray) -> np.ndarray:
    """(2, P, Q) float32: per cell pixel the unit vector (dy, dx) up the gradient of the cell's heat map
    (Cellpose's ``masks_to_flows``: heat injected at the medoid, averaged over the 3x3 neighbourhood inside the
    cell for 2 (h + w) iterations); 0 in the background and in one-pixel cells."""
    labels = np.asarray(labels)
    out = np.zeros((2,) + labels.shape, np.float32)
    for k, box in enumerate(ndi.find_objects(labels), start=1):
        if box is None:
            continue
        r0, r1 = max(box[0].start - 1, 0), min(box[0].stop + 1, labels.shape[0])
        c0, c1 = max(box[1].start - 1, 0), min(box[1].stop + 1, labels.shape[1])
        mask = np.pad(labels[r0:r1, c0:c1] == k, 1)   # a zero rim, so neighbours never wrap
        ys, xs = np.nonzero(mask)
        if len(ys) < 2:
            continue
        ym, xm = np.median(ys), np.median(xs)
        i = int(np.argmin((ys - ym) ** 2 + (xs - xm) ** 2))
        cy, cx = ys[i], xs[i]
        heat = np.zeros(mask.shape, np.float64)
        h, w = mask.shape
        for _ in range(2 * (h + w)):
            heat[cy, cx] += 1.0
            s = (heat[ys - 1, xs - 1] + heat[ys - 1, xs] + heat[ys - 1, xs + 1] + heat[ys, xs - 1] + heat[ys, xs]
                 + heat[ys, xs + 1] + heat[ys + 1, xs - 1] + heat[ys + 1, xs] + heat[ys + 1, xs + 1])
            heat[ys, xs] = s / 9.0
        heat = np.log1p(heat)
        dy = heat[ys + 1, xs] - heat[ys - 1, xs]
        dx = heat[ys, xs + 1] - heat[ys, xs - 1]
        norm = np.sqrt(dy * dy + dx * dx) + 1e-20
        oy, ox = ys - 1 + r0, xs - 1 + c0
        out[0, oy, ox] = dy / norm
        out[1, oy, ox] = dx / norm
    return out


def prepare_flow_pair(image, labels, *, pixel_size_um: float, settings: dict):
    """The network input and its (3, P, Q) target (foreground, FLOW_SCALE * dy, FLOW_SCALE * dx) and the
    instance labels on the working grid."""
    from cellmap.segmentation_cnn import network_input
    from cellmap.segmentation_learned import resample_labels

    x = network_input(image, pixel_size_um=pixel_size_um, settings=settings)
    small = resample_labels(np.asarray(labels), x.shape)
    target = np.concatenate([(small > 0).astype(np.float32)[None], FLOW_SCALE * heat_flows(small)])
    return x, target, small


# ------------------------------------------------------------------------------------------------ geometry


def rotate_vectors(vy, vx, k: int):
    """The components of vectors of an array turned by ``np.rot90(a, k)`` (axes 0, 1): one quarter turn maps
    a displacement (dy, dx) to (-dx, dy)."""
    for _ in range(k % 4):
        vy, vx = -vx, vy
    return vy, vx


def transform_maps(maps: np.ndarray, k: int, mirror: bool) -> np.ndarray:
    """``maps`` (foreground, dy, dx) as the maps of the image ``np.rot90(image, k)`` then mirrored left-right
    (``[:, ::-1]``) if ``mirror``: the arrays moved, and the flow's components turned with them."""
    m = np.rot90(maps, k, axes=(1, 2))
    vy, vx = rotate_vectors(m[1], m[2], k)
    m = np.stack([m[0], vy, vx])
    if mirror:
        m = m[:, :, ::-1] * np.array([1.0, 1.0, -1.0], np.float32)[:, None, None]
    return np.ascontiguousarray(m, dtype=np.float32)


def augment_flow(x, y, rng, crop: int):
    """:func:`cellmap.training_cnn._augment` (the same random draws in the same order) with the flow's
    components turned and mirrored with the crop."""
    from cellmap.training_cnn import _augment

    return _augment(x, y, rng, crop, turn_target=transform_maps)


# ------------------------------------------------------------------------------------------------ training


def fit_flow_network(pairs, *, seed: int = 0, steps: int = 1200, batch: int = 8, crop: int = 128, base: int = 8,
                     learning_rate: float = 3e-3, weight_decay: float = 1e-4, threads: int = 1, progress=None):
    """The shipped loop (:func:`cellmap.training_cnn._fit_member`) on the flow targets; returns ONNX bytes and
    the final running loss."""
    import torch

    from cellmap.training_cnn import _build_unet, export_onnx

    torch.set_num_threads(int(threads))
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True)
    rng = np.random.default_rng([seed, 1])
    net = _build_unet(torch, base, 3).to(memory_format=torch.channels_last)
    optimiser = torch.optim.AdamW(net.parameters(), lr=learning_rate, weight_decay=weight_decay)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, max_lr=learning_rate, total_steps=steps, pct_start=0.1)
    weights = np.array([p[0].size for p in pairs], float)
    weights /= weights.sum()
    net.train()
    running = math.nan
    for step in range(steps):
        chosen = rng.choice(len(pairs), size=batch, p=weights)
        xs, ys = zip(*(augment_flow(pairs[k][0], pairs[k][1], rng, crop) for k in chosen))
        x = torch.from_numpy(np.stack(xs)[:, None]).to(memory_format=torch.channels_last)
        y = torch.from_numpy(np.stack(ys))
        out = net(x)
        loss = (torch.nn.functional.binary_cross_entropy_with_logits(out[:, 0], y[:, 0])
                + 0.5 * torch.nn.functional.mse_loss(out[:, 1:], y[:, 1:]))
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()
        value = float(loss.detach())
        running = value if math.isnan(running) else 0.95 * running + 0.05 * value
        if progress and ((step + 1) % 50 == 0 or step + 1 == steps):
            progress(step + 1, steps, f"loss {running:.4f}")
    net = net.to(memory_format=torch.contiguous_format).eval()
    onnx, difference = export_onnx(torch, net)
    return onnx, running, difference


# ------------------------------------------------------------------------------------------------ inference


def raw_maps(net, x: np.ndarray) -> np.ndarray:
    """(foreground probability, dy, dx) for a working-grid input ``x`` (padded to a multiple of 8)."""
    rows, cols = x.shape
    pad_r, pad_c = (-rows) % 8, (-cols) % 8
    padded = np.pad(x, ((0, pad_r), (0, pad_c)), mode="reflect") if (pad_r or pad_c) else x
    net.setInput(np.ascontiguousarray(padded[None, None], dtype=np.float32))
    out = np.asarray(net.forward(), np.float32)[0, :, :rows, :cols]
    return np.stack([1.0 / (1.0 + np.exp(-out[0])), out[1] / FLOW_SCALE, out[2] / FLOW_SCALE])


def flow_maps(net, x: np.ndarray, flips: int = 4) -> np.ndarray:
    """The maps averaged over ``flips`` (0/1, 2, 4 or 8) orientations of the input, each turned back (the
    flow's components too)."""
    from cellmap.segmentation_cnn import _orientation

    if flips <= 1:
        return raw_maps(net, x)
    total = None
    for j in range(flips):
        k, mirror = _orientation(j, flips)
        view = np.ascontiguousarray(np.rot90(x[:, ::-1] if mirror else x, k))
        m = raw_maps(net, view)
        # back: undo the rotation (turn by -k), then the mirror
        m = transform_maps(m, -k, False)
        if mirror:
            m = transform_maps(m, 0, True)
        total = m if total is None else total + m
    return total / flips


def follow_flows(flow: np.ndarray, foreground: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """End points (rows, cols; float32) of every foreground pixel after ``steps`` Euler steps along ``flow``
    (bilinear; points held inside the image)."""
    rows, cols = foreground.shape
    ys, xs = np.nonzero(foreground)
    n = len(ys)
    width = 1024   # the points as a (-1, 1024) image: cv2.remap takes fewer than 32767 columns
    pad = (-n) % width
    py = np.pad(ys.astype(np.float32), (0, pad)).reshape(-1, width)
    px = np.pad(xs.astype(np.float32), (0, pad)).reshape(-1, width)
    fy = np.ascontiguousarray(flow[0] * foreground, np.float32)
    fx = np.ascontiguousarray(flow[1] * foreground, np.float32)
    for _ in range(int(steps)):
        dy = cv2.remap(fy, px, py, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        dx = cv2.remap(fx, px, py, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        py = np.clip(py + dy, 0, rows - 1)
        px = np.clip(px + dx, 0, cols - 1)
    return py.ravel()[:n], px.ravel()[:n]


def labels_from_flows(maps: np.ndarray, settings: dict, *, ends=None) -> np.ndarray:
    """Instances on the working grid from (foreground probability, dy, dx) maps (see the module text)."""
    s = {**FLOW_DEFAULTS, **settings}
    foreground = maps[0] > s["foreground_threshold"]
    shape = foreground.shape
    if not foreground.any():
        return np.zeros(shape, np.int32)
    py, px = follow_flows(maps[1:], foreground, s["flow_steps"]) if ends is None else ends
    by, bx = np.rint(py).astype(np.int64), np.rint(px).astype(np.int64)
    counts = np.bincount(by * shape[1] + bx, minlength=shape[0] * shape[1]).reshape(shape)
    occupied = (counts >= s["min_bin_count"]).astype(np.uint8)
    r = int(s["cluster_radius_px"])
    if r > 0:
        occupied = cv2.dilate(occupied, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
    _, clusters = cv2.connectedComponents(occupied, connectivity=8)
    labels = np.zeros(shape, np.int32)
    ys, xs = np.nonzero(foreground)
    labels[ys, xs] = clusters[by, bx]
    area = np.bincount(labels.ravel())
    keep = area >= s["min_area_um2"] / s["working_pixel_um"] ** 2
    if s["min_mean_foreground"] > 0:   # faint blobs (the shipped recipe's seed threshold rejects them)
        mean_p = np.bincount(labels.ravel(), weights=maps[0].ravel(), minlength=len(area)) / np.maximum(area, 1)
        keep &= mean_p >= s["min_mean_foreground"]
    keep[0] = False
    new_id = np.zeros(len(area), np.int32)
    new_id[keep] = np.arange(1, int(keep.sum()) + 1, dtype=np.int32)
    return new_id[labels]


def segment_flows(image, *, pixel_size_um: float, net, settings: dict) -> np.ndarray:
    """Full-size labels of ``image`` (the shipped input scaling; ``net`` a ``cv2.dnn`` network)."""
    from cellmap.segmentation_cnn import CNN_DEFAULTS, network_input
    from cellmap.segmentation_learned import resample_labels

    s = {**FLOW_DEFAULTS, **settings}
    x = network_input(image, pixel_size_um=pixel_size_um, settings=CNN_DEFAULTS)
    maps = flow_maps(net, x, int(s["test_time_flips"]))
    return resample_labels(labels_from_flows(maps, s), np.asarray(image).shape).astype(np.int32)
