"""How far the 3D hemisphere family between members is from a member computed there (issue 12).

Leave-one-out on the coarse-mesh 3D maps (``family_3d_hemisphere_coarse/``: Stokes, Re 1.00, Re 3.08, same
nodes, same mesh): the family of Stokes and Re 3.08 read at Re 1.00 against the map calibrated at Re 1.00,
interpolated linearly in Re and in ln(1 + Re); likewise Re 3.08 read between Re 1.00 and Re 6.9 (the member
above the source's flow, ``hemi_coarse_v0.45.csv``); ψ of the wall shear stress the same two ways, with the Stokes
and Re 3.08 maps recomputed to hold it (``*_wss.csv``). Also the embedded (corrected) members: the two-member
family the session before embedded, read at Re 1.00, against the corrected Re 1.00 member now embedded.
Writes ``family_3d_check.csv``; run from the project root: ``.venv/bin/python docs/benchmarks/family_3d_check.py``
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT))

from cellmap.core.atomicio import write_rows_csv_atomic  # noqa: E402
from cellmap.models.family import PairMapFamily  # noqa: E402
from cellmap.models.pair_map import PairMap  # noqa: E402

COARSE = HERE / "family_3d_hemisphere_coarse"
EMBEDDED = ROOT / "cellmap" / "data" / "family"
MEASURANDS = ("psi_mis", "psi_sz_ap", "psi_sz_bp")


def _reynolds(csv: Path, family_json: Path | None = None) -> float:
    from family_embed import member_reynolds  # same folder

    record = json.loads(csv.with_name(csv.stem + ".calibration.json").read_text(encoding="utf-8"))
    return member_reynolds(record, 10.0)


def compare(low: PairMap, high: PairMap, re_low: float, re_high: float, middle: PairMap, re_middle: float,
            case: str, measurands=MEASURANDS) -> list[dict]:
    rows = []
    for interpolation in ("re", "log1p_re"):
        family = PairMapFamily(members=(low, high), reynolds=(re_low, re_high), interpolation=interpolation)
        read = family.at(re_middle)
        for measurand in measurands:
            error = np.abs(read.psi[measurand] - middle.psi[measurand])
            rows.append({"case": case, "interpolation": interpolation, "measurand": measurand,
                         "reynolds": round(re_middle, 4), "max_abs_error": float(error.max()),
                         "median_abs_error": float(np.median(error)),
                         "max_psi_change_over_family": float(np.abs(high.psi[measurand] - low.psi[measurand]).max())})
    return rows


def main() -> None:
    sys.path.insert(0, str(HERE))
    stokes, mid, top = (COARSE / "hemi_coarse_stokes.csv", COARSE / "hemi_coarse_v0.065.csv",
                        COARSE / "hemi_coarse_v0.2.csv")
    re_mid, re_top = _reynolds(mid), _reynolds(top)
    rows = compare(PairMap.load(stokes), PairMap.load(top), 0.0, re_top, PairMap.load(mid), re_mid,
                   "coarse maps, leave Re 1 out")
    high = COARSE / "hemi_coarse_v0.45.csv"
    if high.exists():  # the member above the source's flow: read Re 3.08 between Re 1.00 and 6.9
        rows += compare(PairMap.load(mid), PairMap.load(high), re_mid, _reynolds(high), PairMap.load(top), re_top,
                        "coarse maps, leave Re 3.08 out")
    stokes_wss, top_wss = COARSE / "hemi_coarse_stokes_wss.csv", COARSE / "hemi_coarse_v0.2_wss.csv"
    if stokes_wss.exists() and top_wss.exists():  # ψ of the wall shear stress (session 10: recomputed with it)
        wss = ("psi_wall_shear_stress",)
        rows += compare(PairMap.load(stokes_wss), PairMap.load(top_wss), 0.0, re_top, PairMap.load(mid), re_mid,
                        "coarse maps, leave Re 1 out", wss)
        rows += compare(PairMap.load(mid), PairMap.load(high), re_mid, _reynolds(high), PairMap.load(top_wss), re_top,
                        "coarse maps, leave Re 3.08 out", wss)
    embedded_mid = sorted(EMBEDDED.glob("pair_map_3d_hemisphere_re1.*.csv"))[0]
    rows += compare(PairMap.load(EMBEDDED / "pair_map_3d_hemisphere_re0.csv"),
                    PairMap.load(ROOT / "cellmap" / "data" / "pair_map_3d_hemisphere_default.csv"), 0.0, re_top,
                    PairMap.load(embedded_mid), re_mid, "embedded members, leave Re 1 out")
    out = HERE / "family_3d_check.csv"
    write_rows_csv_atomic(out, rows)
    for r in rows:
        print(f"{r['case']:34s} {r['interpolation']:9s} {r['measurand']:10s} max {r['max_abs_error']:.4f} "
              f"median {r['median_abs_error']:.4f} (family spans {r['max_psi_change_over_family']:.4f})")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
