"""Phase-contrast segmentation by a small convolutional network, run without torch (OpenCV's DNN module).

A U-Net (a few thousand weights per layer; trained by :mod:`cellmap.training_cnn`, which needs the
optional ``cellmap[train]`` extra with torch) predicts two maps on a grid of ``working_pixel_um``:

* the **foreground** probability (cell or not);
* the **normalised distance**: inside each cell, the distance to the cell's own outline divided by the
  largest such distance of that cell. Every cell, however thin and long, has a ridge of value 1 along its
  spine, and touching cells are separated by a valley of 0 at their shared outline. This is what gives the
  thin elongated cells of phase contrast a seed each (a pixel classifier's "interior" class misses them);
* optionally (format version 3) the **contact** probability: the shared outline of two touching cells.

Instances: seeds are the connected regions where the normalised distance exceeds ``seed_threshold``
(within the foreground; with ``seed_prominence`` > 0 only the caps of its peaks that rise that much above
the saddle to a higher peak), grown by a watershed on the negative distance over the foreground
(``p_foreground > foreground_threshold``); objects smaller than ``min_area_um2`` are dropped. With a contact
map and ``contact_threshold`` > 0, the seeds are cut along the contacts (pixels whose contact probability
reaches the threshold are no seed), so that touching cells whose distance ridges join above the seed
threshold still get a seed each.

The network file is ONNX (``MODEL.onnx``), read by ``cv2.dnn`` (opencv-python-headless is a dependency
already), so inference needs no extra package. Its sidecar ``MODEL.onnx.json`` holds the format and version,
the settings, the exact training command, the SHA-256 of every training file, the metrics and the library
versions. Unlike a pickle, an ONNX file holds no code.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from cellmap.segmentation import SegmentationError, _blur, _check_image, _check_pixel_size

#: ``kind`` in the sidecar of a network model.
CNN_KIND = "unet normalised distance + seeded watershed"

#: Settings of the input scaling and the post-processing (lengths in µm, areas in µm²); stored in every model.
CNN_DEFAULTS: dict[str, float] = {
    "working_pixel_um": 1.5,
    "flatten_um": 60.0,
    "foreground_threshold": 0.5,
    "seed_threshold": 0.5,
    "min_seed_area_um2": 20.0,
    "min_area_um2": 100.0,
    "input_percentile": 0.5,
    "test_time_flips": 4.0,
    "seed_prominence": 0.0,
    "small_cell_area_um2": 0.0,
    "small_cell_pixel_um": 0.0,
    "contact_threshold": 0.0,
}

#: The settings fixed by training (the network saw its inputs so); the others may be changed per run.
CNN_FIXED = ("working_pixel_um", "flatten_um", "input_percentile")

#: Settings of version-1 models (made before these settings existed): inputs scaled by the median absolute
#: deviation (``input_percentile`` 0), no test-time flips and no seed prominence, as they were tuned.
CNN_V1_SETTINGS: dict[str, float] = {"input_percentile": 0.0, "test_time_flips": 0.0, "seed_prominence": 0.0}

#: Settings that may be 0 (an option switched off), with their upper bounds (exclusive).
_ZERO_ALLOWED = {"input_percentile": 50.0, "test_time_flips": 8.0 + 1e-9, "seed_prominence": 1.0,
                 "small_cell_area_um2": 1e6, "small_cell_pixel_um": 10.0, "contact_threshold": 1.0}

#: The network's input size must be a multiple of this (its depth: three 2x poolings).
SIZE_MULTIPLE = 8


def resolve_cnn_settings(overrides: dict) -> dict:
    """:data:`CNN_DEFAULTS` with ``overrides``; unknown keys and non-positive values are errors.

    ``input_percentile`` (0 or in (0, 50)), ``test_time_flips`` (0, 2, 4 or 8), ``seed_prominence``
    ([0, 1)), the small-cell rule (``small_cell_area_um2`` and ``small_cell_pixel_um``, both 0 or both
    > 0) and ``contact_threshold`` ([0, 1), a network with a contact map only) may be 0: switched off.
    """
    optional = {}
    for key, upper in _ZERO_ALLOWED.items():
        value = overrides.get(key)
        if value is None:
            continue
        value = float(value)
        if not (math.isfinite(value) and 0 <= value < upper):
            raise SegmentationError(f"network-model setting {key} must lie in [0, {upper:g}), got {value}")
        optional[key] = value
    if optional.get("test_time_flips", 0) not in (0, 1, 2, 4, 8):
        raise SegmentationError(f"test_time_flips must be 0, 1, 2, 4 or 8, got {optional['test_time_flips']:g}")
    rest = {k: v for k, v in overrides.items() if k not in _ZERO_ALLOWED}
    s = {**resolve_model_settings(CNN_DEFAULTS, rest, "network-model"), **optional}
    if (s["small_cell_area_um2"] > 0) != (s["small_cell_pixel_um"] > 0):
        raise SegmentationError("small_cell_area_um2 and small_cell_pixel_um go together: set both > 0 (the "
                                f"small-cell rule) or both 0, got {s['small_cell_area_um2']:g} and "
                                f"{s['small_cell_pixel_um']:g}")
    return s


def resolve_model_settings(defaults: dict, overrides: dict, what: str) -> dict:
    """``defaults`` with ``overrides`` (None: keep the default); unknown keys, values that are not finite and > 0,
    and thresholds outside (0, 1) are errors naming ``what`` model's setting."""
    unknown = sorted(set(overrides) - set(defaults))
    if unknown:
        raise SegmentationError(f"unknown {what} setting(s) {', '.join(unknown)}; expected some of "
                                f"{', '.join(defaults)}")
    s = dict(defaults)
    for key, value in overrides.items():
        if value is None:
            continue
        value = float(value)
        if not (math.isfinite(value) and value > 0):
            raise SegmentationError(f"{what} setting {key} must be finite and > 0, got {value}")
        s[key] = value
    for key in ("foreground_threshold", "seed_threshold"):
        if not 0 < s[key] < 1:
            raise SegmentationError(f"{key} must lie in (0, 1), got {s[key]}")
    return s


