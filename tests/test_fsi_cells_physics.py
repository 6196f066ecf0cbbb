"""What the physics of SPEC §7 implies for the pair problem, on coarse meshes with the real solver."""

import dataclasses

import pytest

from cellmap.fsi.problem import Cell, Fidelity, Inflow, Material, MeshLevel, Scene, shape_preset
from cellmap.fsi.scene import simulate

pytestmark = pytest.mark.slow

STOKES = Fidelity("stokes", "linear", "one-way")
NAVIER_STOKES = Fidelity("navier-stokes", "linear", "one-way")


def pair(d_um=25.0, *, dim=2, fidelity=STOKES, inflow=Inflow("mean", 0.01), level="default", **kwargs):
    return Scene(cells=(Cell(0.0, 0.0), Cell(d_um, 0.0)), dim=dim, fidelity=fidelity, inflow=inflow,
                 mesh=MeshLevel.named(level, dim), **kwargs)


def psi(result, key="psi_mis"):
    return [row[key] for row in result["cells"]]


@pytest.fixture(scope="module")
def stokes_pair():
    return simulate(pair(), progress=False)


def test_stokes_pair_is_fore_aft_symmetric_and_shielded(stokes_pair):
    ante, post = psi(stokes_pair)
    assert ante < 0.99 and post < 0.99  # the neighbour matters at d = 25 µm
    assert ante == pytest.approx(post, abs=0.01)
    sz_ante, sz_post = psi(stokes_pair, "psi_sz_ap")[0], psi(stokes_pair, "psi_sz_bp")[1]
    assert 0 < sz_ante < 1 and 0 < sz_post < 1


def test_stokes_psi_does_not_depend_on_velocity_or_stiffness(stokes_pair):
    faster = simulate(pair(inflow=Inflow("mean", 0.05)), progress=False)
    stiffer = simulate(pair(material=Material(young_pa=40e3)), progress=False)
    for key in ("psi_mis", "psi_sz_ap", "psi_sz_bp", "psi_drag"):
        assert psi(faster, key) == pytest.approx(psi(stokes_pair, key), rel=1e-6)
        assert psi(stiffer, key) == pytest.approx(psi(stokes_pair, key), rel=1e-6)
    # the measurands themselves scale with the load
    assert faster["cells"][0]["drag_n_per_m"] == pytest.approx(5 * stokes_pair["cells"][0]["drag_n_per_m"],
                                                               rel=1e-6)


def test_navier_stokes_at_low_velocity_recovers_the_stokes_psi(stokes_pair):
    creeping = simulate(pair(fidelity=NAVIER_STOKES, inflow=Inflow("mean", 0.001)), progress=False)
    assert psi(creeping) == pytest.approx(psi(stokes_pair), abs=2e-3)


def test_inertia_shields_the_posterior_cell_more():
    result = simulate(pair(fidelity=NAVIER_STOKES, inflow=Inflow("at-height", 0.2, 10.0)), progress=False)
    ante, post = psi(result)
    assert post < ante - 0.1
    assert psi(result, "psi_drag")[1] < psi(result, "psi_drag")[0]
    assert result["run"]["parameters"]["inflow_given"] == "at-height"


def test_psi_tends_to_one_with_distance():
    values = [psi(simulate(pair(d), progress=False))[1] for d in (25.0, 50.0, 100.0)]
    assert values[0] < values[1] < values[2] < 1.0
    assert 1.0 - values[2] < (1.0 - values[0]) / 3


def test_flat_cells_are_less_influenced_than_hemispheres(stokes_pair):
    flat = shape_preset("flat ellipsoid")
    # footprints 40 µm wide: the same 5 µm gap between the cells as the hemisphere pair at d = 25 µm
    scene = dataclasses.replace(pair(45.0), cells=(Cell(0.0, 0.0, flat), Cell(45.0, 0.0, flat)))
    flat_post = psi(simulate(scene, progress=False))[1]
    assert 1.0 - flat_post < 1.0 - psi(stokes_pair)[1]


def test_mirror_symmetry_in_alpha_3d():
    # neighbour across the flow: cell 0 sees it at alpha = 90°, cell 1 at 270°; the box is symmetric in y
    scene = Scene(cells=(Cell(0.0, 0.0), Cell(0.0, 25.0)), dim=3, fidelity=STOKES, inflow=Inflow("mean", 0.01),
                  mesh=MeshLevel.named("coarse", 3))
    result = simulate(scene, progress=False)
    a, b = psi(result)
    assert a < 1.0
    assert a == pytest.approx(b, abs=0.01)


def test_psi_is_stable_when_the_pair_moves_by_less_than_an_element():
    # an unstructured mesh changes from one placement of the pair to the next; with the reference runs on
    # the pair's own mesh that scatter cancels in psi (3D coarsest, 5 placements: 0.03 % against 0.2-0.4 %
    # with a mesh of their own; docs/benchmarks/fsi.md)
    runs = [psi(simulate(pair(dim=3, level="coarsest", fidelity=NAVIER_STOKES, inflow=Inflow("at-height", 0.2, 10.0),
                              origin_um=(87.5 + dx, 100.0 + dy)), progress=False))
            for dx, dy in ((0.0, 0.0), (0.67, 0.41))]
    assert runs[0] != runs[1]  # a different mesh
    assert runs[0] == pytest.approx(runs[1], abs=1e-3)
