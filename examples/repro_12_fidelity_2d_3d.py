"""Issue 15, the fidelity plane 2D against 3D: where a 2D map (cells as cylinders) errs by 1 % and 5 % in ψ_Mis.

The aligned pair of 10 µm hemispheres (E = 10 kPa, linear elastic, one-way coupling), neighbour behind
(α = 180°) and in front (α = 0°), over the distance d and the cell Reynolds number Re = ρ·τ·r²/μ² (τ the wall
shear stress). Both sides are measured maps on the default meshes; no solver runs:

* 3D: cellmap's embedded family (``cellmap/data/family/``), members at Re 0 (Stokes), 1.00, 3.08 (the default map)
  and 6.93, each made from direct 3D simulations;
* 2D: the 2D family of ``docs/benchmarks/family_2d_hemisphere/`` (Stokes and τ = 0.14-48 Pa, 10 distances
  21-130 µm), read at each 3D member's flow (the same wall shear stress), between its members in ln(1 + Re) where
  it has none there (Re 6.93; its measured error there: docs/benchmarks/family.md).

Both are read between their nodes by their own interpolation (monotone PCHIP in d). The error of the cheaper
rung is |ψ_Mis(2D) − ψ_Mis(3D)|; the boundary is the distance beyond which it stays below 1 % and 5 %.

Run: ``python examples/repro_12_fidelity_2d_3d.py [--quick] [--out DIR]``
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from repro_common import figure_style, parse_args, resolution_label, save_figure, save_record, save_rows, say  # noqa: E402

from cellmap.models import PairMap  # noqa: E402
from cellmap.models.family import family_from  # noqa: E402
from cellmap.pipeline import embedded_family, scene_reynolds  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MAP_3D = ROOT / "cellmap" / "data" / "pair_map_3d_hemisphere_default.csv"
MAPS_2D = ROOT / "docs" / "benchmarks" / "family_2d_hemisphere"
STEM = "repro_12_fidelity_2d_3d"
TOLERANCES = (0.01, 0.05)
ANGLES_DEG = (0.0, 180.0)


def family_2d():
    """The 2D family over Re at 10 µm (Re from each map's wall shear stress; the Stokes map at Re 0)."""
    maps, reynolds = [], []
    for csv in sorted(MAPS_2D.glob("2d_*.csv")):
        pmap = PairMap.load(csv)
        stokes = "stokes" in csv.stem
        tau = pmap.metadata()["flow"]["wall_shear_stress_pa"]
        maps.append(pmap)
        reynolds.append(0.0 if stokes else float(scene_reynolds(tau, pmap.footprint_radius_um)))
    order = np.argsort(reynolds)
    return family_from([maps[k] for k in order], [reynolds[k] for k in order])


def error_rows(fam3, fam2, distances_um: np.ndarray) -> list[dict]:
    rows = []
    for re, member in zip(fam3.reynolds, fam3.members):
        in_2d = bool(np.isclose(fam2.reynolds, re, rtol=0.02, atol=1e-9).any())
        at2 = fam2.at(re)
        for alpha in ANGLES_DEG:
            psi3 = member.evaluate_folded(distances_um, np.full(distances_um.size, alpha), "psi_mis")
            psi2 = at2.evaluate_folded(distances_um, np.full(distances_um.size, alpha), "psi_mis")
            for d, p3, p2 in zip(distances_um, psi3, psi2):
                rows.append({"reynolds_cell": round(float(re), 4), "d_um": float(d), "alpha_deg": alpha,
                             "psi_mis_3d": float(p3), "psi_mis_2d": float(p2), "error_2d": float(abs(p2 - p3)),
                             "2d_from": "member" if in_2d else "read between members"})
    return rows


def boundaries(rows: list[dict]) -> list[dict]:
    """Per Re and α, the distance from which the 2D error stays below each tolerance (NaN: never on the map)."""
    out = []
    for re in sorted({r["reynolds_cell"] for r in rows}):
        for alpha in (*ANGLES_DEG, "both"):
            mine = [r for r in rows if r["reynolds_cell"] == re and (alpha == "both" or r["alpha_deg"] == alpha)]
            d = np.array(sorted({r["d_um"] for r in mine}))
            worst = np.array([max(r["error_2d"] for r in mine if r["d_um"] == x) for x in d])
            entry = {"reynolds_cell": re, "alpha_deg": alpha, "error_max": float(worst.max()),
                     "error_at_25um": float(np.interp(25.0, d, worst))}
            for tol in TOLERANCES:
                above = np.flatnonzero(worst >= tol)
                entry[f"d_within_{tol:g}_um"] = float(d[0]) if above.size == 0 else \
                    float(d[above[-1] + 1]) if above[-1] + 1 < d.size else float("nan")
            out.append(entry)
    return out


def distances_max_um(rows: list[dict]) -> float:
    return max(r["d_um"] for r in rows)


def plot(rows: list[dict], bounds: list[dict], note: str):
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(7.2, 3.4), layout="constrained")
    res = sorted({r["reynolds_cell"] for r in rows})
    colours = plt.get_cmap("viridis")(np.linspace(0.0, 0.85, len(res)))
    for colour, re in zip(colours, res):
        for alpha, ls in zip(ANGLES_DEG, ("--", "-")):
            mine = [r for r in rows if r["reynolds_cell"] == re and r["alpha_deg"] == alpha]
            between = mine[0]["2d_from"] != "member"
            ax.plot([r["d_um"] for r in mine], [r["error_2d"] for r in mine], color=colour, ls=ls,
                    label=f"Re {re:.3g}, α = {alpha:g}°" + (" (2D read between members)" if between else ""))
    for tol in TOLERANCES:
        ax.axhline(tol, color="0.3", lw=0.8, ls=":")
        ax.annotate(f"{tol:.0%}", (distances_max_um(rows), tol), ha="right", va="bottom", fontsize=7)
    ax.set(yscale="log", xlabel="distance d (µm)", ylabel=r"$|\psi_\mathrm{Mis}^\mathrm{2D} - \psi_\mathrm{Mis}^\mathrm{3D}|$",
           title="error of the 2D map (solid: neighbour behind, α = 180°)")
    fig.legend(*ax.get_legend_handles_labels(), fontsize=6, loc="outside lower center", ncol=4)
    top = distances_max_um(rows)
    both = [b for b in bounds if b["alpha_deg"] == "both"]
    re = np.array([b["reynolds_cell"] for b in both])
    for tol, marker, colour in zip(TOLERANCES, ("o", "s"), ("C0", "C1")):
        d = np.array([b[f"d_within_{tol:g}_um"] for b in both])
        bx.plot(re, d, marker=marker, color=colour, label=f"2D within {tol:.0%} of 3D beyond this distance")
        never = ~np.isfinite(d)  # not within the tolerance anywhere on the maps' range
        bx.plot(re[never], np.full(never.sum(), top), ls="none", marker="^", mfc="none", color=colour,
                label=f"not within {tol:.0%} up to {top:g} µm")
    bx.set(xscale="symlog", xlabel="cell Reynolds number Re (0 = Stokes)", ylabel="distance d (µm)",
           title="2D-against-3D boundary (both cells)", xticks=re, xticklabels=[f"{r:.3g}" for r in re],
           ylim=(15, top + 10))
    bx.legend(fontsize=6, loc="lower right")
    fig.suptitle(f"10 µm hemispheres, aligned pair, ψ_Mis: 2D against 3D (default meshes)\n{note}", fontsize=7.5)
    return fig


