"""The square-grid density model of SPEC §5.

N cells per mm² sit on a square grid over 1 mm², k = √N cells a side (N must be a square number):
d_grid = 1000/√N µm, d_diag = 1000·√(2/N) µm, n_grid = 2(N − √N) lateral pairs, and the mean distance
d_mean = (n_grid·d_grid + n_diag·d_diag)/(n_grid + n_diag). Two diagonal counts:

``paper``
    The source study's n_diag = 2(√N − 1) + Σ_{i=1}^{√N−2} i; it reproduces the study's numbers.
``exact``
    A k×k grid has 2(k − 1)² nearest-diagonal pairs.

For k = 10 (100 cells/mm²) paper gives 54 diagonal pairs against 162 exact ones; the difference grows as
k²/2 versus 2k², so d_mean(exact) is nearer d_diag at high density.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cellmap.models.critical import DEFAULT_THRESHOLD, _check_threshold
from cellmap.models.errors import CoverageError, ModelError
from cellmap.models.pair_map import PairMap, fold_alpha_deg

DIAG_COUNTS = ("paper", "exact")
CONFLUENT_PER_MM2 = 2500.0
"""Hemispheres of radius 10 µm just touch on the grid at this density (d_grid = 20 µm)."""


#: Densest grid the model takes: 1 µm spacing, far denser than any cell layer (and its pair counts stay exact).
MAX_DENSITY_PER_MM2 = 1e6


def cells_per_side(n_per_mm2: float) -> int:
    """k = √N, checking that N is a square number."""
    n = float(n_per_mm2)
    if not math.isfinite(n) or n > MAX_DENSITY_PER_MM2:
        raise ModelError(f"density {n_per_mm2!r} cells/mm² is not a finite number up to {MAX_DENSITY_PER_MM2:g} "
                         "(a 1 µm grid); expected square numbers such as 100, 400, 2500")
    k = int(round(math.sqrt(n))) if n > 0 else 0
    if n <= 0 or k * k != n:
        lower, upper = max(1, math.isqrt(int(max(n, 1)))), math.isqrt(int(max(n, 1))) + 1
        raise ModelError(f"density {n_per_mm2:g} cells/mm² is not a square number (the grid model needs k = √N cells a "
                         f"side); nearest squares: {lower * lower}, {upper * upper}")
    if k < 2:
        raise ModelError(f"density {n_per_mm2:g} cells/mm² gives a single cell: no pairs to average over (need N >= 4)")
    return k


@dataclass(frozen=True)
class GridDensity:
    """One density of the square-grid model (distances in µm)."""

    n_per_mm2: float
    diag_count: str
    d_grid_um: float
    d_diag_um: float
    n_grid: int
    n_diag: int
    d_mean_um: float


def diagonal_pairs(k: int, diag_count: str = "paper") -> int:
    """Number of diagonal pairs of a k×k grid by the named count (see the module docstring).

    Examples
    --------
    >>> diagonal_pairs(10, "paper"), diagonal_pairs(10, "exact")
    (54, 162)
    """
    if diag_count == "paper":
        return 2 * (k - 1) + sum(range(1, k - 1))
    if diag_count == "exact":
        return 2 * (k - 1) ** 2
    raise ModelError(f"diagonal count must be one of {', '.join(DIAG_COUNTS)}, got {diag_count!r}")


def grid_density(n_per_mm2: float, *, diag_count: str = "paper") -> GridDensity:
    """Grid spacings, pair counts and mean distance for ``n_per_mm2`` cells per mm².

    Examples
    --------
    >>> g = grid_density(2500)
    >>> g.d_grid_um, g.n_grid
    (20.0, 4900)
    """
    k = cells_per_side(n_per_mm2)
    n = k * k
    d_grid = 1000.0 / k
    d_diag = 1000.0 * math.sqrt(2.0 / n)
    n_grid = 2 * (n - k)
    n_diag = diagonal_pairs(k, diag_count)
    d_mean = (n_grid * d_grid + n_diag * d_diag) / (n_grid + n_diag)
    return GridDensity(n_per_mm2=float(n), diag_count=diag_count, d_grid_um=d_grid, d_diag_um=d_diag,
                       n_grid=n_grid, n_diag=n_diag, d_mean_um=d_mean)


def density_table(densities_per_mm2: Sequence[float], *, diag_count: str = "paper") -> list[GridDensity]:
    """:func:`grid_density` for each density."""
    return [grid_density(n, diag_count=diag_count) for n in densities_per_mm2]


@dataclass(frozen=True, eq=False)
class ArbitraryCell:
    """An arbitrary cell of the grid with its ring of neighbours at the grid offsets.

    Attributes
    ----------
    psi : float
        Neighbourhood-rule factor over the neighbours inside the critical area.
    offsets : ndarray (m, 2) of int
        Grid offsets (columns along x, rows along y) of every neighbour examined.
    d_um, alpha_deg, psi_pair : ndarray (m,)
        Their distance, direction (from the flow) and pair factor.
    counted : ndarray (m,) of bool
        Which of them lie inside the critical area (psi_pair < threshold) and so counted.
    """

    n_per_mm2: float
    threshold: float
    psi: float
    offsets: np.ndarray
    d_um: np.ndarray
    alpha_deg: np.ndarray
    psi_pair: np.ndarray
    counted: np.ndarray

    @property
    def counted_offsets(self) -> np.ndarray:
        return self.offsets[self.counted]


def arbitrary_cell(n_per_mm2: float, pair_map: PairMap, *, threshold: float = DEFAULT_THRESHOLD,
                   flow_angle_deg: float = 0.0, measurand: str = "psi_mis") -> ArbitraryCell:
    """psi of an arbitrary (interior) grid cell by the neighbourhood rule over its critical area (SPEC §5).

    Every grid offset within the pair map's largest distance is examined; the grid axes run along x and
    y, and the flow makes ``flow_angle_deg`` with x. Neighbours beyond the map contribute 1 where the map
    has reached 1 there; otherwise they raise :class:`CoverageError`, as do neighbours below its smallest
    distance or at angles it does not cover.
    """
    k = cells_per_side(n_per_mm2)
    return grid_cell_at_spacing(1000.0 / k, pair_map, threshold=threshold, flow_angle_deg=flow_angle_deg,
                                measurand=measurand)


def grid_cell_at_spacing(spacing_um: float, pair_map: PairMap, *, threshold: float = DEFAULT_THRESHOLD,
                         flow_angle_deg: float = 0.0, measurand: str = "psi_mis") -> ArbitraryCell:
    """:func:`arbitrary_cell` of an infinite square grid of any spacing (µm), not only square numbers per mm².

    Examples
    --------
    >>> from cellmap.models.pair_map import synthetic_pair_map
    >>> cell = grid_cell_at_spacing(20.0, synthetic_pair_map())
    >>> cell.n_per_mm2, int(cell.counted.sum()) > 0
    (2500.0, True)
    """
    threshold = _check_threshold(threshold)
    spacing = float(spacing_um)
    if not (math.isfinite(spacing) and spacing > 0):
        raise ModelError(f"grid spacing must be a positive number of µm, got {spacing_um!r}")
    reach = int(math.floor(pair_map.d_max_um / spacing)) + 1
    if reach > 2000:
        raise ModelError(f"grid spacing {spacing:g} µm is too small for a map reaching {pair_map.d_max_um:g} µm")
    r = np.arange(-reach, reach + 1)
    ox, oy = np.meshgrid(r, r, indexing="ij")
    offsets = np.column_stack([ox.ravel(), oy.ravel()])
    offsets = offsets[np.any(offsets != 0, axis=1)]
    d = spacing * np.hypot(offsets[:, 0], offsets[:, 1])
    keep = d <= pair_map.d_max_um * (1 + 1e-12)
    if not np.any(keep):  # sparse grid: even the lateral neighbours lie beyond the map
        keep = np.hypot(offsets[:, 0], offsets[:, 1]) == 1
    offsets, d = offsets[keep], d[keep]
    alpha = np.mod(np.degrees(np.arctan2(offsets[:, 1].astype(float), offsets[:, 0].astype(float)))
                   - flow_angle_deg, 360.0)
    try:
        psi_pair = pair_map(d, alpha, measurand)
    except CoverageError as exc:
        density = 1e6 / spacing**2
        raise CoverageError(f"arbitrary cell at {density:.6g} cells/mm² (d_grid {spacing:.4g} µm): {exc}") from None
    counted = psi_pair < threshold
    order = np.lexsort((alpha, d))
    return ArbitraryCell(n_per_mm2=1e6 / spacing**2, threshold=threshold,
                         psi=float(np.prod(psi_pair[counted])) if counted.any() else 1.0,
                         offsets=offsets[order], d_um=d[order], alpha_deg=alpha[order], psi_pair=psi_pair[order],
                         counted=counted[order])


def grid_psi_at_spacings(spacings_um, pair_map: PairMap, *, threshold: float = DEFAULT_THRESHOLD,
                         flow_angle_deg: float = 0.0, measurand: str = "psi_mis") -> np.ndarray:
    """:func:`grid_cell_at_spacing`'s ψ for many spacings at once (the same neighbours, the same products).

    One set of grid offsets serves every spacing (their angles do not depend on it), so the pair factors of
    all spacings come from one vectorised map evaluation. NaN where a counted neighbour has no known factor.

    >>> from cellmap.models.pair_map import synthetic_pair_map
    >>> m = synthetic_pair_map()
    >>> bool(np.isclose(grid_psi_at_spacings([20.0], m)[0], grid_cell_at_spacing(20.0, m).psi))
    True
    """
    threshold = _check_threshold(threshold)
    s = np.asarray(spacings_um, dtype=float).ravel()
    if not np.all(np.isfinite(s)) or np.any(s <= 0):
        raise ModelError("grid spacings must be positive and finite (µm)")
    if s.size == 0:
        return np.empty(0)
    d_max = pair_map.d_max_um
    reach = int(math.floor(d_max / s.min())) + 1
    if reach > 2000:
        raise ModelError(f"grid spacing {s.min():g} µm is too small for a map reaching {d_max:g} µm")
    r = np.arange(-reach, reach + 1)
    ox, oy = np.meshgrid(r, r, indexing="ij")
    offsets = np.column_stack([ox.ravel(), oy.ravel()])
    offsets = offsets[np.any(offsets != 0, axis=1)]
    norm = np.hypot(offsets[:, 0], offsets[:, 1])
    alpha = np.mod(np.degrees(np.arctan2(offsets[:, 1].astype(float), offsets[:, 0].astype(float)))
                   - flow_angle_deg, 360.0)
    d = s[:, None] * norm[None, :]
    keep = d <= d_max * (1 + 1e-12)
    lone = ~keep.any(axis=1)  # sparse grid: even the lateral neighbours lie beyond the map
    keep[lone] = (norm == 1)[None, :]
    rows, cols = np.nonzero(keep)
    psi_pair = pair_map.evaluate_folded(d[rows, cols], fold_alpha_deg(alpha[cols]), measurand, beyond="nan")
    factor = np.where(np.isnan(psi_pair) | (psi_pair < threshold), psi_pair, 1.0)
    with np.errstate(divide="ignore"):
        log_sum = np.bincount(rows, weights=np.log(factor), minlength=s.size)
    return np.exp(log_sum)


@dataclass(frozen=True, eq=False)
class LocalDensity:
    """Each cell's local density from its Voronoi cell clipped by the field of view.

    Attributes
    ----------
    density_per_mm2 : ndarray (n,)
        1 / (area of the cell's Voronoi region inside the field), in cells per mm².
    area_um2 : ndarray (n,)
        That area (µm²).
    at_border : ndarray (n,) of bool
        The region was cut by the field's edge: the layer goes on beyond the image, so the area is too small
        and the density too high for that cell.
    """

    density_per_mm2: np.ndarray
    area_um2: np.ndarray
    at_border: np.ndarray


def _layout_and_field(positions_um, bounds_um) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """Cell centres as a checked (n, 2) array and the field bounds as four floats (x0, y0, x1, y1)."""
    pts = np.asarray(positions_um, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] == 0 or not np.all(np.isfinite(pts)):
        raise ModelError(f"positions must be a non-empty (n, 2) array of finite µm, got shape {pts.shape}")
    x0, y0, x1, y1 = (float(v) for v in bounds_um)
    if not (x1 > x0 and y1 > y0):
        raise ModelError(f"field bounds must be (x_min, y_min, x_max, y_max) with max > min, got {bounds_um!r}")
    return pts, (x0, y0, x1, y1)


def nearest_neighbour_density(positions_um, bounds_um, *, k: int = 4, neighbour_distances_um=None) -> LocalDensity:
    """Local density of every cell from its ``k`` nearest neighbours: 1 / d̄², d̄ their mean distance.

    It is the density of the square grid whose spacing is the mean distance of a cell's first ``k = 4``
    neighbours, the square-grid model's own reading of a layout (SPEC §5): exact on a square grid, local, and
    a KD-tree query (a million cells in about a second, where Voronoi regions take a minute). Cells nearer to
    the field's edge than their k-th neighbour are flagged: neighbours beyond the image are missing, so d̄ is
    too large and the density too small there. ``neighbour_distances_um``: each cell's sorted distances to at
    least its ``k`` nearest neighbours (itself left out), when the caller has them.

    Examples
    --------
    >>> g = np.stack(np.meshgrid(np.arange(6) * 20.0 + 10, np.arange(6) * 20.0 + 10), -1).reshape(-1, 2)
    >>> est = nearest_neighbour_density(g, (0, 0, 120, 120))
    >>> float(est.density_per_mm2[14]), bool(est.at_border[14]), bool(est.at_border[0])
    (2500.0, False, True)
    """
    pts, (x0, y0, x1, y1) = _layout_and_field(positions_um, bounds_um)
    n = pts.shape[0]
    if n <= k:
        area = np.full(n, (x1 - x0) * (y1 - y0) / n)
        return LocalDensity(density_per_mm2=1e6 / area, area_um2=area, at_border=np.ones(n, dtype=bool))
    if neighbour_distances_um is not None:  # the caller's k nearest (sorted, without the cell itself)
        dist = np.asarray(neighbour_distances_um, dtype=float)[:, :k]
        if dist.shape != (n, k):
            raise ModelError(f"neighbour_distances_um must be ({n}, >= {k}), got shape {np.shape(neighbour_distances_um)}")
    else:
        from scipy.spatial import cKDTree

        dist = cKDTree(pts).query(pts, k=k + 1, workers=2)[0][:, 1:]
    if np.any(dist[:, 0] <= 0):
        raise ModelError("two cells share one position: no spacing to read a density from (merge duplicates first)")
    mean = dist.mean(axis=1)
    edge = np.minimum.reduce([pts[:, 0] - x0, x1 - pts[:, 0], pts[:, 1] - y0, y1 - pts[:, 1]])
    area = mean * mean
    return LocalDensity(density_per_mm2=1e6 / area, area_um2=area, at_border=edge < dist[:, -1])


def local_density(positions_um, bounds_um) -> LocalDensity:
    """Local density of every cell: the inverse area of its Voronoi region clipped by the field of view.

    The Voronoi region of a cell is the part of the plane nearer to it than to any other cell; on a square
    grid of spacing s it is the s × s square, so a perfect grid gives its density exactly. The regions are
    clipped by the field's rectangle (the cells are mirrored across its four edges, which makes every region
    finite and its edges the field's own), and regions cut by an edge are flagged.

    Parameters
    ----------
    positions_um : array (n, 2)
        Cell centres (µm), all inside ``bounds_um``; duplicates are an error.
    bounds_um : (x_min, y_min, x_max, y_max)
        The field of view (µm), e.g. the image's extent.

    Examples
    --------
    >>> g = np.stack(np.meshgrid(np.arange(5) * 20.0 + 10, np.arange(5) * 20.0 + 10), -1).reshape(-1, 2)
    >>> est = local_density(g, (0, 0, 100, 100))
    >>> float(est.density_per_mm2[12]), bool(est.at_border[12]), bool(est.at_border[0])
    (2500.0, False, True)
    """
    from scipy.spatial import Voronoi

    pts, (x0, y0, x1, y1) = _layout_and_field(positions_um, bounds_um)
    tol = 1e-9 * max(x1 - x0, y1 - y0)
    if np.any(pts[:, 0] < x0 - tol) or np.any(pts[:, 0] > x1 + tol) or np.any(pts[:, 1] < y0 - tol) \
            or np.any(pts[:, 1] > y1 + tol):
        raise ModelError("every cell must lie inside the field bounds to estimate its local density")
    n = pts.shape[0]
    if n == 1:
        area = np.array([(x1 - x0) * (y1 - y0)])
        return LocalDensity(density_per_mm2=1e6 / area, area_um2=area, at_border=np.array([True]))
    mirrored = [pts, np.column_stack([2 * x0 - pts[:, 0], pts[:, 1]]), np.column_stack([2 * x1 - pts[:, 0], pts[:, 1]]),
                np.column_stack([pts[:, 0], 2 * y0 - pts[:, 1]]), np.column_stack([pts[:, 0], 2 * y1 - pts[:, 1]])]
    try:
        vor = Voronoi(np.concatenate(mirrored))
    except Exception as exc:  # qhull: all cells on a line with its mirrors, or duplicates
        raise ModelError(f"cannot build the Voronoi regions of the cells: {str(exc).splitlines()[0]}") from None
    # each ridge between cells i and j with vertices a, b adds the triangles (i, a, b) and (j, a, b) to their
    # regions; a region cut by the field's edge has a ridge with a mirror image of some cell
    ridge_pts = vor.ridge_points
    ridge_vs = np.asarray(vor.ridge_vertices)
    mine = (ridge_pts < n).any(axis=1)
    ridge_pts, ridge_vs = ridge_pts[mine], ridge_vs[mine]
    if np.any(ridge_vs < 0):
        raise ModelError("a cell has an unbounded Voronoi region (duplicate positions?)")
    va, vb = vor.vertices[ridge_vs[:, 0]], vor.vertices[ridge_vs[:, 1]]
    area = np.zeros(n)
    for side in (0, 1):
        owner = ridge_pts[:, side]
        own = owner < n
        q = vor.points[owner[own]]
        tri = 0.5 * np.abs((va[own, 0] - q[:, 0]) * (vb[own, 1] - q[:, 1])
                           - (vb[own, 0] - q[:, 0]) * (va[own, 1] - q[:, 1]))
        area += np.bincount(owner[own], weights=tri, minlength=n)
    at_border = np.zeros(n, dtype=bool)
    cut = (ridge_pts >= n).any(axis=1)
    at_border[ridge_pts[cut].min(axis=1)] = True
    if np.any(area <= 0):
        raise ModelError("two cells share one position: their Voronoi regions have no area (merge duplicates first)")
    return LocalDensity(density_per_mm2=1e6 / area, area_um2=area, at_border=at_border)


__all__ = ["CONFLUENT_PER_MM2", "DIAG_COUNTS", "ArbitraryCell", "GridDensity", "LocalDensity", "arbitrary_cell",
           "cells_per_side", "density_table", "diagonal_pairs", "grid_cell_at_spacing", "grid_density", "grid_psi_at_spacings",
           "local_density",
           "nearest_neighbour_density"]
