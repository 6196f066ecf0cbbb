"""Dimensional analysis of the pair data (issue 12): for one shape ratio h/r, ψ depends on d/r, α and the cell
Reynolds number Re = ρ·γ̇·r²/μ only (one-way coupling, linear elastic cell). Two scenes with the same groups,
different sizes and flows, give the same ψ; the same flow on another size (another Re) does not, except in the
Stokes limit, where ψ depends on no Re at all. The flow box is sized in units of r (SPEC §6's 200 × 200 × 75 µm
for 10 µm cells) and so is the mesh."""

import pytest

import cellmap.fsi.jit  # noqa: F401  (first)
from cellmap.fsi.problem import Cell, CellShape, Fidelity, FlowBox, Inflow, MeshLevel, Scene
from cellmap.fsi.scene import simulate

pytestmark = pytest.mark.slow

SOURCE_STRESS_PA = 14.8  # the source study's flow at 10 µm cells (Re about 3)


def _pair_psi(radius_um: float, wall_shear_stress_pa: float, fidelity: str = "ns/linear/one-way") -> list[float]:
    """ψ_Mis of an aligned pair of hemispheres 2.5 radii apart, the scene scaled with the radius (2D)."""
    s = radius_um / 10.0
    shape = CellShape(footprint_radius_um=radius_um, height_um=radius_um, name="hemisphere")
    scene = Scene(cells=(Cell(0.0, 0.0, shape), Cell(2.5 * radius_um, 0.0, shape)), dim=2,
                  box=FlowBox(200.0 * s, 200.0 * s, 75.0 * s), inflow=Inflow("wall-shear-stress", wall_shear_stress_pa),
                  fidelity=Fidelity.parse(fidelity), mesh=MeshLevel("default, scaled", 1.0 * s, 10.0 * s))
    return [c["psi_mis"] for c in simulate(scene, progress=False)["cells"]]


def test_same_reynolds_number_same_psi_at_twice_the_size():
    small = _pair_psi(10.0, SOURCE_STRESS_PA)
    # Re ∝ γ̇ r² and γ̇ = τ/μ: twice the radius at a quarter of the stress is the same Re
    large = _pair_psi(20.0, SOURCE_STRESS_PA / 4.0)
    assert large == pytest.approx(small, abs=1e-3)  # measured 2.5e-5 and 7e-5 (mesh-to-mesh scatter)
    other_re = _pair_psi(20.0, SOURCE_STRESS_PA)  # the same stress on twice the size: Re × 4
    assert max(abs(a - b) for a, b in zip(other_re, small)) > 0.05  # measured 0.12 for the posterior cell


def test_the_stokes_limit_depends_on_no_reynolds_number():
    small = _pair_psi(10.0, SOURCE_STRESS_PA, "stokes/linear/one-way")
    large = _pair_psi(20.0, SOURCE_STRESS_PA, "stokes/linear/one-way")  # Re × 4, yet the same ψ
    assert large == pytest.approx(small, abs=1e-3)  # measured 1.2e-4
    assert small[0] == pytest.approx(small[1], abs=2e-3)  # creeping flow: fore-aft symmetric (SPEC §7)
