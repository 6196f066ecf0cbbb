"""Phase-contrast segmentation by flows: a U-Net predicts where each cell pixel should move, and the pixels
that arrive at the same place are one cell (Cellpose, Stringer et al. 2021); run without torch (``cv2.dnn``).

The network (the U-Net and input of :mod:`cellmap.segmentation_cnn`; trained by
:mod:`cellmap.training_flows`) predicts three maps on a grid of ``working_pixel_um``:

* the **foreground** probability (cell or not);
* the **flow** (dy, dx): for each cell pixel, the unit vector up the gradient of the cell's own heat map,
  heat diffused inside the cell from its medoid. Every cell has one sink, so the pixels of an elongated cell
  that follow it end in one compact cluster, and the flows of two touching cells point away from each other
  across their shared outline. This separates the touching thin cells of phase contrast that a distance
  ridge merges (docs/benchmarks/segmentation.md, "Session 15").

Instances: the maps are averaged over ``test_time_flips`` orientations of the input (the flow's components
turned back with them); every foreground pixel (``p > foreground_threshold``) follows the flow for
``flow_steps`` Euler steps (bilinear, :func:`cv2.remap`); the end points are binned on the grid, bins holding
at least ``min_bin_count`` points are dilated by ``cluster_radius_px`` and cut into connected clusters, and
each pixel takes its end point's cluster. Clusters smaller than ``min_area_um2`` are dropped, and with
``min_mean_foreground`` > 0 those whose mean foreground probability is lower (faint blobs).

The model file is ONNX with a JSON sidecar (kind :data:`FLOW_KIND`), as the other network models.
"""

from __future__ import annotations

import functools
import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from cellmap.segmentation import SegmentationError

#: ``kind`` in the sidecar of a flow model, and the sidecar versions this cellmap reads.
FLOW_KIND = "unet heat flows + flow following"
FLOW_MODEL_VERSION = 1

#: The network learns the flow times this (unit vectors alone give too weak a gradient next to the
#: foreground's cross-entropy; Cellpose's choice).
FLOW_SCALE = 5.0

#: Settings of the input scaling (fixed by training) and of the post-processing (lengths in working-grid
#: pixels unless said; areas in µm²).
FLOW_DEFAULTS: dict[str, float] = {
    "working_pixel_um": 1.5,
    "flatten_um": 60.0,
    "input_percentile": 0.5,
    "foreground_threshold": 0.5,
    "flow_steps": 200.0,
    "cluster_radius_px": 2.0,
    "min_bin_count": 1.0,
    "min_area_um2": 100.0,
    "min_mean_foreground": 0.0,
    "test_time_flips": 4.0,
}

#: The settings fixed by training (the network saw its inputs so).
FLOW_FIXED = ("working_pixel_um", "flatten_um", "input_percentile")

#: Whole-number settings and their smallest value.
_WHOLE = {"flow_steps": 1, "cluster_radius_px": 0, "min_bin_count": 1}


