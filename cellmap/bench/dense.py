"""``cellmap bench dense``: where the rules fail in crowded layers (issue 12, item 5).

Direct 3D simulations of crowded layouts (:data:`LAYOUTS`: aligned rows of four cells from near contact to
60 µm, a 3 × 3 square patch, and a real cluster of five nuclei cut from BBBC039 K12_s7) against what
``cellmap analyze`` answers on the same cell centres: the crowded model (footprints limited by the nearest
neighbour, r = min(10 µm, d_nn / 2.1), the hemisphere scaled down; :mod:`cellmap.models.crowding`), the embedded
family read at each pair's own Re, and the critical, nearest and product rules and the density model.

The simulated cells are the crowded model's own footprints (scaled hemispheres, each cell its own radius), so
the comparison tests the pair rules, the scaling and the family, not the footprint rule. NS/linear/one-way
at the default flow (0.2 m/s at 10 µm) on the coarse mesh: the level whose 4-9-cell boxes fit in memory here
and take 5-15 min a solve; ψ of every cell needs the scene and one reference per cell (on the scene's mesh).

:func:`simulate_layouts` runs the solver for the layouts whose result is not in the folder yet (resumable, each
result written atomically); :func:`compare` reads them all and writes ``dense_bench.csv`` and
``dense_bench.png``.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

#: Preset footprint radius of a cell alone (µm): the embedded hemisphere's.
PRESET_RADIUS_UM = 10.0
#: Rules compared with the direct simulations; "density" is the square-grid model of each cell's density.
COMPARED_RULES = ("critical", "nearest", "product", "density")
#: Relative errors whose boundaries the benchmark states.
ERROR_LEVELS = (0.05, 0.10)

# BBBC039 K12_s7 (0.645 µm px), `cellmap analyze` defaults, cells 121, 128, 110, 127, 117 of its cells.csv:
# five nuclei 11-21 µm apart whose next neighbour lies 34 µm away; centres relative to cell 121, in µm.
_K12_S7_CLUSTER = ((355.55, 125.50), (363.51, 114.03), (360.99, 145.79), (374.74, 115.48), (377.08, 131.12))


@dataclasses.dataclass(frozen=True)
class Layout:
    """Cells of one crowded layout: centres in µm (flow along +x), a nominal spacing and what it is."""

    name: str
    kind: str  # "row", "grid" or "cluster"
    spacing_um: float
    centres_um: tuple[tuple[float, float], ...]
    description: str
    #: the single-cell references' mesh: the scene's (its scatter cancels in ψ) or, where nine more solves of
    #: the whole scene do not fit the session, each lone cell's own (±0.2-0.4 % scatter, docs/benchmarks/fsi.md)
    reference_mesh: str = "shared"

    def footprints_um(self) -> np.ndarray:
        """The crowded model's footprint radius of each cell (µm), as ``analyze`` gives them."""
        from cellmap.models.crowding import crowded_footprints

        return crowded_footprints(np.array(self.centres_um), PRESET_RADIUS_UM, contact_ratio=2.1).radius_um


def _row(spacing_um: float) -> Layout:
    return Layout(f"row4_s{spacing_um:g}", "row", spacing_um,
                  tuple((k * spacing_um, 0.0) for k in range(4)),
                  f"aligned row of 4, {spacing_um:g} µm apart, flow along the row")


def _grid(spacing_um: float) -> Layout:
    return Layout(f"grid3_s{spacing_um:g}", "grid", spacing_um,
                  tuple((i * spacing_um, j * spacing_um) for j in range(3) for i in range(3)),
                  f"3 x 3 square patch, {spacing_um:g} µm apart, flow along a side", reference_mesh="own")


def _cluster() -> Layout:
    x0, y0 = _K12_S7_CLUSTER[0]
    centres = tuple((round(x - x0, 2), round(y - y0, 2)) for x, y in _K12_S7_CLUSTER)
    nearest = min(np.hypot(a[0] - b[0], a[1] - b[1]) for a in centres for b in centres if a != b)
    return Layout("cluster_k12_s7", "cluster", round(float(nearest), 2), centres,
                  "5 nuclei cut from BBBC039 K12_s7 (cells 121, 128, 110, 127, 117), 11-21 µm apart")


#: Every layout of the benchmark, by name.
LAYOUTS: dict[str, Layout] = {layout.name: layout for layout in
                              (*(_row(s) for s in (15.0, 21.0, 30.0, 45.0, 60.0)),
                               *(_grid(s) for s in (15.0, 21.0, 30.0, 45.0)), _cluster())}


