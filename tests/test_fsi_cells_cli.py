"""``cellmap simulate``: the JSON layout of the issue, one-line errors before any work, the picture."""

import json

import numpy as np
import pytest

from cellmap.cli import main


def run(argv, capsys):
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.slow
def test_simulate_json_has_every_measurand_and_psi_per_cell(capsys):
    code, out, _ = run(["simulate", "--dim", "2", "--mesh", "coarse", "--cells", "10,0", "35,0",
                        "--velocity-mean-m-s", "0.02", "--young-pa", "5000", "--fidelity", "stokes/linear/one-way",
                        "--json"], capsys)
    assert code == 0
    result = json.loads(out)
    cells, run_info = result["cells"], result["run"]
    assert [c["id"] for c in cells] == [0, 1]
    assert [(c["x_um"], c["y_um"]) for c in cells] == [(10.0, 0.0), (35.0, 0.0)]
    for cell in cells:
        for key in ("psi_mis", "psi_sz_ap", "psi_sz_bp", "sigma_zz_ap_pa", "sigma_zz_bp_pa",
                    "mises_surface_integral_pa_m", "drag_n_per_m", "lift_n_per_m", "torque_n_m_per_m",
                    "wall_shear_stress_mean_pa", "displacement_max_m", "volume_change_rel"):
            assert np.isfinite(cell[key]), key
        assert 0 < cell["psi_mis"] < 1
        assert cell["sigma_zz_ap_pa"] > 0 > cell["sigma_zz_bp_pa"]  # pulled up in front, pushed down behind
    assert run_info["fidelity"] == "stokes/linear/one-way" and run_info["mesh"] == "coarse"
    assert run_info["fluid_dofs"] > 0 and run_info["wall_time_s"] > 0
    params = run_info["parameters"]
    assert params["inflow_given"] == "mean" and params["velocity_mean_m_s"] == 0.02
    assert params["young_pa"] == 5000
    # the scene's centre sits in the middle of the 200 µm box
    assert params["cells_box_um"] == [[87.5, 100.0], [112.5, 100.0]]
    assert params["reference_mesh"] == "shared"  # the default, recorded so that the run can be repeated


def test_overlapping_cells_fail_in_one_line_before_meshing(capsys):
    code, out, err = run(["simulate", "--cells", "0,0", "15,0"], capsys)
    assert code == 1 and out == ""
    assert err.strip().splitlines() == [
        "cellmap simulate: error: cells 0 and 1 overlap: centres 15 µm apart, gap -5 µm; "
        "they need a gap of at least 0.5 µm"]


def test_bad_arguments_are_errors(capsys, tmp_path):
    code, _, err = run(["simulate", "--cells", "0,0", "--render", str(tmp_path / "missing" / "x.png")], capsys)
    assert code == 1 and "folder does not exist" in err
    code, _, err = run(["simulate", "--cells", "0,0", "--height-um", "5"], capsys)
    assert code == 1 and "--height-um goes with --velocity-at-height-m-s" in err
    code, _, err = run(["simulate", "--cells", "0,0", "--fidelity", "euler/linear/one-way"], capsys)
    assert code == 1 and "flow must be one of" in err
    code, _, err = run(["simulate", "--dim", "2", "--cells", "0,0", "30,4"], capsys)
    assert code == 1 and "same y_um" in err


@pytest.mark.slow
def test_render_and_vtk_write_files(capsys, tmp_path):
    png = tmp_path / "scene.png"
    code, _, _ = run(["simulate", "--dim", "2", "--mesh", "coarse", "--cells", "0,0", "25,0", "--render",
                      str(png), "--vtk", str(tmp_path / "vtk")], capsys)
    assert code == 0
    import matplotlib.image

    image = matplotlib.image.imread(png)
    assert image.shape[0] > 100 and image.shape[1] > 100
    assert len(np.unique(image.reshape(-1, image.shape[-1])[:, :3], axis=0)) > 50  # a picture, not a blank
    names = {p.name for p in (tmp_path / "vtk").iterdir()}
    assert {"fluid_velocity.pvd", "fluid_pressure.pvd", "cells_displacement.pvd", "cells_sigma_zz.pvd"} <= names
    assert not [n for n in names if n.startswith(".")]  # no temporary leftovers
