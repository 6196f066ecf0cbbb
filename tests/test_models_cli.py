"""`cellmap psi`, `cellmap density` and `cellmap bench psi` through cli.main and a subprocess."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from cellmap import cli
from cellmap.models.pair_map import PairMap
from cellmap.models.rules import influence

PSI_COLUMNS = "id,x_um,y_um,psi_product,psi_nearest,psi_critical,n_relevant,relevant_ids,state,psi_model"
ASKED_COLUMNS = "id,x_um,y_um,psi_critical,n_relevant,relevant_ids,state,psi_model"  # the default: --rule alone


def _full_map() -> PairMap:
    d = np.array([10.0, 20.0, 35.0, 60.0])
    a = np.array([0.0, 90.0, 180.0])
    psi = 1 - np.array([1.0, 0.5, 0.15, 0.0])[:, None] * np.array([0.15, 0.25, 0.4])[None, :]
    return PairMap(d_um=d, alpha_deg=a, psi={"psi_mis": psi}, psi_reaches_one=True, produced_by="test values")


@pytest.fixture
def files(tmp_path):
    _full_map().save(tmp_path / "map.csv")
    cells = tmp_path / "cells.csv"
    cells.write_text("id,x_um,y_um,radius_um\n7,0,0,10\n8,21,0,10\n9,30,18,10\n10,200,0,10\n")
    return tmp_path, cells, tmp_path / "map.csv"


def _read(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_psi_writes_the_documented_table(files, capsys):
    tmp, cells, pmap = files
    out = tmp / "out.csv"
    assert cli.main(["psi", str(cells), "--pair-map", str(pmap), "-o", str(out), "--flow-angle-deg", "15",
                     "--rules", "all"]) == 0
    assert out.read_text().splitlines()[0] == PSI_COLUMNS
    rows = _read(out)
    ref = influence([[0, 0], [21, 0], [30, 18], [200, 0]], _full_map(), flow_angle_deg=15,
                    neighbours_for=("critical",))
    assert [float(r["psi_product"]) for r in rows] == ref.psi["product"].tolist()
    assert [float(r["psi_critical"]) for r in rows] == ref.psi["critical"].tolist()
    ids = [7, 8, 9, 10]
    for r, row in enumerate(rows):
        assert json.loads(row["relevant_ids"]) == [ids[k] for k in ref.neighbours["critical"].of(r)]
        assert int(row["n_relevant"]) == len(json.loads(row["relevant_ids"]))
    assert rows[3]["state"] == "isolated" and rows[0]["state"] == "influenced"
    params = json.loads((tmp / "out.json").read_text())
    assert params["rule"] == "critical" and params["pair_map_metadata"]["produced_by"] == "test values"
    assert params["rules_computed"] == ["product", "nearest", "critical"]


def test_psi_json_and_rule_choice(files, capsys):
    _, cells, pmap = files
    assert cli.main(["psi", str(cells), "--pair-map", str(pmap), "--rule", "nearest", "--rules", "all", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert list(rows[0]) == PSI_COLUMNS.split(",")
    assert rows[0]["relevant_ids"] == [8]  # 9 hides behind 8 (inside the circle over 7-9)
    assert rows[3]["psi_critical"] == 1.0


def test_psi_default_ids_and_csv_on_stdout(tmp_path, capsys):
    _full_map().save(tmp_path / "map.csv")
    (tmp_path / "c.csv").write_text("x_um,y_um\n0,0\n20,0\n")
    assert cli.main(["psi", str(tmp_path / "c.csv"), "--pair-map", str(tmp_path / "map.csv")]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == ASKED_COLUMNS and lines[1].startswith("1,") and lines[2].startswith("2,")


@pytest.mark.parametrize("content, match", [
    ("x,y\n0,0\n", "lacks column(s) x_um,y_um"),
    ("x_um,y_um\n0,0\n20,\n", "NaN or not a number in data row 2"),
    ("x_um,y_um\n0,0\n20,abc\n", "not a number"),
    ("id,x_um,y_um\n1,0,0\n1,20,0\n", "id 1 appears twice"),
    ("x_um,y_um\n0,0\n3,0\n", "closer than the pair map's smallest distance"),
    ("x_um,y_um\n", "no rows"),
])
def test_psi_bad_cells_one_line_no_output(files, capsys, content, match):
    tmp, cells, pmap = files
    cells.write_text(content)
    out = tmp / "out.csv"
    assert cli.main(["psi", str(cells), "--pair-map", str(pmap), "-o", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("cellmap psi: error: ") and match in err[0]
    assert not out.exists() and not (tmp / "out.json").exists()


def test_psi_unreadable_files_and_unknown_rule(files, capsys):
    tmp, cells, pmap = files
    assert cli.main(["psi", str(tmp / "none.csv"), "--pair-map", str(pmap)]) == 1
    assert "cell table not found" in capsys.readouterr().err
    (tmp / "map.json").unlink()
    assert cli.main(["psi", str(cells), "--pair-map", str(pmap)]) == 1
    assert "map.json not found" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        cli.main(["psi", str(cells), "--pair-map", str(pmap), "--rule", "everything"])
    assert exc.value.code == 2
    assert "invalid choice" in capsys.readouterr().err
    assert cli.main(["psi", str(cells), "--pair-map", str(pmap), "--threshold", "1.5"]) == 1


def test_psi_subprocess_exit_code_and_single_line(files):
    tmp, cells, pmap = files
    cells.write_text("x_um\n1\n")
    proc = subprocess.run([sys.executable, "-m", "cellmap.cli", "psi", str(cells), "--pair-map", str(pmap), "-o",
                           str(tmp / "o.csv")], capture_output=True, text=True)
    assert proc.returncode == 1
    assert proc.stderr.strip().count("\n") == 0 and "lacks column(s) y_um" in proc.stderr
    assert not (tmp / "o.csv").exists()


def test_density_table_json_and_plot(tmp_path, capsys):
    _full_map().save(tmp_path / "map.csv")
    assert cli.main(["density", "--densities-per-mm2", "100,2500", "--diag-count", "exact"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "n_per_mm2,d_grid_um,d_diag_um,n_grid,n_diag,d_mean_um"
    assert lines[1].split(",")[4] == "162"
    png = tmp_path / "d.png"
    assert cli.main(["density", "--densities-per-mm2", "400,2500", "--pair-map", str(tmp_path / "map.csv"),
                     "--json", "--plot", str(png)]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert rows[1]["d_grid_um"] == 20.0 and rows[1]["n_counted_arbitrary_cell"] >= 4
    assert rows[1]["psi_alpha180_at_d_mean"] < rows[1]["psi_alpha0_at_d_mean"] < 1
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_density_with_a_two_d_map_notes_what_it_cannot_cover(tmp_path, capsys):
    PairMap.from_ante_post([10, 60], [0.9, 1.0], [0.6, 1.0], psi_reaches_one=True, produced_by="t").save(
        tmp_path / "m.csv")
    assert cli.main(["density", "--densities-per-mm2", "2500", "--pair-map", str(tmp_path / "m.csv"), "--json"]) == 0
    captured = capsys.readouterr()
    row = json.loads(captured.out)[0]
    assert row["psi_alpha90_at_d_mean"] is None and row["psi_alpha0_at_d_mean"] is not None
    assert "0° and 180° only" in captured.err


def test_density_non_square_is_one_line_error(capsys):
    assert cli.main(["density", "--densities-per-mm2", "1000"]) == 1
    assert "not a square number" in capsys.readouterr().err


@pytest.mark.slow
def test_bench_psi_smallest_size_writes_csv_and_chart(tmp_path, capsys):
    assert cli.main(["bench", "psi", "--out-dir", str(tmp_path), "--max-cells", "1000", "--repeats", "1"]) == 0
    rows = _read(tmp_path / "psi_bench.csv")
    assert {r["rule"] for r in rows} == {"product", "nearest", "critical", "all"}
    assert all(float(r["wall_s_median"]) > 0 and float(r["peak_rss_mb"]) > 10 for r in rows)
    assert (tmp_path / "psi_bench.png").read_bytes()[:4] == b"\x89PNG"


def test_psi_critical_area_out_is_mirror_symmetric_and_at_the_threshold(files):
    tmp, cells, pmap = files
    crit = tmp / "crit.csv"
    assert cli.main(["psi", str(cells), "--pair-map", str(pmap), "-o", str(tmp / "o.csv"), "--critical-area-out",
                     str(crit), "--threshold", "0.9"]) == 0
    rows = _read(crit)
    alpha = np.array([float(r["alpha_deg"]) for r in rows])
    d = np.array([float(r["d_crit_um"]) for r in rows])
    assert alpha[0] == 0 and alpha[-1] < 360 and np.all(np.diff(alpha) > 0)
    assert np.allclose(np.interp(360 - alpha, alpha, d, period=360), d, atol=1e-9)
    assert np.allclose(_full_map()(d, alpha), 0.9, atol=1e-12)