def simulate_layouts(folder: Path, names: Sequence[str] | None = None, *, mesh: str = "coarse",
                     say: Callable[[str], None] = print, progress_bar=None) -> list[Path]:
    """Solve the layouts ``names`` (default all) whose ``NAME.json`` is not in ``folder`` yet; return the
    paths written. Each result is the ``cellmap simulate --json`` record of the layout. ``progress_bar(name)``,
    if given, is a context manager yielding the :class:`cellmap.core.progress.Progress` of one layout's runs."""
    import contextlib

    from cellmap.core.atomicio import write_text_atomic
    from cellmap.core.extras import require

    require("solver", "cellmap bench dense --simulate")
    from cellmap.core.scene import MeshLevel, shape_from_arguments
    from cellmap.fsi.problem import Cell, Scene
    from cellmap.fsi.scene import simulate

    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for name in names or list(LAYOUTS):
        layout = LAYOUTS[name]
        path = folder / f"{name}.json"
        if path.exists():
            continue
        radii = layout.footprints_um()
        cells = tuple(Cell(x, y, shape_from_arguments("custom", cell_footprint_radius_um=float(r),
                                                      cell_height_um=float(r)))
                      for (x, y), r in zip(layout.centres_um, radii))
        say(f"simulating {name}: {layout.description}, footprints {radii.min():.2f}-{radii.max():.2f} µm")
        with (progress_bar(name) if progress_bar else contextlib.nullcontext()) as progress:
            result = simulate(Scene(cells=cells, dim=3, mesh=MeshLevel.named(mesh, 3),
                                    reference_mesh=layout.reference_mesh), progress=progress)
        result.pop("_solution", None)
        write_text_atomic(path, json.dumps(result, indent=2) + "\n")
        written.append(path)
    return written


def compare(folder: Path) -> list[dict]:
    """Rows of every cell of every simulated layout in ``folder``: the direct ψ_Mis, each rule's and the error."""
    from cellmap.pipeline import embedded_family, embedded_maps, scene_reynolds
    from cellmap.core.scene import DEFAULT_INFLOW, FlowBox, Fluid
    from cellmap.models.layer import layer_psi

    the_map = [p for p in embedded_maps() if "3d_hemisphere_default" in p.name][0]
    family = embedded_family(the_map, "psi_mis")
    re10 = float(scene_reynolds(DEFAULT_INFLOW.wall_shear_stress_pa(FlowBox(), Fluid()), PRESET_RADIUS_UM))
    rows = []
    for layout in LAYOUTS.values():
        path = folder / f"{layout.name}.json"
        if not path.exists():
            continue
        result = json.loads(path.read_text(encoding="utf-8"))
        xy = np.array(layout.centres_um)
        simulated = np.array([[c["x_um"], c["y_um"]] for c in result["cells"]])
        # simulate centres the scene in the box: match cells by their offsets
        if not np.allclose(simulated - simulated[0], xy - xy[0], atol=1e-6):
            raise ValueError(f"{path.name}: its cells are not those of the layout {layout.name}")
        direct = np.array([c["psi_mis"] for c in result["cells"]])
        pad = 200.0
        bounds = (xy[:, 0].min() - pad, xy[:, 1].min() - pad, xy[:, 0].max() + pad, xy[:, 1].max() + pad)
        layers = {rule: layer_psi(xy, PRESET_RADIUS_UM, family.family, bounds_um=bounds, rule=rule, reynolds=re10)
                  for rule in COMPARED_RULES}
        answers = {rule: layer.psi for rule, layer in layers.items()}
        models_used = layers["critical"].psi_model
        radii = layout.footprints_um()
        for k in range(len(xy)):
            row = {"layout": layout.name, "kind": layout.kind, "spacing_um": layout.spacing_um,
                   "density_per_mm2": round(1e6 / layout.spacing_um ** 2, 1), "cell": k,
                   "x_um": float(xy[k, 0]), "y_um": float(xy[k, 1]), "footprint_radius_um": float(radii[k]),
                   "psi_model": str(models_used[k]), "psi_direct": float(direct[k])}
            for rule in COMPARED_RULES:
                row[f"psi_{rule}"] = float(answers[rule][k])
                row[f"error_{rule}"] = float(answers[rule][k] - direct[k])
            rows.append(row)
    return rows


