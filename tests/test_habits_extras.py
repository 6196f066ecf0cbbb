"""The solver stack is an extra: the image commands run, and import nothing of it, without it installed; the
commands that need it say so in one line."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOLVER_MODULES = ("dolfinx_solver", "dolfinx", "gmsh", "pyvista", "vtk", "vtkmodules", "distributed", "dask",
                  "mpi4py", "petsc4py", "ufl", "basix", "ffcx")
# In the child: the solver stack cannot be imported, as after `pip install cellmap` without [solver].
BLOCK = "import sys\n" + "".join(f"sys.modules[{m!r}] = None\n" for m in SOLVER_MODULES)


def _without_solver(script: str):
    return subprocess.run([sys.executable, "-c", BLOCK + script], cwd=ROOT, capture_output=True, text=True)


@pytest.fixture(scope="module")
def example(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ex")
    subprocess.run([sys.executable, str(ROOT / "examples" / "make_example_image.py"), str(folder / "ex.tif")],
                   check=True, capture_output=True)
    return folder


def test_image_commands_run_and_import_nothing_of_the_solver(example):
    pmap = ROOT / "cellmap" / "data" / "pair_map_3d_hemisphere_default.csv"
    commands = [
        ["segment", str(example / "ex.tif"), "-o", str(example / "c.csv")],
        ["overlay", str(example / "c.csv"), str(example / "ex.tif"), "--column", "area_um2", "-o",
         str(example / "f.png")],
        ["psi", str(example / "c.csv"), "--pair-map", str(pmap), "-o", str(example / "p.csv")],
        ["density", "-o", str(example / "d.csv")],
        ["analyze", str(example / "ex.tif"), "--no-simulate", "-o", str(example / "a")],
        ["--help"],
    ]
    script = (f"from cellmap.cli import main\ncodes = []\nfor argv in {commands!r}:\n"
              "    try:\n        codes.append(main(argv))\n    except SystemExit as e:\n        codes.append(e.code)\n"
              "loaded = sorted(m for m, v in sys.modules.items() if v is not None and (m.split('.')[0] in "
              f"{SOLVER_MODULES!r} or m.split('.')[:2] == ['cellmap', 'fsi']))\n"
              "import json\nprint(json.dumps({'codes': codes, 'loaded': loaded}))")
    done = _without_solver(script)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["codes"] == [0, 0, 0, 0, 0, 0], done.stderr
    assert result["loaded"] == []
    assert (example / "a" / "cells.csv").is_file() and (example / "p.csv").is_file()


@pytest.mark.parametrize("argv, what", [
    (["calibrate", "--dim", "2", "-o", "{tmp}/m.csv"], "cellmap calibrate"),
    (["simulate", "--cells", "0,0"], "cellmap simulate"),
    (["validate", "dfg-2d1"], "cellmap validate"),
    (["analyze", "{ex}", "--shape", "flat-ellipsoid", "--wall-shear-stress-pa", "60", "--cache-dir", "{tmp}/cache", "-o", "{tmp}/o"],
     "calibrating pair data for this scene"),
])
def test_commands_that_need_the_solver_say_so_in_one_line(example, tmp_path, argv, what):
    argv = [a.format(tmp=tmp_path, ex=example / "ex.tif") for a in argv]
    done = _without_solver(f"from cellmap.cli import main\nsys.exit(main({argv!r}))")
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 1 and len(lines) == 1, done.stderr
    assert what in lines[0] and "pip install 'cellmap[solver]'" in lines[0]
    assert not (tmp_path / "o").exists() and not (tmp_path / "m.csv").exists()
