"""Training the flow network of :mod:`cellmap.segmentation_flows` (needs torch: ``cellmap[train]``).

The U-Net, input, crops, augmentation and schedule of :mod:`cellmap.training_cnn`, with three output maps:
the foreground logit (binary cross-entropy) and :data:`~cellmap.segmentation_flows.FLOW_SCALE` times the flow
(mean squared error, halved, as Cellpose), the flow's components turned and mirrored with each crop. After
training, the post-processing (foreground threshold, cluster radius, smallest area, faint-object filter) is
chosen on (at most 16 of) the training images, never on evaluation images. The same inputs, seed and thread
count give the same network.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Sequence

import numpy as np
from scipy import ndimage as ndi

from cellmap.core.progress import report
from cellmap.segmentation_flows import (FLOW_DEFAULTS, FLOW_SCALE, FlowModel, flow_maps, follow_flows,
                                        input_settings, labels_from_flows, resolve_flow_settings, transform_maps)

#: Training settings of the flow network (1200 steps: session 14's cross-validation, docs/benchmarks).
FLOW_TRAIN_DEFAULTS: dict[str, float] = {
    "base_channels": 8,
    "steps": 1200,
    "batch_size": 8,
    "crop_px": 128,
    "learning_rate": 3e-3,
    "weight_decay": 1e-4,
}

#: The post-processing settings tried by :func:`tune_flow_post_processing` (every combination).
FLOW_TUNING_GRID: dict[str, tuple] = {
    "foreground_threshold": (0.4, 0.5, 0.6),
    "cluster_radius_px": (2.0, 3.0, 4.0),
    "min_area_um2": (100.0, 200.0, 300.0, 400.0, 500.0),
    "min_mean_foreground": (0.0, 0.7, 0.8),
}

#: At most this many training images are used to choose the post-processing (evenly spread).
TUNING_IMAGES = 16


def heat_flows(labels: np.ndarray) -> np.ndarray:
    """(2, P, Q) float32: for each cell pixel the unit vector (dy, dx) up the gradient of the cell's heat map;
    0 in the background and in one-pixel cells.

    The heat map (Cellpose's ``masks_to_flows``): heat injected at the cell's medoid (its pixel nearest the
    median position), then averaged over each pixel's 3 x 3 neighbourhood, pixels outside the cell held at 0,
    for 2 (h + w) iterations of the cell's box; its logarithm's central differences give the direction.

    Examples
    --------
    >>> labels = np.zeros((9, 9), int); labels[2:7, 2:7] = 1
    >>> f = heat_flows(labels)
    >>> float(f[0, 2, 4]), float(f[1, 4, 2])   # at the top edge: down; at the left edge: right
    (1.0, 1.0)
    """
    labels = np.asarray(labels)
    out = np.zeros((2,) + labels.shape, np.float32)
    for k, box in enumerate(ndi.find_objects(labels), start=1):
        if box is None:
            continue
        r0, r1 = max(box[0].start - 1, 0), min(box[0].stop + 1, labels.shape[0])
        c0, c1 = max(box[1].start - 1, 0), min(box[1].stop + 1, labels.shape[1])
        inside = np.pad(labels[r0:r1, c0:c1] == k, 1)   # a zero rim, so the differences never wrap
        ys, xs = np.nonzero(inside)
        if len(ys) < 2:
            continue
        i = int(np.argmin((ys - np.median(ys)) ** 2 + (xs - np.median(xs)) ** 2))
        mask = inside.astype(np.float64)
        heat = np.zeros(inside.shape, np.float64)
        h, w = inside.shape
        for _ in range(2 * (h + w)):
            heat[ys[i], xs[i]] += 1.0
            heat = cv2_box3(heat) * mask
        heat = np.log1p(heat)
        dy = heat[ys + 1, xs] - heat[ys - 1, xs]
        dx = heat[ys, xs + 1] - heat[ys, xs - 1]
        norm = np.sqrt(dy * dy + dx * dx) + 1e-20
        out[0, ys - 1 + r0, xs - 1 + c0] = dy / norm
        out[1, ys - 1 + r0, xs - 1 + c0] = dx / norm
    return out


def cv2_box3(array: np.ndarray) -> np.ndarray:
    """The 3 x 3 mean of a float64 array, zero outside it."""
    import cv2

    return cv2.boxFilter(array, -1, (3, 3), normalize=True, borderType=cv2.BORDER_CONSTANT)


def prepare_flow_pair(image: np.ndarray, labels: np.ndarray, *, pixel_size_um: float,
                      settings: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The network input, its (3, P, Q) target (foreground, FLOW_SCALE x dy, FLOW_SCALE x dx) and the instance
    labels, all on the working grid."""
    from cellmap.segmentation_cnn import network_input
    from cellmap.segmentation_learned import resample_labels

    x = network_input(image, pixel_size_um=pixel_size_um, settings=input_settings(settings))
    small = resample_labels(np.asarray(labels), x.shape)
    target = np.concatenate([(small > 0).astype(np.float32)[None], FLOW_SCALE * heat_flows(small)])
    return x, target, small


def resolve_flow_train_settings(overrides: dict) -> dict:
    """:data:`FLOW_TRAIN_DEFAULTS` with ``overrides`` (None: keep); unknown keys or non-positive values are
    errors."""
    from cellmap.segmentation_learned import ModelError

    unknown = sorted(set(overrides) - set(FLOW_TRAIN_DEFAULTS))
    if unknown:
        raise ModelError(f"unknown flow training setting(s) {', '.join(unknown)}; expected some of "
                         f"{', '.join(FLOW_TRAIN_DEFAULTS)}")
    t = {**FLOW_TRAIN_DEFAULTS, **{k: v for k, v in overrides.items() if v is not None}}
    for key, value in t.items():
        if not (math.isfinite(float(value)) and float(value) > 0):
            raise ModelError(f"flow training setting {key} must be > 0, got {value}")
    if int(t["crop_px"]) % 8:
        raise ModelError(f"crop_px must be a multiple of 8, got {t['crop_px']}")
    return t


def fit_flow_network(pairs: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], *, settings: dict | None = None,
                     seed: int = 0, train_settings: dict | None = None, threads: int = 2,
                     progress=None, draw_weights: Sequence[float] | None = None) -> FlowModel:
    """Train the flow network on prepared pairs (:func:`prepare_flow_pair`), export it to ONNX and choose its
    post-processing on the same images (:func:`tune_flow_post_processing`).

    Parameters
    ----------
    pairs : sequence of ((P, Q) float32, (3, P, Q) float32, (P, Q) int)
    settings : dict, optional
        Overrides of :data:`~cellmap.segmentation_flows.FLOW_DEFAULTS`.
    seed : int
        Seeds the weights, the crops and the augmentation.
    train_settings : dict, optional
        Overrides of :data:`FLOW_TRAIN_DEFAULTS`.
    threads : int
        CPU threads for torch.
    progress : cellmap.core.progress.Progress, optional
        Told ``(step, steps, "loss L")`` every 50 steps.
    draw_weights : sequence of float, optional
        How often each pair is drawn for a crop, relative (default: its number of pixels).
    """
    from cellmap.training_cnn import _augment, _build_unet, export_onnx, import_torch

    torch = import_torch()
    s = resolve_flow_settings(settings or {})
    t = resolve_flow_train_settings(train_settings or {})
    torch.set_num_threads(int(threads))
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True)
    rng = np.random.default_rng([seed, 1])
    net = _build_unet(torch, int(t["base_channels"]), 3).to(memory_format=torch.channels_last)
    steps, batch, crop = int(t["steps"]), int(t["batch_size"]), int(t["crop_px"])
    optimiser = torch.optim.AdamW(net.parameters(), lr=t["learning_rate"], weight_decay=t["weight_decay"])
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, max_lr=t["learning_rate"], total_steps=steps,
                                                   pct_start=0.1)
    # by default each pixel is seen about equally often
    weights = np.array([p[0].size for p in pairs] if draw_weights is None else draw_weights, float)
    weights /= weights.sum()
    net.train()
    running = math.nan
    report(progress, 0, steps, "step")
    for step in range(steps):
        chosen = rng.choice(len(pairs), size=batch, p=weights)
        xs, ys = zip(*(_augment(pairs[k][0], pairs[k][1], rng, crop, turn_target=transform_maps) for k in chosen))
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
        if (step + 1) % 50 == 0 or step + 1 == steps:
            report(progress, step + 1, steps, f"loss {running:.4f}")
    net = net.to(memory_format=torch.contiguous_format).eval()
    onnx, difference = export_onnx(torch, net, raw=True)
    metadata = {"seed": int(seed), "train_settings": t, "n_images": len(pairs), "final_loss": round(running, 5),
                "n_maps": 3, "n_parameters": int(sum(p.numel() for p in net.parameters())),
                "torch": torch.__version__, "onnx_max_abs_difference": difference}
    tuned, table = tune_flow_post_processing(FlowModel(onnx=onnx, settings=s), pairs)
    metadata["post_processing_tuning"] = {"on": "the training images (working grid)", "grid": FLOW_TUNING_GRID,
                                          "table": table}
    return FlowModel(onnx=onnx, settings=tuned, metadata=metadata)


