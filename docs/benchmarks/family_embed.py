"""Make the embedded 3D pair-map family of a shape: the default-mesh map at its Re plus corrected members.

A shape without a default-mesh map passes its coarse map as both ``--fine`` and ``--coarse-anchor``: the members are
then the coarse maps as they are (no correction).

A member at another Re is the coarse-mesh map there, corrected by the default-mesh map at the anchor's Re
(:func:`cellmap.models.family.corrected_member`: ψ_fine(Re) ≈ ψ_fine(Re₀) + ψ_coarse(Re) − ψ_coarse(Re₀)). Its
isolated cell's stresses are corrected alike, as ratios:
σ_fine(Re)/τ = σ_fine(Re₀)/τ₀ · [σ_coarse(Re)/τ] / [σ_coarse(Re₀)/τ₀].
Writes each member (``MAP.csv`` + ``.json`` + ``.calibration.json``) and ``family_3d_<shape>.json`` (the index
``cellmap analyze`` reads: members, Re, how they were made, the SHA-256 of every input) into ``--out-dir``.

Run from the project root::

    .venv/bin/python docs/benchmarks/family_embed.py --fine cellmap/data/pair_map_3d_hemisphere_default.csv \\
        --coarse-anchor FAMILY/hemi_coarse_v0.2.csv --coarse FAMILY/hemi_coarse_stokes.csv \\
        --out-dir cellmap/data/family
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT))

from cellmap.core.atomicio import write_text_atomic  # noqa: E402
from cellmap.core.scene import Fluid  # noqa: E402
from cellmap.models.family import corrected_member, reynolds_shear  # noqa: E402
from cellmap.models.pair_map import PairMap  # noqa: E402

STRESS_KEYS = ("mises_mean_pa", "mises_surface_integral", "sigma_zz_ap_pa", "sigma_zz_bp_pa",
               "wall_shear_stress_mean_pa")


def _record(csv_path: Path) -> dict:
    return json.loads(csv_path.with_name(csv_path.stem + ".calibration.json").read_text(encoding="utf-8"))


def member_reynolds(record: dict, footprint_radius_um: float) -> float:
    """Re = ρ·τ·r²/μ² of a calibration (0 for the Stokes rung)."""
    if record["spec"]["fidelity"].startswith("stokes"):
        return 0.0
    fluid = Fluid()
    return float(reynolds_shear(record["flow"]["wall_shear_stress_pa"], footprint_radius_um,
                                density_kg_m3=fluid.density_kg_m3, viscosity_pa_s=fluid.viscosity_pa_s))


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fine", type=Path, required=True, help="the default-mesh map (the anchor, embedded)")
    parser.add_argument("--coarse-anchor", type=Path, required=True, help="the coarse map at the fine map's Re")
    parser.add_argument("--coarse", type=Path, nargs="+", required=True, help="coarse maps at other Re")
    parser.add_argument("--out-dir", type=Path, required=True)
    parser.add_argument("--stem", help="name of the family and its members (default: the shape's name); a second "
                        "family of one shape needs its own, e.g. hemisphere-coarse")
    args = parser.parse_args(argv)

    fine, fine_rec = PairMap.load(args.fine), _record(args.fine)
    anchor, anchor_rec = PairMap.load(args.coarse_anchor), _record(args.coarse_anchor)
    r_um = float(fine.footprint_radius_um)
    re0 = member_reynolds(fine_rec, r_um)
    if abs(member_reynolds(anchor_rec, r_um) - re0) > 1e-6 * max(re0, 1.0):
        raise SystemExit("the coarse anchor must be at the fine map's Re")
    tau0, tau0_c = fine_rec["flow"]["wall_shear_stress_pa"], anchor_rec["flow"]["wall_shear_stress_pa"]
    args.out_dir.mkdir(parents=True, exist_ok=True)
    # a shape with no default-mesh map: its coarse map is the anchor itself, and the members go uncorrected
    uncorrected = args.fine.resolve() == args.coarse_anchor.resolve()
    members = [{"map": str(Path("..") / args.fine.name) if args.fine.parent.resolve() == args.out_dir.parent.resolve()
                else str(args.fine), "reynolds": re0,
                "made": f"calibrated on the {fine_rec['spec']['mesh']} mesh (the anchor)"}]
    stem = args.stem or fine.shape.replace(" ", "-")
    inputs = {str(p): _sha256(p) for p in (args.fine, args.coarse_anchor, *args.coarse)}
    for coarse_path in args.coarse:
        coarse, coarse_rec = PairMap.load(coarse_path), _record(coarse_path)
        re = member_reynolds(coarse_rec, r_um)
        this = f"the {coarse_rec['spec']['mesh']}-mesh map at Re {re:.4g} ({coarse_rec['spec']['fidelity']})"
        if uncorrected:
            how = f"{this}, uncorrected (no finer map of this shape holds all its measurands)"
        else:
            how = (f"multi-fidelity: {this} + the {fine_rec['spec']['mesh']}-mesh map at Re {re0:.4g} - the "
                   f"{anchor_rec['spec']['mesh']}-mesh map at Re {re0:.4g} (docs/benchmarks/family.md)")
        member = coarse if uncorrected else corrected_member(coarse, anchor, fine, produced_by=how)
        tau = coarse_rec["flow"]["wall_shear_stress_pa"]
        isolated = {k: fine_rec["isolated"][k] / tau0 * (coarse_rec["isolated"][k] / tau)
                    / (anchor_rec["isolated"][k] / tau0_c) * tau for k in STRESS_KEYS}
        isolated["wetted_measure_um2"] = fine_rec["isolated"]["wetted_measure_um2"]
        name = f"pair_map_3d_{stem}_re{re:.4g}.csv"
        csv_text, json_text = member.file_texts()
        record = {"command": "docs/benchmarks/family_embed.py " + " ".join(argv or sys.argv[1:]),
                  "spec": coarse_rec["spec"] | ({} if uncorrected else
                                               {"mesh": f"{fine_rec['spec']['mesh']} (corrected)"}),
                  "flow": coarse_rec["flow"], "isolated": isolated, "load_invariance": coarse_rec.get("load_invariance"),
                  "physics_schema_version": coarse_rec.get("physics_schema_version"), "made": how,
                  "inputs_sha256": inputs, "point_keys": {"coarse": coarse_rec.get("point_keys"),
                                                          "anchor": anchor_rec.get("point_keys")}}
        write_text_atomic(args.out_dir / name, csv_text)
        write_text_atomic(args.out_dir / (name[:-4] + ".json"), json_text)
        write_text_atomic(args.out_dir / (name[:-4] + ".calibration.json"), json.dumps(record, indent=1) + "\n")
        members.append({"map": name, "reynolds": re, "made": how})
        print(f"wrote {args.out_dir / name} (Re {re:.4g})")
    index = {"format": "cellmap-pair-map-family", "version": 1, "shape": fine.shape, "dim": 3,
             "footprint_radius_um": r_um, "members": sorted(members, key=lambda m: m["reynolds"]),
             "measurands": sorted(set.intersection(*(set(PairMap.load(args.out_dir / m["map"]).psi)
                                                     for m in members))),
             "interpolation": "log1p_re",  # ψ linear in ln(1 + Re) between members: docs/benchmarks/family.md
             "command": "docs/benchmarks/family_embed.py " + " ".join(argv or sys.argv[1:]), "inputs_sha256": inputs}
    out = args.out_dir / f"family_3d_{stem}.json"
    write_text_atomic(out, json.dumps(index, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
