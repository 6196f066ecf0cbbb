"""Every cell of a layer answered: ψ by the pair rules, the crowded model or the density model, and why.

One step from positions and preset footprints to per-cell ψ (numpy and scipy only):

1. footprints limited by the neighbours (:func:`cellmap.models.crowding.crowded_footprints`); overlapping cells
   (nuclei closer than two smallest footprints) are left out and say so;
2. ψ of every other cell by the chosen pair rule (:func:`cellmap.models.rules.influence`), each pair read from the
   map in units of its mean footprint radius, so crowded cells are answered at the closest distance the pair
   data reach in units of radius instead of being blanks;
3. each cell's local density (the square grid of its four nearest neighbours' mean distance,
   :func:`cellmap.models.density.nearest_neighbour_density`) and the square-grid model's ψ of an arbitrary cell at
   that density (SPEC §5), with the footprints of a grid that dense limited by the same crowding rule.

``psi_model`` says which model answered each cell:

``pair-rules``
    The cell and every neighbour that counted have the map's own footprint: the pair data as calibrated.
``crowded``
    The cell's footprint or a counted neighbour's was limited by its neighbours.
``scaled``
    Nothing was clipped, but the footprints differ from the map's (another cell size): the map read in units
    of radius.
``density``
    The main ψ is the density model's (``rule="density"``).
``none: <reason>``
    No ψ, and why (an overlap, a partner beyond pair data that have not reached 1, ...).

Reading the map in units of radius is exact where the flow around the cell has the map's Reynolds number;
``reynolds_ratio`` is (r / r_map)², the factor between a cell's Re and the map's at the same wall shear
rate, so the caller can say how far the scene is from the data.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cellmap.models.critical import DEFAULT_THRESHOLD
from cellmap.models.crowding import MIN_FOOTPRINT_RADIUS_UM, contact_ratio_of, crowded_footprints
from cellmap.models.density import grid_psi_at_spacings, nearest_neighbour_density
from cellmap.models.errors import CoverageError, ModelError
from cellmap.models.family import PairMapFamily
from cellmap.models.grid_search import nearest_distances
from cellmap.models.pair_map import PairMap
from cellmap.models.rules import RULES, Neighbours, influence

LAYER_RULES = (*RULES, "density")
DENSITY_TABLE_RTOL = 5e-4
"""Relative step of the spacing table behind the per-cell density model (ψ exact at its nodes)."""


@dataclass(frozen=True, eq=False)
class LayerPsi:
    """Per-cell result of :func:`layer_psi` (arrays in the order of the input positions).

    Attributes
    ----------
    psi : ndarray (n,)
        ψ by the chosen rule (NaN where ``psi_model`` starts with ``none``).
    psi_model : ndarray (n,) of str
        Which model answered (see the module docstring).
    footprint_radius_um, preset_radius_um, nearest_um : ndarray (n,)
        Modelled and preset footprint radii and the nearest-neighbour distance (µm).
    clipped, overlapping : ndarray (n,) of bool
        Footprint limited by a neighbour; overlap with a neighbour (no ψ).
    n_relevant : ndarray (n,) of int
        Neighbours inside the critical area (the pair rules; 0 where no ψ).
    influenced : ndarray (n,) of bool
    density_per_mm2, psi_density : ndarray (n,)
        Local density (cells/mm²) and the square-grid model's ψ at it.
    density_at_border : ndarray (n,) of bool
        The cell is nearer to the field edge than its 4th neighbour (density underestimated).
    reynolds_ratio : ndarray (n,)
        (footprint radius / map's footprint radius)²: the cell's Re over the map's at the same shear rate.
    notes : tuple of str
    """

    psi: np.ndarray
    psi_model: np.ndarray
    footprint_radius_um: np.ndarray
    preset_radius_um: np.ndarray
    nearest_um: np.ndarray
    clipped: np.ndarray
    overlapping: np.ndarray
    n_relevant: np.ndarray
    influenced: np.ndarray
    density_per_mm2: np.ndarray
    psi_density: np.ndarray
    density_at_border: np.ndarray
    reynolds_ratio: np.ndarray
    rule: str
    contact_ratio: float
    notes: tuple[str, ...]
    #: ψ by every pair rule computed (the main rule's and those asked for with ``also``).
    psi_by_rule: dict | None = None
    #: The neighbours that counted for the main pair rule, rows of the input (:class:`cellmap.models.rules.Neighbours`).
    neighbours: object | None = None

    def counts(self) -> dict[str, int]:
        """How many cells each model answered (``none: ...`` reasons counted apart)."""
        values, n = np.unique(self.psi_model, return_counts=True)
        return {str(v): int(c) for v, c in zip(values, n)}


def layout_bounds(positions_um, nearest_um=None) -> tuple[float, float, float, float]:
    """The field of a layout given without an image: its bounding box grown by half the median
    nearest-neighbour distance on every side (the cells' own share beyond the outermost centres).
    ``nearest_um``: each cell's nearest-neighbour distance, when the caller has it.

    >>> layout_bounds([[0, 0], [10, 0], [0, 10], [10, 10]])
    (-5.0, -5.0, 15.0, 15.0)
    """
    pts = np.asarray(positions_um, dtype=float)
    if len(pts) > 1 and nearest_um is None:
        from scipy.spatial import cKDTree

        nearest_um = cKDTree(pts).query(pts, k=2, workers=2)[0][:, 1]
    half = 0.5 * float(np.median(nearest_um)) if len(pts) > 1 else 1.0
    lo, hi = pts.min(axis=0) - half, pts.max(axis=0) + half
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def density_psi(density_per_mm2, pair_map: PairMap, *, preset_radius_um: float, threshold: float = DEFAULT_THRESHOLD,
                flow_angle_deg: float = 0.0, measurand: str = "psi_mis", reynolds: float | None = None) -> np.ndarray:
    """The square-grid model's ψ of an arbitrary cell at each density (cells/mm²), crowding included.

    A grid of spacing s = 1000/√n µm has footprints min(r_preset, s / c) (the crowding rule), and its pairs
    are read from the map in units of that radius. Densities are looked up in a table of spacings
    :data:`DENSITY_TABLE_RTOL` apart (nearest node), so a million cells cost a few hundred grid evaluations.

    >>> from cellmap.models.pair_map import synthetic_pair_map
    >>> m = synthetic_pair_map(d_min_um=21.0, d_max_um=80.0)
    >>> psi = density_psi([100.0, 2500.0, 10000.0], m, preset_radius_um=10.0)
    >>> bool(psi[0] > psi[1] > psi[2] - 1e-12), bool(np.isfinite(psi).all())
    (True, True)
    """
    n = np.asarray(density_per_mm2, dtype=float)
    if not np.all(np.isfinite(n)) or np.any(n <= 0):
        raise ModelError("densities must be positive and finite (cells/mm²)")
    if pair_map.footprint_radius_um is None:
        raise ModelError("the density model on crowded grids needs a pair map with its footprint_radius_um")
    r_map = float(pair_map.footprint_radius_um)
    c = contact_ratio_of(pair_map.d_min_um, r_map)
    spacing = 1000.0 / np.sqrt(n)
    step = math.log1p(DENSITY_TABLE_RTOL)
    index = np.rint(np.log(spacing) / step).astype(np.int64)
    nodes, inverse = np.unique(index, return_inverse=True)
    s = np.exp(nodes * step)
    r = np.minimum(float(preset_radius_um), s / c)
    possible = r >= MIN_FOOTPRINT_RADIUS_UM  # denser than that: no cells of that size fit
    values = np.full(nodes.size, np.nan)
    scaled = s[possible] * r_map / r[possible]
    if isinstance(pair_map, PairMapFamily):  # each grid at its own Re, linear between the members around it
        if reynolds is None:
            raise ModelError("a family of pair maps needs the scene's reynolds number")
        k, t = pair_map._bracket(reynolds * (r[possible] / r_map) ** 2)
        by_member = np.array([grid_psi_at_spacings(scaled, m, threshold=threshold, flow_angle_deg=flow_angle_deg,
                                                   measurand=measurand) for m in pair_map.members])
        cols = np.arange(scaled.size)
        values[possible] = (1 - t) * by_member[k, cols] + t * by_member[k + 1, cols]
    else:
        values[possible] = grid_psi_at_spacings(scaled, pair_map, threshold=threshold, flow_angle_deg=flow_angle_deg,
                                                measurand=measurand)
    return values[inverse.ravel()]


def layer_psi(positions_um, preset_radius_um, pair_map: PairMap, *, bounds_um, rule: str = "critical",
              flow_angle_deg: float = 0.0, threshold: float = DEFAULT_THRESHOLD, measurand: str = "psi_mis",
              min_radius_um: float = MIN_FOOTPRINT_RADIUS_UM, workers: int = 2,
              reynolds: float | None = None, also: tuple[str, ...] = ()) -> LayerPsi:
    """ψ of every cell of a layer (see the module docstring).

    Parameters
    ----------
    positions_um : array (n, 2)
        Cell centres (µm).
    preset_radius_um : float or array (n,)
        Footprint of each cell alone (µm).
    pair_map : PairMap or PairMapFamily
        Pair data with their ``footprint_radius_um``; a family is read at each pair's own Re.
    bounds_um : (x_min, y_min, x_max, y_max) or None
        The field of view (µm), for the local densities; None: :func:`layout_bounds` of the layout.
    rule : {"critical", "nearest", "product", "density"}
        The rule of the main ``psi``.
    reynolds : float, optional
        With a family: the scene's cell Reynolds number at the family's footprint radius.
    also : tuple of rule names
        Further pair rules to evaluate in the same pass (``psi_by_rule``).

    Examples
    --------
    >>> from cellmap.models.pair_map import synthetic_pair_map
    >>> m = synthetic_pair_map(d_min_um=21.0, d_max_um=80.0)
    >>> r = layer_psi([[20, 50], [35, 50], [150, 50], [151, 50]], 10.0, m, bounds_um=(0, 0, 200, 100))
    >>> r.psi_model.tolist()
    ['crowded', 'crowded', 'none: overlaps a cell 1 µm away', 'none: overlaps a cell 1 µm away']
    """
    if rule not in LAYER_RULES:
        raise ModelError(f"unknown rule {rule!r}; expected one of {', '.join(LAYER_RULES)}")
    pts = np.asarray(positions_um, dtype=float)
    if pair_map.footprint_radius_um is None:
        raise ModelError("the pair map does not record its footprint_radius_um, so cells of other sizes or crowded "
                         "cells cannot be read from it")
    r_map = float(pair_map.footprint_radius_um)
    c = contact_ratio_of(pair_map.d_min_um, r_map)
    n = pts.shape[0]
    # one KD-tree and one search for the nearest neighbours of every cell serve the footprints, the densities,
    # the field and the pair rules
    tree, knn = _nearest_four(pts, workers)
    if bounds_um is None:
        bounds_um = layout_bounds(pts, None if knn is None else knn[:, 0])
    feet = crowded_footprints(pts, preset_radius_um, contact_ratio=c, min_radius_um=min_radius_um,
                              nearest_um=None if knn is None else knn[:, 0])
    notes: list[str] = []
    pair_rule = "critical" if rule == "density" else rule
    rules = tuple(dict.fromkeys((pair_rule, *also)))
    if any(r not in RULES for r in rules):
        raise ModelError(f"unknown pair rule in {rules}; expected {', '.join(RULES)}")
    by_rule = {r: np.full(n, np.nan) for r in rules}
    psi_rule = by_rule[pair_rule]
    n_relevant = np.zeros(n, dtype=int)
    influenced = np.zeros(n, dtype=bool)
    # each cell's model as a code into its texts, made a text array at the end: a million Python strings in an
    # object array cost about 0.35 s to assign and convert
    model_texts: dict[str, int] = {"crowded": 0, "scaled": 1, "pair-rules": 2}
    model = np.zeros(n, dtype=np.intp)  # every cell's code is set below

    def model_code(text: str) -> int:
        return model_texts.setdefault(text, len(model_texts))

    for i in np.flatnonzero(feet.overlapping):
        model[i] = model_code(f"none: overlaps a cell {feet.nearest_um[i]:.3g} µm away")
    keep = np.flatnonzero(~feet.overlapping)
    neighbours = Neighbours(indptr=np.zeros(n + 1, dtype=np.intp), rows=np.empty(0, dtype=np.intp))
    own_size = np.isclose(feet.radius_um, r_map, rtol=1e-9, atol=0.0)
    if keep.size:
        try:
            result = influence(pts[keep], pair_map, flow_angle_deg=flow_angle_deg, threshold=threshold,
                               rules=rules, measurand=measurand, neighbours_for=(pair_rule,),
                               radii_um=feet.radius_um[keep], workers=workers, reynolds=reynolds,
                               min_distance_um=2.0 * min_radius_um,  # nearer cells are overlaps, left out
                               tree=tree if keep.size == n else None)
        except CoverageError as exc:
            raise ModelError(f"the pair data do not cover this layout: {exc}") from None
        for r in rules:
            by_rule[r][keep] = result.psi[r]
        n_relevant[keep] = result.n_relevant
        influenced[keep] = result.influenced
        notes += list(result.notes)
        lists = result.neighbours[pair_rule]
        # a cell's model: crowded if it or a counted neighbour was clipped, else its own size or scaled
        counts = np.diff(lists.indptr)
        owner = np.repeat(np.arange(keep.size), counts)
        nb_clipped = np.zeros(keep.size, dtype=bool)
        nb_scaled = np.zeros(keep.size, dtype=bool)
        nb_clipped[owner[feet.clipped[keep[lists.rows]]]] = True  # any counted neighbour clipped
        nb_scaled[owner[~own_size[keep[lists.rows]]]] = True
        clipped_k = feet.clipped[keep] | nb_clipped
        scaled_k = ~own_size[keep] | nb_scaled
        model[keep] = np.where(clipped_k, 0, np.where(scaled_k, 1, 2))
        per_cell = np.zeros(n, dtype=np.intp)
        per_cell[keep] = counts
        indptr = np.zeros(n + 1, dtype=np.intp)
        np.cumsum(per_cell, out=indptr[1:])
        neighbours = Neighbours(indptr=indptr, rows=keep[lists.rows])
        unknown = keep[~np.isfinite(psi_rule[keep])]
        if unknown.size:
            model[unknown] = model_code("none: a partner lies beyond the pair data, which have not reached psi = 1")
        if feet.overlapping.any():
            notes.append(f"{int(feet.overlapping.sum())} cell(s) overlap a neighbour (nearest closer than "
                         f"{2 * min_radius_um:g} µm): no ψ, and their neighbours' ψ leaves them out")
    dens = nearest_neighbour_density(pts, bounds_um, neighbour_distances_um=knn)
    preset_for_grid = float(np.median(feet.preset_radius_um))
    psi_density = density_psi(dens.density_per_mm2, pair_map, preset_radius_um=preset_for_grid, threshold=threshold,
                              flow_angle_deg=flow_angle_deg, measurand=measurand, reynolds=reynolds)
    if rule == "density":
        main = np.where(feet.overlapping, np.nan, psi_density)
        answered = np.isfinite(main[keep])
        if keep.size:
            model[keep] = np.where(answered, model_code("density") if answered.any() else 0,
                                   model_code("none: denser than cells can be") if not answered.all() else 0)
    else:
        main = psi_rule
    # the texts of the codes in use only (an unused longer text would widen the array's dtype)
    used = np.flatnonzero(np.bincount(model, minlength=len(model_texts)))
    rank = np.zeros(len(model_texts), dtype=np.intp)
    rank[used] = np.arange(used.size)
    psi_model = np.array(list(model_texts))[used][rank[model]] if n else np.array([], dtype=str)
    return LayerPsi(psi=main, psi_model=psi_model, footprint_radius_um=feet.radius_um,
                    preset_radius_um=feet.preset_radius_um, nearest_um=feet.nearest_um, clipped=feet.clipped,
                    overlapping=feet.overlapping, n_relevant=n_relevant, influenced=influenced,
                    density_per_mm2=dens.density_per_mm2, psi_density=psi_density,
                    density_at_border=dens.at_border, reynolds_ratio=(feet.radius_um / r_map) ** 2, rule=rule,
                    contact_ratio=c, notes=tuple(notes), psi_by_rule=by_rule,
                    neighbours=neighbours)


def _nearest_four(pts: np.ndarray, workers: int):
    """The KD-tree of the cells and the distances (n, 4) of every cell's four nearest neighbours (both None
    for layouts of five cells or fewer; the tree None when the grid search found them)."""
    if pts.ndim != 2 or pts.shape[0] <= 5 or pts.shape[1] != 2 or not np.all(np.isfinite(pts)):
        return None, None  # the functions it feeds check the layout and handle small ones themselves
    on_grid = nearest_distances(pts, 4)
    if on_grid is not None:  # many cells: the compiled grid search, and no tree (none is needed then)
        return None, on_grid
    from scipy.spatial import cKDTree

    tree = cKDTree(pts)
    return tree, tree.query(pts, k=5, workers=max(1, workers))[0][:, 1:]


__all__ = ["DENSITY_TABLE_RTOL", "LAYER_RULES", "LayerPsi", "density_psi", "layer_psi", "layout_bounds"]
