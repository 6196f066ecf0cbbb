"""Item 7 of issue 15: 2D pair factors ψ_ante and ψ_post at 25, 50, 75 µm, and rows of three and four cells.

Direct 2D simulations (the x–z section, hemispheres of radius 10 µm, Navier–Stokes, linear elastic, one-way:
the rung of the embedded 2D map) at 0.2 m/s at 10 µm height (the embedded map's flow) and at 0.02 m/s (a 2D map
calibrated here, default mesh, through the cache: the source found the rules' errors growing with velocity) of

1. aligned pairs at d = 25, 50, 75 µm: ψ_ante is the upstream cell's factor, ψ_post the downstream one's,
   compared with the pair map (at 0.2 m/s ``cellmap/data/pair_map_2d_hemisphere_aligned.csv``) at the same d;
2. aligned rows of three and four cells at mixed spacings: every cell's ψ_Mis, σzz at AP and BP from the
   direct simulation, against the product rule and both neighbourhood rules (``nearest``: the adjacent cells;
   ``critical``: the cells inside the critical area at ψ_thr = 0.95), each evaluated on the pair map,
   with the error of each rule (rule − direct).

Each simulation solves the scene and one single-cell reference per cell on the same mesh (ψ's denominator).
``--quick``: 0.2 m/s only, the coarse mesh, one pair distance and one row of three. Full: the default mesh
(that of the maps).

Run: ``python examples/repro_07_2d_rows.py [--quick] [--out DIR]``
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from repro_common import figure_style, parse_args, resolution_label, save_figure, save_record, save_rows, say  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MAP_PATH = ROOT / "cellmap" / "data" / "pair_map_2d_hemisphere_aligned.csv"
STEM = "repro_07_2d_rows"
PAIR_DISTANCES_UM = (25.0, 50.0, 75.0)
#: spacings between consecutive cells, upstream first (µm)
ROW_SPACINGS_UM = ((25.0, 25.0), (25.0, 50.0), (50.0, 25.0), (25.0, 75.0),
                   (25.0, 25.0, 25.0), (25.0, 50.0, 25.0), (50.0, 25.0, 50.0))
QUICK_PAIRS_UM = (25.0,)
QUICK_ROWS_UM = ((25.0, 50.0),)
RULES = ("product", "nearest", "critical")
#: velocities at 10 µm (m/s): 0.2 is the embedded map's; the others get a 2D map calibrated here (cached)
VELOCITIES_AT_10UM_M_S = (0.2, 0.02)
EMBEDDED_VELOCITY_M_S = 0.2
MEASURAND_KEYS = {"psi_mis": "ψ_Mis", "psi_sz_ap": "ψ_σzz,AP", "psi_sz_bp": "ψ_σzz,BP"}


def row_positions_um(spacings_um) -> np.ndarray:
    """Cell centres x (µm) of a row with these spacings, upstream first, starting at 0."""
    return np.concatenate([[0.0], np.cumsum(spacings_um)])


def pair_map_for(velocity_m_s: float, mesh: str):
    """The pair map the rules read: the embedded one at 0.2 m/s, else a 2D calibration at this velocity (cached)."""
    from cellmap.calibration import CalibrationSpec, calibrate
    from cellmap.core.scene import Inflow
    from cellmap.models import PairMap

    if velocity_m_s == EMBEDDED_VELOCITY_M_S:
        return PairMap.load(MAP_PATH), MAP_PATH.name
    spec = CalibrationSpec(dim=2, inflow=Inflow("at-height", velocity_m_s, 10.0),
                           fidelity="navier-stokes/linear/one-way", mesh=mesh)
    say(f"calibrating the 2D map at {velocity_m_s:g} m/s ({mesh} mesh; cached points are reused)")
    return calibrate(spec, workers=1).pair_map, f"2D map calibrated at {velocity_m_s:g} m/s"


def simulate_row(xs_um, mesh: str, velocity_m_s: float) -> dict:
    """Direct 2D simulation of cells at ``xs_um`` (aligned, y = 0): the result of :func:`cellmap.fsi.scene.simulate`."""
    from cellmap.core.scene import Fidelity, Inflow, MeshLevel
    from cellmap.fsi.problem import Cell, Scene
    from cellmap.fsi.scene import simulate

    scene = Scene(cells=tuple(Cell(float(x), 0.0) for x in xs_um), dim=2,
                  inflow=Inflow("at-height", velocity_m_s, 10.0),
                  fidelity=Fidelity.parse("navier-stokes/linear/one-way"), mesh=MeshLevel.named(mesh, 2))
    return simulate(scene)


def pair_rows(pair_map, distances, mesh: str, velocity_m_s: float) -> list[dict]:
    """ψ_ante, ψ_post (each measurand) from direct pair simulations and from the map."""
    rows = []
    for d in distances:
        say(f"pair at {d:g} µm ({mesh} mesh, {velocity_m_s:g} m/s)")
        result = simulate_row([0.0, d], mesh, velocity_m_s)
        for side, cell, alpha in (("ante", result["cells"][0], 0.0), ("post", result["cells"][1], 180.0)):
            row = {"velocity_at_10um_m_s": velocity_m_s, "d_um": d, "side": side, "mesh": mesh}
            for key in MEASURAND_KEYS:
                row[f"{key}_direct"] = cell[key]
                row[f"{key}_map"] = float(pair_map(d, alpha, key))
            row["wall_time_s"] = result["run"]["wall_time_s"]
            rows.append(row)
    return rows


def rule_rows(pair_map, rows_spacings, mesh: str, velocity_m_s: float) -> list[dict]:
    """Every cell of every row: direct ψ and the three rules' ψ (on the map), with each rule's error."""
    from cellmap.models import influence

    out = []
    for spacings in rows_spacings:
        xs = row_positions_um(spacings)
        label = f"{len(xs)} cells, spacings " + "/".join(f"{s:g}" for s in spacings) + " µm"
        say(f"row: {label} ({mesh} mesh, {velocity_m_s:g} m/s)")
        result = simulate_row(xs, mesh, velocity_m_s)
        positions = np.column_stack([xs, np.zeros_like(xs)])
        by_measurand = {key: influence(positions, pair_map, rules=RULES, measurand=key) for key in MEASURAND_KEYS}
        for i, cell in enumerate(result["cells"]):
            row = {"velocity_at_10um_m_s": velocity_m_s, "row": label, "n_cells": len(xs), "spacings_um": "/".join(f"{s:g}" for s in spacings),
                   "cell": i + 1, "x_um": float(xs[i]), "mesh": mesh}
            for key, res in by_measurand.items():
                row[f"{key}_direct"] = cell[key]
                for rule in RULES:
                    value = float(res.psi[rule][i])
                    row[f"{key}_{rule}"] = value
                    row[f"{key}_{rule}_error"] = value - cell[key]
            row["wall_time_s"] = result["run"]["wall_time_s"]
            out.append(row)
    return out


def rows_figure(pairs: list[dict], cells: list[dict], note: str):
    """Per velocity, left: ψ_ante/ψ_post against d, direct and map; right: each rule's error per cell (ψ_Mis)."""
    import matplotlib.pyplot as plt

    velocities = sorted({r["velocity_at_10um_m_s"] for r in pairs}, reverse=True)
    fig, axes = plt.subplots(len(velocities), 2, figsize=(7.2, 3.1 * len(velocities)), squeeze=False,
                             gridspec_kw={"width_ratios": [1, 1.6]})
    colours = {"product": "tab:purple", "nearest": "tab:green", "critical": "tab:orange"}
    for (ax_p, ax_e), v in zip(axes, velocities):
        for side, colour in (("ante", "tab:blue"), ("post", "tab:red")):
            mine = [r for r in pairs if r["side"] == side and r["velocity_at_10um_m_s"] == v]
            d = [r["d_um"] for r in mine]
            ax_p.plot(d, [r["psi_mis_direct"] for r in mine], "o-", color=colour, label=f"ψ_{side}, direct 2D")
            ax_p.plot(d, [r["psi_mis_map"] for r in mine], "x--", color=colour, label=f"ψ_{side}, pair map")
        ax_p.set_xlabel("pair distance d (µm)")
        ax_p.set_ylabel("ψ_Mis (1)")
        ax_p.set_title(f"aligned pair, 2D, {v:g} m/s at 10 µm")
        ax_p.legend()
        mine = [r for r in cells if r["velocity_at_10um_m_s"] == v]
        x = np.arange(len(mine))
        width = 0.26
        for k, rule in enumerate(RULES):
            err = [100 * r[f"psi_mis_{rule}_error"] / r["psi_mis_direct"] for r in mine]
            ax_e.bar(x + (k - 1) * width, err, width, color=colours[rule], label=f"{rule} rule")
        ax_e.axhline(0, color="k", linewidth=0.6)
        ax_e.set_xticks(x, [f"{r['spacings_um']} #{r['cell']}" for r in mine], rotation=90, fontsize=5.5)
        ax_e.set_xlabel("row spacings (µm) and cell (1 = most upstream)")
        ax_e.set_ylabel("rule − direct, relative (%)")
        ax_e.set_title(f"rows of 3 and 4 cells, {v:g} m/s: error of each rule (ψ_Mis)")
        ax_e.legend(fontsize=6.5)
    fig.text(0.01, -0.03 / len(velocities), note, fontsize=6.5, color="0.3")
    fig.tight_layout()
    return fig


