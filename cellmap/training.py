"""``cellmap train``: a phase-contrast model from annotated image files, checked first, written atomically.

Everything is read and checked before any training starts (counts, shapes, empty masks, pixel sizes), so a
bad input costs nothing and writes nothing. The sidecar records the exact command, the SHA-256 of every
image and mask, the settings and seed, the metrics on the training images and the library versions.
"""

from __future__ import annotations

import shlex
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cellmap.segmentation_cnn import CNN_KIND, save_cnn_model
from cellmap.segmentation_learned import (CNN_CONTACT_MODEL_VERSION, CNN_MODEL_VERSION, MODEL_FORMAT, ModelError, _versions, file_sha256,
                                          save_model, segment_learned, train_model)


def read_training_pairs(images: Sequence[str], masks: Sequence[str], *, pixel_size_um: float | None = None,
                        channel: int | None = None) -> list[dict]:
    """Read and check image/mask pairs; return dicts with ``image``, ``labels``, ``pixel_size_um`` and names.

    Raises
    ------
    ModelError, ImageReadError, PixelSizeError, LabelImageError
        One line naming the file and what is wrong: counts that differ, fewer than two images, a mask of
        another shape than its image, an empty mask, an image without a pixel size.
    """
    from cellmap.imageio import read_image
    from cellmap.importers import import_labels

    if len(images) != len(masks):
        raise ModelError(f"{len(images)} images but {len(masks)} masks (--labels): give one mask per image, "
                         "in the same order")
    if len(images) < 2:
        raise ModelError(f"training needs at least 2 annotated images, got {len(images)}")
    pairs = []
    for image_path, mask_path in zip(images, masks):
        picture = read_image(image_path, channel=channel, pixel_size_um=pixel_size_um)
        # hand outlines often leave stray pixels of a cell's id beside it (every Usiigaci mask does)
        labels = import_labels(mask_path, shape=picture.data.shape, one_region_per_label=False)
        if not (labels > 0).any():
            raise ModelError(f"mask {Path(mask_path).name} is empty (no labelled cell): every training mask "
                             "needs cells")
        pairs.append({"image": picture.data, "labels": labels, "pixel_size_um": picture.pixel_size_um,
                      "pixel_size_source": picture.pixel_size_source, "image_path": str(image_path),
                      "mask_path": str(mask_path)})
    return pairs


#: What ``cellmap train`` can make: the flow network (shipped) or the distance network (both need torch), or the
#: pixel classifier.
KINDS = ("flows", "unet", "forest")