def main(argv=None) -> None:
    args = parse_args(__doc__.splitlines()[0], argv)
    figure_style()
    fam3 = embedded_family(MAP_3D, "psi_mis").family
    fam2 = family_2d()
    lo = max(fam3.members[0].d_min_um, fam2.members[0].d_min_um)
    hi = min(min(m.d_max_um for m in fam3.members), min(m.d_max_um for m in fam2.members))
    distances = np.arange(lo, hi + 1e-9, 5.0 if args.quick else 1.0)
    rows = error_rows(fam3, fam2, distances)
    bounds = boundaries(rows)
    note = resolution_label(args.quick, f"{distances.size} distances {lo:g}-{hi:g} µm read from the maps; 3D members "
                            f"Re {', '.join(f'{r:.3g}' for r in fam3.reynolds)}")
    save_rows(rows, args.out, STEM)
    save_rows(bounds, args.out, STEM + "_boundaries")
    save_figure(plot(rows, bounds, note), args.out, STEM)
    save_record({"resolution": note, "maps_3d": [str(m.produced_by) for m in fam3.members],
                 "maps_2d": sorted(p.name for p in MAPS_2D.glob("2d_*.csv")),
                 "reynolds_2d": [float(r) for r in fam2.reynolds], "boundaries": bounds}, args.out, STEM)
    say(f"wrote {args.out / STEM}.csv/.png/.pdf/.json and {STEM}_boundaries.csv")
    for b in bounds:
        say(f"Re {b['reynolds_cell']:.3g}, α {b['alpha_deg']}: largest error {b['error_max']:.3f} (at 25 µm "
            f"{b['error_at_25um']:.3f}); within 1 % beyond {b['d_within_0.01_um']:g} µm, 5 % beyond "
            f"{b['d_within_0.05_um']:g} µm")


if __name__ == "__main__":
    main()
