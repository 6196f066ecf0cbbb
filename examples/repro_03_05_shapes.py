"""Items 3 and 5 of issue 15: polar maps ψ_Mis(α, d) for the four shapes, and their isolated/influenced states.

Item 3: ψ_Mis of the observed cell against the angle α of its neighbour (counterclockwise from the flow; 0°
downstream) and the centre distance d = 20-70 µm (the issue asks 25-70), one polar panel per shape of SPEC §6 (sphere, hemisphere,
high and flat ellipsoid, all of the hemisphere's volume). Item 5: the state diagram over the same (α, d): a cell
is influenced where ψ_Mis < 0.97, isolated elsewhere.

Every shape is read from a 3D map on the same mesh (coarse), flow (0.2 m/s at 10 µm), stiffness (E = 10 kPa) and
nodes (α = 0-180° in 45° steps, mirrored to 180-360° by ψ(α) = ψ(360° − α)), each made by ``cellmap calibrate``
with its command in its ``.calibration.json``: the hemisphere from ``docs/benchmarks/family_3d_hemisphere_coarse``,
the other shapes from ``docs/benchmarks/shapes_3d_coarse``. A shape whose map has not been computed yet gets an
empty panel that says so and the command that makes it. Where the footprints would overlap (d below the map's
smallest distance) there are no data, drawn hatched. No solver runs.

Run: ``python examples/repro_03_05_shapes.py [--quick] [--out DIR]``
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from repro_common import figure_style, parse_args, resolution_label, save_figure, save_record, save_rows, say  # noqa: E402

from cellmap.models import PairMap  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "docs" / "benchmarks"
STEM = "repro_03_05_shapes"
STATE_THRESHOLD = 0.97
D_RANGE_UM = (20.0, 70.0)  # the issue asks 25-70 µm; the closest pairs the maps hold are drawn too
#: shape -> (its coarse 3D map at the source's flow, the command that makes it)
SHAPE_MAPS = {
    "sphere": (BENCH / "shapes_3d_coarse" / "sphere_coarse_v0.2.csv", "--shape sphere --distances-um 17,21,26,36,56,91"),
    "hemisphere": (BENCH / "family_3d_hemisphere_coarse" / "hemi_coarse_v0.2.csv",
                   "--shape hemisphere --distances-um 21,26,36,56,91,131"),
    "high ellipsoid": (BENCH / "shapes_3d_coarse" / "highell_coarse_v0.2.csv",
                       "--shape high-ellipsoid --distances-um 29.3,36,45,56,80,131"),
    "flat ellipsoid": (BENCH / "shapes_3d_coarse" / "flatell_coarse_v0.2.csv",
                       "--shape flat-ellipsoid --distances-um 41,48,56,70,91,131"),
}
COMMAND = ("cellmap calibrate --dim 3 {shape} --young-pa 10000 --mesh coarse --angles-deg 0,45,90,135,180 "
           "--fidelity ns/linear/one-way --velocity-at-height-m-s 0.2 --height-um 10 -o MAP.csv")


def grid_rows(shape: str, pair_map: PairMap, distances_um: np.ndarray, angles_deg: np.ndarray) -> list[dict]:
    """ψ_Mis and the state at every (d, α) of the grid; NaN and ``no data`` below the map's smallest distance."""
    rows = []
    for d in distances_um:
        for a in angles_deg:
            folded = a if a <= 180.0 else 360.0 - a
            covered = d >= pair_map.d_min_um
            psi = float(pair_map(d, folded, "psi_mis")) if covered else float("nan")
            state = ("influenced" if psi < STATE_THRESHOLD else "isolated") if covered else "no data (footprints overlap)"
            rows.append({"shape": shape, "d_um": float(d), "alpha_deg": float(a), "psi_mis": psi, "state": state})
    return rows


