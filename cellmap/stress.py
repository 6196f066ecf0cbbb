"""Which stress a ψ is the ratio of, and that stress for a cell in the scene's flow.

Each measurand of a pair map is the ratio of one stress of a cell beside its neighbour to the same stress of
the cell alone (SPEC §3). The effective stress a cell feels is that ψ times the isolated cell's stress in the
scene's flow. The calibration record holds the isolated cell's stresses at the map's own flow; they are
carried to the scene's flow in proportion to the undisturbed wall shear stress: exact in the Stokes limit
(tractions are linear in the load, and with a linear elastic one-way solid so is the stress inside the cell,
whatever its size at a given shape), and read at the map's Reynolds number otherwise (the output says how
far the cells' Re are from it).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from cellmap.core.scene import ParameterError


@dataclasses.dataclass(frozen=True)
class StressKind:
    """One measurand and the stress it is the ratio of.

    Attributes
    ----------
    measurand : str
        Column of the pair map (``psi_mis`` ...).
    isolated_key : str
        The isolated cell's stress in the calibration record (Pa).
    name : str
        Stem of the output columns (``effective_<name>_<unit>``).
    description : str
    symbol : str
        Label of the ψ on figures.
    """

    measurand: str
    isolated_key: str
    name: str
    description: str
    symbol: str


STRESS_KINDS = {k.measurand: k for k in (
    StressKind("psi_mis", "mises_mean_pa", "mises_stress",
               "mean von Mises stress inside the cell on its wetted surface", "ψ_Mis"),
    StressKind("psi_sz_ap", "sigma_zz_ap_pa", "sigma_zz_ap",
               "normal stress σzz in the cell at its anterior contact point (upstream edge)", "ψ_σzz,AP"),
    StressKind("psi_sz_bp", "sigma_zz_bp_pa", "sigma_zz_bp",
               "normal stress σzz in the cell at its posterior contact point (downstream edge)", "ψ_σzz,BP"),
    StressKind("psi_wall_shear_stress", "wall_shear_stress_mean_pa", "wall_shear_stress",
               "mean fluid wall shear stress on the cell's wetted surface", "ψ_WSS"),
)}
"""The selectable measurands of ``analyze`` and the stress of each."""

#: Output units of stresses: suffix of the column names, factor from Pa, text.
STRESS_UNITS = {"pa": (1.0, "Pa"), "dyn_cm2": (10.0, "dyn/cm²")}


def stress_kind(measurand: str) -> StressKind:
    """The :class:`StressKind` of ``measurand``; a clear error for an unknown one."""
    if measurand not in STRESS_KINDS:
        raise ParameterError(f"unknown measurand {measurand!r}; expected one of {', '.join(STRESS_KINDS)}",
                             parameters=("measurand",))
    return STRESS_KINDS[measurand]


def stress_unit(unit: str) -> tuple[float, str]:
    """(factor from Pa, text) of ``unit`` (``"pa"`` or ``"dyn_cm2"``).

    >>> stress_unit("dyn_cm2")
    (10.0, 'dyn/cm²')
    """
    if unit not in STRESS_UNITS:
        raise ParameterError(f"unknown stress unit {unit!r}; expected one of {', '.join(STRESS_UNITS)}",
                             parameters=("stress_unit",))
    return STRESS_UNITS[unit]


def isolated_stress_pa(record: Mapping[str, Any], measurand: str, wall_shear_stress_pa: float) -> float:
    """The isolated cell's stress for ``measurand`` in a flow of wall shear stress ``wall_shear_stress_pa``.

    ``record`` is a calibration record (``isolated`` at the map's ``flow``); the stress is carried to the
    scene's flow in proportion to the wall shear stress (see the module docstring).

    >>> rec = {"isolated": {"mises_mean_pa": 115.9}, "flow": {"wall_shear_stress_pa": 14.8}}
    >>> round(isolated_stress_pa(rec, "psi_mis", 1.48), 3)
    11.59
    """
    kind = stress_kind(measurand)
    if kind.isolated_key not in record["isolated"]:
        raise ParameterError(f"the calibration record has no isolated-cell {kind.isolated_key}",
                             parameters=("measurand",))
    return float(record["isolated"][kind.isolated_key]) * wall_shear_stress_pa / float(
        record["flow"]["wall_shear_stress_pa"])


def isolated_stress_in_family_pa(records, reynolds_members, measurand: str, wall_shear_stress_pa: float,
                                 reynolds_cells, *, interpolation: str = "re"):
    """The isolated cell's stress for ``measurand`` at each cell's Re, from a family's member records.

    The stress over the wall shear stress, σ/τ, depends on the cell Reynolds number only (for one shape):
    linear between the members in Re, or in ln(1 + Re) (``interpolation="log1p_re"``, as the family's ψ), at
    the end member's value beyond them, times the scene's τ.

    >>> recs = [{"isolated": {"mises_mean_pa": 10.0}, "flow": {"wall_shear_stress_pa": 1.0}},
    ...         {"isolated": {"mises_mean_pa": 90.0}, "flow": {"wall_shear_stress_pa": 10.0}}]
    >>> isolated_stress_in_family_pa(recs, [0.0, 3.0], "psi_mis", 2.0, [0.0, 1.5, 9.0]).tolist()
    [20.0, 19.0, 18.0]
    """
    import numpy as np

    per_tau = [isolated_stress_pa(r, measurand, 1.0) for r in records]
    x, nodes = np.asarray(reynolds_cells, dtype=float), np.asarray(reynolds_members, dtype=float)
    if interpolation == "log1p_re":
        x, nodes = np.log1p(x), np.log1p(nodes)
    return np.interp(x, nodes, per_tau) * wall_shear_stress_pa


__all__ = ["STRESS_KINDS", "STRESS_UNITS", "StressKind", "isolated_stress_in_family_pa", "isolated_stress_pa",
           "stress_kind", "stress_unit"]
