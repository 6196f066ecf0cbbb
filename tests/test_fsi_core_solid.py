"""Solid rungs against exact solutions: the thick-walled cylinder (Lamé) in plane strain.

The quarter annulus a <= r <= b under internal pressure, with roller symmetry on x = 0 and y = 0, has
closed-form solutions: linear elastic (any ν, including the incompressible limit) and, for the
incompressible Neo-Hookean solid, r² = R² + c with the pressure given by an integral of c. A locking
formulation would stiffen as ν -> 0.5; these tests show the displacement converging to the incompressible
answer and the volume change vanishing.
"""

import dolfinx_solver  # noqa: F401
import numpy as np
import pytest
from scipy import integrate, optimize

from cellmap.fsi.fluid import evaluate_at_points
from cellmap.fsi.solid import (SolidMaterial, SolidProblem, max_displacement_m, solve_solid, stress_function,
                       volume_change)
from cellmap.fsi.geometry import gmsh_session
from cellmap.fsi.validation_geometry import _to_dolfinx

INNER_M, OUTER_M = 1.0, 2.0
INNER, OUTER, X0, Y0 = 1, 2, 3, 4


def quarter_annulus(size_m: float):
    import gmsh

    with gmsh_session() as model:
        occ = model.occ
        outer = occ.addDisk(0, 0, 0, OUTER_M, OUTER_M)
        inner = occ.addDisk(0, 0, 0, INNER_M, INNER_M)
        box = occ.addRectangle(0, 0, 0, 3, 3)
        ring, _ = occ.cut([(2, outer)], [(2, inner)])
        quarter, _ = occ.intersect(ring, [(2, box)])
        occ.synchronize()
        groups = {INNER: [], OUTER: [], X0: [], Y0: []}
        for _, curve in model.getEntities(1):
            cx, cy, _ = occ.getCenterOfMass(1, curve)
            r = np.hypot(cx, cy)
            if abs(cx) < 1e-8:
                groups[X0].append(curve)
            elif abs(cy) < 1e-8:
                groups[Y0].append(curve)
            elif r < 0.5 * (INNER_M + OUTER_M):
                groups[INNER].append(curve)
            else:
                groups[OUTER].append(curve)
        model.addPhysicalGroup(2, [s for _, s in quarter], 1)
        for tag, curves in groups.items():
            model.addPhysicalGroup(1, curves, tag)
        gmsh.option.setNumber("Mesh.MeshSizeMax", size_m)
        gmsh.option.setNumber("Mesh.MeshSizeMin", size_m)
        model.mesh.generate(2)
        model.mesh.setOrder(2)
        return _to_dolfinx(model, 2)


def lame_radial_displacement(r, pressure_pa, young_pa, nu):
    """Plane-strain Lamé solution u_r(r) of a thick cylinder under internal pressure."""
    a, b = INNER_M, OUTER_M
    factor = (1 + nu) * pressure_pa * a**2 / (young_pa * (b**2 - a**2))
    return factor * ((1 - 2 * nu) * r + b**2 / r)


def neo_hookean_inner_displacement(pressure_pa, shear_pa):
    """Incompressible Neo-Hookean cylinder: u_r(a) from p = ∫ μ(λ² − λ⁻²)/r dr with r² = R² + c."""

    def pressure_of(c):
        def integrand(r):
            stretch2 = r**2 / (r**2 - c)
            return shear_pa * (stretch2 - 1 / stretch2) / r

        return integrate.quad(integrand, np.sqrt(INNER_M**2 + c), np.sqrt(OUTER_M**2 + c))[0]

    c = optimize.brentq(lambda c: pressure_of(c) - pressure_pa, 0.0, 3.0, xtol=1e-14)
    return np.sqrt(INNER_M**2 + c) - INNER_M


def radial_at(solution, radii):
    points = np.array([[r / np.sqrt(2), r / np.sqrt(2), 0.0] for r in radii])
    values = evaluate_at_points(solution.u, points)
    return values @ np.array([1, 1]) / np.sqrt(2)