def resolve_flow_settings(overrides: dict) -> dict:
    """:data:`FLOW_DEFAULTS` with ``overrides`` (None: keep the default), checked.

    Raises
    ------
    SegmentationError
        An unknown key, or a value out of range (one line naming it).

    Examples
    --------
    >>> resolve_flow_settings({"cluster_radius_px": 3})["cluster_radius_px"]
    3.0
    >>> resolve_flow_settings({"flow_steps": 0})
    Traceback (most recent call last):
    ...
    cellmap.segmentation.SegmentationError: flow-model setting flow_steps must be a whole number >= 1, got 0.0
    """
    unknown = sorted(set(overrides) - set(FLOW_DEFAULTS))
    if unknown:
        raise SegmentationError(f"unknown flow-model setting(s) {', '.join(unknown)}; expected some of "
                                f"{', '.join(FLOW_DEFAULTS)}")
    s = dict(FLOW_DEFAULTS)
    for key, value in overrides.items():
        if value is None:
            continue
        value = float(value)
        if not math.isfinite(value):
            raise SegmentationError(f"flow-model setting {key} must be finite, got {value}")
        s[key] = value
    for key, low in _WHOLE.items():
        if s[key] != int(s[key]) or s[key] < low:
            raise SegmentationError(f"flow-model setting {key} must be a whole number >= {low}, got {s[key]}")
    for key in ("working_pixel_um", "flatten_um"):
        if not s[key] > 0:
            raise SegmentationError(f"flow-model setting {key} must be > 0, got {s[key]}")
    if not 0 < s["foreground_threshold"] < 1:
        raise SegmentationError(f"foreground_threshold must lie in (0, 1), got {s['foreground_threshold']}")
    if not 0 <= s["min_mean_foreground"] < 1:
        raise SegmentationError(f"min_mean_foreground must lie in [0, 1), got {s['min_mean_foreground']}")
    if not 0 <= s["input_percentile"] < 50:
        raise SegmentationError(f"input_percentile must lie in [0, 50), got {s['input_percentile']}")
    if s["min_area_um2"] < 0:
        raise SegmentationError(f"min_area_um2 must be >= 0, got {s['min_area_um2']}")
    if s["test_time_flips"] not in (0, 1, 2, 4, 8):
        raise SegmentationError(f"test_time_flips must be 0, 1, 2, 4 or 8, got {s['test_time_flips']:g}")
    return s


def input_settings(settings: dict) -> dict:
    """The settings :func:`cellmap.segmentation_cnn.network_input` reads (the input scaling)."""
    return {key: settings[key] for key in FLOW_FIXED}


@dataclass(frozen=True)
class FlowModel:
    """A trained flow network (ONNX bytes) with its settings.

    Attributes
    ----------
    onnx : bytes
        The network: input ``(1, 1, H, W)`` float32 (H, W multiples of 8), output ``(1, 3, H, W)``: the
        foreground logit and :data:`FLOW_SCALE` times the flow (dy, dx).
    settings : dict
        :data:`FLOW_DEFAULTS` as resolved when it was trained (post-processing chosen on its training images).
    metadata : dict
        The sidecar: command, data hashes, metrics, versions.
    path : str
        Where it was loaded from ("" for a model made in memory).
    """

    onnx: bytes = field(repr=False)
    settings: dict
    metadata: dict = field(default_factory=dict)
    path: str = ""

    @property
    def name(self) -> str:
        """Short name for messages: the file name, or "in-memory model"."""
        return Path(self.path).name if self.path else "in-memory model"

    @functools.cached_property
    def net(self):
        """The OpenCV DNN network, built once per model."""
        try:
            return cv2.dnn.readNetFromONNX(np.frombuffer(self.onnx, np.uint8))
        except cv2.error as exc:
            raise SegmentationError(f"OpenCV cannot read the network of {self.name}: "
                                    f"{str(exc).strip().splitlines()[-1]}") from None


# ------------------------------------------------------------------------------------------------
# the flow field under flips and rotations
# ------------------------------------------------------------------------------------------------


def transform_maps(maps: np.ndarray, quarter_turns: int, mirror: bool) -> np.ndarray:
    """``maps`` (foreground, dy, dx) as the maps of ``np.rot90(image, quarter_turns)``, then mirrored left to
    right if ``mirror``: the arrays moved, and the flow's components turned with them.

    Examples
    --------
    A flow pointing down (+y) points left (-x) once the image turns a quarter clockwise (``np.rot90(·, -1)``
    sends pixel (r, c) to (c, H - 1 - r)):

    >>> maps = np.zeros((3, 2, 2), np.float32); maps[1] = 1.0
    >>> turned = transform_maps(maps, -1, False)
    >>> float(turned[1, 0, 0]), float(turned[2, 0, 0])
    (0.0, -1.0)
    """
    m = np.rot90(maps, quarter_turns, axes=(1, 2))
    vy, vx = m[1], m[2]
    for _ in range(quarter_turns % 4):   # one counter-clockwise quarter turn maps (dy, dx) to (-dx, dy)
        vy, vx = -vx, vy
    m = np.stack([m[0], vy, vx])
    if mirror:
        m = m[:, :, ::-1] * np.array([1.0, 1.0, -1.0], np.float32)[:, None, None]
    return np.ascontiguousarray(m, dtype=np.float32)


