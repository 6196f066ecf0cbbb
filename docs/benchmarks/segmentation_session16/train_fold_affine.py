"""Session 16 trial (not in the package): training views turned by any angle and zoomed, for the flow network.

``python train_fold_affine.py FOLD SETTINGS_JSON OUT_DIR`` runs ``train_fold.py`` with every training crop drawn
by :func:`augment_affine` (any angle, zoom log-uniform in [1/1.3, 1.3], mirrored at random) in place of
``cellmap.training_cnn._augment``'s quarter turns. ``python train_fold_affine.py --check`` verifies that a view's
flows are the heat flows of its own cells (median cosine, printed).
"""
import math
import runpy
import sys

import numpy as np

import cellmap.training_cnn as training_cnn
from cellmap.segmentation_flows import transform_maps

MAX_ZOOM, FREE_ROTATION = 1.3, True
_quarter_turns = training_cnn._augment


def augment_affine(x: np.ndarray, y: np.ndarray, rng: np.random.Generator, crop: int, *, max_zoom: float,
                   free_rotation: bool) -> tuple[np.ndarray, np.ndarray]:
    """One random ``crop`` x ``crop`` view of a prepared pair, turned by any angle (``free_rotation``; else a
    multiple of 90°), zoomed by a log-uniform factor in [1/max_zoom, max_zoom] and mirrored at random, the flow's
    components turned with it; then the gain, offset, noise and blur of :func:`cellmap.training_cnn._augment`.

    The input is resampled bilinearly, the targets by their nearest pixel (a flow stays a flow of one cell).
    Views are taken where the turned crop lies inside the image; an image too small for that falls back to
    :func:`~cellmap.training_cnn._augment`.
    """
    import cv2

    from cellmap.training_cnn import _intensity_augment

    zoom = float(np.exp(rng.uniform(-np.log(max_zoom), np.log(max_zoom)))) if max_zoom > 1 else 1.0
    angle = float(rng.uniform(0, 360)) if free_rotation else 90.0 * int(rng.integers(0, 4))
    reach = crop / (2 * zoom) * (abs(math.cos(math.radians(angle))) + abs(math.sin(math.radians(angle))))
    rows, cols = x.shape
    if rows < 2 * reach + 2 or cols < 2 * reach + 2:
        return _quarter_turns(x, y, rng, crop, turn_target=transform_maps)
    cy = float(rng.uniform(reach, rows - 1 - reach))
    cx = float(rng.uniform(reach, cols - 1 - reach))
    m = cv2.getRotationMatrix2D((cx, cy), angle, zoom)
    m[:, 2] += (crop - 1) / 2 - np.array([cx, cy])   # the view's centre is the chosen point
    if rng.random() < 0.5:   # mirrored left to right
        m = np.array([[-1.0, 0.0, crop - 1.0], [0.0, 1.0, 0.0]]) @ np.vstack([m, [0.0, 0.0, 1.0]])
    size = (crop, crop)
    view = cv2.warpAffine(x, m, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    target = np.stack([cv2.warpAffine(np.ascontiguousarray(c), m, size, flags=cv2.INTER_NEAREST,
                                      borderMode=cv2.BORDER_CONSTANT) for c in y])
    # (dx, dy) of the source becomes m[:, :2] @ (dx, dy) in the view; lengths are kept
    a = m[:, :2] / zoom
    dx, dy = target[2].copy(), target[1].copy()
    target[2] = a[0, 0] * dx + a[0, 1] * dy
    target[1] = a[1, 0] * dx + a[1, 1] * dy
    return _intensity_augment(view.astype(np.float32), rng), np.ascontiguousarray(target, dtype=np.float32)



def _patched(x, y, rng, crop, turn_target=None):
    return augment_affine(x, y, rng, crop, max_zoom=MAX_ZOOM, free_rotation=FREE_ROTATION)


def check() -> None:
    from scipy import ndimage as ndi

    from cellmap.segmentation_synthetic import phase_scene
    from cellmap.training_flows import heat_flows

    scene = phase_scene(shape=(400, 400), pixel_size_um=1.5, n_cells=14, seed=4)
    y = np.concatenate([(scene.labels > 0)[None], 5.0 * heat_flows(scene.labels), scene.labels[None]])
    rng = np.random.default_rng(0)
    for _ in range(4):
        _, target = augment_affine(scene.image.astype(np.float32), y.astype(np.float32), rng, 96,
                                   max_zoom=MAX_ZOOM, free_rotation=FREE_ROTATION)
        cells = target[3].astype(int)
        cut = np.unique(np.concatenate([cells[0], cells[-1], cells[:, 0], cells[:, -1]]))
        inner = ndi.binary_erosion((cells > 0) & ~np.isin(cells, cut), iterations=2)
        f = heat_flows(cells)
        print("median cosine", float(np.median((f[0] * target[1] + f[1] * target[2])[inner] / 5.0)))


if __name__ == "__main__":
    if sys.argv[1:] == ["--check"]:
        check()
    else:
        training_cnn._augment = _patched
        sys.argv = ["train_fold.py", sys.argv[1], sys.argv[2], "{}", sys.argv[3]]
        runpy.run_path(str(__import__("pathlib").Path(__file__).with_name("train_fold.py")), run_name="__main__")
