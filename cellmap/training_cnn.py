"""Training the phase-contrast network of :mod:`cellmap.segmentation_cnn` (needs torch: ``cellmap[train]``).

A small U-Net (three poolings, ``base_channels`` at the top, doubling per level) learns, from images and
their hand-outlined instance masks resampled to the working pixel size, the foreground (binary
cross-entropy) and the normalised distance to each cell's outline (binary cross-entropy against the soft
target, every pixel) and, with ``contact_weight`` > 0, a third map: the contact, the shared outline of
touching cells (:func:`touching_outline`), or with ``contact_reach_um`` > 0 every pixel with two cells
within that reach (:func:`contact_zone`: the shared outline and the narrow gaps between cells); binary
cross-entropy, its positive pixels weighted by ``contact_weight``. It cuts the seeds at inference. Training is on random crops with flips, 90° rotations, intensity gain and offset,
Gaussian noise and blur; the crops, the augmentation and the weights are drawn from one seed, and torch runs
deterministic kernels on ``threads`` CPU threads, so the same inputs, seed and thread count give the same
network. The network is exported to ONNX for inference without torch (``cv2.dnn``).
"""

from __future__ import annotations

import io
import math
import time
from collections.abc import Sequence

import numpy as np

from cellmap.core.progress import report
from cellmap.segmentation_cnn import (CNN_DEFAULTS, SIZE_MULTIPLE, CnnModel, network_input, normalised_distance,
                                      resolve_cnn_settings, working_shape)

#: Training settings of the network.
CNN_TRAIN_DEFAULTS: dict[str, float] = {
    "base_channels": 8,
    "steps": 600,
    "batch_size": 8,
    "crop_px": 128,
    "learning_rate": 3e-3,
    "weight_decay": 1e-4,
    "boundary_weight": 0.0,
    "boundary_sigma_um": 3.0,
    "touching_gap": 0.0,
    "contact_weight": 0.0,
    "contact_reach_um": 0.0,
}

#: Training settings that may be 0 (switched off) and their value that means "off".
TRAIN_OFF = {"boundary_weight": 0.0, "touching_gap": 0.0, "contact_weight": 0.0, "contact_reach_um": 0.0}


class TorchMissingError(ImportError):
    """torch is not installed: training a network needs the ``cellmap[train]`` extra."""


def import_torch():
    """torch, or a one-line :class:`TorchMissingError` saying how to install it."""
    try:
        import torch
    except ImportError:
        raise TorchMissingError("training the phase-contrast network needs torch: pip install 'cellmap[train]' "
                                "(CPU wheels: --extra-index-url https://download.pytorch.org/whl/cpu), or "
                                "train a pixel classifier with --kind forest") from None
    return torch


def touching_outline(labels: np.ndarray) -> np.ndarray:
    """Cell pixels with a 4-neighbour in another cell: the line where two touching cells meet (both sides).

    Examples
    --------
    >>> labels = np.zeros((3, 6), int); labels[:, :3] = 1; labels[:, 3:5] = 2
    >>> touching_outline(labels)[1].astype(int).tolist()
    [0, 0, 1, 1, 0, 0]
    """
    labels = np.asarray(labels)
    padded = np.pad(labels, 1, mode="constant")
    centre = padded[1:-1, 1:-1]
    out = np.zeros(labels.shape, bool)
    for neighbour in (padded[:-2, 1:-1], padded[2:, 1:-1], padded[1:-1, :-2], padded[1:-1, 2:]):
        out |= (neighbour != centre) & (neighbour > 0)
    return out & (centre > 0)


def contact_zone(labels: np.ndarray, *, reach_px: float) -> np.ndarray:
    """The contact target: pixels whose nearest and second-nearest cells lie within ``reach_px`` together
    (``d1 + d2 <= reach_px``, see :func:`touching_weight`), so the shared outline of touching cells and the
    narrow gaps between close ones; ``reach_px`` 0: the shared outline only (:func:`touching_outline`).

    Examples
    --------
    >>> labels = np.zeros((3, 9), int); labels[:, :4] = 1; labels[:, 5:] = 2
    >>> contact_zone(labels, reach_px=0)[1].astype(int).tolist()
    [0, 0, 0, 0, 0, 0, 0, 0, 0]
    >>> contact_zone(labels, reach_px=2.0)[1].astype(int).tolist()
    [0, 0, 0, 1, 1, 1, 0, 0, 0]
    """
    if not reach_px > 0:
        return touching_outline(labels)
    return touching_weight(labels, sigma_px=float(reach_px) / 3.0) > 0