# ------------------------------------------------------------------------------------------------
# prediction
# ------------------------------------------------------------------------------------------------


def run_flow_network(model: FlowModel, x: np.ndarray, *, size_multiple: int = 8) -> np.ndarray:
    """(foreground probability, dy, dx), shape (3, P, Q) float32, for a working-grid input ``x`` (P, Q), padded
    by reflection to sides that are multiples of ``size_multiple`` (8: every shipped network's three levels)."""
    rows, cols = x.shape
    pad_r, pad_c = (-rows) % size_multiple, (-cols) % size_multiple
    padded = np.pad(x, ((0, pad_r), (0, pad_c)), mode="reflect") if (pad_r or pad_c) else x
    net = model.net
    net.setInput(np.ascontiguousarray(padded[None, None], dtype=np.float32))
    out = np.asarray(net.forward(), np.float32)[0, :, :rows, :cols]
    if out.shape[0] != 3:
        raise SegmentationError(f"the network of {model.name} returns {out.shape[0]} maps, a flow model 3")
    return np.stack([1.0 / (1.0 + np.exp(-out[0])), out[1] / FLOW_SCALE, out[2] / FLOW_SCALE])


def flow_maps(model: FlowModel, x: np.ndarray, flips: int) -> np.ndarray:
    """The maps of a working-grid input ``x`` averaged over ``flips`` orientations (0/1: as it is; 2: mirrored;
    4: quarter turns; 8: both), each turned back, the flow's components with it."""
    from cellmap.segmentation_cnn import _orientation

    if flips <= 1:
        return run_flow_network(model, x)
    total = None
    for k in range(int(flips)):
        turns, mirror = _orientation(k, int(flips))
        view = np.ascontiguousarray(np.rot90(x[:, ::-1] if mirror else x, turns))
        maps = transform_maps(run_flow_network(model, view), -turns, False)
        if mirror:
            maps = transform_maps(maps, 0, True)
        total = maps if total is None else total + maps
    return total / flips


def predict_flow_maps(image: np.ndarray, *, pixel_size_um: float, model: FlowModel,
                      test_time_flips: int | None = None) -> np.ndarray:
    """(3, P, Q) maps of ``image`` on the model's working grid (see :func:`flow_maps`)."""
    from cellmap.segmentation_cnn import network_input

    x = network_input(image, pixel_size_um=pixel_size_um, settings=input_settings(model.settings))
    flips = model.settings["test_time_flips"] if test_time_flips is None else test_time_flips
    return flow_maps(model, x, int(flips))