def train_from_files(images: Sequence[str], masks: Sequence[str], output: str, *,
                     pixel_size_um: float | None = None, seed: int = 0, kind: str = "flows",
                     trees: int | None = None, samples_per_image: int | None = None, steps: int | None = None,
                     jobs: int = 1, channel: int | None = None, argv: Sequence[str] | None = None,
                     progress=None, members: int | None = None, base_channels: int | None = None) -> dict:
    """Train a model on image files and write ``output`` and ``output.json``; return a summary.

    Parameters
    ----------
    images, masks : sequences of paths
        Phase-contrast images and their instance masks, in the same order.
    output : path
        The model file; its folder must exist.
    pixel_size_um : float, optional
        Pixel size of every image (µm); default each file's own calibration (an error where it has none).
    seed : int
        Seeds the pixel sample and the forest, or the network's weights, crops and augmentation.
    kind : {"unet", "flows", "forest"}
        ``unet``: the network of :mod:`cellmap.segmentation_cnn`; ``flows``: the flow network of
        :mod:`cellmap.segmentation_flows` (both ONNX; training needs torch, the ``cellmap[train]`` extra);
        ``forest``: the pixel classifier of :mod:`cellmap.segmentation_learned`.
    trees, samples_per_image : int, optional
        Forest only: overrides of :data:`cellmap.segmentation_learned.TRAIN_DEFAULTS`.
    steps : int, optional
        Networks only: training steps (default :data:`cellmap.training_cnn.CNN_TRAIN_DEFAULTS`,
        :data:`cellmap.training_flows.FLOW_TRAIN_DEFAULTS`).
    base_channels : int, optional
        Networks only: channels of the network's first level, doubling per level (default 8; twice as many
        channels take about four times the arithmetic per pixel).
    members : int, optional
        ``unet`` only: networks trained with seeds ``seed``, ``seed + 1``, ... and written as one ONNX graph
        whose maps are the mean of theirs (default 1: one network).
    jobs : int
        Training threads.
    progress : cellmap.core.progress.Progress, optional
        Network only: told ``(step, steps, "loss L")`` as training goes.
    channel : int, optional
        Channel of multi-channel images.
    argv : sequence of str, optional
        The command line, recorded in the sidecar.
    """
    from cellmap.metrics import evaluate

    output = Path(output)
    if kind not in KINDS:
        raise ModelError(f"unknown model kind {kind!r}; expected one of {', '.join(KINDS)}")
    if kind != "forest" and (trees is not None or samples_per_image is not None):
        raise ModelError("trees and samples per image are settings of --kind forest, not of the network")
    if kind == "forest" and (steps is not None or base_channels is not None):
        raise ModelError("steps and base channels are settings of --kind unet or flows, not of the forest")
    if kind != "unet" and members is not None:
        raise ModelError(f"members is a setting of --kind unet, not of --kind {kind}")
    if kind in ("unet", "flows"):
        from cellmap.training_cnn import check_members, import_torch

        members = check_members(1 if members is None else members)
        import_torch()   # before any reading: without torch nothing is done
    if not output.resolve().parent.is_dir():
        raise FileNotFoundError(f"output folder does not exist: {output.parent}")
    pairs = read_training_pairs(images, masks, pixel_size_um=pixel_size_um, channel=channel)
    start = time.perf_counter()
    if kind == "unet":
        from cellmap.training_cnn import train_network

        model = train_network([p["image"] for p in pairs], [p["labels"] for p in pairs],
                              pixel_size_um=[p["pixel_size_um"] for p in pairs], seed=seed,
                              train_settings={"steps": steps, "base_channels": base_channels}, threads=jobs,
                              progress=progress, members=members)
    elif kind == "flows":
        from cellmap.training_flows import train_flow_network

        model = train_flow_network([p["image"] for p in pairs], [p["labels"] for p in pairs],
                                   pixel_size_um=[p["pixel_size_um"] for p in pairs], seed=seed,
                                   train_settings={"steps": steps, "base_channels": base_channels}, threads=jobs,
                                   progress=progress)
    else:
        train_settings = {}
        if trees is not None:
            train_settings["n_estimators"] = int(trees)
        if samples_per_image is not None:
            train_settings["samples_per_image"] = int(samples_per_image)
        model = train_model([p["image"] for p in pairs], [p["labels"] for p in pairs],
                            pixel_size_um=[p["pixel_size_um"] for p in pairs], seed=seed,
                            train_settings=train_settings, n_jobs=jobs,
                            names=[(Path(p["image_path"]).name, Path(p["mask_path"]).name) for p in pairs])
    train_seconds = time.perf_counter() - start
    scores = [evaluate(segment_learned(p["image"], pixel_size_um=p["pixel_size_um"], model=model, n_jobs=jobs),
                       p["labels"]) for p in pairs]
    metrics = {key: round(float(np.mean([s[key] for s in scores])), 4)
               for key in ("centroid_f1", "ap50", "dsb_mean")}
    command = "cellmap " + " ".join(shlex.quote(a) for a in list(argv or [])[1:]) if argv else None
    extra = {
        "command": command,
        "training_data": [{"image": p["image_path"], "image_sha256": file_sha256(p["image_path"]),
                           "mask": p["mask_path"], "mask_sha256": file_sha256(p["mask_path"]),
                           "pixel_size_um": p["pixel_size_um"], "pixel_size_source": p["pixel_size_source"],
                           "n_cells": int(p["labels"].max())} for p in pairs],
        "train_seconds": round(train_seconds, 2),
        "metrics_on_training_images": {**metrics, "note": "resubstitution on the training images, not a "
                                       "held-out estimate (see docs/benchmarks/segmentation.md)"},
    }
    if kind == "unet":
        sidecar = save_cnn_model(model, output, sidecar=cnn_sidecar(model, extra))
    elif kind == "flows":
        sidecar = save_cnn_model(model, output, sidecar=flow_sidecar(model, extra))
    else:
        sidecar = save_model(model, output, extra=extra)
    return {"kind": kind, "n_images": len(pairs), "n_cells": int(sum(p["labels"].max() for p in pairs)),
            "train_seconds": train_seconds, "metrics_on_training_images": metrics,
            "written": [str(output), str(sidecar)]}


def cnn_sidecar(model, extra: dict | None = None) -> dict:
    """The sidecar of a network model: format, kind and version, settings, training record, checksum."""
    import hashlib

    outputs = ["foreground logit", "normalised distance logit"]
    contact = model.metadata.get("n_maps", 2) == 3   # a cellmap that reads 2 maps must not read 3: version 3
    return {"format": MODEL_FORMAT, "version": CNN_CONTACT_MODEL_VERSION if contact else CNN_MODEL_VERSION,
            "kind": CNN_KIND, "outputs": outputs + ["contact logit"] * contact, "settings": model.settings,
            **model.metadata, **(extra or {}), "versions": _versions(),
            "model_sha256": hashlib.sha256(model.onnx).hexdigest(), "model_bytes": len(model.onnx)}


def flow_sidecar(model, extra: dict | None = None) -> dict:
    """The sidecar of a flow model: format, kind and version, settings, training record, checksum."""
    import hashlib

    from cellmap.segmentation_flows import FLOW_KIND, FLOW_MODEL_VERSION, FLOW_SCALE

    return {"format": MODEL_FORMAT, "version": FLOW_MODEL_VERSION, "kind": FLOW_KIND,
            "outputs": ["foreground logit", f"flow dy x {FLOW_SCALE:g}", f"flow dx x {FLOW_SCALE:g}"],
            "settings": model.settings, **model.metadata, **(extra or {}), "versions": _versions(),
            "model_sha256": hashlib.sha256(model.onnx).hexdigest(), "model_bytes": len(model.onnx)}