def touching_weight(labels: np.ndarray, *, sigma_px: float) -> np.ndarray:
    """The U-Net loss weight that makes the network learn the gap between touching cells (Ronneberger 2015).

    ``exp(-(d1 + d2)² / (2 sigma²))`` where ``d1`` and ``d2`` are a pixel's distances to its nearest and its
    second-nearest cell (a cell pixel's own cell is at distance 0), set to 0 where ``d1 + d2 > 3 sigma``: so
    the weight is close to 1 on the shared outline of two touching cells and in narrow gaps between cells,
    and exactly 0 in an isolated cell, in the background away from any two cells, and in a cell's interior
    farther than 3 sigma from any other cell.

    Parameters
    ----------
    labels : (P, Q) int array
        Instance labels (0: background).
    sigma_px : float
        Width of the weighted band, in pixels.

    Examples
    --------
    >>> labels = np.zeros((5, 12), int); labels[1:4, 1:6] = 1; labels[1:4, 6:11] = 2
    >>> w = touching_weight(labels, sigma_px=1.0)
    >>> round(float(w[2, 5]), 2), round(float(w[2, 6]), 2), float(w[2, 1])
    (0.61, 0.61, 0.0)
    """
    import cv2

    labels = np.asarray(labels)
    reach = 3.0 * float(sigma_px)
    margin = int(math.ceil(reach)) + 1
    rows, cols = labels.shape
    nearest = np.full(labels.shape, np.inf, np.float32)
    second = np.full(labels.shape, np.inf, np.float32)
    from scipy import ndimage as ndi

    for k, box in enumerate(ndi.find_objects(labels), start=1):
        if box is None:
            continue
        r0, r1 = max(box[0].start - margin, 0), min(box[0].stop + margin, rows)
        c0, c1 = max(box[1].start - margin, 0), min(box[1].stop + margin, cols)
        outside = (labels[r0:r1, c0:c1] != k).astype(np.uint8)
        d = cv2.distanceTransform(outside, cv2.DIST_L2, 5)   # 0 in the cell, distance to it elsewhere
        d[d > reach] = np.inf
        n, s2 = nearest[r0:r1, c0:c1], second[r0:r1, c0:c1]
        s2[...] = np.minimum(s2, np.maximum(n, d))
        n[...] = np.minimum(n, d)
    total = nearest + second
    weight = np.exp(-np.square(np.minimum(total, reach + 1.0)) / (2.0 * float(sigma_px) ** 2))
    return np.where(total <= reach, weight, 0.0).astype(np.float32)


def _build_unet(torch, base: int, maps: int = 2, levels: int = 3):
    nn = torch.nn

    def block(c_in: int, c_out: int):
        return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out),
                             nn.ReLU(inplace=True), nn.Conv2d(c_out, c_out, 3, padding=1, bias=False),
                             nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))

    class UNet(nn.Module):
        """``levels`` levels down (3: every shipped network), as many up, skip connections; ``maps`` output maps
        (logits). Inputs need sides that are multiples of ``2 ** levels``."""

        def __init__(self):
            super().__init__()
            widths = [base * 2 ** k for k in range(levels + 1)]
            self.down = nn.ModuleList([block(1, widths[0])] + [block(widths[k - 1], widths[k])
                                                               for k in range(1, levels)])
            self.bottom = block(widths[levels - 1], widths[levels])
            upward = list(reversed(range(levels)))
            self.up = nn.ModuleList([nn.Conv2d(widths[k + 1], widths[k], 1) for k in upward])
            self.merge = nn.ModuleList([block(2 * widths[k], widths[k]) for k in upward])
            self.pool = nn.MaxPool2d(2)
            self.upsample = nn.Upsample(scale_factor=2, mode="nearest")
            self.head = nn.Conv2d(widths[0], maps, 1)

        def forward(self, x):
            skips = []
            for down in self.down:
                x = down(x)
                skips.append(x)
                x = self.pool(x)
            x = self.bottom(x)
            for up, merge, skip in zip(self.up, self.merge, reversed(skips)):
                x = merge(torch.cat([up(self.upsample(x)), skip], dim=1))
            return self.head(x)

    return UNet()


