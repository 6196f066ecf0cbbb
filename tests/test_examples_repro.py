"""The reproduction scripts of issue 15 (examples/repro_*.py) run in their --quick mode and say what they should.

Each runs as a user runs it (a subprocess, its own outputs in a temporary folder, a temporary result cache).
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"


def run_script(name: str, out: Path, *extra: str, cache: Path | None = None) -> None:
    env = os.environ | {"CELLMAP_CACHE_DIR": str(cache or out / "cache"), "MPLBACKEND": "Agg"}
    done = subprocess.run([sys.executable, str(EXAMPLES / name), "--quick", "--out", str(out), *extra], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=1800)
    assert done.returncode == 0, done.stderr[-3000:]


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def assert_figure(out: Path, stem: str) -> None:
    from PIL import Image

    png, pdf = out / f"{stem}.png", out / f"{stem}.pdf"
    assert pdf.read_bytes()[:5] == b"%PDF-"
    with Image.open(png) as image:
        assert round(image.info["dpi"][0]) == 300
        assert image.width > 1000


@pytest.mark.slow
def test_density_script_draws_both_diagonal_counts_and_denser_is_more_shielded(tmp_path):
    run_script("repro_08_density.py", tmp_path)
    rows = read_csv(tmp_path / "repro_08_density.csv")
    assert {r["diag_count"] for r in rows} == {"paper", "exact"}
    for count in ("paper", "exact"):
        mine = sorted((r for r in rows if r["diag_count"] == count), key=lambda r: float(r["n_per_mm2"]))
        post = [float(r["psi_mis_alpha180_at_d_mean"]) for r in mine]
        assert all(b <= a + 1e-12 for a, b in zip(post, post[1:]))  # denser grid, closer pairs, more shielding
        assert post[-1] < 0.95 and post[0] == pytest.approx(1.0)
    by = {(r["n_per_mm2"], r["diag_count"]): float(r["d_mean_um"]) for r in rows}
    assert all(by[(n, "exact")] > by[(n, "paper")] for n, _ in by)  # more diagonal pairs, longer mean distance
    assert_figure(tmp_path, "repro_08_density")


@pytest.mark.slow
def test_overlay_script_analyzes_a_real_nuclei_image(tmp_path, shared_data):
    run_script("repro_09_overlays.py", tmp_path)
    summary = read_csv(tmp_path / "repro_09_overlays.csv")
    cells = read_csv(tmp_path / "repro_09_bbbc039_A02_s1_cells.csv")
    assert len(summary) == 1 and int(summary[0]["n_cells"]) == len(cells) > 50
    psi = [float(c["psi"]) for c in cells]
    assert all(0 < p <= 1.0 + 1e-9 for p in psi) and min(psi) < 0.9
    assert_figure(tmp_path, "repro_09_overlays")
    assert (tmp_path / "repro_09_bbbc039_A02_s1_overlay.png").stat().st_size > 10_000


@pytest.mark.slow
def test_2d_rows_script_compares_direct_rows_with_the_rules(tmp_path):
    run_script("repro_07_2d_rows.py", tmp_path)
    pairs = {r["side"]: r for r in read_csv(tmp_path / "repro_07_2d_rows_pairs.csv")}
    # inertia at 0.2 m/s (Re ~ 3): the posterior cell is shielded far more than the anterior one (SPEC §7)
    assert float(pairs["post"]["psi_mis_direct"]) < float(pairs["ante"]["psi_mis_direct"]) - 0.1
    for side in pairs.values():  # the coarse direct pair against the embedded (default-mesh) map
        assert float(side["psi_mis_direct"]) == pytest.approx(float(side["psi_mis_map"]), abs=0.03)
    cells = read_csv(tmp_path / "repro_07_2d_rows.csv")
    assert [int(c["cell"]) for c in cells] == [1, 2, 3]
    for c in cells:
        for rule in ("product", "nearest", "critical"):
            error = float(c[f"psi_mis_{rule}"]) - float(c["psi_mis_direct"])
            assert float(c[f"psi_mis_{rule}_error"]) == pytest.approx(error)
            assert abs(error) < 0.15  # first-order superposition: errors of several per cent, not tens
    record = json.loads((tmp_path / "repro_07_2d_rows.json").read_text())
    assert record["mesh"] == "coarse" and record["quick"] is True
    assert_figure(tmp_path, "repro_07_2d_rows")
