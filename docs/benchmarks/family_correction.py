"""Is the multi-fidelity correction of a family member right? A 2D test against direct default-mesh maps.

The embedded 3D family makes its members at other Re from coarse-mesh maps, corrected by the default-mesh
map at the anchor's Re (:func:`cellmap.models.family.corrected_member`). In 2D every member can also be calibrated on
the default mesh directly (a 2D point takes seconds), so the correction can be checked: for each Re, the
largest |Δψ| over the distance nodes (α = 0° and 180°) of

- the coarse map alone against the direct default-mesh map (the error without correction),
- the corrected member against it (the error of the correction),
- a two-member family (the corrected Stokes member and the anchor) against it at the Re between them, linear
  in Re and linear in ln(1 + Re) (the error of a family with only those two members, what the 3D family has).

Writes ``family_correction_2d.csv`` and ``family_correction_2d.png`` here. Run from the project root:
``.venv/bin/python docs/benchmarks/family_correction.py --fine docs/benchmarks/family_2d_hemisphere
--coarse docs/benchmarks/family_2d_hemisphere_coarse``
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT))

from cellmap.core.atomicio import write_rows_csv_atomic  # noqa: E402
from cellmap.models.family import PairMapFamily, corrected_member  # noqa: E402
from cellmap.models.pair_map import PairMap  # noqa: E402

MEMBERS = {0.0: "stokes", 1.0: "re1", 2.0: "re2", 3.08: "re3.08"}
ANCHOR_RE = 3.08


def _curves(pmap: PairMap, d: np.ndarray) -> np.ndarray:
    """ψ_Mis at α = 0° and 180° (ante, post) at distances ``d``: shape (2, n)."""
    return np.stack([pmap.evaluate_folded(d, np.full(d.size, a), "psi_mis", beyond="nan") for a in (0.0, 180.0)])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fine", type=Path, required=True, help="folder of 2d_<member>.csv (default mesh)")
    parser.add_argument("--coarse", type=Path, required=True, help="folder of 2dc_<member>.csv (coarse mesh)")
    args = parser.parse_args()
    fine = {re: PairMap.load(args.fine / f"2d_{name}.csv") for re, name in MEMBERS.items()}
    coarse = {re: PairMap.load(args.coarse / f"2dc_{name}.csv") for re, name in MEMBERS.items()}
    d = fine[ANCHOR_RE].d_um
    corrected = {re: corrected_member(coarse[re], coarse[ANCHOR_RE], fine[ANCHOR_RE], produced_by="test")
                 for re in MEMBERS if re != ANCHOR_RE}
    two = PairMapFamily(members=(corrected[0.0], fine[ANCHOR_RE]), reynolds=(0.0, ANCHOR_RE))
    two_log = PairMapFamily(members=(corrected[0.0], fine[ANCHOR_RE]), reynolds=(0.0, ANCHOR_RE),
                            interpolation="log1p_re")
    rows = []
    for re in MEMBERS:
        if re == ANCHOR_RE:
            continue
        truth = _curves(fine[re], d)
        row = {"reynolds": re,
               "coarse_error_max": float(np.nanmax(np.abs(_curves(coarse[re], d) - truth))),
               "corrected_error_max": float(np.nanmax(np.abs(_curves(corrected[re], d) - truth))),
               "two_member_family_error_max": float(np.nanmax(np.abs(_curves(two.at(re), d) - truth))),
               "two_member_family_log1p_error_max": float(np.nanmax(np.abs(_curves(two_log.at(re), d) - truth))),
               "corrected_error_at_21um": float(np.nanmax(np.abs(_curves(corrected[re], d[:1]) - truth[:, :1])))}
        rows.append(row)
        print(", ".join(f"{k} {v:.4g}" for k, v in row.items()))
    write_rows_csv_atomic(HERE / "family_correction_2d.csv", rows)

    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4.2), layout="constrained")
    axes = fig.subplots(1, 2, sharey=True)
    for ax, re in zip(axes, (0.0, 1.0)):
        for k, (label, pmap) in enumerate((("default mesh (truth)", fine[re]), ("coarse mesh", coarse[re]),
                                           ("corrected coarse", corrected[re]))):
            c = _curves(pmap, d)
            ax.plot(d, c[0], color=f"C{k}", marker="o", ms=3, label=f"{label}, ante")
            ax.plot(d, c[1], color=f"C{k}", marker="s", ms=3, ls="--", label=f"{label}, post")
        if re != 0.0:
            c = _curves(two_log.at(re), d)
            ax.plot(d, c[0], color="C3", lw=1, label="two-member family (ln(1+Re)), ante")
            ax.plot(d, c[1], color="C3", lw=1, ls="--", label="two-member family (ln(1+Re)), post")
        ax.set(xlabel="d (µm)", title=f"2D, Re {re:g} (correction anchored at Re {ANCHOR_RE})")
    axes[0].set_ylabel("ψ_Mis")
    axes[1].legend(fontsize=7)
    fig.savefig(HERE / "family_correction_2d.png", dpi=120)
    print(f"wrote {HERE / 'family_correction_2d.csv'} and {HERE / 'family_correction_2d.png'}")


if __name__ == "__main__":
    main()