def prepare_pair(image: np.ndarray, labels: np.ndarray, *, pixel_size_um: float,
                 settings: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The network input, its (2, P, Q) target (foreground, normalised distance) and the instance labels,
    all on the working grid."""
    from cellmap.segmentation_learned import resample_labels

    x = network_input(image, pixel_size_um=pixel_size_um, settings=settings)
    small = resample_labels(np.asarray(labels), x.shape)
    target = np.stack([(small > 0).astype(np.float32), normalised_distance(small)])
    return x, target, small


#: Seed thresholds and smallest seed areas (µm²) tried by :func:`tune_post_processing`.
SEED_THRESHOLDS = (0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.6)
SEED_AREAS_UM2 = (20.0, 50.0)
#: Seed prominences tried (0: seeds are whole threshold regions), each with :data:`PROMINENCE_THRESHOLDS`.
SEED_PROMINENCES = (0.05, 0.1)
PROMINENCE_THRESHOLDS = (0.2, 0.3, 0.4)
#: Contact thresholds tried for a network with a contact map, each with :data:`CONTACT_SEED_THRESHOLDS` and
#: :data:`SEED_AREAS_UM2` (no prominence): the contact cut lets a lower seed threshold keep cells apart.
CONTACT_THRESHOLDS = (0.15, 0.2, 0.3, 0.5, 0.7)
CONTACT_SEED_THRESHOLDS = (0.2, 0.3, 0.4, 0.5)
#: At most this many training images are used to choose the post-processing (evenly spread).
TUNING_IMAGES = 16


def tune_post_processing(model: CnnModel, pairs) -> tuple[dict, list[dict]]:
    """The seed threshold, smallest seed area, seed prominence and (for a network with a contact map) contact
    threshold that score best (mean of centroid F1 and AP@0.5) on the training images, on the working grid;
    returns ``(settings, table of every combination)``.

    The network's distance ridge is lower than 1 where it is unsure (thin cells, short training), so the
    seed threshold is chosen for each network on its own training data, never on evaluation data.
    """
    from cellmap.metrics import evaluate
    from cellmap.segmentation_cnn import flipped_maps, labels_from_maps

    chosen = np.unique(np.linspace(0, len(pairs) - 1, min(TUNING_IMAGES, len(pairs))).round().astype(int))
    flips = int(model.settings.get("test_time_flips", 0))   # chosen on the maps that inference will see
    maps = [(flipped_maps(model, pairs[k][0], flips), pairs[k][2]) for k in chosen]
    trials = ([(threshold, area, 0.0, 0.0) for threshold in SEED_THRESHOLDS for area in SEED_AREAS_UM2]
              + [(threshold, area, prominence, 0.0) for prominence in SEED_PROMINENCES
                 for threshold in PROMINENCE_THRESHOLDS for area in SEED_AREAS_UM2])
    if maps and maps[0][0].shape[0] >= 3:
        trials += [(threshold, area, 0.0, contact) for contact in CONTACT_THRESHOLDS
                   for threshold in CONTACT_SEED_THRESHOLDS for area in SEED_AREAS_UM2]
    table = []
    for threshold, area, prominence, contact in trials:
        trial = {**model.settings, "seed_threshold": threshold, "min_seed_area_um2": area,
                 "seed_prominence": prominence, "contact_threshold": contact}
        scores = [evaluate(labels_from_maps(m, settings=trial), truth) for m, truth in maps]
        f1 = float(np.mean([sc["centroid_f1"] for sc in scores]))
        ap50 = float(np.mean([sc["ap50"] for sc in scores]))
        table.append({"seed_threshold": threshold, "min_seed_area_um2": area, "seed_prominence": prominence,
                      "contact_threshold": contact, "centroid_f1": round(f1, 4), "ap50": round(ap50, 4)})
    best = max(table, key=lambda row: row["centroid_f1"] + row["ap50"])   # first of equals: no contact cut
    return {**model.settings, **{key: best[key] for key in ("seed_threshold", "min_seed_area_um2",
                                                             "seed_prominence", "contact_threshold")}}, table


#: Grids (µm per pixel) and median-object areas (µm²) tried by :func:`tune_small_cell_rule`; area 0 is the
#: rule switched off.
SMALL_CELL_GRIDS_UM = (1.2,)
SMALL_CELL_AREAS_UM2 = (0.0, 1000.0, 1300.0, 1600.0, 2000.0)


def small_cell_rows(model: CnnModel, images, labels, pixel_sizes, *, grids_um=SMALL_CELL_GRIDS_UM) -> list[dict]:
    """Per image: the median object area of the quick pass that the small-cell rule reads, and the scores
    (centroid F1, AP@0.5) of the model's own grid and of each of ``grids_um`` (test-time flips as the model's).
    """
    from cellmap.metrics import evaluate
    from cellmap.segmentation_cnn import labels_from_maps, median_object_area_um2, predict_maps
    from cellmap.segmentation_learned import resample_labels

    s = {**model.settings, "small_cell_area_um2": 0.0, "small_cell_pixel_um": 0.0}
    flips = int(s["test_time_flips"])
    rows = []
    for image, truth, px in zip(images, labels, pixel_sizes):
        quick = labels_from_maps(predict_maps(image, pixel_size_um=px, model=model, test_time_flips=0), settings=s)
        row = {"estimated_median_cell_um2": round(median_object_area_um2(quick, s["working_pixel_um"]), 1)}
        for grid in (s["working_pixel_um"], *grids_um):
            maps = predict_maps(image, pixel_size_um=px, model=model, test_time_flips=flips, working_pixel_um=grid)
            found = resample_labels(labels_from_maps(maps, settings={**s, "working_pixel_um": grid}), truth.shape)
            score = evaluate(found, truth)
            row[f"f1@{grid:g}"], row[f"ap50@{grid:g}"] = score["centroid_f1"], score["ap50"]
        rows.append(row)
    return rows


def choose_small_cell_rule(rows: list[dict], *, base_grid_um: float, grids_um=SMALL_CELL_GRIDS_UM,
                           areas_um2=SMALL_CELL_AREAS_UM2) -> tuple[dict, list[dict]]:
    """The small-cell rule (``small_cell_area_um2``, ``small_cell_pixel_um``) that scores best (mean of centroid
    F1 and AP@0.5) on the rows of :func:`small_cell_rows`; ties go to the rule switched off or the lower area.

    Examples
    --------
    >>> rows = [{"estimated_median_cell_um2": 900, "f1@1.5": 0.6, "ap50@1.5": 0.5, "f1@1.2": 0.7, "ap50@1.2": 0.6},
    ...         {"estimated_median_cell_um2": 2500, "f1@1.5": 0.9, "ap50@1.5": 0.8, "f1@1.2": 0.8, "ap50@1.2": 0.7}]
    >>> choose_small_cell_rule(rows, base_grid_um=1.5, areas_um2=(0.0, 1000.0, 3000.0))[0]
    {'small_cell_area_um2': 1000.0, 'small_cell_pixel_um': 1.2}
    """
    table = []
    for area in areas_um2:
        for grid in (grids_um if area > 0 else (base_grid_um,)):
            used = [grid if 0 < row["estimated_median_cell_um2"] < area else base_grid_um for row in rows]
            f1 = float(np.mean([row[f"f1@{g:g}"] for row, g in zip(rows, used)]))
            ap50 = float(np.mean([row[f"ap50@{g:g}"] for row, g in zip(rows, used)]))
            table.append({"small_cell_area_um2": float(area), "small_cell_pixel_um": float(grid) if area > 0 else 0.0,
                          "centroid_f1": round(f1, 4), "ap50": round(ap50, 4)})
    best = max(table, key=lambda row: round(row["centroid_f1"] + row["ap50"], 10))   # first of equals: simplest
    return {"small_cell_area_um2": best["small_cell_area_um2"], "small_cell_pixel_um": best["small_cell_pixel_um"]}, table


def tune_small_cell_rule(model: CnnModel, images, labels, pixel_sizes) -> tuple[dict, list[dict]]:
    """The small-cell rule chosen on (at most :data:`TUNING_IMAGES`, evenly spread) training images; returns
    ``(model settings with the rule, table of every rule tried)``."""
    chosen = np.unique(np.linspace(0, len(images) - 1, min(TUNING_IMAGES, len(images))).round().astype(int))
    rows = small_cell_rows(model, [images[k] for k in chosen], [np.asarray(labels[k]) for k in chosen],
                           [pixel_sizes[k] for k in chosen])
    rule, table = choose_small_cell_rule(rows, base_grid_um=model.settings["working_pixel_um"])
    return {**model.settings, **rule}, table


def _augment(x: np.ndarray, y: np.ndarray, rng: np.random.Generator, crop: int, turn_target=None):
    """One random crop with flips, a 90° rotation, gain/offset, noise and blur (input only).

    ``turn_target(y, k, mirror)``: how the target maps follow ``np.rot90(·, k)`` and the mirror (default: moved
    as images; a vector field's components must turn too)."""
    import cv2

    rows, cols = x.shape
    if rows < crop or cols < crop:   # small images: pad by reflection up to one crop
        pr, pc = max(crop - rows, 0), max(crop - cols, 0)
        x = np.pad(x, ((0, pr), (0, pc)), mode="reflect")
        y = np.pad(y, ((0, 0), (0, pr), (0, pc)), mode="constant")
        rows, cols = x.shape
    r0, c0 = int(rng.integers(0, rows - crop + 1)), int(rng.integers(0, cols - crop + 1))
    x, y = x[r0:r0 + crop, c0:c0 + crop], y[:, r0:r0 + crop, c0:c0 + crop]
    k = int(rng.integers(0, 4))
    x = np.rot90(x, k)
    mirror = rng.random() < 0.5
    if mirror:
        x = x[:, ::-1]
    if turn_target is not None:
        y = turn_target(y, k, mirror)
    else:
        y = np.rot90(y, k, axes=(1, 2))
        y = y[:, :, ::-1] if mirror else y
    x = _intensity_augment(np.ascontiguousarray(x, dtype=np.float32), rng)
    return x, np.ascontiguousarray(y, dtype=np.float32)


def _intensity_augment(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Blur (30 %), gain and offset, and noise (50 %) of a float32 input crop."""
    import cv2

    if rng.random() < 0.3:
        x = cv2.GaussianBlur(x, (0, 0), float(rng.uniform(0.3, 1.2)))
    x = x * float(rng.uniform(0.7, 1.4)) + float(rng.normal(0, 0.3))
    if rng.random() < 0.5:
        x = x + rng.normal(0, rng.uniform(0.05, 0.6), x.shape).astype(np.float32)
    return x.astype(np.float32)


def fit_network(pairs: Sequence[tuple[np.ndarray, np.ndarray]], *, settings: dict | None = None, seed: int = 0,
                train_settings: dict | None = None, threads: int = 2,
                progress=None, draw_weights: Sequence[float] | None = None, members: int = 1) -> CnnModel:
    """Train the U-Net on prepared ``(input, target)`` pairs (:func:`prepare_pair`); return it as ONNX.

    Parameters
    ----------
    pairs : sequence of ((P, Q) float32, (2, P, Q) float32, (P, Q) int)
        From :func:`prepare_pair`. After training, the seed threshold and smallest seed area are chosen on
        these images (:func:`tune_post_processing`) and stored in the model.
    settings : dict, optional
        Overrides of :data:`cellmap.segmentation_cnn.CNN_DEFAULTS` (stored in the model).
    seed : int
        Seeds the weights, the crops and the augmentation (of the first member; member ``k`` has
        ``seed + k``).
    train_settings : dict, optional
        Overrides of :data:`CNN_TRAIN_DEFAULTS`.
    threads : int
        CPU threads for torch.
    progress : cellmap.core.progress.Progress, optional
        Told ``(step, steps, "loss L")`` every 50 steps (steps counted over all members).
    draw_weights : sequence of float, optional
        How often each pair's crops are drawn, relative to the others (default: its number of pixels, so
        each pixel is seen about equally often).
    members : int
        Networks trained, with seeds ``seed``, ``seed + 1``, ...; more than one are exported as one ONNX
        graph (:func:`_build_ensemble`) whose maps, after the sigmoid, are the mean of the
        members' maps, and the post-processing is chosen on those mean maps. 1: the single network (the
        same file as before members existed).
    """
    members = check_members(members)
    torch = import_torch()
    s = resolve_cnn_settings(settings or {})
    t = resolve_train_settings(train_settings or {})
    torch.set_num_threads(int(threads))
    contact_weight = float(t["contact_weight"])
    n_maps = 3 if contact_weight > 0 else 2
    steps = int(t["steps"])
    nets, losses = [], []
    for k in range(members):
        member_progress = progress if members == 1 else _offset_progress(progress, k * steps, members * steps)
        net, running = _fit_member(torch, pairs, s, t, seed + k, member_progress, draw_weights)
        nets.append(net)
        losses.append(running)
    metadata = {"seed": int(seed), "train_settings": t, "n_images": len(pairs), "final_loss": round(losses[0], 5),
                "n_maps": n_maps,
                "n_parameters": int(sum(p.numel() for net in nets for p in net.parameters())),
                "torch": torch.__version__}
    if members > 1:   # only an ensemble's sidecar names its members, so a single network's record is unchanged
        metadata["members"] = members
        metadata["member_seeds"] = [int(seed) + k for k in range(members)]
        metadata["member_final_losses"] = [round(value, 5) for value in losses]
        metadata["final_loss"] = round(float(np.mean(losses)), 5)
    onnx, difference = export_onnx(torch, nets[0] if members == 1 else _build_ensemble(torch, nets))
    metadata["onnx_max_abs_difference"] = difference
    tuned, table = tune_post_processing(CnnModel(onnx=onnx, settings=s), pairs)
    metadata["post_processing_tuning"] = {"on": "the training images (working grid)", "table": table}
    return CnnModel(onnx=onnx, settings=tuned, metadata=metadata)


def check_members(members) -> int:
    """``members`` as an int >= 1, or a one-line :class:`~cellmap.segmentation_learned.ModelError`.

    Examples
    --------
    >>> check_members(2)
    2
    """
    from cellmap.segmentation_learned import ModelError

    if isinstance(members, bool) or not isinstance(members, (int, np.integer)) or members < 1:
        raise ModelError(f"members (networks in the ensemble) must be a whole number >= 1, got {members!r}")
    return int(members)


def _offset_progress(progress, offset: int, total: int):
    """``progress`` told each member's steps as steps of the whole ensemble (``offset`` done before it)."""
    if progress is None:
        return None
    return lambda done, _steps, what: report(progress, offset + done, total, what)


