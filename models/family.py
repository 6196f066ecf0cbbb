"""A family of pair maps over the cell Reynolds number: pair data for any cell size and any flow.

For one shape ratio h/r, one-way coupling and a linear elastic cell, ψ depends on d/r, α and the cell Reynolds
number Re = ρ·γ̇·r²/μ only (γ̇ the wall shear rate of the undisturbed flow; tests/test_fsi_scaling.py shows it on
the solver). So maps of one shape at a few Re serve every footprint size and every flow: a 30 µm cell at 1 Pa and
a 10 µm cell at 15 Pa are points of one family, and at Re → 0 the family has a Stokes limit that depends on no Re.

:class:`PairMapFamily` holds members of one shape and footprint radius (their node grids may differ) and
interpolates ψ linearly in Re between them, per pair; outside its range of
Re it refuses (:class:`~cellmap.models.errors.CoverageError`), it never extrapolates. :func:`reynolds_shear` gives Re.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cellmap.models.errors import CoverageError, ModelError
from cellmap.models.pair_map import PairMap


def reynolds_shear(wall_shear_stress_pa, radius_um, *, density_kg_m3: float, viscosity_pa_s: float):
    """Cell Reynolds number ρ·γ̇·r²/μ with γ̇ = τ/μ (τ the wall shear stress).

    >>> round(float(reynolds_shear(14.81357, 10.0, density_kg_m3=993.3, viscosity_pa_s=0.6913e-3)), 3)
    3.079
    """
    tau = np.asarray(wall_shear_stress_pa, dtype=float)
    r = np.asarray(radius_um, dtype=float) * 1e-6
    return density_kg_m3 * tau * r * r / (viscosity_pa_s * viscosity_pa_s)


@dataclass(frozen=True, eq=False)
class PairMapFamily:
    """Pair maps of one shape at several cell Reynolds numbers (``0`` for the Stokes limit).

    Parameters
    ----------
    members : sequence of PairMap
        Maps on one node grid with one ``footprint_radius_um``.
    reynolds : sequence of float
        The Re of each member (strictly increasing after sorting; 0 allowed once, for Stokes).
    outside : {"raise", "end-member"}
        A Re outside the members' range: :class:`~cellmap.models.errors.CoverageError` (default), or read at the end
        member nearest to it, for callers that say so per cell (``cellmap analyze``: ``reynolds_pair_data``).
    interpolation : {"re", "log1p_re"}
        ψ is linear between members in Re (default) or in ln(1 + Re). ψ changes fastest at small Re (the
        inertia of the flow around a cell grows like an Oseen correction), and on the 2D family of
        docs/benchmarks/family.md ln(1 + Re) halves the error of a family of few members.
    """

    members: tuple[PairMap, ...]
    reynolds: tuple[float, ...]
    outside: str = "raise"
    interpolation: str = "re"

    def __post_init__(self) -> None:
        if len(self.members) != len(self.reynolds) or len(self.members) < 2:
            raise ModelError("a family needs at least two maps, each with its Reynolds number")
        order = np.argsort(self.reynolds)
        re = np.asarray(self.reynolds, dtype=float)[order]
        if not np.all(np.isfinite(re)) or re[0] < 0 or np.any(np.diff(re) <= 0):
            raise ModelError(f"family Reynolds numbers must be distinct, finite and >= 0, got {list(self.reynolds)}")
        members = tuple(self.members[i] for i in order)
        first = members[0]
        for m in members[1:]:
            if not (set(m.psi) == set(first.psi) and m.footprint_radius_um == first.footprint_radius_um
                    and m.alpha_coverage == first.alpha_coverage and m.shape == first.shape
                    and np.isclose(m.d_min_um, first.d_min_um)
                    and (m.alpha_coverage == "interval" or np.array_equal(m.alpha_deg, first.alpha_deg))):
                raise ModelError("the maps of a family must share shape, measurands, angular coverage, footprint "
                                 "radius and smallest distance")
        if self.outside not in ("raise", "end-member"):
            raise ModelError(f"outside must be 'raise' or 'end-member', got {self.outside!r}")
        if self.interpolation not in ("re", "log1p_re"):
            raise ModelError(f"interpolation must be 're' or 'log1p_re', got {self.interpolation!r}")
        object.__setattr__(self, "members", members)
        object.__setattr__(self, "reynolds", tuple(float(v) for v in re))

    def covered(self, reynolds) -> np.ndarray:
        """The Re the family reads for ``reynolds``: itself inside the range, else the nearest end member's."""
        return np.clip(np.asarray(reynolds, dtype=float), self.reynolds[0], self.reynolds[-1])

    @property
    def d_min_um(self) -> float:
        return self.members[0].d_min_um

    @property
    def d_max_um(self) -> float:
        return self.members[0].d_max_um

    @property
    def footprint_radius_um(self) -> float | None:
        return self.members[0].footprint_radius_um

    @property
    def reaches_one_everywhere(self) -> bool:
        return all(m.reaches_one_everywhere for m in self.members)

    def at(self, reynolds: float) -> PairMap:
        """The map at one Re: ψ interpolated linearly in Re between the two members around it.

        Its nodes are the union of the two members' nodes (calibrations stop where ψ has reached 1, so
        members may end at other distances), up to the distance both cover at every angle.
        """
        k, t = self._bracket(np.array([float(reynolds)]))
        a, b = self.members[int(k[0])], self.members[int(k[0]) + 1]
        w = float(t[0])
        alpha = np.union1d(a.alpha_deg, b.alpha_deg)
        d = np.union1d(a.d_um, b.d_um)
        reach_a = np.array([_reaches_one_at(a, x) for x in alpha])
        reach_b = np.array([_reaches_one_at(b, x) for x in alpha])
        d_end = max(a.d_max_um if reach_b.all() else min(a.d_max_um, b.d_max_um),
                    b.d_max_um if reach_a.all() else min(a.d_max_um, b.d_max_um))
        d = d[d <= d_end * (1 + 1e-12)]
        dd, aa = np.meshgrid(d, alpha, indexing="ij")
        psi = {}
        for name in a.psi:
            va = a.evaluate_folded(dd.ravel(), aa.ravel(), name).reshape(dd.shape)
            vb = b.evaluate_folded(dd.ravel(), aa.ravel(), name).reshape(dd.shape)
            psi[name] = (1 - w) * va + w * vb
        reach = [bool(x and y) for x, y in zip(reach_a, reach_b)]
        return PairMap(d_um=d, alpha_deg=alpha, psi=psi, psi_reaches_one=reach,
                       alpha_coverage=a.alpha_coverage, shape=a.shape, footprint_radius_um=a.footprint_radius_um,
                       stiffness_pa=a.stiffness_pa,
                       produced_by=f"interpolated in Re at {reynolds:.4g} between family members at "
                                   f"{self.reynolds[int(k[0])]:.4g} and {self.reynolds[int(k[0]) + 1]:.4g}",
                       notes=a.notes)

    def _bracket(self, reynolds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        re = np.asarray(self.reynolds)
        x = np.asarray(reynolds, dtype=float)
        lo, hi = re[0], re[-1]
        if self.outside == "end-member":
            x = np.clip(x, lo, hi)
        if x.size and (x.min() < lo * (1 - 1e-9) or x.max() > hi * (1 + 1e-9)):
            bad = x.min() if x.min() < lo * (1 - 1e-9) else x.max()
            raise CoverageError(f"cell Reynolds number {bad:.4g} is outside the family's {lo:.4g}..{hi:.4g} "
                                "(the family never extrapolates in Re)")
        k = np.clip(np.searchsorted(re, x, side="right") - 1, 0, re.size - 2)
        if self.interpolation == "log1p_re":
            re, x = np.log1p(re), np.log1p(x)
        t = np.clip((x - re[k]) / (re[k + 1] - re[k]), 0.0, 1.0)
        return k, t

    def evaluate_both_directions(self, d_um: np.ndarray, alpha_folded_deg: np.ndarray, reynolds: np.ndarray,
                                 measurand: str = "psi_mis", *, beyond: str = "raise") -> tuple[np.ndarray, np.ndarray]:
        """ψ of both cells of each pair, each pair at its own Re (linear between the members around it)."""
        d = np.asarray(d_um, dtype=float)
        re = np.broadcast_to(np.asarray(reynolds, dtype=float), d.shape)
        k, t = self._bracket(re)
        fwd, bwd = np.empty(d.size), np.empty(d.size)
        for j in np.unique(k):
            sel = k == j
            fa, ba = self.members[j].evaluate_both_directions(d[sel], alpha_folded_deg[sel], measurand, beyond=beyond)
            fb, bb = self.members[j + 1].evaluate_both_directions(d[sel], alpha_folded_deg[sel], measurand,
                                                                  beyond=beyond)
            w = t[sel]
            fwd[sel] = (1 - w) * fa + w * fb
            bwd[sel] = (1 - w) * ba + w * bb
        return fwd, bwd


def _reaches_one_at(pmap: PairMap, alpha_deg: float) -> bool:
    """Has ψ reached 1 at the map's largest distance at this angle (both angle nodes around it)?"""
    flags = np.asarray(pmap.psi_reaches_one, dtype=bool)
    nodes = pmap.alpha_deg
    j = int(np.searchsorted(nodes, alpha_deg, side="left"))
    if j < nodes.size and nodes[j] == alpha_deg:
        return bool(flags[j])
    return bool(flags[max(j - 1, 0)] and flags[min(j, nodes.size - 1)])


def leave_one_out_errors(family: PairMapFamily, measurand: str = "psi_mis") -> list[dict]:
    """Each inner member predicted from the family without it: the largest |Δψ| over its nodes.

    This is the family's own interpolation-error estimate in Re (leaving a member out doubles the spacing
    there, so it overstates the full family's error).
    """
    out = []
    for i in range(1, len(family.members) - 1):
        rest = PairMapFamily(interpolation=family.interpolation, members=family.members[:i] + family.members[i + 1:],
                             reynolds=family.reynolds[:i] + family.reynolds[i + 1:])
        member = family.members[i]
        dd, aa = np.meshgrid(member.d_um, member.alpha_deg, indexing="ij")
        at = rest.at(family.reynolds[i])
        inside = dd <= at.d_max_um * (1 + 1e-12)
        predicted = at.evaluate_folded(dd[inside], aa[inside], measurand, beyond="nan")
        out.append({"reynolds": family.reynolds[i],
                    "max_abs_error": float(np.nanmax(np.abs(predicted - member.psi[measurand][inside])))})
    return out


def corrected_member(coarse_member: PairMap, coarse_anchor: PairMap, fine_anchor: PairMap, *,
                     produced_by: str) -> PairMap:
    """A family member at the Re of ``coarse_member`` with the accuracy of ``fine_anchor``'s mesh.

    The multi-fidelity correction: ψ_fine(Re) ≈ ψ_fine(Re₀) + ψ_coarse(Re) − ψ_coarse(Re₀), on the fine
    anchor's nodes, with both coarse maps solved on one mesh level and the anchors at one Re₀. The mesh error
    measured at Re₀ is taken as the same at Re, and the angle-interpolation error of the coarse maps cancels in
    their difference. Measurands: those of all three maps.

    >>> f = PairMap.from_ante_post([20, 60], [0.90, 1.0], [0.60, 1.0], psi_reaches_one=True, produced_by="f")
    >>> c0 = PairMap.from_ante_post([20, 60], [0.88, 1.0], [0.55, 1.0], psi_reaches_one=True, produced_by="c0")
    >>> c1 = PairMap.from_ante_post([20, 60], [0.86, 1.0], [0.65, 1.0], psi_reaches_one=True, produced_by="c1")
    >>> corrected_member(c1, c0, f, produced_by="x").psi["psi_mis"][0].round(6).tolist()
    [0.88, 0.7]
    """
    from cellmap.models.pair_map import PSI_MAX

    if not (coarse_member.footprint_radius_um == coarse_anchor.footprint_radius_um == fine_anchor.footprint_radius_um
            and coarse_member.shape == coarse_anchor.shape == fine_anchor.shape):
        raise ModelError("a corrected member needs three maps of one shape and footprint radius")
    names = [m for m in fine_anchor.psi if m in coarse_member.psi and m in coarse_anchor.psi]
    dd, aa = np.meshgrid(fine_anchor.d_um, fine_anchor.alpha_deg, indexing="ij")
    psi = {}
    for name in names:
        shift = (coarse_member.evaluate_folded(dd.ravel(), aa.ravel(), name, beyond="nan")
                 - coarse_anchor.evaluate_folded(dd.ravel(), aa.ravel(), name, beyond="nan")).reshape(dd.shape)
        if not np.all(np.isfinite(shift)):
            raise ModelError(f"the coarse maps do not cover the fine map's nodes for {name}")
        psi[name] = np.clip(fine_anchor.psi[name] + shift, 1e-6, PSI_MAX)
    reach = [bool(r and _reaches_one_at(coarse_member, a)) for r, a in
             zip(fine_anchor.psi_reaches_one, fine_anchor.alpha_deg)]
    return PairMap(d_um=fine_anchor.d_um.copy(), alpha_deg=fine_anchor.alpha_deg.copy(), psi=psi,
                   psi_reaches_one=reach, alpha_coverage=fine_anchor.alpha_coverage, shape=fine_anchor.shape,
                   footprint_radius_um=fine_anchor.footprint_radius_um, stiffness_pa=fine_anchor.stiffness_pa,
                   flow=coarse_member.flow, produced_by=produced_by, notes=produced_by)


def family_from(maps: Sequence[PairMap], reynolds: Sequence[float]) -> PairMapFamily:
    """:class:`PairMapFamily` from maps and their Re in any order."""
    return PairMapFamily(members=tuple(maps), reynolds=tuple(float(r) for r in reynolds))


__all__ = ["PairMapFamily", "corrected_member", "family_from", "leave_one_out_errors", "reynolds_shear"]
