"""`cellmap psi` as `analyze` answers: too-close cells flagged, each rule where the map can, a links table."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from cellmap import cli
from cellmap.models.pair_map import PairMap
from cellmap.models.rules import influence
from cellmap.tables import exact_float_reading

ROOT = Path(__file__).resolve().parents[1]


def _map_without_footprint() -> PairMap:
    d = np.array([10.0, 20.0, 35.0, 60.0])
    a = np.array([0.0, 90.0, 180.0])
    psi = 1 - np.array([1.0, 0.5, 0.15, 0.0])[:, None] * np.array([0.15, 0.25, 0.4])[None, :]
    return PairMap(d_um=d, alpha_deg=a, psi={"psi_mis": psi}, psi_reaches_one=True, produced_by="test values")


def test_a_pair_closer_than_the_map_is_flagged_not_fatal(tmp_path, capsys):
    _map_without_footprint().save(tmp_path / "map.csv")
    xy = [[0, 0], [21, 0], [30, 18], [200, 0], [203, 0], [120, 0]]
    pd.DataFrame(xy, columns=["x_um", "y_um"]).to_csv(tmp_path / "c.csv", index=False)
    assert cli.main(["psi", str(tmp_path / "c.csv"), "--pair-map", str(tmp_path / "map.csv"),
                     "-o", str(tmp_path / "o.csv"), "--rules", "all"]) == 0
    err = capsys.readouterr().err
    assert "2 cell(s) have a neighbour closer than the pair map's smallest distance 10 µm" in err
    assert "2 of 6 cells have no ψ" in err
    out = pd.read_csv(tmp_path / "o.csv")
    assert out["psi_critical"].isna().tolist() == [False, False, False, True, True, False]
    assert out.loc[3, "psi_model"].startswith("none: a cell 3 µm away") and out.loc[3, "state"] == "no-psi"
    # the others are answered as if the two were not there
    ref = influence(np.array(xy, float)[[0, 1, 2, 5]], _map_without_footprint())
    for rule in ("product", "nearest", "critical"):
        np.testing.assert_array_equal(out[f"psi_{rule}"].to_numpy()[[0, 1, 2, 5]], ref.psi[rule])
    params = json.loads((tmp_path / "o.json").read_text())
    assert params["n_without_psi"] == 2


def test_the_product_rule_on_a_map_that_has_not_reached_one(tmp_path, capsys):
    # the source's Table I style: aligned pairs up to 30 µm, psi still below the threshold there
    table_one = PairMap.from_ante_post([10, 20, 30], [0.80, 0.85, 0.90], [0.55, 0.70, 0.80], psi_reaches_one=False,
                                       produced_by="aligned pairs, not reaching 1")
    table_one.save(tmp_path / "t1.csv")
    pd.DataFrame({"x_um": [0.0, 20.0, 40.0], "y_um": [0.0, 0.0, 0.0]}).to_csv(tmp_path / "row.csv", index=False)
    args = ["psi", str(tmp_path / "row.csv"), "--pair-map", str(tmp_path / "t1.csv")]
    assert cli.main([*args, "--rule", "product", "--rules", "all", "-o", str(tmp_path / "o.csv")]) == 0
    err = capsys.readouterr().err
    assert "note: psi_critical is not available" in err
    out = pd.read_csv(tmp_path / "o.csv")
    assert out["psi_critical"].isna().all()  # said, not failed
    # a row of three within the map's reach: ψ_product is the product of the pair factors
    ante, post = table_one(20, 0), table_one(20, 180)
    np.testing.assert_allclose(out.loc[1, "psi_product"], post * ante, rtol=1e-12)
    np.testing.assert_allclose(out.loc[1, "psi_nearest"], post * ante, rtol=1e-12)
    # the end cells have a partner at 40 µm, beyond a map that has not reached 1: unknown, and said
    assert np.isnan(out.loc[0, "psi_product"]) and "psi_product is unknown (NaN) for 2 cell(s)" in err
    # the rule that cannot answer at all is one clear line and no output
    assert cli.main([*args, "--rule", "critical", "-o", str(tmp_path / "c.csv")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "critical area extends beyond the map" in err[0]
    assert not (tmp_path / "c.csv").exists()


def test_links_table_is_the_counted_pairs_and_overlay_draws_it(tmp_path):
    subprocess.run([sys.executable, str(ROOT / "examples" / "make_example_image.py"), str(tmp_path / "ex.tif")],
                   check=True, capture_output=True)

    def run(*args):
        return subprocess.run([sys.executable, "-m", "cellmap.cli", *map(str, args)], cwd=ROOT, capture_output=True,
                              text=True)

    assert run("segment", tmp_path / "ex.tif", "-o", tmp_path / "cells.csv").returncode == 0
    pmap = ROOT / "cellmap" / "data" / "pair_map_3d_hemisphere_default.csv"
    done = run("psi", tmp_path / "cells.csv", "--pair-map", pmap, "-o", tmp_path / "psi.csv", "--links-out",
               tmp_path / "links.csv")
    assert done.returncode == 0, done.stderr
    psi = pd.read_csv(tmp_path / "psi.csv")
    links = pd.read_csv(tmp_path / "links.csv")
    assert list(links.columns) == ["id_a", "id_b", "d_um", "alpha_deg", "psi_pair"] and len(links) > 5
    # one row per counted neighbour: as many as n_relevant, and their factors multiply to psi_critical
    assert links.groupby("id_a").size().reindex(psi["id"], fill_value=0).tolist() == psi["n_relevant"].tolist()
    product = links.groupby("id_a")["psi_pair"].prod().reindex(psi["id"], fill_value=1.0)
    answered = psi["psi_critical"].notna().to_numpy()
    np.testing.assert_allclose(product.to_numpy()[answered], psi["psi_critical"].to_numpy()[answered], rtol=1e-9)
    assert ((links["alpha_deg"] >= 0) & (links["alpha_deg"] < 360)).all() and (links["psi_pair"] < 0.95).all()
    first = psi.loc[psi["n_relevant"] > 0].iloc[0]
    assert json.loads(first["relevant_ids"]) == links.loc[links["id_a"] == first["id"], "id_b"].tolist()
    done = run("overlay", tmp_path / "cells.csv", tmp_path / "ex.tif", "--column", "area_um2", "--links",
               tmp_path / "links.csv", "-o", tmp_path / "fig.png")
    assert done.returncode == 0, done.stderr


def test_json_lists_and_parquet_list_column(tmp_path, capsys):
    _map_without_footprint().save(tmp_path / "map.csv")
    (tmp_path / "c.csv").write_text("id,x_um,y_um\n7,0,0\n8,21,0\n9,30,18\n10,200,0\n")
    assert cli.main(["psi", str(tmp_path / "c.csv"), "--pair-map", str(tmp_path / "map.csv"), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert all(isinstance(r["relevant_ids"], list) for r in rows) and rows[3]["relevant_ids"] == []
    pytest.importorskip("pyarrow")
    _skip_without_arrow_csv()
    assert cli.main(["psi", str(tmp_path / "c.csv"), "--pair-map", str(tmp_path / "map.csv"), "-o",
                     str(tmp_path / "o.parquet")]) == 0
    back = pd.read_parquet(tmp_path / "o.parquet")
    assert [list(v) for v in back["relevant_ids"]] == [r["relevant_ids"] for r in rows]


def test_only_the_rules_asked_are_computed_and_a_large_table_reads_back_exactly(tmp_path):
    """--rules critical: the psi_critical column of the all-rules run, and no other rule's column; a table of
    more than 10 000 rows (Arrow's writer where pyarrow is installed) reads back to the last bit."""
    from cellmap.bench.psi import confluent_layout
    from importlib.resources import files

    pts = confluent_layout(12_000, density_per_mm2=10_000.0)
    pd.DataFrame({"id": np.arange(len(pts)), "x_um": pts[:, 0], "y_um": pts[:, 1]}).to_csv(tmp_path / "c.csv",
                                                                                           index=False)
    pair_map = str(files("cellmap.data") / "pair_map_3d_hemisphere_default.csv")
    outputs = {}
    for name, extra in (("all", ["--rules", "all"]), ("critical", [])):  # the default: --rule critical alone
        assert cli.main(["psi", str(tmp_path / "c.csv"), "--pair-map", pair_map, "-o", str(tmp_path / f"{name}.csv"),
                         *extra]) == 0
        outputs[name] = pd.read_csv(tmp_path / f"{name}.csv", **exact_float_reading())   # the file, not the parser
    assert {"psi_product", "psi_nearest", "psi_critical"} <= set(outputs["all"].columns)
    assert "psi_product" not in outputs["critical"] and "psi_nearest" not in outputs["critical"]
    np.testing.assert_array_equal(outputs["critical"]["psi_critical"], outputs["all"]["psi_critical"])
    assert outputs["critical"]["relevant_ids"].tolist() == outputs["all"]["relevant_ids"].tolist()
    assert outputs["critical"]["density_at_border"].dtype == bool
    # exact floats: the positions written are the positions read
    np.testing.assert_array_equal(outputs["critical"]["x_um"].to_numpy(), pts[:, 0])
    lists = [json.loads(v) for v in outputs["critical"]["relevant_ids"]]
    assert [len(v) for v in lists] == outputs["critical"]["n_relevant"].tolist()


@pytest.mark.parametrize("layout", ["crowded", "calibrated"])
def test_the_arrow_table_writes_the_bytes_of_the_pandas_table(tmp_path, layout, monkeypatch):
    """A large layout's table built and written by Arrow alone is the file the pandas table gives, byte for
    byte: the crowded model's columns (booleans, radii, densities) and the calibrated rules' (too-close cells'
    notes in psi_model, empty state); and the compiled writer's file is Arrow's own writer's."""
    pytest.importorskip("pyarrow")
    _skip_without_arrow_csv()
    pytest.importorskip("numba")
    from importlib.resources import files

    from cellmap.bench.psi import confluent_layout
    from cellmap.models.grid_search import GRID_FROM_CELLS
    from cellmap.models.pair_map import synthetic_pair_map
    from cellmap.psi_table import layout_psi, psi_arrow_table, psi_table
    from cellmap.tables import write_arrow_csv_exact, write_csv_exact

    n = GRID_FROM_CELLS + 1000
    if layout == "crowded":
        pts = confluent_layout(n, density_per_mm2=10_000.0)
        pair_map = PairMap.load(files("cellmap.data") / "pair_map_3d_hemisphere_default.csv")
    else:
        pts = confluent_layout(n)
        pts[5] = pts[4] + [3.0, 0.0]  # closer than the map's smallest distance: "none: ..." in psi_model
        pair_map = synthetic_pair_map()
    result = layout_psi(pts, pair_map, rule="critical", threshold=0.95, flow_angle_deg=0.0, measurand="psi_mis",
                        rules=("critical",))
    ids = np.arange(n) * 3 - 7  # negative ids too
    by_arrow = psi_arrow_table(ids, pts, result)
    assert by_arrow is not None
    write_arrow_csv_exact(by_arrow, tmp_path / "arrow.csv")
    write_csv_exact(psi_table(ids, pts, result), tmp_path / "pandas.csv")
    assert (tmp_path / "arrow.csv").read_bytes() == (tmp_path / "pandas.csv").read_bytes()
    from cellmap.tables import _compiled_csv_columns

    assert _compiled_csv_columns(by_arrow) is not None  # written by the compiled writer above
    monkeypatch.setenv("CELLMAP_NUMBA", "0")  # Arrow's own writer
    write_arrow_csv_exact(by_arrow, tmp_path / "by_arrows_writer.csv")
    assert (tmp_path / "arrow.csv").read_bytes() == (tmp_path / "by_arrows_writer.csv").read_bytes()
    monkeypatch.delenv("CELLMAP_NUMBA")
    if layout == "calibrated":
        assert "none: a cell 3 µm away" in (tmp_path / "arrow.csv").read_text()
    # text ids are not served here: the caller builds the pandas table
    assert psi_arrow_table(ids.astype(str), pts, result) is None


def test_a_large_layout_runs_without_pandas_and_problem_tables_still_get_their_error(tmp_path, capsys):
    """``cellmap psi`` on a large clean CSV reads and writes by Arrow (pandas is never imported: half a second
    of start-up); a large table with a duplicate id or an empty coordinate still gets pandas' reader and its
    one-line error."""
    pytest.importorskip("pyarrow")
    _skip_without_arrow_csv()
    pytest.importorskip("numba")
    from cellmap.bench.psi import confluent_layout
    from cellmap.models.grid_search import GRID_FROM_CELLS
    from cellmap.models.pair_map import synthetic_pair_map

    synthetic_pair_map().save(tmp_path / "map.csv")
    pts = confluent_layout(GRID_FROM_CELLS + 1000)
    frame = pd.DataFrame({"id": np.arange(len(pts)), "x_um": pts[:, 0], "y_um": pts[:, 1]})
    frame.to_csv(tmp_path / "c.csv", index=False)
    assert (tmp_path / "c.csv").stat().st_size > 4_000_000  # the size from which Arrow reads
    script = ("import sys\nfrom cellmap import cli\ncode = cli.main(sys.argv[1:])\n"
              "print('pandas' in sys.modules, code)")
    done = subprocess.run([sys.executable, "-c", script, "psi", str(tmp_path / "c.csv"), "--pair-map",
                           str(tmp_path / "map.csv"), "-o", str(tmp_path / "o.csv")],
                          capture_output=True, text=True, cwd=ROOT)
    assert done.stdout.split() == ["False", "0"], done.stderr[-500:]
    back = pd.read_csv(tmp_path / "o.csv")
    np.testing.assert_array_equal(back["x_um"].to_numpy(), pts[:, 0])
    np.testing.assert_array_equal(back["id"].to_numpy(), np.arange(len(pts)))
    for problem, message in (("duplicate", "id 17 appears twice"), ("empty", "in data row 11")):
        bad = frame.copy()
        if problem == "duplicate":
            bad.loc[40, "id"] = 17
        else:
            bad["x_um"] = bad["x_um"].astype(object)
            bad.loc[10, "x_um"] = ""
        bad.to_csv(tmp_path / "bad.csv", index=False)
        assert cli.main(["psi", str(tmp_path / "bad.csv"), "--pair-map", str(tmp_path / "map.csv"), "-o",
                         str(tmp_path / "bad_out.csv")]) == 1
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err
        assert not (tmp_path / "bad_out.csv").exists()


def test_psi_rules_flag_refuses_unknown_rules(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["psi", str(tmp_path / "c.csv"), "--pair-map", "m.csv", "--rules", "critical,median"])
    assert exc.value.code == 2
    assert "expected comma-separated rules among product, nearest, critical" in capsys.readouterr().err


def _skip_without_arrow_csv():
    from cellmap.tables import arrow_writes_csv_as_pandas

    if not arrow_writes_csv_as_pandas():
        pytest.skip("this pyarrow cannot write an unquoted header (quoting_header: pyarrow 23); pandas writes")