@dataclass(frozen=True)
class CnnModel:
    """A trained network (ONNX bytes) with the settings it was trained with.

    Attributes
    ----------
    onnx : bytes
        The network, input ``(1, 1, H, W)`` float32 (H, W multiples of :data:`SIZE_MULTIPLE`), output
        ``(1, 2, H, W)``: foreground logit and normalised-distance logit, or ``(1, 3, H, W)`` with the
        contact logit third.
    settings : dict
        :data:`CNN_DEFAULTS` as resolved at training time.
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
# input and target on the working grid (shared by training and inference)
# ------------------------------------------------------------------------------------------------


def working_shape(shape: tuple[int, int], pixel_size_um: float, working_pixel_um: float) -> tuple[int, int]:
    """Shape of an image of ``shape`` resampled from ``pixel_size_um`` to ``working_pixel_um``."""
    scale = pixel_size_um / working_pixel_um
    return max(1, int(round(shape[0] * scale))), max(1, int(round(shape[1] * scale)))


def network_input(image: np.ndarray, *, pixel_size_um: float, settings: dict | None = None) -> np.ndarray:
    """The network's input: the image flattened by its own wide blur, resampled to the working pixel size,
    centred on its median and scaled, float32 on the working grid.

    The scale is the image's own contrast range, from the ``input_percentile`` to the
    ``100 - input_percentile`` percentile (x 1/10, clipped to ±20), so that sparse high-contrast fields
    and crowded low-contrast fields reach the network on one range (the median absolute deviation, which
    ``input_percentile`` 0 selects and every model of version 1 used, measures the background noise, so
    sparse fields reached the network clipped; as in version 1, that scaling does not centre the image).

    Examples
    --------
    >>> from cellmap.segmentation_synthetic import phase_scene
    >>> scene = phase_scene(shape=(120, 100), pixel_size_um=0.87, n_cells=3, seed=0)
    >>> network_input(scene.image, pixel_size_um=0.87).shape
    (70, 58)
    """
    image = _check_image(image)
    px = _check_pixel_size(pixel_size_um)
    s = resolve_cnn_settings(settings or {})
    data = image.astype(np.float32)
    illumination = _blur(data, s["flatten_um"] / px)
    flat = data / np.maximum(illumination, 1e-6 * max(float(np.abs(illumination).max()), 1e-30)) - 1.0
    shape = working_shape(flat.shape, px, s["working_pixel_um"])
    interpolation = cv2.INTER_AREA if shape[0] < flat.shape[0] else cv2.INTER_LINEAR
    flat = cv2.resize(flat, (shape[1], shape[0]), interpolation=interpolation)
    centre = float(np.median(flat))
    if s["input_percentile"] > 0:
        low, high = np.percentile(flat, [s["input_percentile"], 100 - s["input_percentile"]])
        spread = float(high - low) / 10.0
    else:   # version 1 exactly: scaled by the MAD but not centred (the network was trained so)
        spread = float(np.median(np.abs(flat - centre))) * 1.4826
        centre = 0.0
    return np.clip((flat - centre) / max(spread, 1e-12), -20, 20).astype(np.float32)


def normalised_distance(labels: np.ndarray) -> np.ndarray:
    """Per cell, the distance of each pixel to the cell's outline over the cell's largest distance (0..1).

    The outline is every cell pixel with a 4-neighbour of another value (background or a touching cell),
    so touching cells meet at 0. A cell that is all outline (one or two pixels wide) is 1 throughout.
    Background is 0.

    Examples
    --------
    >>> labels = np.zeros((7, 9), int); labels[1:6, 1:4] = 1; labels[1:6, 4:8] = 2
    >>> d = normalised_distance(labels)
    >>> float(d[3, 2]), float(d[3, 0]), float(d[3, 3])
    (1.0, 0.0, 0.0)
    """
    from scipy import ndimage as ndi

    labels = np.asarray(labels).astype(np.int64)
    padded = np.pad(labels, 1, mode="constant")
    centre = padded[1:-1, 1:-1]
    edge = ((centre != padded[:-2, 1:-1]) | (centre != padded[2:, 1:-1]) | (centre != padded[1:-1, :-2])
            | (centre != padded[1:-1, 2:]))
    cell = labels > 0
    distance = cv2.distanceTransform((cell & ~edge).astype(np.uint8), cv2.DIST_L2, 5)
    n = int(labels.max())
    peak = np.zeros(n + 1, np.float32)
    if n:
        peak[1:] = ndi.maximum(distance, labels, index=np.arange(1, n + 1))
    out = np.where(cell, distance / np.maximum(peak[labels], 1e-6), 0.0).astype(np.float32)
    out[cell & (peak[labels] <= 0)] = 1.0
    return out


# ------------------------------------------------------------------------------------------------
# prediction
# ------------------------------------------------------------------------------------------------


def predict_maps(image: np.ndarray, *, pixel_size_um: float, model: CnnModel,
                 test_time_flips: int | None = None, working_pixel_um: float | None = None) -> np.ndarray:
    """Foreground probability and normalised distance (and the contact probability, for a network with a
    contact map) on the working grid, shape (2, P, Q) or (3, P, Q) float32.

    ``test_time_flips``: see :func:`flipped_maps` (default: the model's setting). ``working_pixel_um``:
    the grid the image is resampled to (default: the model's, the one it was trained on; a finer grid
    shows the network the cells larger, see :func:`inference_grid_um`).
    """
    settings = model.settings if working_pixel_um is None else {**model.settings,
                                                                "working_pixel_um": float(working_pixel_um)}
    x = network_input(image, pixel_size_um=pixel_size_um, settings=settings)
    flips = model.settings.get("test_time_flips", 0) if test_time_flips is None else test_time_flips
    return flipped_maps(model, x, int(flips))


def flipped_maps(model: CnnModel, x: np.ndarray, flips: int) -> np.ndarray:
    """The network's maps for a working-grid input ``x``, averaged over ``flips`` orientations.

    With ``flips`` 2 (mirror), 4 (90° rotations) or 8 (both) the maps are the mean over that many of the
    input's flips and rotations, each mapped back; 0 or 1: the input as it is. The network's errors differ
    between orientations, so the mean is smoother and its distance ridges are more even.

    Examples
    --------
    >>> [_orientation(k, 8) for k in (0, 3, 4)]
    [(0, False), (3, False), (0, True)]
    """
    if flips <= 1:
        return run_network(model, x)
    total = None
    for k in range(flips):
        rotations, mirror = _orientation(k, flips)
        view = np.ascontiguousarray(np.rot90(x[:, ::-1] if mirror else x, rotations))
        maps = np.rot90(run_network(model, view), -rotations, axes=(1, 2))
        maps = maps[:, :, ::-1] if mirror else maps
        total = maps.copy() if total is None else total + maps
    return total / flips


def _orientation(k: int, flips: int) -> tuple[int, bool]:
    """The ``k``-th of ``flips`` orientations: (quarter turns, mirrored first)."""
    if flips == 2:
        return 0, k == 1
    return k % 4, k >= 4


def run_network(model: CnnModel, x: np.ndarray) -> np.ndarray:
    """The network's maps (after the sigmoid; 2, or 3 with a contact map) for a working-grid input ``x`` (P, Q)."""
    rows, cols = x.shape
    pad_r, pad_c = (-rows) % SIZE_MULTIPLE, (-cols) % SIZE_MULTIPLE
    padded = np.pad(x, ((0, pad_r), (0, pad_c)), mode="reflect") if (pad_r or pad_c) else x
    net = model.net
    net.setInput(np.ascontiguousarray(padded[None, None], dtype=np.float32))
    logits = np.asarray(net.forward(), np.float32)[0, :, :rows, :cols]
    return 1.0 / (1.0 + np.exp(-logits))


def median_object_area_um2(labels: np.ndarray, working_pixel_um: float) -> float:
    """Median area of the objects of a labels image in µm² (0 if there are none).

    Examples
    --------
    >>> labels = np.zeros((4, 10), int); labels[:2, :2] = 1; labels[:, 4:7] = 2; labels[:1, 8:] = 3
    >>> median_object_area_um2(labels, 0.5)
    1.0
    """
    areas = np.bincount(np.asarray(labels).ravel())[1:]
    areas = areas[areas > 0]
    return float(np.median(areas)) * float(working_pixel_um) ** 2 if len(areas) else 0.0


def inference_grid_um(image: np.ndarray, *, pixel_size_um: float, model: CnnModel, settings: dict) -> float:
    """The working pixel size to segment ``image`` on: the model's, or with the small-cell rule switched on
    (``small_cell_area_um2`` > 0) ``small_cell_pixel_um`` for a field of small cells.

    A field is of small cells when the median object of a quick pass (the model's grid, no test-time flips)
    is smaller than ``small_cell_area_um2``: touching thin cells are then merged most often (their distance
    ridges join), and a finer grid shows them to the network at the size of the cells it separates well.
    The rule reads only the image; its two settings are chosen on training images (``cellmap train``).
    """
    s = resolve_cnn_settings(settings)
    if not s["small_cell_area_um2"] > 0:
        return s["working_pixel_um"]
    quick = labels_from_maps(predict_maps(image, pixel_size_um=pixel_size_um, model=model, test_time_flips=0),
                             settings=s)
    small = 0 < median_object_area_um2(quick, s["working_pixel_um"]) < s["small_cell_area_um2"]
    return s["small_cell_pixel_um"] if small else s["working_pixel_um"]


def labels_from_maps(maps: np.ndarray, *, settings: dict | None = None) -> np.ndarray:
    """Instances from the maps (working grid): seeds on the distance ridge (cut along the contacts when
    ``contact_threshold`` > 0), watershed over the foreground.

    Parameters
    ----------
    maps : (2, P, Q) or (3, P, Q) float array
        Foreground probability, normalised distance and, third, the contact probability (only read when
        ``contact_threshold`` > 0).
    settings : dict, optional
        Overrides of :data:`CNN_DEFAULTS` (thresholds and areas).

    Returns
    -------
    (P, Q) int32 labels on the working grid.
    """
    from skimage.segmentation import watershed

    s = resolve_cnn_settings(settings or {})
    area_px = s["working_pixel_um"] ** 2
    p_foreground, distance = maps[0], maps[1]
    foreground = p_foreground > s["foreground_threshold"]
    seeds = (distance > s["seed_threshold"]) & foreground
    if s["contact_threshold"] > 0:
        if maps.shape[0] < 3:
            raise SegmentationError("contact_threshold needs a network with a contact map (format version 3); "
                                    "this network has 2 maps: set contact_threshold 0")
        seeds &= maps[2] < s["contact_threshold"]
    if s["seed_prominence"] > 0:
        # two touching cells whose ridges meet above the threshold get a seed each when the valley between
        # their peaks is at least seed_prominence deep
        from skimage.morphology import h_maxima

        seeds &= h_maxima(distance, s["seed_prominence"]).astype(bool)
    n, markers, stats, _ = cv2.connectedComponentsWithStats(seeds.astype(np.uint8), connectivity=8)
    keep = stats[:, cv2.CC_STAT_AREA] >= s["min_seed_area_um2"] / area_px
    keep[0] = False
    new_id = np.zeros(n, np.int32)
    new_id[keep] = np.arange(1, int(keep.sum()) + 1, dtype=np.int32)
    labels = watershed(-distance, new_id[markers], mask=foreground)
    area = np.bincount(labels.ravel())
    keep = area >= s["min_area_um2"] / area_px
    keep[0] = False
    new_id = np.zeros(len(area), np.int32)
    new_id[keep] = np.arange(1, int(keep.sum()) + 1, dtype=np.int32)
    return new_id[labels]


# ------------------------------------------------------------------------------------------------
# files
# ------------------------------------------------------------------------------------------------


def save_cnn_model(model: CnnModel, path: str | os.PathLike, *, sidecar: dict) -> Path:
    """Write the ONNX network and its JSON sidecar atomically (both or neither); return the sidecar path."""
    from cellmap.core.atomicio import atomic_path

    path = Path(path)
    side = path.with_name(path.name + ".json")
    with atomic_path(path) as tmp_model, atomic_path(side) as tmp_side:
        tmp_model.write_bytes(model.onnx)
        tmp_side.write_text(json.dumps(sidecar, indent=2, default=_json_default) + "\n", encoding="utf-8")
        umask = os.umask(0)
        os.umask(umask)
        for tmp in (tmp_model, tmp_side):   # temporary files are private; a model is for reading by all
            os.chmod(tmp, 0o666 & ~umask)
    return side


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def cnn_model_from_file(path: str, payload: bytes, meta: dict) -> CnnModel:
    """A :class:`CnnModel` from a file's bytes and its (already checked) sidecar; the network is parsed once."""
    if hashlib.sha256(payload).hexdigest() != meta.get("model_sha256"):
        raise SegmentationError(f"model {Path(path).name} does not match the checksum in its sidecar "
                                "(changed or truncated)")
    stored = {k: v for k, v in meta.get("settings", {}).items() if k in CNN_DEFAULTS}
    settings = resolve_cnn_settings({**(CNN_V1_SETTINGS if meta.get("version") == 1 else {}), **stored})
    model = CnnModel(onnx=payload, settings=settings, metadata=meta, path=path)
    _ = model.net   # a file OpenCV cannot read is an error at load time, not at the first image
    return model


__all__ = ["CNN_DEFAULTS", "CNN_FIXED", "CNN_V1_SETTINGS", "CNN_KIND", "CnnModel", "flipped_maps", "inference_grid_um", "labels_from_maps",
           "median_object_area_um2", "network_input",
           "normalised_distance", "predict_maps", "resolve_cnn_settings", "run_network", "save_cnn_model",
           "working_shape"]
