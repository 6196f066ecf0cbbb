"""Item 8 of issue 15: ψ against cell density on the square grid (SPEC §5), from the embedded 3D pair map.

For N cells per mm² on a k×k grid (k = √N) the model's mean pair distance d_mean mixes the lateral spacing
d_grid = 1000/k µm and the diagonal spacing d_diag = √2·d_grid with the numbers of lateral and diagonal pairs.
The diagonal count is the source study's formula (``paper``) or the exact 2(k − 1)² (``exact``); both are
drawn. ψ(N) in a direction α is the pair factor ψ_Mis(d_mean, α): α = 0° (the neighbour downstream, the cell
anterior) and α = 180° (the cell in the lee). The third curve is an arbitrary interior grid cell: the
neighbourhood rule over every grid neighbour inside its critical area (ψ_pair < 0.95), which does not
depend on the diagonal count.

The pair map is cellmap's embedded 3D hemisphere map (E = 10 kPa, 0.2 m/s at 10 µm height); it starts at
21 µm (touching + 1 µm), so the densest grid drawn has d_grid ≥ 21 µm (k ≤ 47, 2209 cells/mm²), just below the
confluent 2500 cells/mm². No solver runs: the whole script takes about a second.

Run: ``python examples/repro_08_density.py [--quick] [--out DIR]``
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from repro_common import figure_style, parse_args, resolution_label, save_figure, save_record, save_rows, say  # noqa: E402

from cellmap.models import DIAG_COUNTS, PairMap, arbitrary_cell, grid_density  # noqa: E402

MAP_PATH = Path(__file__).resolve().parents[1] / "cellmap" / "data" / "pair_map_3d_hemisphere_default.csv"
THRESHOLD = 0.95
STEM = "repro_08_density"


def densities_per_mm2(pair_map: PairMap, quick: bool) -> list[int]:
    """Square numbers from 16 cells/mm² up to the densest grid whose spacing the map covers."""
    k_max = int(math.floor(1000.0 / pair_map.d_min_um))
    ks = range(4, k_max + 1, 4 if quick else 1)
    return [k * k for k in ks] + ([k_max * k_max] if quick and k_max % 4 else [])


def density_rows(pair_map: PairMap, densities: list[int]) -> list[dict]:
    """One row per density and diagonal count: spacings, pair counts, d_mean, ψ at α = 0°, 180°, arbitrary cell."""
    rows = []
    for n in densities:
        cell = arbitrary_cell(n, pair_map, threshold=THRESHOLD)
        for diag_count in DIAG_COUNTS:
            g = grid_density(n, diag_count=diag_count)
            rows.append({"n_per_mm2": g.n_per_mm2, "diag_count": diag_count, "d_grid_um": g.d_grid_um,
                         "d_diag_um": g.d_diag_um, "n_grid": g.n_grid, "n_diag": g.n_diag,
                         "d_mean_um": g.d_mean_um,
                         "psi_mis_alpha0_at_d_mean": float(pair_map(g.d_mean_um, 0.0)),
                         "psi_mis_alpha180_at_d_mean": float(pair_map(g.d_mean_um, 180.0)),
                         "psi_mis_arbitrary_cell": cell.psi,
                         "n_counted_arbitrary_cell": int(cell.counted.sum()),
                         "counted_offsets_arbitrary_cell": " ".join(f"{dx}:{dy}" for dx, dy in cell.counted_offsets)})
    return rows


def density_figure(rows: list[dict], note: str):
    """ψ_Mis against density: α = 0° and 180° at d_mean by both diagonal counts, and the arbitrary grid cell."""
    import matplotlib.pyplot as plt

    fig, (ax, ax_d) = plt.subplots(1, 2, figsize=(7.0, 3.0), gridspec_kw={"width_ratios": [1.6, 1]})
    styles = {"paper": "-", "exact": "--"}
    for diag_count in DIAG_COUNTS:
        mine = [r for r in rows if r["diag_count"] == diag_count]
        n = [r["n_per_mm2"] for r in mine]
        ax.plot(n, [r["psi_mis_alpha0_at_d_mean"] for r in mine], styles[diag_count], color="tab:blue",
                label=f"α = 0° at d_mean ({diag_count} n_diag)")
        ax.plot(n, [r["psi_mis_alpha180_at_d_mean"] for r in mine], styles[diag_count], color="tab:red",
                label=f"α = 180° at d_mean ({diag_count} n_diag)")
        ax_d.plot(n, [r["d_mean_um"] for r in mine], styles[diag_count], color="k", label=f"d_mean ({diag_count})")
    paper = [r for r in rows if r["diag_count"] == "paper"]
    ax.plot([r["n_per_mm2"] for r in paper], [r["psi_mis_arbitrary_cell"] for r in paper], "o-", color="tab:green",
            markersize=2.5, label=f"arbitrary grid cell (NR, ψ_thr = {THRESHOLD})")
    ax.set_xlabel("cell density N (cells/mm²)")
    ax.set_ylabel("ψ_Mis (1)")
    ax.legend(loc="lower left")
    ax.set_title("influence factor against density (3D hemisphere, 0.2 m/s at 10 µm)")
    ax_d.plot([r["n_per_mm2"] for r in paper], [r["d_grid_um"] for r in paper], ":", color="0.4", label="d_grid")
    ax_d.set_xlabel("cell density N (cells/mm²)")
    ax_d.set_ylabel("distance (µm)")
    ax_d.set_yscale("log")
    ax_d.legend()
    ax_d.set_title("mean pair distance")
    fig.text(0.01, -0.02, note, fontsize=6.5, color="0.3")
    fig.tight_layout()
    return fig


def main(argv=None) -> int:
    args = parse_args(__doc__.splitlines()[0], argv)
    figure_style()
    pair_map = PairMap.load(MAP_PATH)
    densities = densities_per_mm2(pair_map, args.quick)
    rows = density_rows(pair_map, densities)
    note = resolution_label(args.quick, f"{len(densities)} square densities {densities[0]}-{densities[-1]} /mm²; "
                            f"map {MAP_PATH.name} (no solver)")
    save_rows(rows, args.out, STEM)
    save_figure(density_figure(rows, note), args.out, STEM)
    save_record({"item": 8, "pair_map": MAP_PATH.name, "threshold": THRESHOLD, "quick": args.quick,
                 "densities_per_mm2": densities}, args.out, STEM)
    say(f"wrote {args.out / STEM}.csv/.png/.pdf/.json ({len(rows)} rows)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