def error_summary(cells: list[dict]) -> dict:
    """Largest and mean |relative error| of each rule and measurand over all cells of all rows, per velocity."""
    out = {}
    for v in sorted({r["velocity_at_10um_m_s"] for r in cells}):
        mine = [r for r in cells if r["velocity_at_10um_m_s"] == v]
        for key in MEASURAND_KEYS:
            for rule in RULES:
                rel = np.array([abs(r[f"{key}_{rule}_error"]) / r[f"{key}_direct"] for r in mine])
                out[f"{v:g}_m_s_{key}_{rule}"] = {"max_rel": float(rel.max()), "mean_rel": float(rel.mean())}
    return out


def main(argv=None) -> int:
    args = parse_args(__doc__.splitlines()[0], argv)
    figure_style()
    mesh = "coarse" if args.quick else "default"
    velocities = (EMBEDDED_VELOCITY_M_S,) if args.quick else VELOCITIES_AT_10UM_M_S
    pairs, cells, maps = [], [], {}
    for v in velocities:
        pair_map, maps[v] = pair_map_for(v, "default")  # the quick run reads the default-mesh embedded map
        pairs += pair_rows(pair_map, QUICK_PAIRS_UM if args.quick else PAIR_DISTANCES_UM, mesh, v)
        cells += rule_rows(pair_map, QUICK_ROWS_UM if args.quick else ROW_SPACINGS_UM, mesh, v)
    note = resolution_label(args.quick, f"2D {mesh} mesh, NS/linear/one-way; rules on default-mesh 2D maps: "
                            + "; ".join(f"{v:g} m/s: {name}" for v, name in maps.items()))
    save_rows(pairs, args.out, STEM + "_pairs")
    save_rows(cells, args.out, STEM)
    save_figure(rows_figure(pairs, cells, note), args.out, STEM)
    summary = error_summary(cells)
    save_record({"item": 7, "mesh": mesh, "quick": args.quick, "pair_maps": {f"{v:g}": n for v, n in maps.items()},
                 "velocities_at_10um_m_s": list(velocities), "rule_errors": summary}, args.out, STEM)
    for name, s in summary.items():
        say(f"{name}: max |err| {100 * s['max_rel']:.2f} %, mean {100 * s['mean_rel']:.2f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