def tune_flow_post_processing(model: FlowModel, pairs, *, grid: dict | None = None) -> tuple[dict, list[dict]]:
    """The post-processing settings of ``grid`` (default :data:`FLOW_TUNING_GRID`) that score best (mean of
    centroid F1 and AP@0.5, first of equals) on (at most :data:`TUNING_IMAGES`, evenly spread) of the training
    ``pairs``, on the working grid; returns ``(settings, table of every combination)``. The flows are followed
    once per image and foreground threshold."""
    from cellmap.metrics import evaluate

    grid = FLOW_TUNING_GRID if grid is None else grid
    chosen = np.unique(np.linspace(0, len(pairs) - 1, min(TUNING_IMAGES, len(pairs))).round().astype(int))
    flips = int(model.settings["test_time_flips"])   # chosen on the maps that inference will see
    maps = [(flow_maps(model, pairs[k][0], flips), pairs[k][2]) for k in chosen]
    ends = {}
    table = []
    for values in itertools.product(*grid.values()):
        trial = resolve_flow_settings({**model.settings, **dict(zip(grid, values))})
        scores = []
        for j, (m, truth) in enumerate(maps):
            key = (j, trial["foreground_threshold"], trial["flow_steps"])
            if key not in ends:
                ends[key] = follow_flows(m[1:], m[0] > trial["foreground_threshold"], int(trial["flow_steps"]))
            scores.append(evaluate(labels_from_flows(m, trial, ends=ends[key]), truth))
        table.append({**dict(zip(grid, values)),
                      "centroid_f1": round(float(np.mean([sc["centroid_f1"] for sc in scores])), 4),
                      "ap50": round(float(np.mean([sc["ap50"] for sc in scores])), 4)})
    best = max(table, key=lambda row: row["centroid_f1"] + row["ap50"])
    return resolve_flow_settings({**model.settings, **{key: best[key] for key in grid}}), table


