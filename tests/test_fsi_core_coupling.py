"""Coupling: consistent interface load, one-way against two-way, inverted elements reported."""

import dolfinx_solver  # noqa: F401
import numpy as np
import pytest
from dolfinx import fem

from cellmap.fsi.coupling import InterfaceLoad, SteadyFsi, check_mesh_orientation, solve_one_way, _jacobian_determinants
from cellmap.fsi.errors import InvertedElementError
from cellmap.fsi.fluid import FlowProblem, evaluate_at_points, surface_force
from cellmap.fsi.solid import displacement_space
from cellmap.fsi.validation import _turek_hron_flow_options, _turek_hron_material
from cellmap.fsi.validation_geometry import TUREK_HRON_POINT_A, TurekHronTag, turek_hron_meshes

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def meshes():
    return turek_hron_meshes(0.008, 0.05)


def _coupled(meshes, material=None):
    fluid, flag = meshes
    return SteadyFsi(fluid.mesh, fluid.facet_tags, flag.mesh, flag.facet_tags,
                     flow_options=_turek_hron_flow_options(TurekHronTag),
                     material=material or _turek_hron_material(), clamped_tags=[TurekHronTag.CLAMP],
                     fluid_interface_tags=[TurekHronTag.INTERFACE], solid_interface_tags=[TurekHronTag.INTERFACE])


def test_interface_reactions_sum_to_the_volume_force(meshes):
    fluid, flag = meshes
    problem = FlowProblem(fluid.mesh, fluid.facet_tags, **_turek_hron_flow_options(TurekHronTag))
    flow = problem.solve()
    load = InterfaceLoad(problem, fluid.facet_tags, [TurekHronTag.INTERFACE], displacement_space(flag.mesh),
                         flag.facet_tags, [TurekHronTag.INTERFACE])
    traction = load.update()
    expected = surface_force(flow, fluid.facet_tags, TurekHronTag.INTERFACE, method="volume")
    np.testing.assert_allclose(load.nodal_forces().sum(axis=0), expected, rtol=1e-10)
    # the reference traction integrates back to the same force on the solid side
    import ufl

    ds = ufl.Measure("ds", domain=flag.mesh, subdomain_data=flag.facet_tags)
    on_solid = [fem.assemble_scalar(fem.form(traction[i] * ds(TurekHronTag.INTERFACE))) for i in range(2)]
    np.testing.assert_allclose(on_solid, expected, rtol=1e-8)


def test_two_way_converges_and_feedback_matters_for_the_flag(meshes):
    fluid, flag = meshes
    coupled = _coupled(meshes)
    solution = coupled.solve(rtol=1e-5)
    assert solution.residual_history[-1] < 1e-5
    assert solution.coupling_iterations == len(solution.residual_history) <= 10
    two_way = evaluate_at_points(solution.solid.u, np.array([[*TUREK_HRON_POINT_A, 0.0]]))[0, 1]
    coupled.reset_mesh()
    problem = FlowProblem(fluid.mesh, fluid.facet_tags, **_turek_hron_flow_options(TurekHronTag))
    problem.solve()
    one = solve_one_way(problem, fluid.facet_tags, [TurekHronTag.INTERFACE], flag.mesh, flag.facet_tags,
                        _turek_hron_material(), clamped_tags=[TurekHronTag.CLAMP],
                        solid_interface_tags=[TurekHronTag.INTERFACE])
    one_way = evaluate_at_points(one.u, np.array([[*TUREK_HRON_POINT_A, 0.0]]))[0, 1]
    # Turek-Hron: the lift on the undeformed geometry (CFD1, 1.119 N/m) is far above the coupled one
    # (FSI1, 0.764 N/m), so the one-way deflection overshoots; two-way must pull it down to ~0.82 mm
    assert two_way == pytest.approx(8.209e-4, rel=0.05)
    assert one_way > 1.5 * two_way


def test_mesh_pushed_through_the_wall_raises_inverted_element_error(meshes):
    coupled = _coupled(meshes)
    lift = fem.Function(coupled.solid_problem.V)
    lift.interpolate(lambda x: np.vstack([0 * x[0], 0.3 * (x[0] - 0.24) / 0.36]))  # tip 0.3 m up: through y = 0.41
    with pytest.raises(InvertedElementError, match="inverted cells") as caught:
        coupled.move_fluid_mesh(lift, step=3)
    assert caught.value.num_inverted > 0 and caught.value.step == 3
    coupled.reset_mesh()
    signs = np.sign(_jacobian_determinants(coupled.fluid_mesh)[:, -1])
    check_mesh_orientation(coupled.fluid_mesh, signs, "reset mesh")  # back to valid
    small = fem.Function(coupled.solid_problem.V)
    small.interpolate(lambda x: np.vstack([0 * x[0], 1e-3 * (x[0] - 0.24) / 0.36]))
    coupled.move_fluid_mesh(small)  # a 1 mm tip deflection is fine
    coupled.reset_mesh()


def test_coupling_out_of_iterations_raises_named_error(meshes):
    from cellmap.fsi.errors import SolverDivergedError

    coupled = _coupled(meshes)
    with pytest.raises(SolverDivergedError, match="coupling did not reach rtol") as caught:
        coupled.solve(rtol=1e-5, max_iterations=2)
    assert caught.value.iteration == 2 and caught.value.reason == 0
    coupled.reset_mesh()
