"""Item 6 of issue 15: ψ_Mis against the neighbour's angle α for flow velocities 0.001-0.2 m/s (3D, d = 25 µm).

10 µm hemispheres, E = 10 kPa, velocity given at 10 µm height. The Reynolds number of the cell
(ρ·τ·r²/μ², τ the wall shear stress) grows linearly with the velocity: 3.08 at 0.2 m/s. The values come from
cellmap's embedded family over Re (``cellmap/data/family/``): members at Re 0 (the Stokes limit, which
0.001 m/s, Re 0.015, is within 0.002 of), 1.00 (0.065 m/s) and 3.08 (0.2 m/s); the velocities between members
are read from it (linear in ln(1 + Re); its measured error between members: docs/benchmarks/family.md, ≤ 0.008
for a family without the middle member). No solver runs.

Run: ``python examples/repro_06_velocity.py [--quick] [--out DIR]``
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from repro_common import figure_style, parse_args, resolution_label, save_figure, save_record, save_rows, say  # noqa: E402

from cellmap.pipeline import embedded_family  # noqa: E402

MAP_PATH = Path(__file__).resolve().parents[1] / "cellmap" / "data" / "pair_map_3d_hemisphere_default.csv"
STEM = "repro_06_velocity"
DISTANCE_UM = 25.0
VELOCITIES_M_S = (0.001, 0.01, 0.065, 0.1, 0.2)
TOP_VELOCITY_M_S = 0.2


def velocity_rows(family, angles_deg: np.ndarray) -> list[dict]:
    re_top = family.reynolds[-1]
    rows = []
    for v in VELOCITIES_M_S:
        re = re_top * v / TOP_VELOCITY_M_S
        member = bool(np.isclose(family.reynolds, re, rtol=0.02).any())
        at = family.at(re)
        for a in angles_deg:
            rows.append({"velocity_at_10um_m_s": v, "reynolds_cell": round(re, 5), "d_um": DISTANCE_UM,
                         "alpha_deg": float(a), "psi_mis": float(at(DISTANCE_UM, a, "psi_mis")),
                         "from": "member" if member else "interpolated"})
    return rows


def plot(rows: list[dict], note: str):
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.6, 4.4), layout="constrained")
    colours = plt.get_cmap("viridis")(np.linspace(0.0, 0.85, len(VELOCITIES_M_S)))
    for colour, v in zip(colours, VELOCITIES_M_S):
        mine = [r for r in rows if r["velocity_at_10um_m_s"] == v]
        ax.plot([r["alpha_deg"] for r in mine], [r["psi_mis"] for r in mine], color=colour,
                ls="-" if mine[0]["from"] == "member" else "--",
                label=f"{v:g} m/s (Re {mine[0]['reynolds_cell']:.3g}){'' if mine[0]['from'] == 'member' else ', read between members'}")
    ax.set(xlabel="angle of the neighbour α (°, 0 = downstream)", ylabel=r"$\psi_\mathrm{Mis}$ (1)",
           xticks=range(0, 361, 45), xlim=(0, 360))
    fig.legend(fontsize=6.5, loc="outside lower center", ncol=2)
    ax.set_title(f"10 µm hemispheres, neighbour at {DISTANCE_UM:g} µm, velocity at 10 µm\n{note}", fontsize=7.5)
    return fig


def main(argv=None) -> None:
    args = parse_args(__doc__.splitlines()[0], argv)
    figure_style()
    family = embedded_family(MAP_PATH, "psi_mis").family
    angles = np.arange(0.0, 360.0 + 1e-9, 15.0 if args.quick else 2.0)
    rows = velocity_rows(family, angles)
    note = resolution_label(args.quick, f"{len(angles)} angles, embedded family (members Re {', '.join(f'{r:.3g}' for r in family.reynolds)})")
    save_rows(rows, args.out, STEM)
    save_figure(plot(rows, note), args.out, STEM)
    summary = {}
    for v in VELOCITIES_M_S:
        mine = {r["alpha_deg"]: r["psi_mis"] for r in rows if r["velocity_at_10um_m_s"] == v}
        summary[f"{v:g}"] = {"psi_mis_alpha0": mine[0.0], "psi_mis_alpha180": mine[180.0],
                             "fore_aft_difference": mine[0.0] - mine[180.0]}
    save_record({"resolution": note, "d_um": DISTANCE_UM, "by_velocity_m_s": summary}, args.out, STEM)
    say(f"wrote {args.out / STEM}.csv/.png/.pdf/.json")
    for v, s in summary.items():
        say(f"{v} m/s: ψ_Mis(0°) {s['psi_mis_alpha0']:.3f}, ψ_Mis(180°) {s['psi_mis_alpha180']:.3f}, "
            f"fore-aft {s['fore_aft_difference']:+.3f}")


if __name__ == "__main__":
    main()
