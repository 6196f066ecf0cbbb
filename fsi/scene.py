"""Solve a scene of cells in the flow box: flow, cell stress, measurands per cell and ψ (SPEC §3, §6).

Order of work (as in the dolfinx demos): mesh (:mod:`cellmap.fsi.geometry`) → flow on the fluid submesh around the
undeformed cells (:mod:`cellmap.fsi.fluid`) → the fluid traction loads the cells on the solid submesh, bonded on
their footprints (:mod:`cellmap.fsi.solid`; two-way coupling via :mod:`cellmap.fsi.coupling`) → measurands per cell
→ ψ from single-cell reference runs of each cell at its own position, same flow, same mesh level.

Units: the solver runs in a scaled system, lengths in µm, velocities in µm/s, displacements in µm, stresses
in Pa, viscosity in Pa·s and density in Pa·s²/µm² (= kg/m³ × 1e-12, passed as the solvers' ``density_kg_m3``,
whose names give SI units: see :mod:`cellmap.fsi.fluid`). Element sizes are then of order one and the residuals of
order the physical loads, which keeps MUMPS and the Newton tolerances well conditioned. Every number
leaves this module in SI with the unit in its key; the fields of a :class:`SceneSolution` are named in the
scaled units (``velocity_um_s``, ``displacement_um``; :mod:`cellmap.fsi.render` writes them in SI).

Examples
--------
>>> from cellmap.fsi.problem import Cell, Scene, MeshLevel
>>> result = simulate(Scene(cells=(Cell(0, 0), Cell(25, 0)), dim=2))   # doctest: +SKIP
>>> result["cells"][1]["psi_mis"] < 1                                    # doctest: +SKIP
True
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from cellmap.core.progress import Progress, report
from cellmap.core.scene import ParameterError
from cellmap.fsi.errors import FsiError
from cellmap.fsi.geometry import CellMesh, Tag, build_cell_mesh
from cellmap.fsi.problem import Cell, Scene

UM = 1e-6
#: Density in the scaled system per kg/m³ (Pa·s²/µm²).
DENSITY_SCALE = 1e-12
#: Height above the substrate at which σ_zz is read at AP and BP (µm): 1 nm.
BELT_HEIGHT_UM = 1e-3

#: Measurands whose ratio to the single-cell reference is reported as ψ, and the ψ key of each.
PSI_KEYS = {
    "mises_surface_integral": "psi_mis",
    "sigma_zz_ap_pa": "psi_sz_ap",
    "sigma_zz_bp_pa": "psi_sz_bp",
    "drag": "psi_drag",
    "lift": "psi_lift",
    "torque": "psi_torque",
    "wall_shear_stress_mean_pa": "psi_wall_shear_stress",
    "displacement_max_m": "psi_displacement_max",
}


def unit_keys(dim: int) -> dict[str, str]:
    """JSON keys (with units) of the extensive measurands: 2D values are per metre of depth."""
    if dim == 3:
        return {"mises_surface_integral": "mises_surface_integral_pa_m2", "drag": "drag_n", "lift": "lift_n",
                "torque": "torque_n_m"}
    return {"mises_surface_integral": "mises_surface_integral_pa_m", "drag": "drag_n_per_m",
            "lift": "lift_n_per_m", "torque": "torque_n_m_per_m"}


@dataclasses.dataclass
class SceneSolution:
    """One solved scene (no ψ): measurands per cell, run facts, and the fields for output."""

    scene: Scene
    measurands: list[dict[str, float]]
    run: dict[str, Any]
    cell_mesh: CellMesh | None = None
    fields: dict[str, Any] = dataclasses.field(default_factory=dict)


def _inflow_profile(scene: Scene):
    """Inlet velocity x -> (gdim, n) in µm/s: the developed free-slip-top profile (SPEC §6)."""
    u_mean_um_s = scene.inflow.mean_velocity_m_s(scene.box, scene.fluid) / UM
    height = scene.box.height_um
    gdim = scene.dim

    def profile(x: np.ndarray) -> np.ndarray:
        s = x[gdim - 1] / height
        values = np.zeros((gdim, x.shape[1]))
        values[0] = 1.5 * u_mean_um_s * (2.0 * s - s * s)
        return values

    return profile


def flow_options(scene: Scene, num_cells: int) -> dict[str, Any]:
    """Keywords of :class:`cellmap.fsi.fluid.FlowProblem` for the scene, in the scaled units (see module docstring)."""
    free_slip = [int(Tag.TOP)] + ([int(Tag.SIDE_Y0), int(Tag.SIDE_Y1)] if scene.dim == 3 else [])
    no_slip = [int(Tag.SUBSTRATE)] + [int(Tag.INTERFACE) + i for i in range(num_cells)]
    return dict(density_kg_m3=scene.fluid.density_kg_m3 * DENSITY_SCALE,  # scaled: Pa·s²/µm²
                viscosity_pa_s=scene.fluid.viscosity_pa_s, inflow=_inflow_profile(scene),
                inlet_tag=int(Tag.INLET), no_slip_tags=no_slip, free_slip_tags=free_slip,
                outlet_tag=int(Tag.OUTLET), stokes=scene.fidelity.flow == "stokes",
                # ψ is settled to ~1e-11 at this Newton tolerance; 1e-10 costs one more factorization
                petsc_options={"snes_rtol": 1e-8})


def solve_flow_around_cells(scene: Scene, cell_mesh: CellMesh):
    """Steady flow on the fluid submesh around the undeformed cells (scaled units).

    Returns
    -------
    (cellmap.fsi.fluid.FlowProblem, cellmap.fsi.fluid.FlowSolution, cellmap.fsi.geometry.SubMesh)
    """
    from cellmap.fsi.fluid import FlowProblem

    fluid_sub = cell_mesh.fluid_submesh()
    problem = FlowProblem(fluid_sub.mesh, fluid_sub.facet_tags, **flow_options(scene, len(cell_mesh.cells)))
    return problem, problem.solve(), fluid_sub


def flow_measurands(scene: Scene, cell_mesh: CellMesh, flow, fluid_sub) -> list[dict[str, float]]:
    """Drag, lift, torque and mean wall shear stress of every cell (SI, keys with units)."""
    import ufl
    from dolfinx import fem
    from mpi4py import MPI

    from cellmap.fsi.fluid import fluid_stress, surface_force, wall_shear_stress

    dim = scene.dim
    keys = unit_keys(dim)
    force_scale = UM ** (dim - 1)  # Pa·µm^(d-1) -> N (3D) or N/m (2D)
    torque_scale = UM**dim  # Pa·µm^d -> N·m (3D) or N·m/m (2D)
    msh = fluid_sub.mesh
    sigma = fluid_stress(flow)
    n = ufl.FacetNormal(msh)  # outward of the fluid: the traction on the cell is -σ n
    x = ufl.SpatialCoordinate(msh)
    ds = ufl.Measure("ds", domain=msh, subdomain_data=fluid_sub.facet_tags)
    rows = []
    for i, cell in enumerate(cell_mesh.cells):
        tag = int(Tag.INTERFACE) + i
        force = surface_force(flow, fluid_sub.facet_tags, tag, method="volume")
        traction = -ufl.dot(sigma, n)
        # torque about the footprint centre, component along y (the axis normal to the x–z section)
        rx = x[0] - cell.x_um
        rz = x[dim - 1]
        torque_form = fem.form((rz * traction[0] - rx * traction[dim - 1]) * ds(tag))
        torque = msh.comm.allreduce(fem.assemble_scalar(torque_form), op=MPI.SUM)
        rows.append({
            keys["drag"]: float(force[0]) * force_scale,
            keys["lift"]: float(force[dim - 1]) * force_scale,
            keys["torque"]: float(torque) * torque_scale,
            "wall_shear_stress_mean_pa": wall_shear_stress(flow, fluid_sub.facet_tags, tag),
        })
    return rows


def _solid_material(scene: Scene):
    from cellmap.fsi.solid import SolidMaterial

    return SolidMaterial(scene.fidelity.solid, scene.material.young_pa, scene.material.poisson_ratio)


def belt_points_um(scene: Scene, cell: Cell, inset_um: float = BELT_HEIGHT_UM) -> np.ndarray:
    """AP and BP of ``cell`` (rows), 1 nm above the substrate and ``inset_um`` inside its surface (µm)."""
    half = cell.shape.half_width_at_um(BELT_HEIGHT_UM) - inset_um
    ap = [cell.x_um - half, cell.y_um, BELT_HEIGHT_UM]
    bp = [cell.x_um + half, cell.y_um, BELT_HEIGHT_UM]
    points = np.array([ap, bp])
    if scene.dim == 2:
        points = np.column_stack([points[:, 0], points[:, 2], np.zeros(2)])
    return points


def solid_measurands(scene: Scene, cell_mesh: CellMesh, solid_sub, solution) -> list[dict[str, float]]:
    """σ_zz at AP and BP, von Mises over the wetted surface, max displacement, volume change (SI)."""
    import ufl
    from dolfinx import fem
    from mpi4py import MPI

    from cellmap.fsi.fluid import evaluate_at_points
    from cellmap.fsi.solid import integrate_over_facets, stress_function, von_mises

    dim = scene.dim
    keys = unit_keys(dim)
    msh = solid_sub.mesh
    comm = msh.comm
    stress = stress_function(solution, "cauchy", degree=1)
    zz = 8 if dim == 3 else 4  # the physical z is mesh axis dim-1; stress is 3x3 row-major
    mises = von_mises(solution)
    u = solution.u
    if scene.fidelity.solid == "linear":
        dilatation = ufl.div(u)
    else:
        dilatation = ufl.det(ufl.Identity(dim) + ufl.grad(u)) - 1.0
    dx = ufl.Measure("dx", domain=msh, subdomain_data=solid_sub.cell_tags)
    bs = u.function_space.dofmap.index_map_bs
    values = u.x.array.reshape(-1, bs)
    tdim = msh.topology.dim
    rows = []
    for i, cell in enumerate(cell_mesh.cells):
        # the faceted surface lies inside the true one: step inwards until the points are in the mesh
        for inset in BELT_HEIGHT_UM * 2.0 ** np.arange(14):
            points = belt_points_um(scene, cell, inset)
            sigma = evaluate_at_points(stress, points)
            if not np.isnan(sigma).any():
                break
        else:
            raise RuntimeError(f"AP/BP of cell {i} at {points.tolist()} µm lie outside the cell mesh")
        volume = comm.allreduce(fem.assemble_scalar(fem.form(1.0 * dx(int(Tag.CELL) + i))), op=MPI.SUM)
        change = comm.allreduce(fem.assemble_scalar(fem.form(dilatation * dx(int(Tag.CELL) + i))), op=MPI.SUM)
        dofs = fem.locate_dofs_topological(u.function_space, tdim, solid_sub.cell_tags.find(int(Tag.CELL) + i))
        local = float(np.max(np.linalg.norm(values[dofs], axis=1))) if len(dofs) else 0.0
        rows.append({
            "sigma_zz_ap_pa": float(sigma[0, zz]),
            "sigma_zz_bp_pa": float(sigma[1, zz]),
            keys["mises_surface_integral"]: integrate_over_facets(
                solution, mises, solid_sub.facet_tags, int(Tag.INTERFACE) + i) * UM ** (dim - 1),
            "displacement_max_m": comm.allreduce(local, op=MPI.MAX) * UM,
            "volume_change_rel": float(change / volume),
        })
    return rows


#: Where steady two-way coupling was measured to converge (examples/repro_11_solver_limits.py: the 2D aligned
#: hemisphere pair at d = 25 µm, default mesh, Neo-Hookean): down to E = 625 Pa at 0.2 m/s at 10 µm (at
#: 312.5 Pa the moved fluid mesh inverts) and up to 1.6 m/s at E = 10 kPa (at 3.2 m/s the Neo-Hookean Newton
#: solve diverges).
TWO_WAY_LOWEST_YOUNG_PA_AT_0_2_M_S = 625.0
TWO_WAY_HIGHEST_VELOCITY_M_S_AT_10_KPA = 1.6


def two_way_failure_message(scene: Scene, exc: Exception) -> str:
    """One line: the two-way solve failed at this load, why, and the measured convergence limit."""
    top = scene.inflow.velocity_at_height_m_s(max(c.shape.height_um for c in scene.cells), scene.box, scene.fluid)
    at10 = scene.inflow.velocity_at_height_m_s(10.0, scene.box, scene.fluid)
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return (f"two-way coupling failed at E = {scene.material.young_pa:g} Pa and {at10:.3g} m/s at 10 µm "
            f"({top:.3g} m/s at the cell top): {first}; beyond the measured limit of two-way coupling (2D pair, "
            f"default mesh: E >= {TWO_WAY_LOWEST_YOUNG_PA_AT_0_2_M_S:g} Pa at 0.2 m/s, velocity <= "
            f"{TWO_WAY_HIGHEST_VELOCITY_M_S_AT_10_KPA:g} m/s at 10 kPa); use a stiffer cell, a smaller load or "
            f"one-way coupling")


def solve_scene(scene: Scene, *, keep_fields: bool = False, comm=None) -> SceneSolution:
    """Solve one scene at its fidelity rung: measurands of every cell, no ψ.

    One-way coupling: the flow around the undeformed cells, whose traction loads the cells (bonded on
    their footprints). Two-way: :func:`cellmap.fsi.coupling.solve_two_way` iterates flow and solid on the moved
    fluid mesh to a relative tolerance of 1e-5.

    Parameters
    ----------
    scene : Scene
    keep_fields : bool
        Keep the mesh and the solution fields (for ``--vtk`` and ``--render``).
    comm : mpi4py communicator, optional

    Returns
    -------
    SceneSolution
    """
    started = time.perf_counter()
    cell_mesh = build_cell_mesh(scene, comm=comm)
    fid = scene.fidelity
    solid_sub = cell_mesh.solid_submesh()
    material = _solid_material(scene)
    clamped = [int(Tag.FOOTPRINT) + i for i in range(len(cell_mesh.cells))]
    interfaces = [int(Tag.INTERFACE) + i for i in range(len(cell_mesh.cells))]
    coupling_iterations = 0
    if fid.coupling == "one-way":
        from cellmap.fsi.coupling import solve_one_way

        flow_problem, flow, fluid_sub = solve_flow_around_cells(scene, cell_mesh)
        # the consistent nodal reactions of the fluid on the interface load the cells
        solid = solve_one_way(flow_problem, fluid_sub.facet_tags, interfaces, solid_sub.mesh, solid_sub.facet_tags,
                              material, clamped_tags=clamped, solid_interface_tags=interfaces)
        flow_time, solid_time = flow.wall_time_s, solid.wall_time_s
    else:
        from cellmap.fsi.coupling import SteadyFsi

        fluid_sub = cell_mesh.fluid_submesh()
        fsi = SteadyFsi(fluid_sub.mesh, fluid_sub.facet_tags, solid_sub.mesh, solid_sub.facet_tags,
                        flow_options=flow_options(scene, len(cell_mesh.cells)), material=material,
                        clamped_tags=clamped, fluid_interface_tags=interfaces, solid_interface_tags=interfaces)
        try:
            coupled = fsi.solve(rtol=1e-5)  # the fluid mesh stays deformed: forces on the deformed cells
        except FsiError as exc:  # name the load and the measured limit, keep the error's type and facts
            exc.args = (two_way_failure_message(scene, exc),)
            raise
        flow, solid = coupled.flow, coupled.solid
        flow_time, solid_time = coupled.wall_time_s, 0.0
        coupling_iterations = coupled.coupling_iterations
    flow.u.name, solid.u.name = "velocity_um_s", "displacement_um"  # the solvers name them in SI
    fluid_rows = flow_measurands(scene, cell_mesh, flow, fluid_sub)
    solid_rows = solid_measurands(scene, cell_mesh, solid_sub, solid)
    measurands = [f | s for f, s in zip(fluid_rows, solid_rows)]
    run = {
        "fidelity": fid.name,
        "dim": scene.dim,
        "mesh": scene.mesh.name,
        "cell_size_um": scene.mesh.cell_size_um,
        "far_size_um": scene.mesh.far_size_um,
        "mesh_elements": cell_mesh.num_cells_gmsh,
        "fluid_dofs": flow.num_dofs,
        "solid_dofs": solid.num_dofs,
        "newton_iterations_fluid": flow.newton_iterations,
        "newton_iterations_solid": solid.newton_iterations,
        "coupling_iterations": coupling_iterations,
        "mesh_time_s": cell_mesh.mesh_time_s,
        "flow_time_s": flow_time,
        "solid_time_s": solid_time,
        "wall_time_s": time.perf_counter() - started,
        "mpi_processes": cell_mesh.mesh.comm.size,
    }
    fields = {"flow": flow, "fluid_sub": fluid_sub, "solid": solid, "solid_sub": solid_sub} if keep_fields else {}
    return SceneSolution(scene, measurands, run, cell_mesh if keep_fields else None, fields)


def _psi(value: float, reference: float) -> float:
    return float(value / reference) if reference != 0 and math.isfinite(reference) else math.nan


def psi_table(scene: Scene, solution: SceneSolution, references: list[SceneSolution]) -> list[dict[str, Any]]:
    """Rows of the ``cells`` list: id, position in the scene's frame, ψ of each measurand, measurands."""
    keys = unit_keys(scene.dim)
    rows = []
    for i, (cell, values) in enumerate(zip(scene.cells, solution.measurands)):
        alone = references[i].measurands[0]
        row: dict[str, Any] = {"id": i, "x_um": cell.x_um, "y_um": cell.y_um, "shape": cell.shape.name}
        for measurand, psi_key in PSI_KEYS.items():
            key = keys.get(measurand, measurand)
            row[psi_key] = _psi(values[key], alone[key])
        row.update(values)
        row.update({f"{k}_alone": v for k, v in alone.items()})
        rows.append(row)
    return rows


