"""Influence models: pair maps psi_pair(d, alpha), the product and neighbourhood rules, critical
distances and the square-grid density model (numpy and scipy only)."""

from cellmap.models.critical import DEFAULT_THRESHOLD, CriticalArea, critical_area, critical_distance_um
from cellmap.models.density import (DIAG_COUNTS, ArbitraryCell, GridDensity, arbitrary_cell, density_table,
                            grid_density)
from cellmap.models.errors import CoverageError, LayoutError, ModelError, PairMapFormatError
from cellmap.models.pair_map import MEASURANDS, PairMap, fold_alpha_deg, synthetic_pair_map
from cellmap.models.rules import RULES, InfluenceResult, first_shell_edges, influence

__all__ = [
    "DEFAULT_THRESHOLD", "DIAG_COUNTS", "MEASURANDS", "RULES", "ArbitraryCell", "CoverageError", "CriticalArea",
    "GridDensity", "InfluenceResult", "LayoutError", "ModelError", "PairMap", "PairMapFormatError",
    "arbitrary_cell", "critical_area", "critical_distance_um", "density_table", "first_shell_edges",
    "fold_alpha_deg", "grid_density", "influence", "synthetic_pair_map",
]
