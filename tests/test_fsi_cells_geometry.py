"""The pair problem as data and its gmsh geometry: presets, inflow conversions, placement errors, tags."""

import dataclasses
import math

import numpy as np
import pytest

from cellmap.fsi.errors import MeshError
from cellmap.fsi.problem import (CELL_VOLUME_UM3, Cell, CellShape, Fidelity, FlowBox, Fluid, Inflow, MeshLevel,
                         ProblemError, Scene, cap_for_height, shape_preset)


@pytest.mark.parametrize("name", ["sphere", "hemisphere", "high ellipsoid", "flat_ellipsoid"])
def test_presets_conserve_the_hemisphere_volume(name):
    shape = shape_preset(name)
    assert shape.volume_um3 == pytest.approx(CELL_VOLUME_UM3, rel=1e-9)


def test_footprint_radius_follows_from_volume_and_height():
    shape = cap_for_height(5.0)
    assert shape.footprint_radius_um == pytest.approx(math.sqrt(3 * CELL_VOLUME_UM3 / (2 * math.pi * 5.0)))
    sphere = shape_preset("sphere")
    assert sphere.kind == "truncated-sphere" and sphere.footprint_radius_um == 3.0
    assert sphere.height_um == pytest.approx(sphere.sphere_radius_um + math.sqrt(sphere.sphere_radius_um**2 - 9))


def test_inflow_conversions_agree_with_the_free_slip_profile():
    box, fluid = FlowBox(), Fluid()
    at_top = Inflow("at-height", 0.2, 10.0)
    mean = at_top.mean_velocity_m_s(box, fluid)
    # the SPEC's 2.7x between the mean inlet velocity and the velocity at the cell top
    assert mean / 0.2 == pytest.approx(1 / (1.5 * (2 * 10 / 75 - (10 / 75) ** 2)))
    tau = at_top.wall_shear_stress_pa(box, fluid)
    assert tau == pytest.approx(3 * fluid.viscosity_pa_s * mean / 75e-6)
    back = Inflow("wall-shear-stress", tau)
    assert back.mean_velocity_m_s(box, fluid) == pytest.approx(mean)
    assert back.velocity_at_height_m_s(10.0, box, fluid) == pytest.approx(0.2)


def test_invalid_values_and_unknown_keys_are_errors():
    with pytest.raises(ProblemError, match="unknown key"):
        Cell.from_dict({"x_um": 0, "y_um": 0, "colour": "red"})
    with pytest.raises(ProblemError, match="height_um"):
        Inflow("at-height", 0.2)
    with pytest.raises(ProblemError, match="footprint_radius_um"):
        CellShape(-1.0, 2.0)
    with pytest.raises(ProblemError, match="fidelity"):
        Fidelity.parse("ns")
    with pytest.raises(ProblemError, match="same y_um"):
        Scene(cells=(Cell(0, 0), Cell(30, 5)), dim=2)
    assert Cell.from_dict({"x_um": 1, "y_um": 2, "shape": "flat ellipsoid"}).shape.height_um == 2.5


def test_positions_are_relative_and_references_keep_them():
    scene = Scene(cells=(Cell(0, 0), Cell(25, 10)), dim=3)
    placed = scene.placed_cells()
    assert [(c.x_um, c.y_um) for c in placed] == [(87.5, 95.0), (112.5, 105.0)]
    ref = scene.reference_scene(1)  # the shared mesh: the other cell stays, filled with fluid
    assert ref.placed_cells() == placed and ref.fluid_cells == (0,) and ref.solid_indices == (1,)
    own = dataclasses.replace(scene, reference_mesh="own").reference_scene(1)
    assert [(c.x_um, c.y_um) for c in own.placed_cells()] == [(112.5, 105.0)] and own.fluid_cells == ()
    moved = Scene(cells=(Cell(0, 0),), dim=3, origin_um=(40, 60))
    assert (moved.placed_cells()[0].x_um, moved.placed_cells()[0].y_um) == (40, 60)


