"""Synthesise the example image: fluorescent nuclei of a sparse adherent layer, with ground truth.

Nuclei of 4–6.5 µm equivalent radius (slightly elliptical, randomly oriented, with chromatin-like texture)
mark the cells of a sparse layer on a noisy, unevenly lit background. The layout is what a flow-chamber study
sees: cell centres at least 21 µm apart (hemispherical cells of 10 µm footprint radius do not overlap), three
short rows aligned with the flow (along +x, the image's rightward axis) with 22–32 µm spacing, a few shielding
pairs 21–27 µm apart, and two pairs of nearly touching nuclei whose cells would overlap (outside every pair
model, so `cellmap analyze` flags them). The pixel size (0.65 µm, as a 10x/20x
widefield camera gives) is written as ImageJ calibration, so `cellmap segment` reads it without flags.

Run ``python examples/make_example_image.py OUT.tif`` to write ``OUT.tif`` and ``OUT_labels.tif``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

PIXEL_SIZE_UM = 0.65
SHAPE = (480, 640)  # rows, columns: 312 x 416 µm
N_CELLS = 60
# Centres closer than this would make hemispherical cells of 10 µm footprint radius overlap.
MIN_CENTRE_DISTANCE_UM = 21.0


def make_example_image(path, *, seed: int = 0) -> tuple[Path, Path]:
    """Write a synthetic nuclei image (uint16 ImageJ TIFF) and its instance labels beside it.

    Parameters
    ----------
    path : path-like
        The image to write; the labels go to ``<stem>_labels.tif`` in the same folder.
    seed : int
        Seed of the random layout and noise (the same seed gives the same files).

    Returns
    -------
    image_path, labels_path : pathlib.Path
    """
    from cellmap.core.atomicio import atomic_path

    image, labels = synthesise_nuclei(seed=seed)
    path = Path(path)
    labels_path = path.with_name(f"{path.stem}_labels.tif")
    import tifffile

    calibration = {"resolution": (1 / PIXEL_SIZE_UM, 1 / PIXEL_SIZE_UM), "metadata": {"unit": "um"},
                   "imagej": True}
    with atomic_path(path, suffix=".tif") as tmp:
        tifffile.imwrite(tmp, image, **calibration)
    with atomic_path(labels_path, suffix=".tif") as tmp:
        tifffile.imwrite(tmp, labels.astype(np.uint16), **calibration)
    return path, labels_path


def synthesise_nuclei(*, seed: int = 0, shape: tuple[int, int] = SHAPE,
                      pixel_size_um: float = PIXEL_SIZE_UM) -> tuple[np.ndarray, np.ndarray]:
    """The image (uint16, 12-bit range) and its int32 ground-truth labels, without writing files."""
    from scipy import ndimage as ndi

    rng = np.random.default_rng(seed)
    px = pixel_size_um
    n_rows, n_cols = shape
    labels = np.zeros(shape, dtype=np.int32)
    brightness: dict[int, float] = {}

    def place(x_um: float, y_um: float, radius_um: float, aspect: float, angle_deg: float) -> bool:
        """Rasterise one elliptical nucleus centred at (x, y) µm (physical frame, y up) if it fits."""
        a, b = radius_um * np.sqrt(aspect) / px, radius_um / np.sqrt(aspect) / px
        col0, row0 = x_um / px, (n_rows - 1) - y_um / px
        half = int(np.ceil(max(a, b))) + 1
        r_lo, r_hi = int(np.floor(row0)) - half, int(np.ceil(row0)) + half + 1
        c_lo, c_hi = int(np.floor(col0)) - half, int(np.ceil(col0)) + half + 1
        if r_lo < 0 or c_lo < 0 or r_hi > n_rows or c_hi > n_cols:
            # Cells cut by the border are wanted too; clip the window.
            r_lo, c_lo, r_hi, c_hi = max(r_lo, 0), max(c_lo, 0), min(r_hi, n_rows), min(c_hi, n_cols)
            if r_lo >= r_hi or c_lo >= c_hi:
                return False
        rr, cc = np.mgrid[r_lo:r_hi, c_lo:c_hi]
        dx, dy = cc - col0, row0 - rr  # y up
        t = np.radians(angle_deg)
        u, v = dx * np.cos(t) + dy * np.sin(t), -dx * np.sin(t) + dy * np.cos(t)
        mask = (u / a) ** 2 + (v / b) ** 2 <= 1
        window = labels[r_lo:r_hi, c_lo:c_hi]
        if not mask.any() or (window[mask] > 0).any():
            return False
        cell_id = len(brightness) + 1
        window[mask] = cell_id
        brightness[cell_id] = float(rng.uniform(0.6, 1.4))
        return True

    def random_nucleus() -> tuple[float, float, float]:
        return float(rng.uniform(4.0, 6.5)), float(rng.uniform(1.0, 1.6)), float(rng.uniform(-90, 90))

    width_um, height_um = n_cols * px, n_rows * px
    centres: list[tuple[float, float]] = []

    def place_cell(x_um: float, y_um: float, *, min_distance_um: float = MIN_CENTRE_DISTANCE_UM) -> bool:
        """Place a random nucleus at (x, y) if no other cell centre is closer than ``min_distance_um``."""
        if any(np.hypot(x_um - cx, y_um - cy) < min_distance_um for cx, cy in centres):
            return False
        radius, aspect, angle = random_nucleus()
        if place(x_um, y_um, radius, aspect, angle):
            centres.append((x_um, y_um))
            return True
        return False

    # Rows aligned with the flow (+x): 4-5 cells, centre spacing 22-32 µm (hemispherical cells of 10 µm
    # footprint radius just clear each other), the case the row formula of SPEC §4 describes.
    rows_placed = 0
    while rows_placed < 3:
        x = float(rng.uniform(0.05, 0.35) * width_um)
        y = float(rng.uniform(0.1, 0.9) * height_um)
        n_row = int(rng.integers(4, 6))
        row = [(x + k_spacing, y + float(rng.normal(0, 0.5)))
               for k_spacing in np.cumsum([0.0, *rng.uniform(22.0, 32.0, n_row - 1)])]
        if all(min((np.hypot(px_ - cx, py_ - cy) for cx, cy in centres), default=np.inf) >= 30.0
               for px_, py_ in row):
            for px_, py_ in row:
                place_cell(px_, py_)
            rows_placed += 1
    # Shielding pairs: centre distance 21-27 µm in random directions.
    for _ in range(8):
        x, y = rng.uniform(0.05, 0.95) * width_um, rng.uniform(0.05, 0.95) * height_um
        if place_cell(x, y, min_distance_um=40.0):
            direction, d = rng.uniform(0, 2 * np.pi), rng.uniform(21.0, 27.0)
            place_cell(x + d * np.cos(direction), y + d * np.sin(direction))
    # Two pairs of nearly touching nuclei: their cells would overlap, outside every pair model (flagged).
    for _ in range(2):
        for _attempt in range(200):
            x, y = rng.uniform(0.1, 0.9) * width_um, rng.uniform(0.1, 0.9) * height_um
            if place_cell(x, y, min_distance_um=45.0):
                direction = rng.uniform(0, 2 * np.pi)
                for gap in (12.0, 13.0, 14.0, 15.0):
                    if place_cell(x + gap * np.cos(direction), y + gap * np.sin(direction), min_distance_um=gap - 0.5):
                        break
                break
    # The rest of the sparse layer, scattered at random (border-cut ones included).
    for _ in range(4000):
        if len(brightness) >= N_CELLS:
            break
        place_cell(rng.uniform(-3, width_um + 3), rng.uniform(-3, height_um + 3))

    # Fluorescence: textured nuclei, optical blur, uneven illumination, photon and read noise.
    level = np.zeros(len(brightness) + 1)
    level[1:] = [brightness[i] for i in range(1, len(brightness) + 1)]
    texture = ndi.gaussian_filter(rng.normal(0, 1, shape), 1.5)
    signal = level[labels] * (1 + 0.25 * texture / texture.std()) * (labels > 0)
    # Nuclei are brighter at the centre: scale by the distance to the edge, saturating after ~2 µm.
    inside = ndi.distance_transform_edt(labels > 0) * px
    signal *= 0.65 + 0.35 * np.tanh(inside / 2.0)
    signal = ndi.gaussian_filter(signal, 1.2)  # widefield point-spread function
    rows, cols = np.mgrid[0:n_rows, 0:n_cols]
    illumination = 1.0 - 0.25 * (((cols / n_cols - 0.6) ** 2 + (rows / n_rows - 0.4) ** 2) / 0.5)
    photons = (120 + 900 * signal) * illumination
    counts = rng.poisson(photons).astype(float) + rng.normal(0, 6, shape)
    image = np.clip(np.round(counts), 0, 4095).astype(np.uint16)
    return image, labels


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("output", help="image path (.tif); labels go to <stem>_labels.tif")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    args = parser.parse_args(argv)
    image_path, labels_path = make_example_image(args.output, seed=args.seed)
    print(f"wrote {image_path} and {labels_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
