"""Writes ``pair_map_synthetic.csv`` + ``.json``: a full-circle pair map of made-up values (not physics).

It shows the pair-map file format and feeds ``cellmap psi`` / ``cellmap density`` before any FSI
calibration exists: psi_mis = 1 - A(alpha) ((60 - d)/50)^2 for d = 10..60 µm, alpha = 0..180° every 30°,
A from 0.15 (neighbour downstream) to 0.40 (neighbour upstream); psi reaches exactly 1 at 60 µm.

    python examples/pair_map_synthetic.py
    cellmap psi examples/pair_map_cells.csv --pair-map examples/pair_map_synthetic.csv
"""

from pathlib import Path

from cellmap.models.pair_map import synthetic_pair_map

if __name__ == "__main__":
    here = Path(__file__).resolve().parent
    csv_path, json_path = synthetic_pair_map().save(here / "pair_map_synthetic.csv")
    print(f"wrote {csv_path} and {json_path}")