@dataclasses.dataclass(frozen=True)
class References:
    """The single-cell reference solution of every cell of a scene (ψ's denominators).

    ``per_cell[i]`` is the reference of cell ``i``; ``solved`` the distinct scenes that were solved for them
    (none for a lone cell, which is its own reference).
    """

    per_cell: tuple[SceneSolution, ...]
    solved: tuple[SceneSolution, ...]

    @property
    def wall_time_s(self) -> float:
        return float(sum(r.run["wall_time_s"] for r in self.solved))


def solve_references(scene: Scene, main: SceneSolution, *, comm=None,
                     done: Callable[[], None] = lambda: None) -> References:
    """Solve the reference scene of each cell (:meth:`cellmap.fsi.problem.Scene.reference_scene`), identical ones once.

    A lone cell is its own reference: ``main`` is returned for it and nothing is solved. ``done`` is called
    after each cell's reference.
    """
    if len(scene.cells) == 1:
        return References((main,), ())
    solved: dict[Scene, SceneSolution] = {}
    per_cell = []
    for i in range(len(scene.cells)):
        ref_scene = scene.reference_scene(i)
        if ref_scene not in solved:
            solved[ref_scene] = solve_scene(ref_scene, comm=comm)
        per_cell.append(solved[ref_scene])
        done()
    return References(tuple(per_cell), tuple(solved.values()))


