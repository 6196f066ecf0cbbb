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

from models.critical import DEFAULT_THRESHOLD, _check_threshold
from models.errors import CoverageError, ModelError
from models.pair_map import PairMap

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
    threshold = _check_threshold(threshold)
    k = cells_per_side(n_per_mm2)
    spacing = 1000.0 / k
    reach = int(math.floor(pair_map.d_max_um / spacing)) + 1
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
        raise CoverageError(f"arbitrary cell at {n_per_mm2:g} cells/mm² (d_grid {spacing:.4g} µm): {exc}") from None
    counted = psi_pair < threshold
    order = np.lexsort((alpha, d))
    return ArbitraryCell(n_per_mm2=float(k * k), threshold=threshold,
                         psi=float(np.prod(psi_pair[counted])) if counted.any() else 1.0,
                         offsets=offsets[order], d_um=d[order], alpha_deg=alpha[order], psi_pair=psi_pair[order],
                         counted=counted[order])


__all__ = ["CONFLUENT_PER_MM2", "DIAG_COUNTS", "ArbitraryCell", "GridDensity", "arbitrary_cell", "cells_per_side",
           "density_table", "diagonal_pairs", "grid_density"]