def test_fluid_cells_and_reference_mesh_are_checked():
    with pytest.raises(ProblemError, match="reference_mesh"):
        Scene(cells=(Cell(0, 0), Cell(25, 0)), dim=2, reference_mesh="none")
    with pytest.raises(ProblemError, match="some, not all"):
        Scene(cells=(Cell(0, 0), Cell(25, 0)), dim=2, fluid_cells=(0, 1))
    with pytest.raises(ProblemError, match="some, not all"):
        Scene(cells=(Cell(0, 0), Cell(25, 0)), dim=2, fluid_cells=(2,))


def test_overlap_and_thin_gap_name_the_two_cells():
    with pytest.raises(MeshError, match="cells 0 and 2 overlap"):
        Scene(cells=(Cell(0, 0), Cell(40, 0), Cell(15, 0)), dim=3)
    with pytest.raises(MeshError, match=r"cells 0 and 1 leave a gap of 0\.2 µm, too thin"):
        Scene(cells=(Cell(0, 0), Cell(20.2, 0)), dim=2)
    with pytest.raises(MeshError, match="cell 0 .* inlet wall"):
        Scene(cells=(Cell(0, 0),), dim=2, origin_um=(5, 0))


def _assemble(expr, measure):
    import dolfinx_solver  # noqa: F401
    from dolfinx import fem

    return fem.assemble_scalar(fem.form(expr * measure))


def test_2d_mesh_has_named_groups_and_the_cell_areas():
    import ufl

    from cellmap.fsi.geometry import Tag, build_cell_mesh

    scene = Scene(cells=(Cell(0, 0), Cell(30, 0, shape_preset("sphere"))), dim=2,
                  mesh=MeshLevel.named("default", 2))
    cm = build_cell_mesh(scene)
    facet_values = set(np.unique(cm.facet_tags.values).tolist())
    expected = {Tag.INLET, Tag.OUTLET, Tag.TOP, Tag.SUBSTRATE, Tag.INTERFACE, Tag.INTERFACE + 1,
                Tag.FOOTPRINT, Tag.FOOTPRINT + 1}
    assert facet_values == {int(t) for t in expected}
    dx = ufl.Measure("dx", domain=cm.mesh, subdomain_data=cm.cell_tags)
    ds = ufl.Measure("ds", domain=cm.solid_submesh().mesh, subdomain_data=cm.solid_submesh().facet_tags)
    for i, cell in enumerate(cm.cells):
        assert _assemble(1.0, dx(Tag.CELL + i)) == pytest.approx(cell.shape.section_area_um2, rel=5e-3)
        footprint = _assemble(1.0, ds(Tag.FOOTPRINT + i))
        assert footprint == pytest.approx(2 * cell.shape.footprint_radius_um, rel=1e-9)
    box = scene.box
    total = _assemble(1.0, dx(Tag.FLUID)) + sum(_assemble(1.0, dx(Tag.CELL + i)) for i in range(2))
    assert total == pytest.approx(box.length_um * box.height_um, rel=1e-9)


def test_3d_mesh_has_named_groups_and_the_cell_volumes():
    import ufl

    from cellmap.fsi.geometry import Tag, build_cell_mesh

    scene = Scene(cells=(Cell(0, 0), Cell(25, 25)), dim=3, mesh=MeshLevel.named("coarse", 3))
    cm = build_cell_mesh(scene)
    assert set(np.unique(cm.facet_tags.values).tolist()) == {
        int(t) for t in (Tag.INLET, Tag.OUTLET, Tag.TOP, Tag.SIDE_Y0, Tag.SIDE_Y1, Tag.SUBSTRATE, Tag.INTERFACE,
                         Tag.INTERFACE + 1, Tag.FOOTPRINT, Tag.FOOTPRINT + 1)}
    dx = ufl.Measure("dx", domain=cm.mesh, subdomain_data=cm.cell_tags)
    for i in range(2):
        # a faceted coarse cap loses a little volume: within 2 %
        assert _assemble(1.0, dx(Tag.CELL + i)) == pytest.approx(CELL_VOLUME_UM3, rel=2e-2)
    fluid = cm.fluid_submesh()
    assert set(np.unique(fluid.facet_tags.values).tolist()) >= {int(Tag.INTERFACE), int(Tag.INTERFACE) + 1}


