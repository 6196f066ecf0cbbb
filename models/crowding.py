"""Crowded cells: footprints limited by their neighbours, so that every cell of a dense layer is modelled.

In a crowded layer a cell cannot spread to its preset footprint: its neighbours stop it. As CellProfiler's
"distance-N" expansion of nuclei stops where two expanding cells meet, each footprint here is the preset disc
clipped to the distance its nearest neighbour leaves it:

    r_i = min(r_preset,i, d_nn,i / c),

with d_nn,i the distance to the nearest other cell and c the contact ratio: the smallest pair distance of the
pair data in units of the footprint radius (the embedded maps start at touching + 1 µm for 10 µm cells,
c = 21 / 10 = 2.1). So the clipped cell and its nearest neighbour sit just at the closest distance the pair
data reach, in units of radius, and never closer.

Shape rule: a clipped cell is the preset shape scaled down (same height over radius), not a taller cap of the
same volume: the scaled shape keeps the map's dimensionless ψ(d/r, α) valid (see
:func:`cellmap.models.rules.influence` with ``radii_um``), while a volume-conserving cap would change the shape ratio
and need pair data of its own for every clipping. docs/benchmarks/dense.md ("The shape rule") compares the two
on solved pairs at contact: they differ by up to 0.165 in ψ_Mis (the downstream cell of an aligned pair; the
taller cap shields more), and the crowded model reproduces the scaled pair's direct solve within 0.025.

Two nuclei closer than twice the smallest footprint a cell can have (:data:`MIN_FOOTPRINT_RADIUS_UM`) are not a
crowded pair but an overlap (a segmentation merge, a dividing or stacked cell): such cells get no footprint
(NaN) and are flagged, never a number from nowhere.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cellmap.models.errors import ModelError

MIN_FOOTPRINT_RADIUS_UM = 2.5
"""Smallest footprint radius a crowded adherent cell is given (µm): about the radius of a small nucleus."""


@dataclass(frozen=True, eq=False)
class CrowdedFootprints:
    """Footprint radii of the cells of a layer, limited by their neighbours.

    Attributes
    ----------
    radius_um : ndarray (n,)
        Modelled footprint radius (µm); NaN for overlapping cells.
    preset_radius_um : ndarray (n,)
        The radius each cell would have alone (µm).
    nearest_um : ndarray (n,)
        Distance to the nearest other cell (µm; inf for a lone cell).
    clipped : ndarray (n,) of bool
        The nearest neighbour limited the footprint (the crowded model answers for this cell).
    overlapping : ndarray (n,) of bool
        The nearest neighbour is closer than two smallest footprints: no physical pair of adherent cells.
    contact_ratio : float
        The c of the rule.
    """

    radius_um: np.ndarray
    preset_radius_um: np.ndarray
    nearest_um: np.ndarray
    clipped: np.ndarray
    overlapping: np.ndarray
    contact_ratio: float


def crowded_footprints(positions_um, preset_radius_um, *, contact_ratio: float,
                       min_radius_um: float = MIN_FOOTPRINT_RADIUS_UM, nearest_um=None) -> CrowdedFootprints:
    """Clip every cell's footprint to what its nearest neighbour leaves it (see the module docstring).

    Parameters
    ----------
    positions_um : array (n, 2)
        Cell centres (µm).
    preset_radius_um : float or array (n,)
        Footprint radius of each cell alone (µm): the shape preset's, the user's, or each outline's.
    contact_ratio : float
        Smallest pair distance of the pair data in units of footprint radius (> 2: footprints apart).
    min_radius_um : float
        Smallest footprint a crowded cell is given; nearer neighbours are overlaps.
    nearest_um : array (n,), optional
        Each cell's nearest-neighbour distance, when the caller has it (found here otherwise).

    Examples
    --------
    >>> f = crowded_footprints([[0, 0], [15, 0], [60, 0]], 10.0, contact_ratio=2.1)
    >>> f.radius_um.round(3).tolist(), f.clipped.tolist()
    ([7.143, 7.143, 10.0], [True, True, False])
    >>> crowded_footprints([[0, 0], [2, 0]], 10.0, contact_ratio=2.1).overlapping.tolist()
    [True, True]
    """
    pts = np.asarray(positions_um, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2 or not np.all(np.isfinite(pts)):
        raise ModelError(f"positions must be an (n, 2) array of finite µm, got shape {pts.shape}")
    n = pts.shape[0]
    preset = np.broadcast_to(np.asarray(preset_radius_um, dtype=float), (n,)).copy()
    if not np.all(np.isfinite(preset)) or np.any(preset <= 0):
        raise ModelError("preset footprint radii must be positive and finite (µm)")
    if not (np.isfinite(contact_ratio) and contact_ratio > 2.0):
        raise ModelError(f"contact_ratio must be > 2 (footprints apart at the closest pair), got {contact_ratio!r}")
    if not (np.isfinite(min_radius_um) and min_radius_um > 0):
        raise ModelError(f"min_radius_um must be positive, got {min_radius_um!r}")
    if nearest_um is not None:
        nearest = np.asarray(nearest_um, dtype=float)
        if nearest.shape != (n,):
            raise ModelError(f"nearest_um must hold one distance per cell ({n}), got shape {nearest.shape}")
    elif n < 2:
        nearest = np.full(n, np.inf)
    else:
        from scipy.spatial import cKDTree

        nearest = cKDTree(pts).query(pts, k=2, workers=2)[0][:, 1]
    limit = nearest / contact_ratio
    overlapping = nearest < 2.0 * min_radius_um
    radius = np.minimum(preset, limit)
    clipped = (limit < preset) & ~overlapping
    radius[overlapping] = np.nan
    return CrowdedFootprints(radius_um=radius, preset_radius_um=preset, nearest_um=nearest, clipped=clipped,
                             overlapping=overlapping, contact_ratio=float(contact_ratio))


def contact_ratio_of(d_min_um: float, footprint_radius_um: float) -> float:
    """The contact ratio of pair data starting at ``d_min_um`` for cells of ``footprint_radius_um``.

    >>> contact_ratio_of(21.0, 10.0)
    2.1
    """
    ratio = float(d_min_um) / float(footprint_radius_um)
    if not ratio > 2.0:
        raise ModelError(f"pair data starting at {d_min_um:g} µm for {footprint_radius_um:g} µm cells have "
                         "overlapping footprints at their smallest distance")
    return ratio


__all__ = ["MIN_FOOTPRINT_RADIUS_UM", "CrowdedFootprints", "contact_ratio_of", "crowded_footprints"]
