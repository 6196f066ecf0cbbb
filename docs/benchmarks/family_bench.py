"""The pair-map family over the cell Reynolds number: how ψ moves with Re, and the interpolation error in Re.

Reads every map of a family folder (``MAP.csv`` + ``MAP.json`` + ``MAP.calibration.json``, as `cellmap
calibrate` writes them), takes each member's Re = ρ·τ·r²/μ² from its recorded wall shear stress (0 for the Stokes
rung), and writes

- ``family_<name>.csv``: ψ_ante and ψ_post at every distance node for every member;
- ``family_<name>_loo.csv``: each inner member predicted from the others (linear in Re), largest |Δψ|;
- ``family_<name>.png``: ψ against Re at the closest distances, and the leave-one-out error against Re.

Run from the project root: ``.venv/bin/python docs/benchmarks/family_bench.py FOLDER --name 2d_hemisphere``
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT))

from cellmap.core.scene import Fluid  # noqa: E402
from cellmap.models.family import family_from, leave_one_out_errors, reynolds_shear  # noqa: E402
from cellmap.models.pair_map import PairMap  # noqa: E402


def load_family(folder: Path):
    maps, reynolds, names = [], [], []
    fluid = Fluid()
    for csv_path in sorted(folder.glob("*.csv")):
        record_path = csv_path.with_name(csv_path.stem + ".calibration.json")
        if not record_path.exists():
            continue
        record = json.loads(record_path.read_text())
        pmap = PairMap.load(csv_path)
        stokes = record["spec"]["fidelity"].startswith("stokes")
        re = 0.0 if stokes else float(reynolds_shear(record["flow"]["wall_shear_stress_pa"], pmap.footprint_radius_um,
                                                     density_kg_m3=fluid.density_kg_m3,
                                                     viscosity_pa_s=fluid.viscosity_pa_s))
        maps.append(pmap)
        reynolds.append(re)
        names.append(csv_path.name)
    return family_from(maps, reynolds), dict(zip(reynolds, names))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", type=Path)
    parser.add_argument("--name", default="family")
    args = parser.parse_args()
    family, names = load_family(args.folder)
    rows = []
    for re, m in zip(family.reynolds, family.members):
        ante, post = m.psi["psi_mis"][:, 0], m.psi["psi_mis"][:, -1]
        for d, a, p in zip(m.d_um, ante, post):
            rows.append({"reynolds": re, "map": names[re], "d_um": float(d), "psi_ante": float(a), "psi_post": float(p)})
    with (HERE / f"family_{args.name}.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    loo = leave_one_out_errors(family)
    with (HERE / f"family_{args.name}_loo.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["reynolds", "max_abs_error"])
        w.writeheader()
        w.writerows(loo)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9, 3.6), constrained_layout=True)
    re = np.array(family.reynolds)
    x = np.where(re > 0, re, min(re[re > 0]) / 3)  # Stokes drawn left of the smallest Re
    for k, d in enumerate(family.members[0].d_um[:3]):
        ax1.plot(x, [m.psi["psi_mis"][k, 0] for m in family.members], "o-", color=f"C{k}", label=f"ante, d = {d:g} µm")
        ax1.plot(x, [m.psi["psi_mis"][k, -1] for m in family.members], "s--", color=f"C{k}",
                 label=f"post, d = {d:g} µm")
    ax1.set_xscale("log")
    ax1.set_xlabel("cell Reynolds number ρ·γ̇·r²/μ (Stokes at the left end)")
    ax1.set_ylabel("ψ_Mis (1)")
    ax1.legend(fontsize=7)
    ax2.semilogx([e["reynolds"] for e in loo], [e["max_abs_error"] for e in loo], "o-")
    ax2.axhline(0.01, color="grey", lw=0.8, ls=":")
    ax2.set_xlabel("Re of the member left out")
    ax2.set_ylabel("max |Δψ| predicted from the others (1)")
    fig.savefig(HERE / f"family_{args.name}.png", dpi=150)
    print(json.dumps({"reynolds": family.reynolds, "leave_one_out": loo}, indent=1))


if __name__ == "__main__":
    main()