#: An ensemble's mean probability is clipped to [EPS, 1 - EPS] before its logit, so the logit stays finite
#: (|logit| <= 13.8; float32 holds 1 - 1e-6). Its maps differ from the members' mean by at most EPS.
ENSEMBLE_EPS = 1e-6


def _build_ensemble(torch, nets):
    """One module that runs every member on the input and returns ``logit(mean(sigmoid(member logits)))``,
    clipped by :data:`ENSEMBLE_EPS`: what one network returns (logits), so that the sigmoid of
    :func:`~cellmap.segmentation_cnn.run_network` gives the mean of the members' maps."""
    nn = torch.nn

    class Ensemble(nn.Module):
        """The members' maps averaged after the sigmoid, returned as logits."""

        def __init__(self):
            super().__init__()
            self.members = nn.ModuleList(nets)

        def forward(self, x):
            total = None
            for member in self.members:
                p = torch.sigmoid(member(x))
                total = p if total is None else total + p
            mean = torch.clamp(total * (1.0 / len(self.members)), ENSEMBLE_EPS, 1.0 - ENSEMBLE_EPS)
            return torch.log(mean) - torch.log(1.0 - mean)

    return Ensemble().eval()


def _fit_member(torch, pairs, s: dict, t: dict, seed: int, progress, draw_weights):
    """One network trained from ``seed`` (resolved settings ``s`` and ``t``); returns ``(net in eval mode,
    running loss)``. The same seed, inputs and thread count give the same network, alone or as a member."""
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True)
    rng = np.random.default_rng([seed, 1])
    contact_weight = float(t["contact_weight"])
    n_maps = 3 if contact_weight > 0 else 2
    # channels-last convolutions are about 1.8x faster on CPU (measured, 2 threads)
    net = _build_unet(torch, int(t["base_channels"]), n_maps).to(memory_format=torch.channels_last)
    steps, batch, crop = int(t["steps"]), int(t["batch_size"]), int(t["crop_px"])
    optimiser = torch.optim.AdamW(net.parameters(), lr=t["learning_rate"], weight_decay=t["weight_decay"])
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, max_lr=t["learning_rate"], total_steps=steps,
                                                   pct_start=0.1)
    if float(t["touching_gap"]) > 0:   # touching cells' shared outline is background in the foreground target
        pairs = [(p[0], np.concatenate([p[1][:1] * ~touching_outline(p[2]), p[1][1:]]), p[2]) for p in pairs]
    if n_maps == 3:   # the contact target is the third plane
        reach_px = float(t["contact_reach_um"]) / s["working_pixel_um"]
        pairs = [(p[0], np.concatenate([p[1][:2], contact_zone(p[2], reach_px=reach_px)[None].astype(np.float32),
                                        p[1][2:]]), p[2]) for p in pairs]
    boundary_weight = float(t["boundary_weight"])
    if boundary_weight > 0:   # the weight plane (last) rides with the target through the crops and flips
        sigma_px = float(t["boundary_sigma_um"]) / s["working_pixel_um"]
        pairs = [(p[0], np.concatenate([p[1][:n_maps], 1.0 + boundary_weight * touching_weight(p[2], sigma_px=sigma_px)[None]]),
                  p[2]) for p in pairs]

    def loss_of(logits, target, weight):
        return torch.nn.functional.binary_cross_entropy_with_logits(logits, target, weight=weight)

    # Images are drawn in proportion to their area, so each pixel is seen about equally often.
    weights = np.array([p[0].size for p in pairs] if draw_weights is None else draw_weights, float)
    weights /= weights.sum()
    net.train()
    running = math.nan
    report(progress, 0, steps, "step")
    for step in range(steps):
        chosen = rng.choice(len(pairs), size=batch, p=weights)
        xs, ys = zip(*(_augment(pairs[k][0], pairs[k][1], rng, crop) for k in chosen))
        x = torch.from_numpy(np.stack(xs)[:, None]).to(memory_format=torch.channels_last)
        y = torch.from_numpy(np.stack(ys))
        logits = net(x)
        weight = y[:, n_maps] if boundary_weight > 0 else None
        loss = loss_of(logits[:, 0], y[:, 0], weight) + loss_of(logits[:, 1], y[:, 1], weight)
        if n_maps == 3:   # contact pixels are few: weighted so that the network does not learn "never"
            loss = loss + torch.nn.functional.binary_cross_entropy_with_logits(
                logits[:, 2], y[:, 2], pos_weight=torch.tensor(contact_weight))
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()
        value = float(loss.detach())
        running = value if math.isnan(running) else 0.95 * running + 0.05 * value
        if (step + 1) % 50 == 0 or step + 1 == steps:
            report(progress, step + 1, steps, f"loss {running:.4f}")
    return net.to(memory_format=torch.contiguous_format).eval(), running


