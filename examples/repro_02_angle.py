"""Item 2 of issue 15: ψ against the angle of the neighbour at d = 25 µm, α = 0-360° (3D), and the critical sector.

σzz at AP and BP and ψ_Mis of a 10 µm hemisphere whose neighbour sits at 25 µm and angle α (counterclockwise
from the flow; 0° downstream, 180° upstream), E = 10 kPa, 0.2 m/s at 10 µm, from cellmap's embedded 3D pair
map: direct simulations on the default mesh at α = 0-180° in 11.25° steps at 21 and 26 µm, read at 25 µm
(PCHIP in d) and mirrored to 180-360° (ψ(α) = ψ(360° − α), SPEC §7). The critical sector at ψ_Mis = 0.9
(SPEC §3) is the range of α where ψ_Mis < 0.9. No solver runs.

Run: ``python examples/repro_02_angle.py [--quick] [--out DIR]``
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from repro_common import figure_style, parse_args, resolution_label, save_figure, save_record, save_rows, say  # noqa: E402

from cellmap.models import PairMap  # noqa: E402

MAP_PATH = Path(__file__).resolve().parents[1] / "cellmap" / "data" / "pair_map_3d_hemisphere_default.csv"
STEM = "repro_02_angle"
DISTANCE_UM = 25.0
SECTOR_THRESHOLD = 0.9
MEASURANDS = {"psi_mis": r"$\psi_\mathrm{Mis}$", "psi_sz_ap": r"$\psi_{\sigma_{zz},\mathrm{AP}}$",
              "psi_sz_bp": r"$\psi_{\sigma_{zz},\mathrm{BP}}$"}


def angle_rows(pair_map: PairMap, angles_deg: np.ndarray) -> list[dict]:
    return [{"d_um": DISTANCE_UM, "alpha_deg": float(a)} | {m: float(pair_map(DISTANCE_UM, a, m)) for m in MEASURANDS}
            for a in angles_deg]


def critical_sector(rows: list[dict]) -> tuple[float, float] | None:
    """The α range (degrees, through 180°) where ψ_Mis < the sector threshold, or None if there is none."""
    inside = [r["alpha_deg"] for r in rows if r["psi_mis"] < SECTOR_THRESHOLD]
    return (min(inside), max(inside)) if inside else None


def plot(rows: list[dict], sector, note: str):
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(7.2, 3.3), layout="constrained")
    ax = fig.add_subplot(1, 2, 1)
    polar = fig.add_subplot(1, 2, 2, projection="polar")
    alpha = np.array([r["alpha_deg"] for r in rows])
    for k, (m, label) in enumerate(MEASURANDS.items()):
        values = np.array([r[m] for r in rows])
        ax.plot(alpha, values, color=f"C{k}", label=label)
        polar.plot(np.radians(alpha), values, color=f"C{k}")
    if sector:
        ax.axvspan(*sector, color="grey", alpha=0.15, label=f"critical sector (ψ_Mis < {SECTOR_THRESHOLD:g})")
        polar.fill_between(np.radians(np.linspace(*sector, 50)), 0.6, 1.08, color="grey", alpha=0.15)
    ax.axhline(SECTOR_THRESHOLD, color="grey", ls=":", lw=0.8)
    ax.set(xlabel="angle of the neighbour α (°, 0 = downstream)", ylabel="ψ (1)", xticks=range(0, 361, 90),
           xlim=(0, 360))
    fig.legend(loc="outside lower center", ncol=4)
    polar.set_ylim(0.6, 1.08)
    polar.set_rticks([0.7, 0.8, 0.9, 1.0])
    polar.set_rlabel_position(112)
    polar.tick_params(axis="y", labelsize=6.5)
    polar.set_title("the same, polar (radius ψ)", fontsize=8)
    fig.suptitle(f"10 µm hemisphere, neighbour at {DISTANCE_UM:g} µm, 0.2 m/s at 10 µm (Re 3.1); {note}",
                 fontsize=7.5)
    return fig


def main(argv=None) -> None:
    args = parse_args(__doc__.splitlines()[0], argv)
    figure_style()
    pair_map = PairMap.load(MAP_PATH)
    angles = np.arange(0.0, 360.0 + 1e-9, 15.0 if args.quick else 1.0)
    rows = angle_rows(pair_map, angles)
    sector = critical_sector(rows)
    note = resolution_label(args.quick, f"{len(angles)} angles from the embedded map")
    save_rows(rows, args.out, STEM)
    save_figure(plot(rows, sector, note), args.out, STEM)
    strongest = min(rows, key=lambda r: r["psi_mis"])
    save_record({"pair_map": MAP_PATH.name, "resolution": note, "d_um": DISTANCE_UM,
                 "critical_sector_deg": sector, "sector_threshold": SECTOR_THRESHOLD,
                 "strongest_shielding": {"alpha_deg": strongest["alpha_deg"], "psi_mis": strongest["psi_mis"]}}, args.out, STEM)
    say(f"wrote {args.out / STEM}.csv/.png/.pdf/.json; critical sector {sector}")


if __name__ == "__main__":
    main()
