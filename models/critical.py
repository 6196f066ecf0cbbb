"""Critical distance d_crit(alpha) and critical area of a pair map at a threshold (SPEC §3).

d_crit(alpha) is the distance beyond which psi_pair(d, alpha) >= threshold: the largest root of
psi_pair(d, alpha) = threshold on the map's distance range, found on the interpolant itself (dense sampling
per node interval, then bisection to machine precision). The critical area is {(d, alpha): d < d_crit(alpha)},
of area 1/2 ∮ d_crit(alpha)² d(alpha).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cellmap.models.errors import CoverageError, ModelError
from cellmap.models.pair_map import PairMap, fold_alpha_deg

#: numpy >= 2 names it trapezoid; 1.26 (napari and Cellpose environments) only has trapz
_trapezoid = getattr(np, "trapezoid", None) or np.trapz

DEFAULT_THRESHOLD = 0.95
"""The source study's suggested threshold for critical distances (0.95 ± 0.03)."""

_SAMPLES_PER_INTERVAL = 64
_BISECTIONS = 60


def _check_threshold(threshold: float) -> float:
    threshold = float(threshold)
    if not (0.0 < threshold <= 1.0 and np.isfinite(threshold)):
        raise ModelError(f"threshold must lie in (0, 1], got {threshold}")
    return threshold


def critical_distance_um(pair_map: PairMap, alpha_deg, *, threshold: float = DEFAULT_THRESHOLD,
                         measurand: str = "psi_mis") -> np.ndarray:
    """d_crit(alpha) in µm: beyond it psi_pair(d, alpha) >= ``threshold``.

    Where psi never falls below the threshold on the map, d_crit is the smallest calibrated distance
    (nothing inside). Where psi is still below the threshold at the largest distance, d_crit is that
    distance if the map says psi has reached 1 there, else :class:`CoverageError` (the critical area
    reaches beyond the map).

    Examples
    --------
    >>> m = PairMap.from_ante_post([20, 60], [0.9, 1.0], [0.7, 1.0], psi_reaches_one=True, produced_by="ex")
    >>> critical_distance_um(m, [0.0, 180.0], threshold=0.95).round(6).tolist()
    [40.0, 53.333333]
    """
    threshold = _check_threshold(threshold)
    a = fold_alpha_deg(np.atleast_1d(np.asarray(alpha_deg, dtype=float)))
    d_nodes = pair_map.d_um
    sub = np.linspace(0.0, 1.0, _SAMPLES_PER_INTERVAL, endpoint=False)
    samples = np.append((d_nodes[:-1, None] + np.diff(d_nodes)[:, None] * sub[None, :]).ravel(), d_nodes[-1])
    n_s = samples.size
    at_angles = pair_map.along_distance(a, measurand)  # each angle's part of the patches once, not per sample
    values = at_angles(samples[None, :], np.arange(a.size)[:, None])  # (angle, sample)
    below = values < threshold
    any_below = below.any(axis=1)
    last = np.where(any_below, n_s - 1 - np.argmax(below[:, ::-1], axis=1), 0)
    d_crit = np.full(a.size, pair_map.d_min_um)
    at_end = any_below & (last == n_s - 1)
    if np.any(at_end):
        reached = pair_map.evaluate_folded(np.full(at_end.sum(), 2 * pair_map.d_max_um + 1), a[at_end], measurand,
                                           beyond="nan")
        if np.any(np.isnan(reached)):
            bad = a[at_end][np.isnan(reached)][0]
            raise CoverageError(f"psi is still below the threshold {threshold} at the pair map's largest distance "
                                f"{pair_map.d_max_um:g} µm (alpha {bad:g}°) and the map does not say it reaches 1 "
                                "there: the critical area extends beyond the map")
        d_crit[at_end] = pair_map.d_max_um
    inner = any_below & ~at_end
    if np.any(inner):
        lo = samples[last[inner]]
        hi = samples[last[inner] + 1]
        k_inner = np.flatnonzero(inner)
        for _ in range(_BISECTIONS):  # psi(lo) < threshold <= psi(hi)
            mid = 0.5 * (lo + hi)
            is_below = at_angles(mid, k_inner) < threshold
            lo = np.where(is_below, mid, lo)
            hi = np.where(is_below, hi, mid)
        d_crit[inner] = hi
    return d_crit


@dataclass(frozen=True, eq=False)
class CriticalArea:
    """The critical area of a cell for one pair map and threshold.

    Attributes
    ----------
    threshold : float
    alpha_deg : ndarray
        Angles sampled (degrees, within the map's coverage, 0..180 by symmetry).
    d_crit_um : ndarray
        d_crit at those angles (µm).
    area_um2 : float or None
        1/2 ∮ d_crit² d(alpha) (µm²); None when the map does not cover every angle.
    d_crit_max_um : float
        The largest critical distance (µm): the search radius for neighbours inside the area.
    """

    threshold: float
    alpha_deg: np.ndarray
    d_crit_um: np.ndarray
    area_um2: float | None
    d_crit_max_um: float


def critical_area(pair_map: PairMap, *, threshold: float = DEFAULT_THRESHOLD, measurand: str = "psi_mis",
                  n_alpha: int = 361) -> CriticalArea:
    """d_crit over the map's angular coverage and the critical area (SPEC §3).

    For a map covering only the angle nodes (2D simulations) d_crit is given at those nodes and
    ``area_um2`` is None: the area needs every angle.
    """
    threshold = _check_threshold(threshold)
    if pair_map.alpha_coverage == "nodes":
        alpha = pair_map.alpha_deg.copy()
    else:
        dense = np.linspace(pair_map.alpha_deg[0], pair_map.alpha_deg[-1], n_alpha)
        alpha = np.union1d(dense, pair_map.alpha_deg)  # the nodes too, so the maximum is not missed there
    d_crit = critical_distance_um(pair_map, alpha, threshold=threshold, measurand=measurand)
    area = None
    if pair_map.covers_full_circle:
        # mirror symmetry: the full circle is twice the half circle 0..180°
        area = float(2 * 0.5 * _trapezoid(d_crit**2, np.radians(alpha)))
    return CriticalArea(threshold=threshold, alpha_deg=alpha, d_crit_um=d_crit, area_um2=area,
                        d_crit_max_um=float(d_crit.max()))


__all__ = ["DEFAULT_THRESHOLD", "CriticalArea", "critical_area", "critical_distance_um"]
