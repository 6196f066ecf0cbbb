"""Pair influence maps psi_pair(d, alpha): storage, file format and interpolation.

A :class:`PairMap` holds the influence factor of an observed cell with one neighbour at distance ``d``
(centre to centre, µm) and direction ``alpha`` (degrees, counterclockwise from the flow; 0° = neighbour
downstream, 180° = neighbour upstream), for one cell shape, flow and stiffness (SPEC §3).

File format
-----------
``NAME.csv`` with the header ``d_um,alpha_deg,psi_mis[,psi_sz_ap][,psi_sz_bp]``: one row per node of a
full grid (every distance with every angle), ``0 <= alpha_deg <= 180`` (the map is mirror-symmetric, so
the other half is implied). ``NAME.json`` beside it holds the metadata (see :meth:`PairMap.metadata`):
what produced the map, units, shape, flow, stiffness, angular coverage and whether psi has reached 1 at
the largest distance (per angle node).

Interpolation
-------------
Along every node line the map is a monotonicity-preserving PCHIP interpolant (the Fritsch–Butland slopes
of :class:`scipy.interpolate.PchipInterpolator`, computed by :func:`pchip_slopes` here: importing
scipy.interpolate costs about a second of every warm ``cellmap analyze``): in ``d`` for each angle node, in ``alpha`` for each
distance node, where the alpha slopes are taken on the mirrored, periodic extension of the data so they
are exactly zero at 0° and 180°. Between node lines the surface is the C¹ bicubic Hermite patch with
those node slopes (zero twist). The result is exact at the nodes, mirror-symmetric
(alpha <-> 360° - alpha), periodic in alpha, never overshoots along node lines, and is evaluated by one
gather of 16 coefficients per query (vectorised for millions of pairs).

A map from 2D simulations covers only alpha = 0° and 180° (``alpha_coverage="nodes"``): any other angle is
an error, never an extrapolation. Distances below the smallest node are an error; beyond the largest node
the map returns exactly 1 only at angles where its metadata says psi has reached 1 there.
"""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from cellmap.models.errors import CoverageError, ModelError, PairMapFormatError
from cellmap.models.grid_search import patch_values_both

MEASURANDS = ("psi_mis", "psi_sz_ap", "psi_sz_bp", "psi_wall_shear_stress")
"""Measurands a map may hold (SPEC §3); ``psi_mis`` is required and the default."""

FORMAT_NAME = "cellmap-pair-map"
FORMAT_VERSION = 1
PSI_MAX = 1.5
"""Largest pair factor a map may hold. The solver's maps stay within 0.43..1.06; ψ = 1.6 or 1e6 would
multiply into nonsense (ψ_product 8e5) and is refused as a broken file."""
REACH_TOLERANCE = 0.02
"""Where a map says psi has reached 1 at its largest distance, every node value there must lie within
this distance of 1 (otherwise returning exactly 1 beyond it would be a jump)."""
ALPHA_NODE_TOLERANCE_DEG = 1e-6
"""Angles this close to a node count as the node (floating-point rounding of atan2 on aligned rows)."""
_DISTANCE_RTOL = 1e-9
_CHUNK = 1 << 15

_METADATA_KEYS = {"format", "version", "produced_by", "units", "shape", "flow", "stiffness_pa",
                  "alpha_coverage", "psi_reaches_one", "footprint_radius_um", "notes"}
_UNITS = {"d": "um", "alpha": "deg", "psi": "1"}

# Cubic Hermite basis: p(t) = [1, t, t², t³] @ _HERMITE @ [p0, p1, m0, m1].
_HERMITE = np.array([[1.0, 0.0, 0.0, 0.0],
                     [0.0, 0.0, 1.0, 0.0],
                     [-3.0, 3.0, -2.0, -1.0],
                     [2.0, -2.0, 1.0, 1.0]])


def fold_alpha_deg(alpha_deg: np.ndarray | float) -> np.ndarray:
    """Map any angle (degrees) to [0, 180] using periodicity and the mirror symmetry alpha <-> 360 - alpha.

    Examples
    --------
    >>> fold_alpha_deg([-30.0, 30.0, 330.0, 540.0]).tolist()
    [30.0, 30.0, 30.0, 180.0]
    """
    a = np.mod(np.asarray(alpha_deg, dtype=float), 360.0)
    return np.where(a > 180.0, 360.0 - a, a)