def train_flow_network(images, labels, *, pixel_size_um, seed: int = 0, settings: dict | None = None,
                       train_settings: dict | None = None, threads: int = 2, progress=None) -> FlowModel:
    """Train the flow network from images and instance masks (checked as
    :func:`cellmap.training_cnn.train_network` checks them).

    Examples
    --------
    Needs torch (skipped otherwise); a few steps on two synthetic scenes:

    >>> import pytest; _ = pytest.importorskip("torch")
    >>> from cellmap.segmentation_synthetic import phase_scene
    >>> scenes = [phase_scene(shape=(160, 160), pixel_size_um=0.87, n_cells=6, seed=k) for k in (1, 2)]
    >>> model = train_flow_network([s.image for s in scenes], [s.labels for s in scenes], pixel_size_um=0.87,
    ...                            train_settings={"steps": 3, "batch_size": 2, "crop_px": 64, "base_channels": 4})
    >>> model.metadata["n_maps"]
    3
    """
    from cellmap.training_cnn import check_training_images, import_torch

    images, labels, sizes = check_training_images(images, labels, pixel_size_um)
    s = resolve_flow_settings(settings or {})
    resolve_flow_train_settings(train_settings or {})
    import_torch()
    pairs = [prepare_flow_pair(image, mask, pixel_size_um=px, settings=s)
             for image, mask, px in zip(images, labels, sizes)]
    start = time.perf_counter()
    model = fit_flow_network(pairs, settings=s, seed=seed, train_settings=train_settings, threads=threads,
                             progress=progress)
    model.metadata["fit_seconds"] = round(time.perf_counter() - start, 2)
    model.metadata["n_cells"] = int(sum(len(np.unique(np.asarray(m))) - 1 for m in labels))
    return model


__all__ = ["FLOW_DEFAULTS", "FLOW_TRAIN_DEFAULTS", "FLOW_TUNING_GRID", "TUNING_IMAGES", "fit_flow_network",
           "heat_flows", "prepare_flow_pair", "resolve_flow_train_settings", "train_flow_network",
           "tune_flow_post_processing"]