@pytest.fixture(scope="module")
def annulus():
    return quarter_annulus(0.12)


@pytest.mark.slow
@pytest.mark.parametrize("nu", [0.3, 0.49, 0.4999, 0.5])
def test_linear_mixed_matches_lame_without_locking(annulus, nu):
    young, pressure = 1.0e4, 10.0
    material = SolidMaterial("linear", young_pa=young, poisson_ratio=nu)
    solution = solve_solid(annulus.mesh, annulus.facet_tags, material, symmetry_tags=[X0, Y0],
                           pressure={INNER: pressure})
    radii = np.array([1.0, 1.25, 1.5, 2.0])
    computed = radial_at(solution, radii)
    exact = lame_radial_displacement(radii, pressure, young, nu)
    assert np.max(np.abs(computed - exact) / exact) < 2e-4
    if nu == 0.5:
        assert abs(volume_change(solution)) < 1e-9


@pytest.mark.slow
@pytest.mark.parametrize("nu", [0.49, 0.4999, 0.5])
def test_neo_hookean_mixed_large_strain_incompressible_limit(annulus, nu):
    young = 3.0e4  # shear modulus 1e4 Pa at nu = 0.5
    material = SolidMaterial("neo-hookean", young_pa=young, poisson_ratio=nu)
    pressure = 0.4 * material.shear_modulus_pa  # large strain: u_r(a)/a about 0.3
    solution = solve_solid(annulus.mesh, annulus.facet_tags, material, symmetry_tags=[X0, Y0],
                           pressure={INNER: pressure}, load_steps=4)
    computed = radial_at(solution, [INNER_M])[0]
    exact = neo_hookean_inner_displacement(pressure, material.shear_modulus_pa)
    assert exact > 0.2 * INNER_M
    # converges to the incompressible answer as nu -> 0.5 (no locking: the solution does not shrink)
    tolerance = {0.49: 3e-2, 0.4999: 1e-3, 0.5: 2e-4}[nu]
    assert abs(computed - exact) / exact < tolerance
    limit = {0.49: 1e-2, 0.4999: 1e-4, 0.5: 1e-10}[nu]
    assert abs(volume_change(solution)) < limit


@pytest.mark.slow
def test_small_load_neo_hookean_agrees_with_linear(annulus):
    material_nh = SolidMaterial("neo-hookean", young_pa=3e4, poisson_ratio=0.5)
    material_lin = SolidMaterial("linear", young_pa=3e4, poisson_ratio=0.5)
    kwargs = dict(symmetry_tags=[X0, Y0], pressure={INNER: 1e-3 * 1e4})
    nh = solve_solid(annulus.mesh, annulus.facet_tags, material_nh, **kwargs)
    lin = solve_solid(annulus.mesh, annulus.facet_tags, material_lin, **kwargs)
    assert max_displacement_m(nh) == pytest.approx(max_displacement_m(lin), rel=2e-3)


@pytest.mark.slow
def test_stress_post_processing_matches_lame(annulus):
    young, nu, pressure = 1e4, 0.3, 10.0
    material = SolidMaterial("linear", young_pa=young, poisson_ratio=nu)
    solution = solve_solid(annulus.mesh, annulus.facet_tags, material, symmetry_tags=[X0, Y0],
                           pressure={INNER: pressure})
    sigma = stress_function(solution, "cauchy", degree=1)
    r = 1.5
    point = np.array([[r, 1e-9, 0.0]])  # on the x axis: sigma_xx = sigma_rr, sigma_yy = sigma_tt
    values = evaluate_at_points(sigma, point)[0].reshape(3, 3)
    a, b = INNER_M, OUTER_M
    k = pressure * a**2 / (b**2 - a**2)
    sigma_rr, sigma_tt = k * (1 - b**2 / r**2), k * (1 + b**2 / r**2)
    assert values[0, 0] == pytest.approx(sigma_rr, rel=1e-2)
    assert values[1, 1] == pytest.approx(sigma_tt, rel=1e-2)
    assert values[2, 2] == pytest.approx(nu * (sigma_rr + sigma_tt), rel=1e-2)  # plane strain
    mises = evaluate_at_points(stress_function(solution, "von_mises"), point)[0, 0]
    s = np.array([sigma_rr, sigma_tt, nu * (sigma_rr + sigma_tt)])
    expected = np.sqrt(0.5 * ((s[0] - s[1]) ** 2 + (s[1] - s[2]) ** 2 + (s[2] - s[0]) ** 2))
    assert mises == pytest.approx(expected, rel=1e-2)


