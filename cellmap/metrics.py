"""Accuracy of an instance segmentation against hand-made ground truth, as the field measures it.

* AP at an IoU threshold t: one-to-one (Hungarian) matching of predicted and true objects with
  IoU >= t, then ``TP / (TP + FP + FN)`` (StarDist's ``accuracy``, Cellpose's ``average_precision``).
* DSB2018 score: the mean of that AP over t = 0.50, 0.55, ..., 0.95.
* Centroid F1: one-to-one matching of centroids closer than half the median true equivalent radius,
  ``2 TP / (2 TP + FP + FN)``.

The IoU matrix is built sparsely from the label overlaps (only pairs that share pixels), and the
matching is solved separately on each connected group of candidate pairs, so that images with many
thousands of objects stay cheap.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from scipy import ndimage as ndi
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

IOU_THRESHOLDS = tuple(round(0.50 + 0.05 * k, 2) for k in range(10))


class GroundTruthError(ValueError):
    """A ground-truth file that cannot be read as instance labels."""


def _check_labels(labels: np.ndarray, name: str) -> np.ndarray:
    labels = np.asarray(labels)
    if labels.ndim != 2:
        raise ValueError(f"{name} must be a 2D label image, got shape {labels.shape}")
    if not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(f"{name} must hold integer labels, got dtype {labels.dtype}")
    if labels.size and labels.min() < 0:
        raise ValueError(f"{name} must hold labels >= 0 (0 = background), got {labels.min()}")
    return labels


def _sequential(labels: np.ndarray) -> tuple[np.ndarray, int]:
    """Relabel to 1..n (0 stays background); return the relabelled image and n."""
    ids, inverse = np.unique(labels, return_inverse=True)
    inverse = inverse.reshape(labels.shape)
    if ids[0] == 0:
        return inverse.astype(np.int64), len(ids) - 1
    return inverse.astype(np.int64) + 1, len(ids)


def _max_matching(rows: np.ndarray, cols: np.ndarray, quality: np.ndarray, n_rows: int,
                  n_cols: int) -> np.ndarray:
    """One-to-one matching over candidate pairs: the most pairs, then the best total ``quality``.

    Returns the indices (into ``rows``/``cols``) of the chosen pairs. Each connected group of candidate
    pairs is solved with the Hungarian method on its own small dense matrix.
    """
    if len(rows) == 0:
        return np.zeros(0, dtype=np.int64)
    graph = coo_matrix((np.ones(len(rows)), (rows, cols + n_rows)), shape=(n_rows + n_cols,) * 2)
    _, component = connected_components(graph, directed=False)
    pair_component = component[rows]
    order = np.argsort(pair_component, kind="stable")
    bounds = np.flatnonzero(np.diff(pair_component[order])) + 1
    chosen: list[np.ndarray] = []
    for group in np.split(order, bounds):
        if len(group) == 1:
            chosen.append(group)
            continue
        r_ids, r_local = np.unique(rows[group], return_inverse=True)
        c_ids, c_local = np.unique(cols[group], return_inverse=True)
        # A bonus per pair larger than any quality sum makes the count come first.
        bonus = float(len(group) + 1)
        weight = np.zeros((len(r_ids), len(c_ids)))
        weight[r_local, c_local] = bonus + quality[group]
        pair_index = np.full((len(r_ids), len(c_ids)), -1, dtype=np.int64)
        pair_index[r_local, c_local] = group
        r_sel, c_sel = linear_sum_assignment(weight, maximize=True)
        picked = pair_index[r_sel, c_sel]
        chosen.append(picked[picked >= 0])
    return np.concatenate(chosen)


def _overlap_pairs(pred: np.ndarray, true: np.ndarray, n_pred: int, n_true: int):
    """Sparse IoU of every (pred, true) pair that shares pixels; ids are 1-based."""
    both = (pred > 0) & (true > 0)
    key = pred[both] * (n_true + 1) + true[both]
    keys, intersection = np.unique(key, return_counts=True)
    p, t = np.divmod(keys, n_true + 1)
    area_pred = np.bincount(pred.ravel(), minlength=n_pred + 1)
    area_true = np.bincount(true.ravel(), minlength=n_true + 1)
    union = area_pred[p] + area_true[t] - intersection
    return p, t, intersection / union


def _centroids(labels: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Centroids (row, col) and areas in pixels of labels 1..n."""
    if n == 0:
        return np.zeros((0, 2)), np.zeros(0)
    index = np.arange(1, n + 1)
    area = ndi.sum_labels(np.ones(labels.shape), labels, index)
    rows, cols = np.indices(labels.shape, sparse=True)
    r = ndi.sum_labels(np.broadcast_to(rows, labels.shape), labels, index) / area
    c = ndi.sum_labels(np.broadcast_to(cols, labels.shape), labels, index) / area
    return np.column_stack([r, c]), area


def _score(tp: int, fp: int, fn: int) -> float:
    total = tp + fp + fn
    return tp / total if total else 1.0


