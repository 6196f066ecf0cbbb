"""Fluid solver: exact Poiseuille flow, forces, point evaluation and the named errors."""

import dolfinx_solver  # noqa: F401
import numpy as np
import pytest
from dolfinx import mesh as dmesh
from mpi4py import MPI

from cellmap.fsi.errors import MeshError, SolverDivergedError
from cellmap.fsi.fluid import (FlowProblem, evaluate_at_points, fluid_stress, solve_flow, surface_force,
                       wall_shear_stress)

LENGTH_M, HEIGHT_M, U_MEAN_M_S, MU_PA_S, RHO = 2.0, 1.0, 0.5, 0.1, 2.0
INLET, OUTLET, BOTTOM, TOP = 1, 2, 3, 4


def channel(nx=8, ny=4, cell=dmesh.CellType.triangle):
    msh = dmesh.create_rectangle(MPI.COMM_WORLD, [[0, 0], [LENGTH_M, HEIGHT_M]], [nx, ny], cell)
    markers = {INLET: lambda x: np.isclose(x[0], 0), OUTLET: lambda x: np.isclose(x[0], LENGTH_M),
               BOTTOM: lambda x: np.isclose(x[1], 0), TOP: lambda x: np.isclose(x[1], HEIGHT_M)}
    facets, values = [], []
    for tag, where in markers.items():
        found = dmesh.locate_entities_boundary(msh, 1, where)
        facets.append(found)
        values.append(np.full(len(found), tag, dtype=np.int32))
    facets, values = np.concatenate(facets), np.concatenate(values)
    order = np.argsort(facets)
    return msh, dmesh.meshtags(msh, 1, facets[order], values[order])


def developed_profile(x):
    """u(z) = 3/2 U (2z/H - z²/H²): free-slip top, no-slip bottom (SPEC 6)."""
    z = x[1] / HEIGHT_M
    return np.vstack([1.5 * U_MEAN_M_S * (2 * z - z**2), 0 * x[0]])


@pytest.mark.parametrize("stokes", [True, False])
def test_poiseuille_with_free_slip_top_is_exact(stokes):
    msh, tags = channel()
    flow = solve_flow(msh, tags, density_kg_m3=RHO, viscosity_pa_s=MU_PA_S, inflow=developed_profile,
                      inlet_tag=INLET, no_slip_tags=[BOTTOM], free_slip_tags=[TOP], outlet_tag=OUTLET,
                      stokes=stokes)
    points = np.array([[0.3, 0.1, 0], [1.0, 0.5, 0], [1.7, 0.93, 0], [1.99, 0.999, 0]])
    computed = evaluate_at_points(flow.u, points)
    np.testing.assert_allclose(computed, developed_profile(points.T).T, atol=1e-12)
    # dp/dx = -3 mu U / H², zero at the do-nothing outlet
    dpdx = -3 * MU_PA_S * U_MEAN_M_S / HEIGHT_M**2
    np.testing.assert_allclose(evaluate_at_points(flow.p, points)[:, 0], dpdx * (points[:, 0] - LENGTH_M),
                               atol=1e-11)
    tau_wall = 3 * MU_PA_S * U_MEAN_M_S / HEIGHT_M
    assert wall_shear_stress(flow, tags, BOTTOM) == pytest.approx(tau_wall, rel=1e-10)
    mean_pressure_on_bottom = -dpdx * LENGTH_M / 2
    force = surface_force(flow, tags, BOTTOM, method="surface")
    np.testing.assert_allclose(force, [tau_wall * LENGTH_M, -mean_pressure_on_bottom * LENGTH_M], rtol=1e-10)
    stress = evaluate_at_points(fluid_stress(flow), points[:1])[0].reshape(2, 2)
    z = points[0, 1] / HEIGHT_M
    assert stress[0, 1] == pytest.approx(MU_PA_S * 1.5 * U_MEAN_M_S * (2 - 2 * z) / HEIGHT_M, rel=1e-10)
    assert flow.num_dofs == 2 * (17 * 9) + 9 * 5
    assert flow.newton_iterations >= 1 and flow.wall_time_s > 0


def test_volume_and_surface_forces_agree_on_a_body():
    """On an interior body both force methods converge to the same value (drag of the DFG cylinder)."""
    from cellmap.fsi.validation_geometry import DfgTag, dfg_2d_mesh

    domain = dfg_2d_mesh(0.01, 0.05, geometry_order=2)
    flow = solve_flow(domain.mesh, domain.facet_tags, density_kg_m3=1.0, viscosity_pa_s=1e-3,
                      inflow=lambda x: np.vstack([1.2 * x[1] * (0.41 - x[1]) / 0.41**2, 0 * x[0]]),
                      inlet_tag=DfgTag.INLET, no_slip_tags=[DfgTag.WALLS, DfgTag.CYLINDER],
                      outlet_tag=DfgTag.OUTLET)
    volume = surface_force(flow, domain.facet_tags, DfgTag.CYLINDER)
    surface = surface_force(flow, domain.facet_tags, DfgTag.CYLINDER, method="surface")
    assert volume[0] == pytest.approx(surface[0], rel=3e-3)
    with pytest.raises(ValueError, match="method"):
        surface_force(flow, domain.facet_tags, DfgTag.CYLINDER, method="magic")