def _readonly(values, name: str, ndim: int) -> np.ndarray:
    arr = np.array(values, dtype=float, copy=True)
    if arr.ndim != ndim:
        raise ModelError(f"{name} must be a {ndim}-D array, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ModelError(f"{name} contains NaN or infinite values")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class PairMap:
    """Influence factor of a cell with one neighbour, psi_pair(d, alpha), for one shape/flow/stiffness.

    Parameters
    ----------
    d_um : array (n_d,)
        Distance nodes (centre to centre, µm), strictly increasing, at least two.
    alpha_deg : array (n_alpha,)
        Angle nodes in degrees, strictly increasing within [0, 180].
    psi : mapping measurand -> array (n_d, n_alpha)
        Node values of each measurand; ``psi_mis`` is required, ``psi_sz_ap`` and ``psi_sz_bp`` optional.
    produced_by : str
        What produced the map (solver, fidelity, version, or "synthetic" for made-up values).
    psi_reaches_one : bool or sequence of bool (n_alpha,)
        Whether psi has reached 1 at the largest distance, per angle node (a single bool applies to all).
        Only there does the map return 1 beyond ``d_um[-1]``.
    alpha_coverage : {"interval", "nodes"}
        ``"interval"``: every angle whose folded value lies within [alpha_deg[0], alpha_deg[-1]] (the full
        circle when the nodes include 0 and 180). ``"nodes"``: the angle nodes only (2D simulations).
    shape, flow, stiffness_pa, footprint_radius_um, notes
        Metadata stored in the JSON sidecar (``flow`` is a mapping such as ``{"velocity_mean_m_s": 0.2}``).
        ``footprint_radius_um`` is the cell's radius as an image outlines it, its largest horizontal radius
        (for a cap the bonded footprint, for the truncated sphere the sphere's radius, not its contact disc):
        the length the map's distances are read in units of, and the one layers size their cells by.

    Examples
    --------
    >>> m = PairMap.from_ante_post([20, 40, 80], [0.9, 0.97, 1.0], [0.6, 0.85, 1.0],
    ...                            psi_reaches_one=True, produced_by="example values")
    >>> float(m(40.0, 180.0)), float(m(120.0, 0.0))
    (0.85, 1.0)
    """

    d_um: np.ndarray
    alpha_deg: np.ndarray
    psi: Mapping[str, np.ndarray]
    produced_by: str
    psi_reaches_one: tuple[bool, ...] | bool
    alpha_coverage: Literal["interval", "nodes"] = "interval"
    shape: str = "unknown"
    flow: Mapping[str, float | str] = field(default_factory=dict)
    stiffness_pa: float | None = None
    footprint_radius_um: float | None = None
    notes: str = ""
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        d = _readonly(self.d_um, "d_um", 1)
        a = _readonly(self.alpha_deg, "alpha_deg", 1)
        if d.size < 2 or np.any(np.diff(d) <= 0) or d[0] < 0:
            raise ModelError(f"d_um must hold at least two strictly increasing distances >= 0, got {d.tolist()}")
        if a.size < 1 or np.any(np.diff(a) <= 0) or a[0] < 0 or a[-1] > 180:
            raise ModelError(f"alpha_deg must be strictly increasing within [0, 180] (the map is mirror-"
                             f"symmetric), got {a.tolist()}")
        if self.alpha_coverage not in ("interval", "nodes"):
            raise ModelError(f"alpha_coverage must be 'interval' or 'nodes', got {self.alpha_coverage!r}")
        if self.alpha_coverage == "interval" and a.size < 2:
            raise ModelError("alpha_coverage='interval' needs at least two angle nodes; use 'nodes'")
        if "psi_mis" not in self.psi:
            raise ModelError(f"a pair map needs psi_mis; got measurands {sorted(self.psi)}")
        psi = {}
        for name, values in self.psi.items():
            if name not in MEASURANDS:
                raise ModelError(f"unknown measurand {name!r}; expected one of {', '.join(MEASURANDS)}")
            arr = _readonly(values, name, 2)
            if arr.shape != (d.size, a.size):
                raise ModelError(f"{name} must have shape (n_d, n_alpha) = {(d.size, a.size)}, got {arr.shape}")
            if np.any(arr <= 0):
                raise ModelError(f"{name} must be > 0 everywhere (psi is a ratio of stresses)")
            if np.any(arr > PSI_MAX):
                raise ModelError(f"{name} reaches {float(arr.max()):.6g}; expected at most {PSI_MAX} (a neighbour "
                                 "that raised the stress by more than half is no pair factor: a wrong column?)")
            psi[name] = arr
        reach = self.psi_reaches_one
        reach = (bool(reach),) * a.size if isinstance(reach, (bool, np.bool_)) else tuple(bool(r) for r in reach)
        if len(reach) != a.size:
            raise ModelError(f"psi_reaches_one needs one flag per angle node ({a.size}), got {len(reach)}")
        for name, arr in psi.items():
            off = [float(a[k]) for k in range(a.size) if reach[k] and abs(arr[-1, k] - 1.0) > REACH_TOLERANCE]
            if off:
                raise ModelError(f"{name} at the largest distance {d[-1]:g} µm is not within {REACH_TOLERANCE} "
                                 f"of 1 at alpha {off} deg, yet psi_reaches_one says it has reached 1 there")
        if not self.produced_by:
            raise ModelError("produced_by must say what produced the map")
        object.__setattr__(self, "d_um", d)
        object.__setattr__(self, "alpha_deg", a)
        object.__setattr__(self, "psi", psi)
        object.__setattr__(self, "psi_reaches_one", reach)
        object.__setattr__(self, "flow", dict(self.flow))

    # ------------------------------------------------------------------------------------------------
    # construction
    # ------------------------------------------------------------------------------------------------

    @classmethod
    def from_ante_post(cls, d_um: Sequence[float], psi_ante: Sequence[float], psi_post: Sequence[float], *,
                       psi_reaches_one: bool | tuple[bool, bool], produced_by: str,
                       extra: Mapping[str, tuple[Sequence[float], Sequence[float]]] | None = None,
                       **metadata) -> PairMap:
        """Build a 2D map (alpha = 0° and 180° only) from the aligned-pair curves psi_ante(d), psi_post(d).

        Parameters
        ----------
        d_um : sequence (n,)
            Distances (µm), strictly increasing.
        psi_ante, psi_post : sequence (n,)
            psi_mis of the anterior cell (neighbour downstream, alpha = 0°) and of the posterior cell
            (neighbour upstream, alpha = 180°).
        psi_reaches_one : bool or (bool, bool)
            Whether psi has reached 1 at the largest distance (for ante, post).
        produced_by : str
            What produced the values.
        extra : mapping, optional
            Further measurands as ``{"psi_sz_ap": (ante, post), ...}``.
        **metadata
            ``shape``, ``flow``, ``stiffness_pa``, ``footprint_radius_um``, ``notes``.
        """
        psi = {"psi_mis": np.column_stack([psi_ante, psi_post])}
        for name, (ante, post) in (extra or {}).items():
            psi[name] = np.column_stack([ante, post])
        return cls(d_um=np.asarray(d_um, dtype=float), alpha_deg=np.array([0.0, 180.0]), psi=psi,
                   produced_by=produced_by, psi_reaches_one=psi_reaches_one, alpha_coverage="nodes",
                   **metadata)

    # ------------------------------------------------------------------------------------------------
    # properties
    # ------------------------------------------------------------------------------------------------

    @property
    def measurands(self) -> tuple[str, ...]:
        """Measurands held by the map, ``psi_mis`` first."""
        return tuple(m for m in MEASURANDS if m in self.psi)

    @property
    def d_min_um(self) -> float:
        """Smallest calibrated distance (µm); closer pairs are outside the coverage."""
        return float(self.d_um[0])

    @property
    def d_max_um(self) -> float:
        """Largest calibrated distance (µm)."""
        return float(self.d_um[-1])

    @property
    def reaches_one_everywhere(self) -> bool:
        """True when psi has reached 1 at the largest distance at every angle node."""
        return all(self.psi_reaches_one)

    @property
    def covers_full_circle(self) -> bool:
        """True when every angle is covered (interval coverage from 0° to 180°)."""
        return self.alpha_coverage == "interval" and self.alpha_deg[0] == 0.0 and self.alpha_deg[-1] == 180.0

    def describe_coverage(self) -> str:
        """One line describing the coverage, for error messages and reports."""
        if self.alpha_coverage == "nodes":
            angles = "alpha = " + ", ".join(f"{v:g}°" for v in self.alpha_deg) + " only"
        elif self.covers_full_circle:
            angles = "every alpha"
        else:
            angles = f"alpha within {self.alpha_deg[0]:g}°..{self.alpha_deg[-1]:g}° (and mirrored)"
        return f"d = {self.d_min_um:g}..{self.d_max_um:g} µm, {angles}"

    def metadata(self) -> dict:
        """The JSON sidecar content."""
        return {
            "format": FORMAT_NAME, "version": FORMAT_VERSION, "produced_by": self.produced_by,
            "units": dict(_UNITS), "shape": self.shape, "flow": dict(self.flow),
            "stiffness_pa": self.stiffness_pa, "alpha_coverage": self.alpha_coverage,
            "psi_reaches_one": list(self.psi_reaches_one), "footprint_radius_um": self.footprint_radius_um,
            "notes": self.notes,
        }

    # ------------------------------------------------------------------------------------------------
    # evaluation
    # ------------------------------------------------------------------------------------------------

    def __call__(self, d_um, alpha_deg, measurand: str = "psi_mis") -> np.ndarray:
        """psi_pair at distances ``d_um`` (µm) and angles ``alpha_deg`` (degrees), broadcast together.

        Raises :class:`~cellmap.models.errors.CoverageError` for any query outside the map's coverage.
        """
        d, a = np.broadcast_arrays(np.asarray(d_um, dtype=float), np.asarray(alpha_deg, dtype=float))
        values = self.evaluate_folded(d.ravel(), fold_alpha_deg(a.ravel()), measurand, beyond="raise")
        return values.reshape(d.shape)

    def evaluate_folded(self, d_um: np.ndarray, alpha_folded_deg: np.ndarray, measurand: str = "psi_mis",
                        *, beyond: Literal["raise", "nan"] = "raise") -> np.ndarray:
        """Evaluate at 1-D arrays of distances and angles already folded to [0, 180].

        ``beyond="nan"`` returns NaN (instead of raising) where ``d`` exceeds the largest distance at an
        angle where psi has not reached 1; everything else outside the coverage still raises.
        """
        d = np.asarray(d_um, dtype=float)
        a = np.asarray(alpha_folded_deg, dtype=float)
        if measurand not in self.psi:
            raise ModelError(f"this pair map has no {measurand!r}; it holds {', '.join(self.measurands)}")
        if d.size == 0:
            return np.empty(0)
        if not (np.all(np.isfinite(d)) and np.all(np.isfinite(a))):
            raise ModelError("distances and angles must be finite")
        dmin = self.d_min_um
        if d.min() < dmin * (1 - _DISTANCE_RTOL):
            raise CoverageError(f"distance {d.min():.6g} µm is below the pair map's smallest calibrated distance "
                                f"{dmin:g} µm (the map never extrapolates; coverage: {self.describe_coverage()})")
        value = np.empty(d.size)
        beyond_mask = np.zeros(d.size, dtype=bool)
        node_reach = np.zeros(d.size, dtype=bool)
        for start in range(0, d.size, _CHUNK):  # chunks keep the temporaries in cache
            sl = slice(start, start + _CHUNK)
            value[sl], beyond_mask[sl], node_reach[sl] = self._evaluate_chunk(d[sl], a[sl], measurand)
        if np.any(beyond_mask):
            reached = node_reach[beyond_mask]
            if not np.all(reached):
                if beyond == "raise":
                    k = np.flatnonzero(beyond_mask)[~reached][0]
                    raise CoverageError(
                        f"distance {d[k]:.6g} µm at alpha {a[k]:.6g}° is beyond the pair map's largest distance "
                        f"{self.d_max_um:g} µm, and the map does not say psi has reached 1 there")
                value[np.flatnonzero(beyond_mask)[~reached]] = np.nan
            value[np.flatnonzero(beyond_mask)[reached]] = 1.0
        return value

    def along_distance(self, alpha_folded_deg: np.ndarray, measurand: str = "psi_mis"):
        """psi at fixed angles as a function of distance: ``values(d_um, k)`` is ``evaluate_folded(d_um,
        alpha_folded_deg[k])``, bit for bit, for distances within the calibrated range (``d_um`` and ``k``
        broadcast together).

        The angle part of every patch is evaluated once per angle, so a sweep over many distances at the same
        angles (critical distances) costs one cubic per point.
        """
        if measurand not in self.psi:
            raise ModelError(f"this pair map has no {measurand!r}; it holds {', '.join(self.measurands)}")
        a = np.asarray(alpha_folded_deg, dtype=float)
        if not np.all(np.isfinite(a)):
            raise ModelError("distances and angles must be finite")
        j, u = self._alpha_index(a)
        coef = self._coefficients(measurand)
        patch = np.arange(self.d_um.size)[:, None] * self.alpha_deg.size + j[None, :]  # (distance interval, angle)
        rows = np.stack(self._angle_parts(coef, patch, u))  # as _patch_values makes them: the same floats
        d_locator = self._cached("d_locator", lambda: _IntervalLocator(self.d_um))
        lo, hi = self.d_um[0], self.d_um[-1]

        def values(d_um: np.ndarray, k: np.ndarray) -> np.ndarray:
            d = np.asarray(d_um, dtype=float)
            if d.size and (d.min() < lo * (1 - _DISTANCE_RTOL) or d.max() > hi * (1 + _DISTANCE_RTOL)):
                raise CoverageError(f"distances {d.min():.6g}-{d.max():.6g} µm leave the pair map's calibrated range "
                                    f"{lo:g}-{hi:g} µm")
            i, t = d_locator(np.minimum(np.maximum(d, lo), hi))
            r0, r1, r2, r3 = rows[:, i, k]
            return ((r3 * t + r2) * t + r1) * t + r0

        return values

    def evaluate_both_directions(self, d_um: np.ndarray, alpha_folded_deg: np.ndarray, measurand: str = "psi_mis",
                                 *, beyond: Literal["raise", "nan"] = "raise") -> tuple[np.ndarray, np.ndarray]:
        """psi at (d, alpha) and at (d, 180° - alpha): both cells of a pair, sharing the distance lookup.

        The same as two calls of :meth:`evaluate_folded` (seen from the neighbour, the observed cell lies
        at alpha + 180°, whose folded angle is 180° - alpha), at about 60 % of their cost.
        """
        d = np.asarray(d_um, dtype=float)
        a = np.asarray(alpha_folded_deg, dtype=float)
        if d.size == 0 or d.max() > self.d_um[-1] * (1 + _DISTANCE_RTOL) or measurand not in self.psi:
            return (self.evaluate_folded(d, a, measurand, beyond=beyond),
                    self.evaluate_folded(d, 180.0 - a, measurand, beyond=beyond))
        if not (np.all(np.isfinite(d)) and np.all(np.isfinite(a))):
            raise ModelError("distances and angles must be finite")
        if d.min() < self.d_min_um * (1 - _DISTANCE_RTOL):
            raise CoverageError(f"distance {d.min():.6g} µm is below the pair map's smallest calibrated distance "
                                f"{self.d_min_um:g} µm (the map never extrapolates; coverage: "
                                f"{self.describe_coverage()})")
        d_locator = self._cached("d_locator", lambda: _IntervalLocator(self.d_um))
        coef = self._coefficients(measurand)
        if self.alpha_coverage == "interval" and self.alpha_deg[0] == 0.0 and self.alpha_deg[-1] == 180.0:
            # many pairs with numba: one compiled pass, the same values (a map over 0-180° covers every angle)
            compiled = patch_values_both(d, a, coef, d_locator,
                                         self._cached("alpha_locator", lambda: _IntervalLocator(self.alpha_deg)))
            if compiled is not None:
                return compiled
        fwd, bwd = np.empty(d.size), np.empty(d.size)
        for start in range(0, d.size, _CHUNK):
            sl = slice(start, start + _CHUNK)
            i, t = d_locator(np.maximum(d[sl], self.d_um[0]))
            fwd[sl] = self._patch_values(coef, i, t, a[sl])
            bwd[sl] = self._patch_values(coef, i, t, 180.0 - a[sl])
        return fwd, bwd

    def _patch_values(self, coef: np.ndarray, i: np.ndarray, t: np.ndarray, a: np.ndarray) -> np.ndarray:
        j, u = self._alpha_index(a)
        rows = self._angle_parts(coef, i * self.alpha_deg.size + j, u)
        return ((rows[3] * t + rows[2]) * t + rows[1]) * t + rows[0]

    def _angle_parts(self, coef: np.ndarray, patch: np.ndarray, u: np.ndarray) -> list[np.ndarray]:
        """The four coefficients in t of each query's patch at its local angle u (a map at angle nodes: the
        node's own)."""
        if self.alpha_coverage == "nodes":
            return [coef[r, 0][patch] for r in range(4)]
        return [((coef[r][3][patch] * u + coef[r][2][patch]) * u + coef[r][1][patch]) * u + coef[r][0][patch]
                for r in range(4)]

    def _evaluate_chunk(self, d: np.ndarray, a: np.ndarray, measurand: str):
        d_locator = self._cached("d_locator", lambda: _IntervalLocator(self.d_um))
        dc = np.minimum(np.maximum(d, self.d_um[0]), self.d_um[-1])
        i, t = d_locator(dc)
        beyond_mask = d > self.d_um[-1] * (1 + _DISTANCE_RTOL)
        j, u = self._alpha_index(a)
        value = self._patch_values(self._coefficients(measurand), i, t, a)
        node_reach = np.zeros(d.size, dtype=bool)
        if beyond_mask.any():
            reach = np.array(self.psi_reaches_one)
            reach_next = np.append(reach[1:], reach[-1])
            node_reach = np.where(u == 0.0, reach[j], reach[j] & reach_next[j])
        return value, beyond_mask, node_reach

    def _alpha_index(self, a: np.ndarray):
        nodes = self.alpha_deg
        if self.alpha_coverage == "nodes":
            j = np.abs(a[:, None] - nodes[None, :]).argmin(axis=1) if nodes.size > 1 else np.zeros(a.size, int)
            off = np.abs(a - nodes[j]) > ALPHA_NODE_TOLERANCE_DEG
            if np.any(off):
                bad = a[off][0]
                hint = "; a map from 2D simulations covers alpha = 0° and 180° only" if nodes.size == 2 else ""
                raise CoverageError(f"alpha {bad:.6g}° is outside the pair map's coverage "
                                    f"({self.describe_coverage()}{hint})")
            return j, np.zeros(a.size)
        lo, hi = nodes[0], nodes[-1]
        if lo > 0.0 or hi < 180.0:
            out = (a < lo - ALPHA_NODE_TOLERANCE_DEG) | (a > hi + ALPHA_NODE_TOLERANCE_DEG)
            if np.any(out):
                raise CoverageError(f"alpha {a[out][0]:.6g}° (folded to 0..180) is outside the pair map's "
                                    f"coverage ({self.describe_coverage()})")
        locator = self._cached("alpha_locator", lambda: _IntervalLocator(nodes))
        return locator(np.minimum(np.maximum(a, lo), hi))

    def _cached(self, key, build):
        if key not in self._cache:
            self._cache[key] = build()
        return self._cache[key]

    def _coefficients(self, measurand: str) -> np.ndarray:
        """Patch coefficients (4, 4, n_d * n_alpha): value = sum_ab C[a, b] t^a u^b on each patch."""
        return self._cached(("coef", measurand), lambda: _patch_coefficients(
            self.d_um, self.alpha_deg, self.psi[measurand], self.alpha_coverage == "interval"))

    def node_slopes(self, measurand: str = "psi_mis") -> tuple[np.ndarray, np.ndarray]:
        """PCHIP slopes at the nodes: (d psi / d d per µm, d psi / d alpha per degree), each (n_d, n_alpha)."""
        return _node_slopes(self.d_um, self.alpha_deg, self.psi[measurand], self.alpha_coverage == "interval")

    # ------------------------------------------------------------------------------------------------
    # files
    # ------------------------------------------------------------------------------------------------

    def save(self, path: str | os.PathLike) -> tuple[Path, Path]:
        """Write ``NAME.csv`` and its sidecar ``NAME.json`` atomically, both or neither; return both paths."""
        from cellmap.core.atomicio import atomic_paths  # stdlib-only helper

        csv_path = Path(path)
        if csv_path.suffix.lower() != ".csv":
            raise ModelError(f"a pair map is saved as NAME.csv (with NAME.json beside it), got {csv_path.name}")
        json_path = sidecar_path(csv_path)
        csv_text, json_text = self.file_texts()
        with atomic_paths([csv_path, json_path]) as (csv_tmp, json_tmp):
            json_tmp.write_text(json_text, encoding="utf-8")
            csv_tmp.write_text(csv_text, encoding="utf-8")
        return csv_path, json_path

    def file_texts(self) -> tuple[str, str]:
        """The text of ``NAME.csv`` and of its sidecar ``NAME.json``."""
        names = self.measurands
        lines = [",".join(("d_um", "alpha_deg") + names)]
        for i, d in enumerate(self.d_um):
            for k, a in enumerate(self.alpha_deg):
                lines.append(",".join(repr(float(v)) for v in (d, a, *(self.psi[m][i, k] for m in names))))
        return "\n".join(lines) + "\n", json.dumps(self.metadata(), indent=2) + "\n"

    @classmethod
    def load(cls, path: str | os.PathLike) -> PairMap:
        """Read ``NAME.csv`` and its sidecar ``NAME.json`` (see the module docstring for the format)."""
        csv_path = Path(path)
        json_path = sidecar_path(csv_path)
        try:
            with open(csv_path, newline="", encoding="utf-8") as fh:
                rows = list(csv.reader(fh))
        except OSError as exc:
            raise PairMapFormatError(f"cannot read pair map {csv_path}: {exc.strerror or exc}") from None
        except UnicodeDecodeError:
            raise PairMapFormatError(f"pair map {csv_path} is not a UTF-8 text CSV") from None
        rows = [r for r in rows if r and any(c.strip() for c in r)]
        if not rows:
            raise PairMapFormatError(f"pair map {csv_path} is empty")
        header = [h.strip() for h in rows[0]]
        required = ["d_um", "alpha_deg", "psi_mis"]
        if header[:3] != required or any(h not in MEASURANDS[1:] for h in header[3:]) or len(set(header)) != len(header):
            raise PairMapFormatError(f"pair map {csv_path.name} has columns {','.join(header)}; expected "
                                     "d_um,alpha_deg,psi_mis[,psi_sz_ap][,psi_sz_bp]")
        try:
            data = np.array([[float(c) for c in r] for r in rows[1:]], dtype=float).reshape(-1, len(header))
        except ValueError:
            raise PairMapFormatError(f"pair map {csv_path.name} has a non-numeric or missing value") from None
        if data.shape[0] == 0 or not np.all(np.isfinite(data)):
            raise PairMapFormatError(f"pair map {csv_path.name} has no rows or contains NaN/inf values")
        d_nodes, a_nodes = np.unique(data[:, 0]), np.unique(data[:, 1])
        if data.shape[0] != d_nodes.size * a_nodes.size:
            raise PairMapFormatError(
                f"pair map {csv_path.name} is not a full grid: {data.shape[0]} rows for {d_nodes.size} distances x "
                f"{a_nodes.size} angles (every distance needs every angle, once)")
        i = np.searchsorted(d_nodes, data[:, 0])
        k = np.searchsorted(a_nodes, data[:, 1])
        seen = np.zeros((d_nodes.size, a_nodes.size), dtype=bool)
        seen[i, k] = True
        if not seen.all():
            raise PairMapFormatError(f"pair map {csv_path.name} lists a (d_um, alpha_deg) node twice")
        psi = {}
        for col, name in enumerate(header[2:], start=2):
            grid = np.empty((d_nodes.size, a_nodes.size))
            grid[i, k] = data[:, col]
            psi[name] = grid
        meta = _read_sidecar(json_path)
        try:
            return cls(d_um=d_nodes, alpha_deg=a_nodes, psi=psi, **meta)
        except ModelError as exc:
            raise PairMapFormatError(f"pair map {csv_path.name}: {exc}") from None


def sidecar_path(csv_path: str | os.PathLike) -> Path:
    """The JSON sidecar of a pair-map CSV: ``NAME.csv`` -> ``NAME.json``."""
    return Path(csv_path).with_suffix(".json")


def _read_sidecar(json_path: Path) -> dict:
    try:
        meta = json.loads(json_path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise PairMapFormatError(f"pair-map metadata {json_path} not found (every NAME.csv needs NAME.json with "
                                 "produced_by, alpha_coverage and psi_reaches_one)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PairMapFormatError(f"cannot read pair-map metadata {json_path}: {exc}") from None
    if not isinstance(meta, dict):
        raise PairMapFormatError(f"pair-map metadata {json_path.name} must be a JSON object")
    unknown = set(meta) - _METADATA_KEYS
    if unknown:
        raise PairMapFormatError(f"pair-map metadata {json_path.name} has unknown keys {sorted(unknown)}; expected "
                                 f"{sorted(_METADATA_KEYS)}")
    version = meta.get("version")
    if (meta.get("format") != FORMAT_NAME or type(version) is not int  # noqa: E721 (true is not 1)
            or version != FORMAT_VERSION):
        raise PairMapFormatError(f"pair-map metadata {json_path.name} is format {meta.get('format')!r} version "
                                 f"{meta.get('version')!r}; expected \"format\": {FORMAT_NAME!r} and \"version\": "
                                 f"{FORMAT_VERSION} (a whole number)")
    units = meta.get("units", _UNITS)
    if units != _UNITS:
        raise PairMapFormatError(f"pair-map metadata {json_path.name} has units {units}; expected {_UNITS}")
    for key in ("produced_by", "alpha_coverage", "psi_reaches_one"):
        if key not in meta:
            raise PairMapFormatError(f"pair-map metadata {json_path.name} lacks {key!r}")
    _check_sidecar_types(meta, json_path.name)
    return {k: v for k, v in meta.items() if k not in ("format", "version", "units")}


def _check_sidecar_types(meta: dict, name: str) -> None:
    """Every sidecar value of the type the format says: JSON booleans are true/false, never "false"."""
    def fail(key: str, expected: str) -> None:
        raise PairMapFormatError(f"pair-map metadata {name}: {key} is {meta[key]!r}; expected {expected}")

    def is_number(v) -> bool:
        return isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v)

    for key in ("produced_by", "notes", "shape", "alpha_coverage"):
        if key in meta and not isinstance(meta[key], str):
            fail(key, "text")
    reach = meta["psi_reaches_one"]
    if not (isinstance(reach, bool) or (isinstance(reach, list) and reach
                                        and all(isinstance(r, bool) for r in reach))):
        fail("psi_reaches_one", "true/false or a list of true/false, one per angle node (JSON booleans)")
    for key in ("stiffness_pa", "footprint_radius_um"):
        if key in meta and meta[key] is not None and not (is_number(meta[key]) and meta[key] > 0):
            fail(key, "a positive number or null")
    if "flow" in meta:
        flow = meta["flow"]
        if not isinstance(flow, dict) or not all(
                isinstance(v, str) or v is None or is_number(v) for v in flow.values()):
            fail("flow", "an object of numbers and text")


class _IntervalLocator:
    """Interval index and local coordinate of queries on sorted nodes, in O(1) per query.

    Equivalent to ``i = searchsorted(nodes, x, side="right") - 1`` for ``nodes[0] <= x <= nodes[-1]``
    (the last node gets its own index with local coordinate 0), but through a bucket table of width
    half the smallest node spacing, about ten times faster than a binary search for millions of queries.
    """

    def __init__(self, nodes: np.ndarray) -> None:
        self.nodes = nodes
        self.ext = np.append(nodes, np.inf)
        self.inv_width = np.append(1.0 / np.diff(nodes), 0.0) if nodes.size > 1 else np.zeros(1)
        span = nodes[-1] - nodes[0]
        width = np.diff(nodes).min() / 2 if nodes.size > 1 else 1.0
        n_buckets = int(np.ceil(span / width)) + 2 if nodes.size > 1 else 1
        self.inv_bucket = 1.0 / width
        starts = nodes[0] + np.arange(n_buckets) * width
        self.table = np.clip(np.searchsorted(nodes, starts, side="right") - 1, 0, nodes.size - 1)

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        b = ((x - self.nodes[0]) * self.inv_bucket).astype(np.intp)
        np.clip(b, 0, self.table.size - 1, out=b)
        i = self.table[b]
        i += x >= self.ext[i + 1]  # the bucket may hold one node boundary (or one rounding step)
        i -= x < self.nodes[i]
        return i, (x - self.nodes[i]) * self.inv_width[i]


def pchip_slopes(x: np.ndarray, y: np.ndarray, axis: int = 0) -> np.ndarray:
    """The node slopes of the PCHIP interpolant of ``y`` over the strictly increasing nodes ``x`` along ``axis``.

    The slopes of :class:`scipy.interpolate.PchipInterpolator` (Fritsch & Butland 1984; SciPy's
    ``_find_derivatives``): zero where the secants change sign or one is zero, else their weighted harmonic
    mean; one-sided three-point ends, limited to keep the shape. Two nodes give the secant at both.

    >>> pchip_slopes(np.array([0.0, 1.0, 2.0]), np.array([0.0, 1.0, 0.0])).tolist()
    [2.0, 0.0, -2.0]
    """
    y = np.moveaxis(np.asarray(y, dtype=float), axis, 0)
    x = np.asarray(x, dtype=float)
    shape = (-1,) + (1,) * (y.ndim - 1)
    h = np.diff(x).reshape(shape)
    m = np.diff(y, axis=0) / h
    if x.size == 2:
        return np.moveaxis(np.concatenate([m, m]), 0, axis)
    slopes = np.empty_like(y)
    h0, h1, m0, m1 = h[:-1], h[1:], m[:-1], m[1:]
    w1, w2 = 2 * h1 + h0, h1 + 2 * h0
    flat = (np.sign(m0) != np.sign(m1)) | (m0 == 0) | (m1 == 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        harmonic = (w1 + w2) / (w1 / m0 + w2 / m1)
    slopes[1:-1] = np.where(flat, 0.0, harmonic)
    slopes[0] = _pchip_end(h[0], h[1], m[0], m[1])
    slopes[-1] = _pchip_end(h[-1], h[-2], m[-1], m[-2])
    return np.moveaxis(slopes, 0, axis)


def _pchip_end(h0, h1, m0, m1):
    d = ((2 * h0 + h1) * m0 - h0 * m1) / (h0 + h1)
    d = np.where(np.sign(d) != np.sign(m0), 0.0, d)
    return np.where((np.sign(m0) != np.sign(m1)) & (np.abs(d) > np.abs(3 * m0)), 3 * m0, d)


def _node_slopes(d: np.ndarray, a: np.ndarray, values: np.ndarray, interval: bool):
    slope_d = pchip_slopes(d, values, axis=0)
    if not interval:
        return slope_d, np.zeros_like(values)
    ext_a, ext_v = a, values
    if a[0] == 0.0 and a.size > 1:  # mirror about 0°: psi(-alpha) = psi(alpha)
        ext_a = np.concatenate([-a[:0:-1], ext_a])
        ext_v = np.concatenate([values[:, :0:-1], ext_v], axis=1)
    if a[-1] == 180.0 and a.size > 1:  # mirror about 180°: psi(360 - alpha) = psi(alpha)
        ext_a = np.concatenate([ext_a, 360.0 - a[-2::-1]])
        ext_v = np.concatenate([ext_v, values[:, -2::-1]], axis=1)
    slope_a = pchip_slopes(ext_a, ext_v, axis=1)[:, np.searchsorted(ext_a, a)]
    slope_a[:, a == 0.0] = 0.0  # exactly zero by symmetry (PCHIP gives it up to rounding)
    slope_a[:, a == 180.0] = 0.0
    return slope_d, slope_a


def _patch_coefficients(d: np.ndarray, a: np.ndarray, values: np.ndarray, interval: bool) -> np.ndarray:
    slope_d, slope_a = _node_slopes(d, a, values, interval)
    n_d, n_a = values.shape
    # The last node in each direction owns a degenerate patch (constant), so queries on it are exact.
    nxt_d = np.minimum(np.arange(n_d) + 1, n_d - 1)
    nxt_a = np.minimum(np.arange(n_a) + 1, n_a - 1)
    h = np.append(np.diff(d), 0.0)[:, None]
    k = np.append(np.diff(a), 0.0)[None, :] if n_a > 1 else np.zeros((1, 1))
    f = values
    g = np.zeros((n_d, n_a, 4, 4))
    g[..., 0, 0] = f
    g[..., 0, 1] = f[:, nxt_a]
    g[..., 1, 0] = f[nxt_d, :]
    g[..., 1, 1] = f[nxt_d][:, nxt_a]
    g[..., 2, 0] = slope_d * h
    g[..., 2, 1] = slope_d[:, nxt_a] * h
    g[..., 3, 0] = slope_d[nxt_d, :] * h
    g[..., 3, 1] = slope_d[nxt_d][:, nxt_a] * h
    g[..., 0, 2] = slope_a * k
    g[..., 0, 3] = slope_a[:, nxt_a] * k
    g[..., 1, 2] = slope_a[nxt_d, :] * k
    g[..., 1, 3] = slope_a[nxt_d][:, nxt_a] * k
    coef = np.einsum("ap,ijpq,bq->ijab", _HERMITE, g, _HERMITE)
    coef[..., 0, 0] = f  # exactly the node value (the product above adds exact zeros; keep it explicit)
    return np.ascontiguousarray(coef.reshape(n_d * n_a, 4, 4).transpose(1, 2, 0))


def synthetic_pair_map(*, d_min_um: float = 10.0, d_max_um: float = 60.0, n_d: int = 11,
                       alpha_step_deg: float = 30.0, depth_ante: float = 0.15, depth_post: float = 0.40) -> PairMap:
    """An illustrative full-circle map of made-up values (not physics), for demos and benchmarks.

    psi_mis = 1 - A(alpha) * ((d_max - d) / (d_max - d_min))**2 with A rising smoothly from ``depth_ante``
    at 0° to ``depth_post`` at 180° (the strongest shielding upstream, SPEC §7); psi reaches exactly 1 at
    ``d_max_um``.
    """
    d = np.linspace(d_min_um, d_max_um, n_d)
    a = np.arange(0.0, 180.0 + alpha_step_deg / 2, alpha_step_deg)
    a[-1] = 180.0
    depth = depth_ante + (depth_post - depth_ante) * (1 - np.cos(np.radians(a))) / 2
    s = ((d_max_um - d) / (d_max_um - d_min_um)) ** 2
    psi = 1.0 - s[:, None] * depth[None, :]
    return PairMap(d_um=d, alpha_deg=a, psi={"psi_mis": psi}, psi_reaches_one=True,
                   produced_by="synthetic: cellmap.models.pair_map.synthetic_pair_map (made-up values, not physics)",
                   shape="hemisphere", footprint_radius_um=10.0,
                   notes=f"1 - A(alpha) ((d_max - d)/(d_max - d_min))^2, A = {depth_ante}..{depth_post}")


__all__ = ["MEASURANDS", "PairMap", "fold_alpha_deg", "pchip_slopes", "sidecar_path", "synthetic_pair_map"]
