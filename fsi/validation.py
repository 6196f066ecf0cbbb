"""The public benchmarks of SPEC §8 run through the solver core, with their reference values and goals.

``run_benchmark(name, mesh="default") -> ValidationResult`` for ``name`` in :data:`BENCHMARKS`:

- ``dfg-2d1``: DFG 2D-1 (Schäfer & Turek 1996), steady Re = 20: c_D (goal 0.1 %), c_L (2 %), Δp (0.5 %).
- ``dfg-3d1z``: DFG 3D-1Z, steady Re = 20: c_D (1 %); c_L reported without a goal.
- ``turek-hron-csm1``: the flag under gravity, St. Venant–Kirchhoff, load stepping: u_y(A) (1 %).
- ``turek-hron-cfd1``: rigid flag, Re = 20: drag (0.5 %); lift reported.
- ``turek-hron-fsi1``: steady two-way ALE coupling: u_y(A) (3 %), drag (1 %); u_x(A), lift reported.

Mesh levels (:data:`MESH_LEVELS`): ``coarse`` is what the CI tests run, ``default`` the mesh the
``cellmap validate`` command uses (it meets every goal with margin), ``fine`` a refinement for convergence
checks. Forces come from the volume-integral (Babuška–Miller) residual, pressures and displacements from
point evaluation through the bounding-box tree.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from cellmap.core.progress import Progress, report
from cellmap.core.validation_names import BENCHMARKS, MESH_LEVEL_NAMES  # noqa: F401  (known without the solver)

# element sizes (m): at the bodies, far field, and inside the flag (Turek–Hron)
MESH_LEVELS: dict[str, dict[str, dict[str, float]]] = {
    "dfg-2d1": {"coarse": {"size_body_m": 0.005, "size_far_m": 0.04},
                "default": {"size_body_m": 0.002, "size_far_m": 0.02},
                "fine": {"size_body_m": 0.0015, "size_far_m": 0.015}},
    "dfg-3d1z": {"coarse": {"size_body_m": 0.02, "size_far_m": 0.1},
                 "default": {"size_body_m": 0.017, "size_far_m": 0.085},
                 "fine": {"size_body_m": 0.014, "size_far_m": 0.07}},
    "turek-hron-csm1": {"coarse": {"size_body_m": 0.005, "size_far_m": 0.05},
                        "default": {"size_body_m": 0.0025, "size_far_m": 0.05},
                        "fine": {"size_body_m": 0.00125, "size_far_m": 0.05}},
    "turek-hron-cfd1": {"coarse": {"size_body_m": 0.005, "size_far_m": 0.04},
                        "default": {"size_body_m": 0.0025, "size_far_m": 0.03},
                        "fine": {"size_body_m": 0.00125, "size_far_m": 0.02}},
    "turek-hron-fsi1": {"coarse": {"size_body_m": 0.005, "size_far_m": 0.04},
                        "default": {"size_body_m": 0.0025, "size_far_m": 0.03},
                        "fine": {"size_body_m": 0.00125, "size_far_m": 0.02}},
}


@dataclass(frozen=True)
class Quantity:
    """One computed benchmark quantity against its reference.

    ``tolerance_rel`` is the issue's goal (relative), or None when the quantity is reported only.
    """

    name: str
    unit: str
    value: float
    reference: float
    tolerance_rel: float | None = None

    @property
    def rel_error(self) -> float:
        return (self.value - self.reference) / abs(self.reference)

    @property
    def passed(self) -> bool | None:
        return None if self.tolerance_rel is None else bool(abs(self.rel_error) <= self.tolerance_rel)


@dataclass(frozen=True)
class ValidationResult:
    """The outcome of one benchmark run."""

    name: str
    mesh: str
    quantities: tuple[Quantity, ...]
    num_dofs: int
    wall_time_s: float
    details: dict = field(default_factory=dict)

    @property
    def passed(self) -> bool:
        return all(q.passed is not False for q in self.quantities)

    def quantity(self, name: str) -> Quantity:
        for q in self.quantities:
            if q.name == name:
                return q
        raise KeyError(f"{self.name} has no quantity {name!r}; it has {[q.name for q in self.quantities]}")

    def to_dict(self) -> dict:
        return {
            "benchmark": self.name, "mesh": self.mesh, "num_dofs": self.num_dofs,
            "wall_time_s": self.wall_time_s, "passed": self.passed, "details": self.details,
            "quantities": [{**asdict(q), "rel_error": q.rel_error, "passed": q.passed} for q in self.quantities],
        }

    def to_text(self) -> str:
        lines = [f"{self.name} (mesh {self.mesh}): {self.num_dofs} dof, {self.wall_time_s:.2f} s"]
        lines.append(f"  {'quantity':<14} {'computed':>15} {'reference':>15} {'rel. error':>11} {'goal':>8}")
        for q in self.quantities:
            goal = "-" if q.tolerance_rel is None else f"{100 * q.tolerance_rel:g} %"
            verdict = "" if q.passed is None else ("  ok" if q.passed else "  MISSED")
            lines.append(f"  {q.name + ' [' + q.unit + ']':<14} {q.value:>15.8g} {q.reference:>15.8g} "
                         f"{100 * q.rel_error:>9.4f} % {goal:>8}{verdict}")
        return "\n".join(lines)


def _sizes(name: str, mesh: str) -> dict[str, float]:
    if mesh not in MESH_LEVEL_NAMES:
        raise ValueError(f"mesh must be one of {', '.join(MESH_LEVEL_NAMES)}; got {mesh!r}")
    return MESH_LEVELS[name][mesh]


def _dfg_2d1(mesh: str, progress) -> ValidationResult:
    from cellmap.fsi.fluid import evaluate_at_points, solve_flow, surface_force
    from cellmap.fsi.validation_geometry import DfgTag, dfg_2d_mesh

    start = time.perf_counter()
    sizes = _sizes("dfg-2d1", mesh)
    progress("meshing")
    domain = dfg_2d_mesh(sizes["size_body_m"], sizes["size_far_m"], geometry_order=2)
    progress("solving Navier-Stokes")
    height, u_max, u_mean, diameter, rho, nu = 0.41, 0.3, 0.2, 0.1, 1.0, 1e-3
    flow = solve_flow(domain.mesh, domain.facet_tags, density_kg_m3=rho, viscosity_pa_s=rho * nu,
                      inflow=lambda x: np.vstack([4 * u_max * x[1] * (height - x[1]) / height**2, 0 * x[0]]),
                      inlet_tag=DfgTag.INLET, no_slip_tags=[DfgTag.WALLS, DfgTag.CYLINDER],
                      outlet_tag=DfgTag.OUTLET)
    force = surface_force(flow, domain.facet_tags, DfgTag.CYLINDER)
    coefficient = 2 * force / (rho * u_mean**2 * diameter)
    pressure = evaluate_at_points(flow.p, np.array([[0.15, 0.2, 0.0], [0.25, 0.2, 0.0]]))[:, 0]
    quantities = (
        Quantity("c_D", "1", float(coefficient[0]), 5.57953523384, 1e-3),
        Quantity("c_L", "1", float(coefficient[1]), 0.010618948146, 2e-2),
        Quantity("delta_p", "Pa", float(pressure[0] - pressure[1]), 0.11752016697, 5e-3),
    )
    return ValidationResult("dfg-2d1", mesh, quantities, flow.num_dofs, time.perf_counter() - start,
                            {"newton_iterations": flow.newton_iterations, **sizes})


def _dfg_3d1z(mesh: str, progress) -> ValidationResult:
    from cellmap.fsi.fluid import solve_flow, surface_force
    from cellmap.fsi.validation_geometry import DfgTag, dfg_3d_mesh

    start = time.perf_counter()
    sizes = _sizes("dfg-3d1z", mesh)
    progress("meshing")
    domain = dfg_3d_mesh(sizes["size_body_m"], sizes["size_far_m"], geometry_order=2)
    progress("solving Navier-Stokes")
    h, u_max, u_mean, diameter, rho, nu = 0.41, 0.45, 0.2, 0.1, 1.0, 1e-3

    def inflow(x):
        return np.vstack([16 * u_max * x[1] * x[2] * (h - x[1]) * (h - x[2]) / h**4, 0 * x[0], 0 * x[0]])

    flow = solve_flow(domain.mesh, domain.facet_tags, density_kg_m3=rho, viscosity_pa_s=rho * nu, inflow=inflow,
                      inlet_tag=DfgTag.INLET, no_slip_tags=[DfgTag.WALLS, DfgTag.CYLINDER],
                      outlet_tag=DfgTag.OUTLET)
    force = surface_force(flow, domain.facet_tags, DfgTag.CYLINDER)
    coefficient = 2 * force / (rho * u_mean**2 * diameter * h)
    quantities = (
        Quantity("c_D", "1", float(coefficient[0]), 6.18533, 1e-2),
        Quantity("c_L", "1", float(coefficient[1]), 0.009401, None),
    )
    return ValidationResult("dfg-3d1z", mesh, quantities, flow.num_dofs, time.perf_counter() - start,
                            {"newton_iterations": flow.newton_iterations, **sizes})


TUREK_HRON_SOLID = {"density_kg_m3": 1000.0, "poisson_ratio": 0.4, "shear_modulus_pa": 0.5e6}


def _turek_hron_material():
    from cellmap.fsi.solid import SolidMaterial

    mu, nu = TUREK_HRON_SOLID["shear_modulus_pa"], TUREK_HRON_SOLID["poisson_ratio"]
    return SolidMaterial("svk", young_pa=2 * mu * (1 + nu), poisson_ratio=nu,
                         density_kg_m3=TUREK_HRON_SOLID["density_kg_m3"])


def _turek_hron_flow_options(tag_enum) -> dict:
    height, u_mean = 0.41, 0.2
    return {
        "density_kg_m3": 1000.0, "viscosity_pa_s": 1000.0 * 1e-3,
        "inflow": lambda x: np.vstack([1.5 * u_mean * x[1] * (height - x[1]) / (height / 2) ** 2, 0 * x[0]]),
        "inlet_tag": tag_enum.INLET, "no_slip_tags": [tag_enum.WALLS, tag_enum.CYLINDER, tag_enum.INTERFACE],
        "outlet_tag": tag_enum.OUTLET,
    }


def _turek_hron_csm1(mesh: str, progress) -> ValidationResult:
    from cellmap.fsi.fluid import evaluate_at_points
    from cellmap.fsi.solid import solve_solid
    from cellmap.fsi.validation_geometry import TUREK_HRON_POINT_A, TurekHronTag, turek_hron_meshes

    start = time.perf_counter()
    sizes = _sizes("turek-hron-csm1", mesh)
    progress("meshing")
    _, flag = turek_hron_meshes(sizes["size_body_m"], sizes["size_far_m"], size_solid_m=sizes["size_body_m"],
                                fluid=False)
    progress("solving the solid")
    solution = solve_solid(flag.mesh, flag.facet_tags, _turek_hron_material(), clamped_tags=[TurekHronTag.CLAMP],
                           gravity_m_s2=[0.0, -2.0], load_steps=4)
    u_a = evaluate_at_points(solution.u, np.array([[*TUREK_HRON_POINT_A, 0.0]]))[0]
    quantities = (
        Quantity("u_x(A)", "m", float(u_a[0]), -7.18777e-3, None),
        Quantity("u_y(A)", "m", float(u_a[1]), -66.1029e-3, 1e-2),
    )
    return ValidationResult("turek-hron-csm1", mesh, quantities, solution.num_dofs, time.perf_counter() - start,
                            {"newton_iterations": solution.newton_iterations, "load_steps": 4,
                             "size_solid_m": sizes["size_body_m"]})


def _turek_hron_cfd1(mesh: str, progress) -> ValidationResult:
    from cellmap.fsi.fluid import solve_flow, surface_force
    from cellmap.fsi.validation_geometry import TurekHronTag, turek_hron_meshes

    start = time.perf_counter()
    sizes = _sizes("turek-hron-cfd1", mesh)
    progress("meshing")
    fluid, _ = turek_hron_meshes(sizes["size_body_m"], sizes["size_far_m"], solid=False)
    progress("solving Navier-Stokes")
    flow = solve_flow(fluid.mesh, fluid.facet_tags, **_turek_hron_flow_options(TurekHronTag))
    force = surface_force(flow, fluid.facet_tags, [TurekHronTag.CYLINDER, TurekHronTag.INTERFACE])
    quantities = (
        Quantity("drag", "N/m", float(force[0]), 14.2929, 5e-3),
        Quantity("lift", "N/m", float(force[1]), 1.11905, None),
    )
    return ValidationResult("turek-hron-cfd1", mesh, quantities, flow.num_dofs, time.perf_counter() - start,
                            {"newton_iterations": flow.newton_iterations, **sizes})


def _turek_hron_fsi1(mesh: str, progress) -> ValidationResult:
    from cellmap.fsi.coupling import SteadyFsi
    from cellmap.fsi.fluid import evaluate_at_points, surface_force
    from cellmap.fsi.validation_geometry import TUREK_HRON_POINT_A, TurekHronTag, turek_hron_meshes

    start = time.perf_counter()
    sizes = _sizes("turek-hron-fsi1", mesh)
    progress("meshing")
    fluid, flag = turek_hron_meshes(sizes["size_body_m"], sizes["size_far_m"], size_solid_m=sizes["size_body_m"])
    progress("coupling")
    coupled = SteadyFsi(fluid.mesh, fluid.facet_tags, flag.mesh, flag.facet_tags,
                        flow_options=_turek_hron_flow_options(TurekHronTag), material=_turek_hron_material(),
                        clamped_tags=[TurekHronTag.CLAMP], fluid_interface_tags=[TurekHronTag.INTERFACE],
                        solid_interface_tags=[TurekHronTag.INTERFACE])
    solution = coupled.solve(rtol=1e-5, progress=lambda i, _, change: progress(
        f"coupling iteration {i} done, {change}"))
    force = surface_force(solution.flow, fluid.facet_tags, [TurekHronTag.CYLINDER, TurekHronTag.INTERFACE])
    u_a = evaluate_at_points(solution.solid.u, np.array([[*TUREK_HRON_POINT_A, 0.0]]))[0]
    quantities = (
        Quantity("u_x(A)", "m", float(u_a[0]), 2.27e-5, None),
        Quantity("u_y(A)", "m", float(u_a[1]), 8.209e-4, 3e-2),
        Quantity("drag", "N/m", float(force[0]), 14.295, 1e-2),
        Quantity("lift", "N/m", float(force[1]), 0.7638, None),
    )
    details = {"coupling_iterations": solution.coupling_iterations,
               "coupling_residuals": [float(r) for r in solution.residual_history], "rtol": 1e-5, **sizes}
    return ValidationResult("turek-hron-fsi1", mesh, quantities, solution.num_dofs, time.perf_counter() - start,
                            details)


_RUNNERS = {"dfg-2d1": _dfg_2d1, "dfg-3d1z": _dfg_3d1z, "turek-hron-csm1": _turek_hron_csm1,
            "turek-hron-cfd1": _turek_hron_cfd1, "turek-hron-fsi1": _turek_hron_fsi1}


def run_benchmark(name: str, mesh: str = "default", progress: Progress | None = None) -> ValidationResult:
    """Run one benchmark at a mesh level and compare with its reference values.

    Parameters
    ----------
    name : str
        One of :data:`BENCHMARKS`.
    mesh : {"coarse", "default", "fine"}
    progress : cellmap.core.progress.Progress, optional
        Told of each stage as it starts: (stages finished, 0 as the number of stages is not known ahead,
        a short description: meshing, solving, coupling steps).

    Returns
    -------
    ValidationResult
        Computed values, references, relative errors, dof and wall time (mesh generation included).
    """
    if name not in _RUNNERS:
        raise ValueError(f"unknown benchmark {name!r}; expected one of {', '.join(BENCHMARKS)}")
    stages = itertools.count()
    result = _RUNNERS[name](mesh, lambda stage: report(progress, next(stages), 0, stage))
    if not all(math.isfinite(q.value) for q in result.quantities):
        raise RuntimeError(f"{name}: a computed quantity is not finite: {result.quantities}")
    return result
