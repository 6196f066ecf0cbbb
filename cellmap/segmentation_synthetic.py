"""Synthetic microscopy scenes with known cells, for tests and the stability benchmark.

A scene is defined in µm (cell centres, semi-axes, orientations) and rendered at any pixel size, so
the same cells can be drawn at two magnifications. Degradations (noise, blur, uneven illumination) are
separate functions so that a benchmark can push each one on its own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Scene:
    """A rendered scene: ``image`` (float32), true instance ``labels`` (int32) and the cells in µm.

    ``cells`` has one row per cell: centre x_um, centre y_um (both from the top-left corner, x along
    columns, y along rows), semi-axes a_um >= b_um, orientation angle_rad.
    """

    image: np.ndarray
    labels: np.ndarray
    cells: np.ndarray
    pixel_size_um: float


def place_cells(size_um: tuple[float, float], *, n_cells: int, radius_um: float = 8.0,
                elongation: float = 1.3, min_gap_um: float = -2.0, seed: int = 0,
                max_tries: int = 20000) -> np.ndarray:
    """Random non-overlapping elliptical cells in a field of ``size_um`` = (height, width).

    ``min_gap_um`` < 0 lets neighbours overlap by that much (touching cells), measured between circles
    of each cell's mean semi-axis. Returns an array (n, 5): x_um, y_um, a_um, b_um, angle_rad; fewer than
    ``n_cells`` if the field is full.
    """
    rng = np.random.default_rng(seed)
    height, width = size_um
    cells = np.zeros((max(n_cells, 0), 5))
    n = 0
    for _ in range(max_tries):
        if n >= n_cells:
            break
        r = radius_um * rng.uniform(0.8, 1.2)
        a, b = r * math.sqrt(elongation), r / math.sqrt(elongation)
        x, y = rng.uniform(0, width), rng.uniform(0, height)
        placed = cells[:n]
        reach = 0.5 * (placed[:, 2] + a) + 0.5 * (placed[:, 3] + b) + min_gap_um
        if np.all(np.hypot(placed[:, 0] - x, placed[:, 1] - y) >= reach):
            cells[n] = (x, y, a, b, rng.uniform(0, math.pi))
            n += 1
    cells = cells[:n]
    return np.array(cells, dtype=np.float64).reshape(-1, 5)


def render_labels(cells: np.ndarray, shape: tuple[int, int], pixel_size_um: float) -> np.ndarray:
    """True instance labels of ``cells`` (µm) on a pixel grid; later cells never overwrite earlier ones."""
    labels = np.zeros(shape, np.int32)
    rows, cols = np.indices(shape, dtype=np.float64)
    y_um, x_um = (rows + 0.5) * pixel_size_um, (cols + 0.5) * pixel_size_um
    for k, (x, y, a, b, angle) in enumerate(cells, start=1):
        # Only the bounding box of each ellipse is evaluated.
        r0, r1 = max(0, int((y - a) / pixel_size_um) - 1), min(shape[0], int((y + a) / pixel_size_um) + 2)
        c0, c1 = max(0, int((x - a) / pixel_size_um) - 1), min(shape[1], int((x + a) / pixel_size_um) + 2)
        if r0 >= r1 or c0 >= c1:
            continue
        dx, dy = x_um[r0:r1, c0:c1] - x, y_um[r0:r1, c0:c1] - y
        u = dx * math.cos(angle) + dy * math.sin(angle)
        v = -dx * math.sin(angle) + dy * math.cos(angle)
        inside = (u / a) ** 2 + (v / b) ** 2 <= 1.0
        view = labels[r0:r1, c0:c1]
        view[inside & (view == 0)] = k
    return labels


def nuclei_scene(*, shape: tuple[int, int], pixel_size_um: float, n_cells: int, radius_um: float = 8.0,
                 min_gap_um: float = -2.0, seed: int = 0, cells: np.ndarray | None = None) -> Scene:
    """Fluorescence-like nuclei: bright, slightly varying ellipses on a dark, faintly noisy background.

    Intensities resemble a 12-bit camera (background ~150, nuclei ~600-1000), optically blurred by
    0.6 µm. Pass ``cells`` to render a given set of cells (µm) instead of placing new ones.
    """
    rng = np.random.default_rng(seed + 1)
    if cells is None:
        cells = place_cells((shape[0] * pixel_size_um, shape[1] * pixel_size_um), n_cells=n_cells,
                            radius_um=radius_um, min_gap_um=min_gap_um, seed=seed)
    labels = render_labels(cells, shape, pixel_size_um)
    brightness = np.concatenate([[0.0], rng.uniform(450, 850, len(cells))])
    image = 150.0 + brightness[labels]
    image = cv2.GaussianBlur(image.astype(np.float32), (0, 0), 0.6 / pixel_size_um)
    image += rng.normal(0, 4.0, shape).astype(np.float32)
    return Scene(image=image.astype(np.float32), labels=labels, cells=cells, pixel_size_um=pixel_size_um)


def phase_scene(*, shape: tuple[int, int], pixel_size_um: float, n_cells: int, radius_um: float = 15.0,
                min_gap_um: float = 3.0, seed: int = 0) -> Scene:
    """Phase-contrast-like cells: a textured dark body inside a bright halo ring on a mid-grey field."""
    rng = np.random.default_rng(seed + 1)
    cells = place_cells((shape[0] * pixel_size_um, shape[1] * pixel_size_um), n_cells=n_cells,
                        radius_um=radius_um, elongation=2.0, min_gap_um=min_gap_um, seed=seed)
    labels = render_labels(cells, shape, pixel_size_um)
    inside = labels > 0
    texture = cv2.GaussianBlur(rng.normal(0, 1, shape).astype(np.float32), (0, 0), 0.8 / pixel_size_um)
    texture /= max(float(texture.std()), 1e-9)
    image = np.full(shape, 1000.0, np.float32)
    image[inside] += -120.0 + 80.0 * texture[inside]
    halo = cv2.dilate(inside.astype(np.uint8), cv2.getStructuringElement(
        cv2.MORPH_ELLIPSE, (2 * max(1, round(1.5 / pixel_size_um)) + 1,) * 2)).astype(bool) & ~inside
    image[halo] += 250.0
    image = cv2.GaussianBlur(image, (0, 0), 0.5 / pixel_size_um)
    image += rng.normal(0, 8.0, shape).astype(np.float32)
    return Scene(image=image, labels=labels, cells=cells, pixel_size_um=pixel_size_um)


def add_noise(image: np.ndarray, relative_sd: float, *, seed: int = 0) -> np.ndarray:
    """Add Gaussian noise with SD = ``relative_sd`` x the image's 1-99 percentile range."""
    rng = np.random.default_rng(seed)
    low, high = np.percentile(image, [1, 99])
    return (image + rng.normal(0, relative_sd * (high - low), image.shape)).astype(np.float32)


def add_blur(image: np.ndarray, sigma_um: float, pixel_size_um: float) -> np.ndarray:
    """Gaussian defocus blur of ``sigma_um``."""
    if sigma_um <= 0:
        return image.astype(np.float32)
    return cv2.GaussianBlur(image.astype(np.float32), (0, 0), sigma_um / pixel_size_um)


def add_uneven_illumination(image: np.ndarray, amplitude: float) -> np.ndarray:
    """Multiply by a smooth left-to-right ramp from 1 - amplitude to 1 + amplitude (vignetting-like)."""
    ramp = np.linspace(1.0 - amplitude, 1.0 + amplitude, image.shape[1], dtype=np.float32)
    offset = float(np.percentile(image, 1))
    # Both the background and the objects scale, as with an uneven lamp.
    return ((image - offset) * ramp[None, :] + offset * ramp[None, :]).astype(np.float32)
