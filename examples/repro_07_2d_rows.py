"""Item 7 of issue 15: 2D pair factors ψ_ante and ψ_post at 25, 50, 75 µm, and rows of three and four cells.

Direct 2D simulations (the x–z section, hemispheres of radius 10 µm, 0.2 m/s at 10 µm height, Navier–Stokes,
linear elastic, one-way: the rung of the embedded 2D map) of

1. aligned pairs at d = 25, 50, 75 µm: ψ_ante is the upstream cell's factor, ψ_post the downstream one's,
   compared with the embedded map ``cellmap/data/pair_map_2d_hemisphere_aligned.csv`` at the same d;
2. aligned rows of three and four cells at mixed spacings: every cell's ψ_Mis, σzz at AP and BP from the
   direct simulation, against the product rule and both neighbourhood rules (``nearest``: the adjacent cells;
   ``critical``: the cells inside the critical area at ψ_thr = 0.95), each evaluated on the embedded map,
   with the error of each rule (rule − direct).

Each simulation solves the scene and one single-cell reference per cell on the same mesh (ψ's denominator).
``--quick``: the coarse mesh, one pair distance and one row of three. Full: the default mesh (that of the map).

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
VELOCITY_AT_10UM_M_S = 0.2
MEASURAND_KEYS = {"psi_mis": "ψ_Mis", "psi_sz_ap": "ψ_σzz,AP", "psi_sz_bp": "ψ_σzz,BP"}


def row_positions_um(spacings_um) -> np.ndarray:
    """Cell centres x (µm) of a row with these spacings, upstream first, starting at 0."""
    return np.concatenate([[0.0], np.cumsum(spacings_um)])


def simulate_row(xs_um, mesh: str) -> dict:
    """Direct 2D simulation of cells at ``xs_um`` (aligned, y = 0): the result of :func:`fsi.scene.simulate`."""
    from core.scene import Fidelity, Inflow, MeshLevel
    from fsi.problem import Cell, Scene
    from fsi.scene import simulate

    scene = Scene(cells=tuple(Cell(float(x), 0.0) for x in xs_um), dim=2,
                  inflow=Inflow("at-height", VELOCITY_AT_10UM_M_S, 10.0),
                  fidelity=Fidelity.parse("navier-stokes/linear/one-way"), mesh=MeshLevel.named(mesh, 2))
    return simulate(scene)


def pair_rows(pair_map, distances, mesh: str) -> list[dict]:
    """ψ_ante, ψ_post (each measurand) from direct pair simulations and from the map."""
    rows = []
    for d in distances:
        say(f"pair at {d:g} µm ({mesh} mesh)")
        result = simulate_row([0.0, d], mesh)
        for side, cell, alpha in (("ante", result["cells"][0], 0.0), ("post", result["cells"][1], 180.0)):
            row = {"d_um": d, "side": side, "mesh": mesh}
            for key in MEASURAND_KEYS:
                row[f"{key}_direct"] = cell[key]
                row[f"{key}_map"] = float(pair_map(d, alpha, key))
            row["wall_time_s"] = result["run"]["wall_time_s"]
            rows.append(row)
    return rows


def rule_rows(pair_map, rows_spacings, mesh: str) -> list[dict]:
    """Every cell of every row: direct ψ and the three rules' ψ (on the map), with each rule's error."""
    from models import influence

    out = []
    for spacings in rows_spacings:
        xs = row_positions_um(spacings)
        label = f"{len(xs)} cells, spacings " + "/".join(f"{s:g}" for s in spacings) + " µm"
        say(f"row: {label} ({mesh} mesh)")
        result = simulate_row(xs, mesh)
        positions = np.column_stack([xs, np.zeros_like(xs)])
        by_measurand = {key: influence(positions, pair_map, rules=RULES, measurand=key) for key in MEASURAND_KEYS}
        for i, cell in enumerate(result["cells"]):
            row = {"row": label, "n_cells": len(xs), "spacings_um": "/".join(f"{s:g}" for s in spacings),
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
    """Left: ψ_ante/ψ_post against d, direct and map. Right: error of each rule per cell of every row (ψ_Mis)."""
    import matplotlib.pyplot as plt

    fig, (ax_p, ax_e) = plt.subplots(1, 2, figsize=(7.2, 3.2), gridspec_kw={"width_ratios": [1, 1.5]})
    for side, colour in (("ante", "tab:blue"), ("post", "tab:red")):
        mine = [r for r in pairs if r["side"] == side]
        d = [r["d_um"] for r in mine]
        ax_p.plot(d, [r["psi_mis_direct"] for r in mine], "o-", color=colour, label=f"ψ_{side}, direct 2D")
        ax_p.plot(d, [r["psi_mis_map"] for r in mine], "x--", color=colour, label=f"ψ_{side}, embedded map")
    ax_p.set_xlabel("pair distance d (µm)")
    ax_p.set_ylabel("ψ_Mis (1)")
    ax_p.set_title("aligned pair, 2D")
    ax_p.legend()
    markers = {"product": ("s", "tab:purple"), "nearest": ("o", "tab:green"), "critical": ("^", "tab:orange")}
    labels = []
    for j, row in enumerate(cells):
        labels.append(f"{row['spacings_um']} #{row['cell']}")
    x = np.arange(len(cells))
    width = 0.26
    for k, rule in enumerate(RULES):
        err = [100 * r[f"psi_mis_{rule}_error"] / r["psi_mis_direct"] for r in cells]
        marker, colour = markers[rule]
        ax_e.bar(x + (k - 1) * width, err, width, color=colour, label=f"{rule} rule")
    ax_e.axhline(0, color="k", linewidth=0.6)
    ax_e.set_xticks(x, labels, rotation=90, fontsize=5.5)
    ax_e.set_xlabel("row spacings (µm) and cell (1 = most upstream)")
    ax_e.set_ylabel("rule − direct, relative (%)")
    ax_e.set_title("rows of 3 and 4 cells: error of each rule (ψ_Mis)")
    ax_e.legend(fontsize=6.5)
    fig.text(0.01, -0.05, note, fontsize=6.5, color="0.3")
    fig.tight_layout()
    return fig


def error_summary(cells: list[dict]) -> dict:
    """Largest and mean |relative error| of each rule and measurand over all cells of all rows."""
    out = {}
    for key in MEASURAND_KEYS:
        for rule in RULES:
            rel = np.array([abs(r[f"{key}_{rule}_error"]) / r[f"{key}_direct"] for r in cells])
            out[f"{key}_{rule}"] = {"max_rel": float(rel.max()), "mean_rel": float(rel.mean())}
    return out


def main(argv=None) -> int:
    args = parse_args(__doc__.splitlines()[0], argv)
    figure_style()
    from models import PairMap

    pair_map = PairMap.load(MAP_PATH)
    mesh = "coarse" if args.quick else "default"
    pairs = pair_rows(pair_map, QUICK_PAIRS_UM if args.quick else PAIR_DISTANCES_UM, mesh)
    cells = rule_rows(pair_map, QUICK_ROWS_UM if args.quick else ROW_SPACINGS_UM, mesh)
    note = resolution_label(args.quick, f"2D {mesh} mesh, NS/linear/one-way, {VELOCITY_AT_10UM_M_S} m/s at 10 µm; "
                            f"rules on {MAP_PATH.name} (default mesh)")
    save_rows(pairs, args.out, STEM + "_pairs")
    save_rows(cells, args.out, STEM)
    save_figure(rows_figure(pairs, cells, note), args.out, STEM)
    summary = error_summary(cells)
    save_record({"item": 7, "mesh": mesh, "quick": args.quick, "pair_map": MAP_PATH.name,
                 "velocity_at_10um_m_s": VELOCITY_AT_10UM_M_S, "rule_errors": summary}, args.out, STEM)
    for name, s in summary.items():
        say(f"{name}: max |err| {100 * s['max_rel']:.2f} %, mean {100 * s['mean_rel']:.2f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