def follow_flows(flow: np.ndarray, foreground: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """End points (rows, cols; float32) of every foreground pixel after ``steps`` Euler steps along ``flow``
    (2, P, Q), bilinear, the flow 0 outside the foreground; points are held inside the image.

    Examples
    --------
    >>> flow = np.zeros((2, 5, 5), np.float32); flow[1] = 1.0   # everything moves right
    >>> ys, xs = follow_flows(flow, np.ones((5, 5), bool), 10)
    >>> float(xs.min()), float(xs.max())
    (4.0, 4.0)
    """
    rows, cols = foreground.shape
    ys, xs = np.nonzero(foreground)
    n = len(ys)
    if n == 0:
        return np.zeros(0, np.float32), np.zeros(0, np.float32)
    width = 1024   # the points as a (-1, 1024) image: cv2.remap takes fewer than 32767 columns
    pad = (-n) % width
    py = np.pad(ys.astype(np.float32), (0, pad)).reshape(-1, width)
    px = np.pad(xs.astype(np.float32), (0, pad)).reshape(-1, width)
    fy = np.ascontiguousarray(flow[0] * foreground, np.float32)
    fx = np.ascontiguousarray(flow[1] * foreground, np.float32)
    for _ in range(int(steps)):
        dy = cv2.remap(fy, px, py, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        dx = cv2.remap(fx, px, py, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        np.clip(py + dy, 0, rows - 1, out=py)
        np.clip(px + dx, 0, cols - 1, out=px)
    return py.ravel()[:n], px.ravel()[:n]


def labels_from_flows(maps: np.ndarray, settings: dict | None = None, *, ends=None) -> np.ndarray:
    """Instances on the working grid from (foreground probability, dy, dx) maps (see the module text).

    Parameters
    ----------
    maps : (3, P, Q) float array
    settings : dict, optional
        Overrides of :data:`FLOW_DEFAULTS`.
    ends : (rows, cols), optional
        The end points of :func:`follow_flows` for this foreground and number of steps, when already known
        (the post-processing tuning reuses them).

    Returns
    -------
    (P, Q) int32 labels, 0 = background.
    """
    s = resolve_flow_settings(settings or {})
    foreground = maps[0] > s["foreground_threshold"]
    shape = foreground.shape
    if not foreground.any():
        return np.zeros(shape, np.int32)
    py, px = follow_flows(maps[1:], foreground, int(s["flow_steps"])) if ends is None else ends
    by, bx = np.rint(py).astype(np.int64), np.rint(px).astype(np.int64)
    counts = np.bincount(by * shape[1] + bx, minlength=shape[0] * shape[1]).reshape(shape)
    occupied = (counts >= s["min_bin_count"]).astype(np.uint8)
    radius = int(s["cluster_radius_px"])
    if radius > 0:
        disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
        occupied = cv2.dilate(occupied, disk)
    _, clusters = cv2.connectedComponents(occupied, connectivity=8)
    labels = np.zeros(shape, np.int32)
    ys, xs = np.nonzero(foreground)
    labels[ys, xs] = clusters[by, bx]
    area = np.bincount(labels.ravel())
    keep = area >= s["min_area_um2"] / s["working_pixel_um"] ** 2
    if s["min_mean_foreground"] > 0:
        mean_p = np.bincount(labels.ravel(), weights=maps[0].ravel(), minlength=len(area)) / np.maximum(area, 1)
        keep &= mean_p >= s["min_mean_foreground"]
    keep[0] = False
    new_id = np.zeros(len(area), np.int32)
    new_id[keep] = np.arange(1, int(keep.sum()) + 1, dtype=np.int32)
    return new_id[labels]


def segment_flow_tile(image: np.ndarray, *, pixel_size_um: float, model: FlowModel, settings: dict,
                      n_jobs: int = 2) -> np.ndarray:
    """Full-size labels of one image (or tile) with ``settings`` (resolved)."""
    from cellmap.segmentation_learned import resample_labels

    threads = cv2.getNumThreads()
    cv2.setNumThreads(int(n_jobs))
    try:
        maps = predict_flow_maps(image, pixel_size_um=pixel_size_um, model=model,
                                 test_time_flips=int(settings["test_time_flips"]))
        labels = labels_from_flows(maps, settings)
    finally:
        cv2.setNumThreads(threads)
    return resample_labels(labels, image.shape).astype(np.int32)


# ------------------------------------------------------------------------------------------------
# files
# ------------------------------------------------------------------------------------------------


def flow_model_from_file(path: str, payload: bytes, meta: dict) -> FlowModel:
    """A :class:`FlowModel` from a file's bytes and its (already checked) sidecar; the network is parsed once."""
    if hashlib.sha256(payload).hexdigest() != meta.get("model_sha256"):
        raise SegmentationError(f"model {Path(path).name} does not match the checksum in its sidecar "
                                "(changed or truncated)")
    stored = {k: v for k, v in meta.get("settings", {}).items() if k in FLOW_DEFAULTS}
    model = FlowModel(onnx=payload, settings=resolve_flow_settings(stored), metadata=meta, path=path)
    _ = model.net   # a file OpenCV cannot read is an error at load time, not at the first image
    return model


__all__ = ["FLOW_DEFAULTS", "FLOW_FIXED", "FLOW_KIND", "FLOW_MODEL_VERSION", "FLOW_SCALE", "FlowModel",
           "flow_maps", "flow_model_from_file", "follow_flows", "input_settings", "labels_from_flows",
           "predict_flow_maps", "resolve_flow_settings", "run_flow_network", "segment_flow_tile",
           "transform_maps"]