def run_record(scene: Scene, main: SceneSolution, references: References, *, started: float) -> dict[str, Any]:
    """The ``run`` part of a :func:`simulate` result: the main run's facts, the wall times, the parameters."""
    run = dict(main.run)
    run["pair_wall_time_s"] = main.run["wall_time_s"]
    run["reference_wall_time_s"] = references.wall_time_s
    run["wall_time_s"] = time.perf_counter() - started
    run["parameters"] = _parameters(scene)
    return run


def simulate(scene: Scene, *, keep_fields: bool = False, progress: Progress | None = None,
             comm=None) -> dict[str, Any]:
    """Solve a scene and the single-cell reference run of each cell; every measurand and ψ per cell.

    Steps: :func:`solve_scene` → :func:`solve_references` → :func:`psi_table` and :func:`run_record`. The
    reference of cell ``i`` is the same scene with only that cell, at the same box position, the same flow,
    rung and mesh level. Identical references (a lone cell) are solved once. ``progress``
    (:class:`cellmap.core.progress.Progress`) is told of every finished run (the scene, then each reference).

    Returns
    -------
    dict
        ``{"cells": [{"id", "x_um", "y_um", "psi_mis", "psi_sz_ap", "psi_sz_bp", ..., <measurands>}],
        "run": {...}}`` (JSON-ready; the fields under the key ``"_solution"`` when ``keep_fields``).
    """
    from mpi4py import MPI

    comm = MPI.COMM_WORLD if comm is None else comm
    started = time.perf_counter()
    runs = 1 + (len(scene.cells) if len(scene.cells) > 1 else 0)
    finished = iter(range(1, runs + 1))

    def done() -> None:
        report(progress, next(finished), runs, "run")

    main = solve_scene(scene, keep_fields=keep_fields, comm=comm)
    done()
    references = solve_references(scene, main, comm=comm, done=done)
    result: dict[str, Any] = {"cells": psi_table(scene, main, list(references.per_cell)),
                              "run": run_record(scene, main, references, started=started)}
    if keep_fields:
        result["_solution"] = main
    return result


