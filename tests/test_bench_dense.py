"""`cellmap bench dense`: the layouts, their footprints, the comparison with the committed direct simulations."""

from pathlib import Path

import numpy as np
import pytest

from cellmap import cli
from cellmap.bench.dense import LAYOUTS, boundaries, compare

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "benchmarks" / "dense"


def test_layout_footprints_are_the_crowded_model_s():
    assert LAYOUTS["row4_s15"].footprints_um() == pytest.approx([15 / 2.1] * 4)
    assert LAYOUTS["row4_s30"].footprints_um() == pytest.approx([10.0] * 4)  # the preset: no neighbour too close
    grid = LAYOUTS["grid3_s15"]
    assert len(grid.centres_um) == 9 and grid.footprints_um() == pytest.approx([15 / 2.1] * 9)
    cluster = LAYOUTS["cluster_k12_s7"]
    radii = cluster.footprints_um()
    assert len(radii) == 5 and radii.min() == pytest.approx(cluster.spacing_um / 2.1, rel=1e-3) and radii.max() <= 10.0


def test_boundaries_read_the_widest_passing_run_of_spacings():
    rows = [{"spacing_um": s, "psi_direct": 1.0, **{f"error_{r}": e for r in ("critical", "nearest", "product",
                                                                              "density")}}
            for s, e in ((15.0, 0.2), (21.0, 0.07), (30.0, 0.03), (60.0, 0.01))]
    by = {(b["rule"], b["relative_error"]): b["passes_from_spacing_um"] for b in boundaries(rows)}
    assert by[("critical", 0.05)] == 30.0 and by[("critical", 0.10)] == 21.0
    rows[-1]["error_product"] = 0.2  # failing at the widest spacing: passes nowhere
    assert {b["passes_from_spacing_um"] for b in boundaries(rows) if b["rule"] == "product"} == {None}


@pytest.mark.skipif(not (RESULTS / "row4_s15.json").exists(), reason="no committed dense-layout results")
def test_compare_with_the_committed_simulations(tmp_path):
    rows = compare(RESULTS)
    s15 = [r for r in rows if r["layout"] == "row4_s15"]
    assert len(s15) == 4 and all(r["psi_model"] == "crowded" for r in s15)
    # the crowded model with the default rule stays within 0.05 of the direct simulation on the crowded row
    assert max(abs(r["error_critical"]) for r in s15) < 0.05
    # a row of four in an empty field has a sparse layer's density: the density model answers 1, and is wrong
    assert all(r["psi_density"] == pytest.approx(1.0) for r in s15)
    patch = [r for r in rows if r["layout"] == "grid3_s15"]
    if patch:  # the 3 x 3 patch, flow along +x: mirror-symmetric about its middle row, its centre the most shielded
        psi = np.array([r["psi_direct"] for r in patch]).reshape(3, 3)  # [row y][column x]
        assert np.allclose(psi[0], psi[2], atol=0.005)
        assert psi[1, 1] == psi.min() and (psi[:, 1] < psi[:, 0]).all() and (psi[:, 1] < psi[:, 2]).all()
    assert cli.main(["bench", "dense", "--results", str(RESULTS), "--out-dir", str(tmp_path)]) == 0
    assert {p.name for p in tmp_path.iterdir()} == {"dense_bench.csv", "dense_bench.json", "dense_bench.png"}


def test_unknown_layout_is_refused(capsys):
    assert cli.main(["bench", "dense", "--simulate", "--layouts", "row4_s99"]) == 1
    assert "unknown layout 'row4_s99'" in capsys.readouterr().err