def resolve_train_settings(overrides: dict) -> dict:
    """:data:`CNN_TRAIN_DEFAULTS` with ``overrides``; unknown keys or non-positive values are errors."""
    from cellmap.segmentation_learned import ModelError

    unknown = sorted(set(overrides) - set(CNN_TRAIN_DEFAULTS))
    if unknown:
        raise ModelError(f"unknown network training setting(s) {', '.join(unknown)}; expected some of "
                         f"{', '.join(CNN_TRAIN_DEFAULTS)}")
    t = {**CNN_TRAIN_DEFAULTS, **{k: v for k, v in overrides.items() if v is not None}}
    for key, value in t.items():
        if key in TRAIN_OFF and math.isfinite(float(value)) and float(value) == TRAIN_OFF[key]:
            continue
        if not (math.isfinite(float(value)) and float(value) > 0):
            raise ModelError(f"network training setting {key} must be > 0, got {value}")
    if int(t["crop_px"]) % SIZE_MULTIPLE:
        raise ModelError(f"crop_px must be a multiple of {SIZE_MULTIPLE}, got {t['crop_px']}")
    return t


def export_onnx(torch, net, *, raw: bool = False, size_multiple: int = SIZE_MULTIPLE) -> tuple[bytes, float]:
    """The network as ONNX bytes (opset 17, dynamic height and width), checked by reading it back with
    ``cv2.dnn``: returns ``(onnx, max_abs_difference)`` of the maps on a random input whose sides are multiples
    of ``size_multiple`` (after the sigmoid, or with ``raw`` the outputs as they are: a flow network's vectors);
    an export that OpenCV computes differently (more than 1e-3) is an error."""
    import cv2

    buffer = io.BytesIO()
    dummy = torch.zeros(1, 1, 64, 64)
    with torch.no_grad():
        torch.onnx.export(net, (dummy,), buffer, input_names=["image"], output_names=["maps"], opset_version=17,
                          dynamic_axes={"image": {2: "height", 3: "width"}, "maps": {2: "height", 3: "width"}},
                          dynamo=False)
        x = np.random.default_rng(0).normal(size=(11 * size_multiple, 15 * size_multiple)).astype(np.float32)
        expected = net(torch.from_numpy(x[None, None])).numpy()[0]
    onnx = buffer.getvalue()
    reader = cv2.dnn.readNetFromONNX(np.frombuffer(onnx, np.uint8))
    reader.setInput(x[None, None])
    got = np.asarray(reader.forward(), np.float32)[0]
    if not raw:
        got, expected = 1.0 / (1.0 + np.exp(-got)), 1.0 / (1.0 + np.exp(-expected))
    difference = float(np.abs(got - expected).max())
    if not difference < 1e-3:
        raise RuntimeError(f"the ONNX export differs from the torch network by {difference:.2g} in OpenCV")
    return onnx, difference


