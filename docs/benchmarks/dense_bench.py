"""Where the rules fail in crowded layers (issue 12, item 5): direct 3D simulations against the pair rules.

Reads the ``cellmap simulate --json`` results of crowded layouts (``row4_s<spacing>.json``: an aligned row of
four cells at one spacing, flow along the row, each cell a hemisphere scaled to the crowded model's footprint
r = min(10 µm, spacing / 2.1)) and evaluates, on the same layout, what ``cellmap analyze`` would answer: the
crowded model through :func:`cellmap.models.layer.layer_psi` with the embedded family read at each pair's Re, for the
critical, nearest and product rules and the density model. Writes ``dense_bench.csv`` (every cell of every
layout: the direct ψ_Mis and each rule's, and the error) and ``dense_bench.png`` (error against spacing) here.

Run from the project root: ``.venv/bin/python docs/benchmarks/dense_bench.py FOLDER`` (the folder of the
simulate results; the commands that made them are in ``FOLDER/run.sh``).
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT))

from cellmap.pipeline import embedded_family, embedded_maps, scene_reynolds  # noqa: E402
from cellmap.core.atomicio import write_rows_csv_atomic  # noqa: E402
from cellmap.core.scene import DEFAULT_INFLOW, FlowBox, Fluid  # noqa: E402
from cellmap.models.layer import layer_psi  # noqa: E402

RULES = ("critical", "nearest", "product", "density")


def main() -> None:
    folder = Path(sys.argv[1])
    the_map = [p for p in embedded_maps() if "3d_hemisphere_default" in p.name][0]
    family = embedded_family(the_map, "psi_mis")
    tau = DEFAULT_INFLOW.wall_shear_stress_pa(FlowBox(), Fluid())
    re10 = float(scene_reynolds(tau, 10.0))
    rows = []
    for path in sorted(folder.glob("row4_s*.json"), key=lambda p: float(re.findall(r"s([\d.]+)", p.stem)[0])):
        spacing = float(re.findall(r"s([\d.]+)", path.stem)[0])
        result = json.loads(path.read_text())
        cells = sorted(result["cells"], key=lambda c: c["x_um"])
        xy = np.array([[c["x_um"], c["y_um"]] for c in cells])
        direct = np.array([c["psi_mis"] for c in cells])
        pad = 200.0
        bounds = (xy[:, 0].min() - pad, -pad, xy[:, 0].max() + pad, pad)
        answers = {}
        for rule in RULES:
            layer = layer_psi(xy, 10.0, family.family, bounds_um=bounds, rule=rule, reynolds=re10,
                              also=("nearest", "product") if rule == "critical" else ())
            answers[rule] = layer.psi
        for k, c in enumerate(cells):
            row = {"layout": f"row of 4, {spacing:g} µm", "spacing_um": spacing, "cell": k,
                   "footprint_radius_um": min(10.0, spacing / 2.1), "psi_direct": float(direct[k])}
            for rule in RULES:
                row[f"psi_{rule}"] = float(answers[rule][k])
                row[f"error_{rule}"] = float(answers[rule][k] - direct[k])
            rows.append(row)
            print(", ".join(f"{k2} {v:.4g}" if isinstance(v, float) else f"{k2} {v}" for k2, v in row.items()))
    write_rows_csv_atomic(HERE / "dense_bench.csv", rows)

    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 4.2), layout="constrained")
    ax = fig.subplots()
    spacings = sorted({r["spacing_um"] for r in rows})
    for k, rule in enumerate(RULES):
        worst = [max(abs(r[f"error_{rule}"]) for r in rows if r["spacing_um"] == s) for s in spacings]
        ax.plot(spacings, worst, marker="o", color=f"C{k}", label=rule)
    ax.axhline(0.05, color="grey", ls="-.", lw=1, label="0.05 (goal)")
    ax.axhline(0.10, color="grey", ls=":", lw=1, label="0.10")
    ax.set(xlabel="spacing of the row (µm)", ylabel="largest |ψ_rule − ψ_direct| over the 4 cells",
           title="aligned row of 4 crowded cells, 3D coarse direct simulations")
    ax.legend()
    fig.savefig(HERE / "dense_bench.png", dpi=120)
    print(f"wrote {HERE / 'dense_bench.csv'} and {HERE / 'dense_bench.png'}")


if __name__ == "__main__":
    main()