def test_3d_cells_abreast_at_a_position_where_an_occ_box_intersection_failed():
    # cells at box y = 87 and 113 µm: building each cap as sphere ∩ box lost the cell in OCC
    from cellmap.fsi.geometry import Tag, build_cell_mesh

    scene = Scene(cells=(Cell(0, 0), Cell(0, 26)), dim=3, mesh=MeshLevel.named("coarse", 3))
    cm = build_cell_mesh(scene)
    assert [(c.x_um, c.y_um) for c in cm.cells] == [(100.0, 87.0), (100.0, 113.0)]
    assert {int(Tag.CELL), int(Tag.CELL) + 1} <= set(np.unique(cm.cell_tags.values).tolist())


def test_a_shared_reference_mesh_is_the_scene_mesh_with_the_other_cell_filled_with_fluid():
    import ufl

    from cellmap.fsi.geometry import Tag, build_cell_mesh

    scene = Scene(cells=(Cell(0, 0), Cell(25, 0)), dim=2, mesh=MeshLevel.named("coarse", 2))
    pair, ref = build_cell_mesh(scene), build_cell_mesh(scene.reference_scene(0))
    # the very same elements and nodes (the mesh around the cell is what cancels in psi)
    assert ref.num_cells_gmsh == pair.num_cells_gmsh
    np.testing.assert_array_equal(np.sort(ref.mesh.geometry.x, axis=0), np.sort(pair.mesh.geometry.x, axis=0))
    assert [c.x_um for c in ref.cells] == [pair.cells[0].x_um]  # one solid cell, tagged 0
    assert set(np.unique(ref.facet_tags.values).tolist()) == {
        int(t) for t in (Tag.INLET, Tag.OUTLET, Tag.TOP, Tag.SUBSTRATE, Tag.INTERFACE, Tag.FOOTPRINT)}
    dx_pair = ufl.Measure("dx", domain=pair.mesh, subdomain_data=pair.cell_tags)
    dx_ref = ufl.Measure("dx", domain=ref.mesh, subdomain_data=ref.cell_tags)
    assert _assemble(1.0, dx_ref(Tag.FLUID)) == pytest.approx(
        _assemble(1.0, dx_pair(Tag.FLUID)) + _assemble(1.0, dx_pair(Tag.CELL + 1)), rel=1e-12)
    ds_pair = ufl.Measure("ds", domain=pair.mesh, subdomain_data=pair.facet_tags)
    ds_ref = ufl.Measure("ds", domain=ref.mesh, subdomain_data=ref.facet_tags)
    # the filled cell's footprint is substrate now
    assert _assemble(1.0, ds_ref(Tag.SUBSTRATE)) == pytest.approx(
        _assemble(1.0, ds_pair(Tag.SUBSTRATE)) + 2 * scene.cells[1].shape.footprint_radius_um, rel=1e-12)


def _shortest_edge_um(cell_mesh) -> float:
    msh = cell_mesh.mesh
    x = msh.geometry.x
    nodes = msh.geometry.dofmap[:, : msh.topology.dim + 1]  # the vertices of each simplex
    ends = [(a, b) for a in range(nodes.shape[1]) for b in range(a + 1, nodes.shape[1])]
    return float(min(np.linalg.norm(x[nodes[:, a]] - x[nodes[:, b]], axis=1).min() for a, b in ends))


@pytest.mark.parametrize("dim", [2, 3])
def test_gap_refinement_scales_with_the_mesh_level(dim):
    # d = 21 µm leaves a 1 µm gap, refined at every level: by the same fraction of the cell size, so that
    # the levels stay refinements of one another (a fixed size would refine the gap equally at all levels)
    from cellmap.fsi.geometry import build_cell_mesh
    from cellmap.fsi.problem import MESH_LEVELS

    shortest = {level: _shortest_edge_um(build_cell_mesh(
        Scene(cells=(Cell(0, 0), Cell(21, 0)), dim=dim, mesh=MeshLevel.named(level, dim))))
        for level in ("coarse", "default")}
    ratio = MESH_LEVELS[dim]["coarse"][0] / MESH_LEVELS[dim]["default"][0]
    assert shortest["coarse"] / shortest["default"] == pytest.approx(ratio, rel=0.3)
    assert shortest["default"] < 1.0 / 2  # at least ~4 elements across the 1 µm gap at the default level