def _parameters(scene: Scene) -> dict[str, Any]:
    """The resolved physical parameters, SI, with the inflow as given and converted."""
    box, fluid, inflow = scene.box, scene.fluid, scene.inflow
    return {
        "inflow_given": inflow.given,
        "inflow_value": inflow.value,
        "inflow_height_um": inflow.height_um,
        "velocity_mean_m_s": inflow.mean_velocity_m_s(box, fluid),
        "velocity_at_10um_m_s": inflow.velocity_at_height_m_s(10.0, box, fluid),
        "wall_shear_stress_pa": inflow.wall_shear_stress_pa(box, fluid),
        "density_kg_m3": fluid.density_kg_m3,
        "viscosity_pa_s": fluid.viscosity_pa_s,
        "young_pa": scene.material.young_pa,
        "poisson_ratio": scene.material.poisson_ratio,
        "box_um": [box.length_um, box.width_um, box.height_um],
        "origin_um": list(scene.origin_um) if scene.origin_um is not None else None,
        "cells_box_um": [[c.x_um, c.y_um] for c in scene.placed_cells()],
        "reference_mesh": scene.reference_mesh,
    }


def write_outputs(result: dict[str, Any], *, vtk_dir=None, render_path=None) -> None:
    """Write ``--vtk`` fields and the ``--render`` picture of a :func:`simulate` result (kept fields)."""
    if not (vtk_dir or render_path):
        return
    solution = result.get("_solution")
    if solution is None:
        raise ValueError("write_outputs needs simulate(..., keep_fields=True)")
    from cellmap.fsi import render

    if render_path:
        from pathlib import Path

        if solution.cell_mesh.mesh.comm.size > 1:
            raise ParameterError("render_path works in one process (pyvista sees only the local part); use vtk_dir",
                                 parameters=("render_path", "vtk_dir"))
        if not Path(render_path).parent.exists():
            raise FileNotFoundError(f"output folder does not exist: {Path(render_path).parent}")
    if vtk_dir:
        result["run"]["vtk_files"] = [str(p) for p in render.write_vtk(solution, vtk_dir)]
    if render_path:
        cells, fluid = render.scene_grids(solution)
        image = render.render_scene(cells, fluid, dim=solution.scene.dim,
                                    slice_y_um=solution.cell_mesh.cells[0].y_um)
        render.write_png(image, render_path)
        result["run"]["render"] = str(render_path)


def summary_table(result: dict[str, Any]) -> str:
    """A short human-readable table of a :func:`simulate` result."""
    columns = ["id", "x_um", "y_um", "psi_mis", "psi_sz_ap", "psi_sz_bp", "psi_drag", "psi_wall_shear_stress"]
    lines = ["  ".join(f"{c:>12}" for c in columns)]
    for row in result["cells"]:
        lines.append("  ".join(f"{row[c]:>12.4g}" if isinstance(row[c], float) else f"{row[c]:>12}"
                               for c in columns))
    run = result["run"]
    lines.append(f"rung {run['fidelity']}, {run['dim']}D, mesh {run['mesh']} ({run['fluid_dofs']} fluid + "
                 f"{run['solid_dofs']} solid dof), pair {run['pair_wall_time_s']:.2f} s, "
                 f"total {run['wall_time_s']:.2f} s")
    return "\n".join(lines)