def test_points_outside_the_mesh_are_nan():
    msh, tags = channel(2, 2)
    flow = solve_flow(msh, tags, density_kg_m3=RHO, viscosity_pa_s=MU_PA_S, inflow=developed_profile,
                      inlet_tag=INLET, no_slip_tags=[BOTTOM], free_slip_tags=[TOP], outlet_tag=OUTLET, stokes=True)
    values = evaluate_at_points(flow.u, np.array([[5.0, 0.5, 0.0], [1.0, 0.5, 0.0]]))
    assert np.all(np.isnan(values[0])) and np.all(np.isfinite(values[1]))


def test_impossible_newton_solve_raises_named_error():
    """A plug inflow at Re ~ 1e5 with one Newton iteration allowed and no continuation cannot converge."""
    msh, tags = channel(16, 8)
    problem = FlowProblem(msh, tags, density_kg_m3=1e3, viscosity_pa_s=1e-3,
                          inflow=lambda x: np.vstack([100.0 + 0 * x[0], 0 * x[0]]), inlet_tag=INLET,
                          no_slip_tags=[BOTTOM, TOP], outlet_tag=OUTLET, petsc_options={"snes_max_it": 1})
    with pytest.raises(SolverDivergedError, match="did not converge") as caught:
        problem.solve(max_halvings=0)
    assert caught.value.reason < 0
    assert caught.value.iteration == 1
    assert caught.value.step == 1


def test_missing_tag_and_slanted_free_slip_wall_raise_mesh_error():
    msh, tags = channel(4, 2)
    common = dict(density_kg_m3=1.0, viscosity_pa_s=1.0, inflow=developed_profile, outlet_tag=OUTLET)
    with pytest.raises(MeshError, match="facet tag 99"):
        FlowProblem(msh, tags, inlet_tag=99, **common)
    # a free-slip "wall" made of the bottom and the inlet is not normal to one axis
    values = tags.values.copy()
    values[values == INLET] = BOTTOM
    merged = dmesh.meshtags(msh, 1, tags.indices, values)
    with pytest.raises(MeshError, match="not a flat wall"):
        FlowProblem(msh, merged, inlet_tag=TOP, free_slip_tags=[BOTTOM], **common)


def test_bad_fluid_properties_rejected():
    msh, tags = channel(2, 2)
    with pytest.raises(ValueError, match="viscosity"):
        FlowProblem(msh, tags, density_kg_m3=1.0, viscosity_pa_s=0.0, inflow=developed_profile, inlet_tag=INLET)


def test_reynolds_continuation_halves_steps_and_reaches_the_same_flow():
    """Re = 100 past the DFG cylinder: with 4 Newton iterations allowed per step, the jump from Stokes
    fails and is halved; the continued solution is the one a patient Newton finds directly."""
    from cellmap.fsi.validation_geometry import DfgTag, dfg_2d_mesh

    domain = dfg_2d_mesh(0.01, 0.05)

    def problem(max_it):
        return FlowProblem(domain.mesh, domain.facet_tags, density_kg_m3=1.0, viscosity_pa_s=1e-3,
                           inflow=lambda x: np.vstack([6.0 * x[1] * (0.41 - x[1]) / 0.41**2, 0 * x[0]]),
                           inlet_tag=DfgTag.INLET, no_slip_tags=[DfgTag.WALLS, DfgTag.CYLINDER],
                           outlet_tag=DfgTag.OUTLET, petsc_options={"snes_max_it": max_it})

    direct = problem(30).solve()
    continued = problem(4).solve()
    assert direct.reynolds_steps == 1
    assert continued.reynolds_steps > 1
    np.testing.assert_allclose(surface_force(continued, domain.facet_tags, DfgTag.CYLINDER),
                               surface_force(direct, domain.facet_tags, DfgTag.CYLINDER), rtol=1e-8)


def test_stokes_force_is_linear_in_the_inflow_and_navier_stokes_is_not():
    from cellmap.fsi.validation_geometry import DfgTag, dfg_2d_mesh

    domain = dfg_2d_mesh(0.01, 0.05)

    def drag(scale, stokes):
        flow = solve_flow(domain.mesh, domain.facet_tags, density_kg_m3=1.0, viscosity_pa_s=1e-3,
                          inflow=lambda x: np.vstack([scale * 1.2 * x[1] * (0.41 - x[1]) / 0.41**2, 0 * x[0]]),
                          inlet_tag=DfgTag.INLET, no_slip_tags=[DfgTag.WALLS, DfgTag.CYLINDER],
                          outlet_tag=DfgTag.OUTLET, stokes=stokes)
        assert flow.reynolds_steps == (0 if stokes else 1)
        return surface_force(flow, domain.facet_tags, DfgTag.CYLINDER)[0]

    assert drag(2.0, True) == pytest.approx(2 * drag(1.0, True), rel=1e-9)
    assert drag(2.0, False) > 2.05 * drag(1.0, False)