def boundaries(rows: Sequence[dict]) -> list[dict]:
    """Per rule and error level: the smallest spacing from which every layout of the benchmark at that spacing
    or wider keeps every cell within the level (relative to the direct ψ), or None if none does."""
    out = []
    spacings = sorted({r["spacing_um"] for r in rows})
    for rule in COMPARED_RULES:
        worst = {s: max(abs(r[f"error_{rule}"]) / r["psi_direct"] for r in rows if r["spacing_um"] == s)
                 for s in spacings}
        for level in ERROR_LEVELS:
            passing = None
            for s in reversed(spacings):
                if worst[s] > level:
                    break
                passing = s
            out.append({"rule": rule, "relative_error": level, "passes_from_spacing_um": passing,
                        "worst_relative_error_by_spacing": {f"{s:g}": round(worst[s], 4) for s in spacings}})
    return out


def plot_errors(rows: Sequence[dict]):
    """The largest relative error of each rule against spacing (rows as solid lines, the patches as dashed ones,
    the cluster as points)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.0, 4.4), layout="constrained")
    ax = fig.subplots()
    for k, rule in enumerate(COMPARED_RULES):
        for kind, style in (("row", dict(marker="o", ls="-")), ("grid", dict(marker="s", ls="--", ms=6)),
                            ("cluster", dict(marker="*", ls="none", ms=12))):
            picked = [r for r in rows if r["kind"] == kind]
            spacings = sorted({r["spacing_um"] for r in picked})
            if not spacings:
                continue
            worst = [100 * max(abs(r[f"error_{rule}"]) / r["psi_direct"] for r in picked if r["spacing_um"] == s)
                     for s in spacings]
            ax.plot(spacings, worst, color=f"C{k}", label=f"{rule}, {kind}", **style)
    for level, ls in zip(ERROR_LEVELS, ("-.", ":")):
        ax.axhline(100 * level, color="grey", ls=ls, lw=1)
        ax.text(0.01, 100 * level, f"{100 * level:g} %", va="bottom", ha="left", color="grey", fontsize=8,
                transform=ax.get_yaxis_transform())
    from matplotlib.ticker import NullFormatter, ScalarFormatter

    ax.set_yscale("log")
    ax.set_yticks([1, 2, 5, 10, 20, 50, 100])
    ax.yaxis.set_major_formatter(ScalarFormatter())
    ax.yaxis.set_minor_formatter(NullFormatter())
    ax.set(xlabel="spacing (µm; nearest-neighbour distance of the cluster)",
           ylabel=r"largest $|\psi_\mathrm{rule} - \psi_\mathrm{direct}|\,/\,\psi_\mathrm{direct}$ (%)",
           title="crowded layouts: rules against direct 3D simulations (coarse mesh)")
    top = ax.secondary_xaxis("top", functions=(lambda s: 1e6 / np.maximum(s, 1e-9) ** 2,
                                               lambda n: 1e3 / np.sqrt(np.maximum(n, 1e-9))))
    top.set_ticks([300, 500, 1000, 2000, 4000, 10000])
    top.set_xlabel("square-grid density at that spacing (cells/mm²)")
    ax.legend(fontsize=7, ncol=2)
    return fig


def run_dense_bench(results: Path, out_dir: Path, *, simulate: bool = False, names: Sequence[str] | None = None,
                    say: Callable[[str], None] = print, progress_bar=None) -> list[str]:
    """Simulate what is missing (with ``simulate``), compare, write ``dense_bench.csv``, ``dense_bench.json``
    (the boundaries) and ``dense_bench.png`` into ``out_dir``; return the lines to print."""
    from cellmap.overlay import save_figure
    from cellmap.core.atomicio import write_rows_csv_atomic, write_text_atomic

    if simulate:
        simulate_layouts(results, names, say=say, progress_bar=progress_bar)
    rows = compare(results)
    if not rows:
        raise FileNotFoundError(f"no layout results (NAME.json for {', '.join(LAYOUTS)}) in {results}; run with "
                                "--simulate to compute them")
    out_dir.mkdir(parents=True, exist_ok=True)
    write_rows_csv_atomic(out_dir / "dense_bench.csv", rows)
    limits = boundaries(rows)
    write_text_atomic(out_dir / "dense_bench.json", json.dumps({"boundaries": limits}, indent=1) + "\n")
    save_figure(plot_errors(rows), out_dir / "dense_bench.png", formats=("png",), dpi=200)
    lines = [f"{r['layout']:15s} cell {r['cell']} r {r['footprint_radius_um']:.2f} µm direct {r['psi_direct']:.3f} "
             + " ".join(f"{rule} {r[f'psi_{rule}']:.3f}" for rule in COMPARED_RULES) for r in rows]
    lines += [f"{b['rule']}: within {100 * b['relative_error']:g} % from {b['passes_from_spacing_um']} µm"
              for b in limits]
    lines.append(f"wrote {out_dir / 'dense_bench.csv'}, dense_bench.json, dense_bench.png")
    return lines