def plot(maps: dict, grids: dict, distances_um: np.ndarray, angles_deg: np.ndarray, note: str):
    import matplotlib.pyplot as plt
    from matplotlib.colors import BoundaryNorm, ListedColormap, TwoSlopeNorm

    fig = plt.figure(figsize=(7.2, 5.6), layout="constrained")
    top = fig.subfigures(2, 1)
    theta = np.radians(angles_deg)
    levels = np.linspace(0.6, 1.1, 11)
    mesh = None
    for row, (kind, sub) in enumerate(zip(("psi", "state"), top)):
        axes = sub.subplots(1, len(SHAPE_MAPS), subplot_kw={"projection": "polar"})
        for ax, shape in zip(axes, SHAPE_MAPS):
            ax.set_title(shape, fontsize=8)
            ax.set_rlim(0.0, distances_um[-1])
            ax.set_rticks([25, 50, 70])
            ax.set_rlabel_position(100)
            ax.tick_params(labelsize=6)
            ax.grid(alpha=0.3)
            if shape not in grids:
                ax.text(0.5, 0.5, "map not\ncomputed yet", transform=ax.transAxes, ha="center", va="center",
                        fontsize=7, color="0.35")
                continue
            values = np.array([r["psi_mis"] for r in grids[shape]]).reshape(distances_um.size, angles_deg.size)
            gap = maps[shape].d_min_um
            ax.fill_between(np.linspace(0, 2 * np.pi, 100), 0.0, min(gap, distances_um[-1]), facecolor="none",
                            edgecolor="0.6", hatch="////", linewidth=0.0)
            if kind == "psi":
                mesh = ax.contourf(theta, distances_um, values, levels=levels, cmap="RdBu", extend="both",
                                   norm=TwoSlopeNorm(vcenter=1.0, vmin=levels[0], vmax=levels[-1]))  # ψ = 1 white
            else:
                influenced = np.where(np.isfinite(values), (values < STATE_THRESHOLD).astype(float), np.nan)
                ax.pcolormesh(theta, distances_um, influenced, shading="nearest",
                              cmap=ListedColormap(["#f0f0f0", "#b2182b"]), norm=BoundaryNorm([-0.5, 0.5, 1.5], 2))
            ax.set_theta_zero_location("E")
        if kind == "psi" and mesh is not None:
            sub.colorbar(mesh, ax=axes, shrink=0.7, label=r"$\psi_\mathrm{Mis}$ (1)", ticks=levels[::2])
            sub.suptitle(r"$\psi_\mathrm{Mis}(\alpha, d)$: angle counterclockwise from the flow (0° downstream), "
                         "radius d in µm; hatched: no data (footprints overlap)", fontsize=7.5)
        elif kind == "state":
            sub.suptitle(f"state: influenced (red) where $\\psi_\\mathrm{{Mis}}$ < {STATE_THRESHOLD:g}, isolated "
                         "(light grey) elsewhere", fontsize=7.5)
    fig.text(0.5, -0.01, f"0.2 m/s at 10 µm, E = 10 kPa, coarse 3D mesh, α nodes every 45°; {note}", ha="center",
             fontsize=6.5)
    return fig


def main(argv=None) -> None:
    args = parse_args(__doc__.splitlines()[0], argv)
    figure_style()
    distances = np.arange(D_RANGE_UM[0], D_RANGE_UM[1] + 1e-9, 5.0 if args.quick else 1.0)
    angles = np.arange(0.0, 360.0 + 1e-9, 15.0 if args.quick else 2.0)
    maps = {shape: PairMap.load(path) for shape, (path, _) in SHAPE_MAPS.items() if path.exists()}
    missing = {shape: COMMAND.format(shape=flags) for shape, (path, flags) in SHAPE_MAPS.items() if shape not in maps}
    grids = {shape: grid_rows(shape, m, distances, angles) for shape, m in maps.items()}
    note = resolution_label(args.quick, f"{distances.size} distances × {angles.size} angles read from the maps")
    save_rows([r for rows in grids.values() for r in rows], args.out, STEM)
    save_figure(plot(maps, grids, distances, angles, note), args.out, STEM)
    summary = {}
    for shape, rows in grids.items():
        influenced = [r for r in rows if r["state"] == "influenced"]
        summary[shape] = {"psi_mis_min": min(r["psi_mis"] for r in rows if np.isfinite(r["psi_mis"])),
                          "farthest_influenced_d_um": max((r["d_um"] for r in influenced), default=None),
                          "map_d_min_um": maps[shape].d_min_um}
    save_record({"maps": {s: str(SHAPE_MAPS[s][0].relative_to(ROOT)) for s in maps}, "missing": missing,
                 "state_threshold": STATE_THRESHOLD, "resolution": note, "summary": summary}, args.out, STEM)
    say(f"wrote {args.out / STEM}.csv/.png/.pdf/.json; shapes with maps: {', '.join(maps) or 'none'}"
        + (f"; not computed yet: {', '.join(missing)}" if missing else ""))


if __name__ == "__main__":
    main()
