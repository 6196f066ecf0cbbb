"""Item 1 of issue 15: ψ against distance for an aligned pair, 25-80 µm, both cells (3D).

σzz at the anterior and posterior points (AP, BP) and ψ_Mis of the upstream cell (its neighbour downstream,
α = 0°: ψ_ante) and of the downstream cell (neighbour upstream, α = 180°: ψ_post), 10 µm hemispheres, E = 10 kPa,
0.2 m/s at 10 µm (Re 3.1), NS/linear/one-way. The values are cellmap's embedded 3D pair map: its nodes at 21,
26, 36, 56, 91 and 131 µm are direct simulations on the default mesh (drawn as points), the curve between them
its shape-preserving (PCHIP) interpolation, whose leave-one-out error the map records. No solver runs.

Run: ``python examples/repro_01_distance.py [--quick] [--out DIR]``
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from repro_common import figure_style, parse_args, resolution_label, save_figure, save_record, save_rows, say  # noqa: E402

from cellmap.models import PairMap  # noqa: E402

MAP_PATH = Path(__file__).resolve().parents[1] / "cellmap" / "data" / "pair_map_3d_hemisphere_default.csv"
STEM = "repro_01_distance"
MEASURANDS = {"psi_mis": r"$\psi_\mathrm{Mis}$", "psi_sz_ap": r"$\psi_{\sigma_{zz},\mathrm{AP}}$",
              "psi_sz_bp": r"$\psi_{\sigma_{zz},\mathrm{BP}}$"}
CELLS = {0.0: "upstream cell (neighbour downstream, α = 0°)", 180.0: "downstream cell (neighbour upstream, α = 180°)"}


def distance_rows(pair_map: PairMap, distances_um: np.ndarray) -> list[dict]:
    rows = []
    for alpha, cell in CELLS.items():
        for d in distances_um:
            row = {"d_um": float(d), "alpha_deg": alpha, "cell": "upstream" if alpha == 0 else "downstream",
                   "calibration_node": bool(np.isclose(pair_map.d_um, d).any())}
            row |= {m: float(pair_map(d, alpha, m)) for m in MEASURANDS}
            rows.append(row)
    return rows


def plot(rows: list[dict], pair_map: PairMap, note: str):
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(7.2, 3.2), sharey=True, layout="constrained")
    for ax, (measurand, label) in zip(axes, MEASURANDS.items()):
        for k, (alpha, cell) in enumerate(CELLS.items()):
            mine = [r for r in rows if r["alpha_deg"] == alpha]
            ax.plot([r["d_um"] for r in mine], [r[measurand] for r in mine], color=f"C{k}",
                    label=cell if measurand == "psi_mis" else None)
            nodes = pair_map.d_um[(pair_map.d_um >= mine[0]["d_um"]) & (pair_map.d_um <= mine[-1]["d_um"])]
            ax.plot(nodes, [float(pair_map(d, alpha, measurand)) for d in nodes], "o", color=f"C{k}", ms=4)
        ax.axhline(1.0, color="grey", lw=0.8)
        ax.set(xlabel="centre distance d (µm)", title=label)
    axes[0].set_ylabel("ψ (1)")
    fig.legend(loc="outside lower center", ncol=2)
    fig.suptitle("aligned pair of 10 µm hemispheres, E 10 kPa, 0.2 m/s at 10 µm (Re 3.1)\npoints: direct 3D "
                 f"simulations (default mesh); lines: PCHIP between them; {note}", fontsize=7.5)
    return fig


def main(argv=None) -> None:
    args = parse_args(__doc__.splitlines()[0], argv)
    figure_style()
    pair_map = PairMap.load(MAP_PATH)
    step = 5.0 if args.quick else 0.5
    distances = np.union1d(np.arange(25.0, 80.0 + step / 2, step), pair_map.d_um[(pair_map.d_um >= 25)
                                                                               & (pair_map.d_um <= 80)])
    rows = distance_rows(pair_map, distances)
    note = resolution_label(args.quick, f"{len(distances)} distances from the embedded map")
    save_rows(rows, args.out, STEM)
    save_figure(plot(rows, pair_map, note), args.out, STEM)
    at = {(r["alpha_deg"], r["d_um"]): r for r in rows}
    record = {"pair_map": str(MAP_PATH.name), "resolution": note,
              "psi_mis_at_25um": {"upstream": at[(0.0, 25.0)]["psi_mis"], "downstream": at[(180.0, 25.0)]["psi_mis"]},
              "psi_mis_at_80um": {"upstream": at[(0.0, 80.0)]["psi_mis"], "downstream": at[(180.0, 80.0)]["psi_mis"]}}
    save_record(record, args.out, STEM)
    say(f"wrote {args.out / STEM}.csv/.png/.pdf/.json")


if __name__ == "__main__":
    main()