def check_training_images(images, labels, pixel_size_um) -> tuple[list, list, list[float]]:
    """``(images, labels, pixel sizes)`` as lists, checked for a network's training: one mask per image, at least
    two, one pixel size or one per image, each pair as :func:`~cellmap.segmentation_learned.train_model` checks
    it; a one-line :class:`~cellmap.segmentation_learned.ModelError` otherwise."""
    from cellmap.segmentation_learned import ModelError, _check_training_pair

    images, labels = list(images), list(labels)
    if len(images) != len(labels):
        raise ModelError(f"{len(images)} images but {len(labels)} masks: give one mask per image")
    if len(images) < 2:
        raise ModelError(f"training needs at least 2 annotated images, got {len(images)}")
    sizes = [float(pixel_size_um)] * len(images) if np.ndim(pixel_size_um) == 0 else list(pixel_size_um)
    if len(sizes) != len(images):
        raise ModelError(f"{len(sizes)} pixel sizes for {len(images)} images")
    for k, (image, mask) in enumerate(zip(images, labels)):
        _check_training_pair(k, np.asarray(image), np.asarray(mask), (f"image #{k + 1}", f"mask #{k + 1}"))
    return images, labels, sizes


def train_network(images, labels, *, pixel_size_um, seed: int = 0, settings: dict | None = None,
                  train_settings: dict | None = None, threads: int = 2, progress=None,
                  small_cell_rule: bool = False, members: int = 1) -> CnnModel:
    """Train the network from images and instance masks (checked like :func:`~cellmap.segmentation_learned.train_model`).

    With ``members`` > 1, that many networks (seeds ``seed``, ``seed + 1``, ...) in one ONNX graph that
    returns the mean of their maps (:func:`fit_network`).

    After training, the seeds are chosen on the training images (:func:`tune_post_processing`), then, with
    ``small_cell_rule``, whether fields of small cells are segmented on a finer grid
    (:func:`tune_small_cell_rule`; switched off if it does not score better on the training images).

    Examples
    --------
    Needs torch (skipped otherwise); a few steps on two synthetic scenes:

    >>> import pytest; _ = pytest.importorskip("torch")
    >>> from cellmap.segmentation_synthetic import phase_scene
    >>> scenes = [phase_scene(shape=(160, 160), pixel_size_um=0.87, n_cells=6, seed=k) for k in (1, 2)]
    >>> model = train_network([s.image for s in scenes], [s.labels for s in scenes], pixel_size_um=0.87,
    ...                       train_settings={"steps": 3, "batch_size": 2, "crop_px": 64, "base_channels": 4})
    >>> model.onnx[:2] != b""
    True
    """
    members = check_members(members)
    images, labels, sizes = check_training_images(images, labels, pixel_size_um)
    s = resolve_cnn_settings(settings or {})
    resolve_train_settings(train_settings or {})
    import_torch()
    pairs = [prepare_pair(image, mask, pixel_size_um=px, settings=s) for image, mask, px in zip(images, labels, sizes)]
    start = time.perf_counter()
    model = fit_network(pairs, settings=s, seed=seed, train_settings=train_settings, threads=threads,
                        progress=progress, members=members)
    if small_cell_rule:
        settings_with_rule, table = tune_small_cell_rule(model, images, labels, sizes)
        model.metadata["small_cell_rule_tuning"] = {"on": "the training images (full size)", "table": table}
        model = CnnModel(onnx=model.onnx, settings=settings_with_rule, metadata=model.metadata)
    model.metadata["fit_seconds"] = round(time.perf_counter() - start, 2)
    model.metadata["n_cells"] = int(sum(len(np.unique(np.asarray(m))) - 1 for m in labels))
    return model


__all__ = ["CNN_DEFAULTS", "CNN_TRAIN_DEFAULTS", "ENSEMBLE_EPS", "TorchMissingError", "check_members", "fit_network",
           "import_torch",
           "prepare_pair", "resolve_train_settings", "train_network", "tune_small_cell_rule", "working_shape"]