def test_material_validation():
    with pytest.raises(ValueError, match="poisson_ratio"):
        SolidMaterial("svk", young_pa=1e3, poisson_ratio=0.5)
    with pytest.raises(ValueError, match="solid model"):
        SolidMaterial("rubber", young_pa=1e3, poisson_ratio=0.3)
    with pytest.raises(ValueError, match="young_pa"):
        SolidMaterial("linear", young_pa=0.0, poisson_ratio=0.3)


def test_unconstrained_solid_is_rejected(annulus):
    with pytest.raises(ValueError, match="bonded boundary"):
        SolidProblem(annulus.mesh, annulus.facet_tags, SolidMaterial("linear", 1e3, 0.3))


def _unit_box_with_tags(dim):
    from dolfinx import mesh as dmesh
    from mpi4py import MPI

    if dim == 2:
        msh = dmesh.create_unit_square(MPI.COMM_WORLD, 2, 2)
    else:
        msh = dmesh.create_unit_cube(MPI.COMM_WORLD, 2, 2, 2)
    fdim = dim - 1
    facets, values = [], []
    for axis in range(dim):
        for tag, where in ((1 + axis, 0.0), (11 + axis, 1.0)):
            found = dmesh.locate_entities_boundary(msh, fdim, lambda x, a=axis, w=where: np.isclose(x[a], w))
            facets.append(found)
            values.append(np.full(len(found), tag, dtype=np.int32))
    facets, values = np.concatenate(facets), np.concatenate(values)
    order = np.argsort(facets)
    return msh, dmesh.meshtags(msh, fdim, facets[order], values[order])


@pytest.mark.parametrize("dim", [2, 3])
def test_incompressible_neo_hookean_uniaxial_stretch_is_exact(dim):
    """Homogeneous stretch along the last axis under a dead nominal traction P (exact for any mesh).

    3D (free lateral faces): P = mu (l - l^-2); 2D plane strain: P = mu (l - l^-3).
    """
    mu, nominal_pa = 1e3, 600.0
    msh, tags = _unit_box_with_tags(dim)
    material = SolidMaterial("neo-hookean", young_pa=3 * mu, poisson_ratio=0.5)
    top = 10 + dim
    traction = np.zeros(dim)
    traction[-1] = nominal_pa
    solution = solve_solid(msh, tags, material, symmetry_tags=list(range(1, dim + 1)), traction={top: traction},
                           load_steps=3)
    power = 2 if dim == 3 else 3
    stretch = optimize.brentq(lambda s: mu * (s - s ** (-power)) - nominal_pa, 1.0, 3.0, xtol=1e-14)
    corner = evaluate_at_points(solution.u, np.ones((1, 3)) if dim == 3 else np.array([[1.0, 1.0, 0.0]]))[0]
    assert corner[-1] == pytest.approx(stretch - 1, rel=1e-8)
    lateral = 1 / np.sqrt(stretch) - 1 if dim == 3 else 1 / stretch - 1
    np.testing.assert_allclose(corner[:-1], lateral, rtol=1e-8)
    assert abs(volume_change(solution)) < 1e-10
    centre = np.array([[0.5, 0.5, 0.5 if dim == 3 else 0.0]])
    sigma = evaluate_at_points(stress_function(solution, "cauchy"), centre)[0].reshape(3, 3)
    assert sigma[dim - 1, dim - 1] == pytest.approx(nominal_pa * stretch, rel=1e-8)  # Cauchy = P * l