def evaluate(pred_labels: np.ndarray, true_labels: np.ndarray) -> dict:
    """Compare a predicted instance label image with the ground truth.

    Parameters
    ----------
    pred_labels, true_labels : (M, N) integer arrays
        Instance labels, 0 = background; ids need not be sequential.

    Returns
    -------
    dict
        ``ap50`` (TP/(TP+FP+FN) at IoU >= 0.5), ``dsb_mean`` (mean AP over IoU 0.50:0.05:0.95),
        ``ap_by_iou`` ({threshold: AP}), ``centroid_f1``, ``centroid_precision``, ``centroid_recall``,
        ``n_pred``, ``n_true``, ``tp50``, ``fp50``, ``fn50``, ``centroid_tp``, ``centroid_radius_px``.
        Two empty images score 1.

    Examples
    --------
    >>> import numpy as np
    >>> true = np.zeros((6, 6), int); true[0:3, 0:3] = 1; true[3:6, 3:6] = 2
    >>> pred = np.zeros((6, 6), int); pred[0:3, 0:3] = 7
    >>> r = evaluate(pred, true)
    >>> r["tp50"], r["fp50"], r["fn50"], r["ap50"]
    (1, 0, 1, 0.5)
    """
    pred = _check_labels(pred_labels, "pred_labels")
    true = _check_labels(true_labels, "true_labels")
    if pred.shape != true.shape:
        raise ValueError(f"pred_labels and true_labels must have the same shape, got {pred.shape} "
                         f"and {true.shape}")
    pred, n_pred = _sequential(pred)
    true, n_true = _sequential(true)

    p, t, iou = _overlap_pairs(pred, true, n_pred, n_true)
    ap_by_iou: dict[float, float] = {}
    counts_50 = (0, n_pred, n_true)
    for threshold in IOU_THRESHOLDS:
        keep = iou >= threshold - 1e-12
        matched = _max_matching(p[keep] - 1, t[keep] - 1, iou[keep], n_pred, n_true)
        tp = len(matched)
        ap_by_iou[threshold] = _score(tp, n_pred - tp, n_true - tp)
        if threshold == 0.5:
            counts_50 = (tp, n_pred - tp, n_true - tp)

    c_pred, _ = _centroids(pred, n_pred)
    c_true, area_true = _centroids(true, n_true)
    radius = 0.5 * float(np.median(np.sqrt(area_true / np.pi))) if n_true else 0.0
    if n_pred and n_true:
        dist = cKDTree(c_pred).sparse_distance_matrix(cKDTree(c_true), radius, output_type="ndarray")
        close = dist["v"] <= radius
        # Prefer closer pairs: quality is 1 at zero distance, 0 at the radius.
        quality = 1.0 - dist["v"][close] / radius
        matched = _max_matching(dist["i"][close], dist["j"][close], quality, n_pred, n_true)
        c_tp = len(matched)
    else:
        c_tp = 0
    c_fp, c_fn = n_pred - c_tp, n_true - c_tp
    denominator = 2 * c_tp + c_fp + c_fn
    return {
        "ap50": ap_by_iou[0.5],
        "dsb_mean": float(np.mean(list(ap_by_iou.values()))),
        "ap_by_iou": ap_by_iou,
        "centroid_f1": 2 * c_tp / denominator if denominator else 1.0,
        "centroid_precision": c_tp / n_pred if n_pred else float(n_true == 0),
        "centroid_recall": c_tp / n_true if n_true else float(n_pred == 0),
        "n_pred": n_pred,
        "n_true": n_true,
        "tp50": counts_50[0],
        "fp50": counts_50[1],
        "fn50": counts_50[2],
        "centroid_tp": c_tp,
        "centroid_radius_px": radius,
    }


def labels_from_colours(colour_image: np.ndarray) -> np.ndarray:
    """Instances of a "coloured" mask: the 4-connected components of each non-zero value separately.

    Parameters
    ----------
    colour_image : (M, N) integer array
        Values 1, 2, 3, ... are colours that let touching objects differ (BBBC039 masks); 0 is background.

    Returns
    -------
    (M, N) int32 array of instance ids 1..n.
    """
    colour_image = np.asarray(colour_image)
    out = np.zeros(colour_image.shape, dtype=np.int32)
    offset = 0
    four_connected = ndi.generate_binary_structure(2, 1)
    for value in np.unique(colour_image):
        if value == 0:
            continue
        components, n = ndi.label(colour_image == value, structure=four_connected)
        out[components > 0] = components[components > 0] + offset
        offset += n
    return out


def read_ground_truth(path: str | os.PathLike) -> np.ndarray:
    """Instance labels from a ground-truth file.

    Parameters
    ----------
    path : path-like
        * an RGB(A) PNG whose R channel holds colours 1, 2, 3 (BBBC039 masks): instances are the
          4-connected components of each colour separately;
        * a single-channel integer PNG or TIFF of instance ids (Usiigaci ``instances_ids.png``,
          Cellpose/StarDist label TIFFs): used as is.

    Returns
    -------
    (M, N) int32 array of instance ids, 0 = background.
    """
    path = Path(path)
    if not path.is_file():
        raise GroundTruthError(f"ground-truth file not found: {path}")
    try:
        if path.suffix.lower() in {".tif", ".tiff"}:
            import tifffile

            data = tifffile.imread(path)
        else:
            from PIL import Image

            with Image.open(path) as picture:
                data = np.asarray(picture)
    except Exception as exc:  # noqa: BLE001 - any reader failure is a bad ground-truth file
        raise GroundTruthError(f"cannot read ground truth {path}: {exc}") from None
    data = np.asarray(data)
    if data.ndim == 3 and data.shape[-1] in (3, 4):
        return labels_from_colours(data[..., 0])
    data = np.squeeze(data)
    if data.ndim != 2 or not np.issubdtype(data.dtype, np.integer):
        raise GroundTruthError(f"ground truth {path} must be a 2D integer label image or an RGB(A) "
                               f"colour mask, got shape {data.shape} dtype {data.dtype}")
    return data.astype(np.int32)
