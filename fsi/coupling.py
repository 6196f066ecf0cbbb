"""Fluid–solid coupling: one-way stress recovery and two-way steady ALE.

The fluid and the solid live on separate meshes whose interface nodes coincide in the reference
configuration (cut from one mesh, e.g. :func:`cellmap.fsi.validation_geometry.submesh`). Data cross the interface by
non-matching interpolation in the reference configuration, so the transfer operators are built once:

- fluid → solid: the consistent nodal reactions of the fluid momentum residual on the interface
  (:class:`InterfaceLoad`), matched to the solid's interface dofs and applied as a reference traction
  (pointwise interpolation of the fluid stress, the simpler alternative, was a few per cent less accurate on
  the Turek–Hron flag).
- solid → fluid: the solid displacement on the interface is the Dirichlet value of the mesh extension, a
  harmonic extension stiffened in small cells (coefficient 1/|det J| of the reference cell) that moves
  ``mesh.geometry.x`` of the fluid mesh in place (steady ALE: the flow is solved on the deformed domain).

Public API
----------
``InterfaceLoad(flow_problem, fluid_facet_tags, fluid_interface_tags, solid_space, solid_facet_tags,
solid_interface_tags)``
    ``.update()`` -> the reference traction Function on the solid (Pa) from the current flow state;
    ``.nodal_forces()`` the fluid's force on each interface dof.
``solve_one_way(flow_problem, fluid_facet_tags, fluid_interface_tags, solid_mesh, solid_facet_tags, material,
*, clamped_tags, solid_interface_tags, load_steps=1)`` -> :class:`cellmap.fsi.solid.SolidSolution`: the solved
    flow on the undeformed geometry loads the solid.
``SteadyFsi(fluid_mesh, fluid_facet_tags, solid_mesh, solid_facet_tags, *, flow_options, material,
clamped_tags, fluid_interface_tags, solid_interface_tags, solid_options=None)``
    ``flow_options``: keywords of :class:`cellmap.fsi.fluid.FlowProblem` (the interface must be among its
    ``no_slip_tags``). ``.solve(rtol=1e-5, max_iterations=50)`` -> :class:`FsiSolution`: fixed-point
    iterations with Aitken relaxation until the relative change of the interface displacement is below
    ``rtol``. Leaves the fluid mesh deformed; ``.reset_mesh()`` moves it back; ``.move_fluid_mesh(d)``
    applies the mesh extension of a solid displacement ``d``.
``check_mesh_orientation(mesh, reference_signs, what, step=None)``
    Raise :class:`cellmap.fsi.errors.InvertedElementError` if any cell flipped or collapsed.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import cellmap.fsi.jit  # noqa: F401  (first: it imports dolfinx_solver and guards the JIT cache against killed runs)
import basix
import numpy as np
import ufl
from dolfinx import fem, mesh as dmesh
from dolfinx.fem.petsc import LinearProblem
from mpi4py import MPI

from cellmap.core.progress import Progress, report
from cellmap.fsi.errors import InvertedElementError, SolverDivergedError
from cellmap.fsi.fluid import FlowProblem, FlowSolution, _as_tags
from cellmap.fsi.solid import SolidMaterial, SolidProblem, SolidSolution

_EXTENSION_OPTIONS = {"ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": "mumps",
                      "ksp_error_if_not_converged": True}


def _cells_on_facets(msh: dmesh.Mesh, facet_tags: dmesh.MeshTags, tags: Sequence[int]) -> np.ndarray:
    tdim = msh.topology.dim
    msh.topology.create_connectivity(tdim - 1, tdim)
    facets = np.concatenate([facet_tags.find(t) for t in _as_tags(tags)])
    return np.unique(dmesh.compute_incident_entities(msh.topology, facets.astype(np.int32), tdim - 1, tdim))


def _global_extent(msh: dmesh.Mesh) -> float:
    """Largest side of the bounding box of the whole mesh (a rank may own no part of a small submesh)."""
    gdim = msh.geometry.dim
    x = msh.geometry.x[:, :gdim]
    bounds = np.concatenate([-x.min(axis=0), x.max(axis=0)]) if len(x) else np.full(2 * gdim, -np.inf)
    msh.comm.Allreduce(MPI.IN_PLACE, bounds, op=MPI.MAX)
    return float(np.max(bounds[gdim:] + bounds[:gdim]))


def _jacobian_determinants(msh: dmesh.Mesh) -> np.ndarray:
    """det J of every local cell at its reference vertices and midpoint, shape (num_cells, num_points)."""
    cell = msh.topology.cell_type.name
    vertices = basix.geometry(getattr(basix.CellType, cell))
    points = np.vstack([vertices, vertices.mean(axis=0)])
    expression = fem.Expression(ufl.JacobianDeterminant(msh), points)
    num_cells = msh.topology.index_map(msh.topology.dim).size_local
    values = expression.eval(msh, np.arange(num_cells, dtype=np.int32))
    return np.asarray(values).reshape(num_cells, -1)


def check_mesh_orientation(msh: dmesh.Mesh, reference_signs: np.ndarray, what: str,
                           step: int | None = None) -> None:
    """Raise :class:`InvertedElementError` if a cell's det J changed sign or vanished against the reference."""
    det = _jacobian_determinants(msh)
    inverted = int(np.count_nonzero(np.any(det * reference_signs[:, None] <= 0, axis=1)))
    inverted = msh.comm.allreduce(inverted, op=MPI.SUM)
    if inverted:
        raise InvertedElementError(f"{what}: the moved mesh has inverted cells; expected a smaller "
                                   "displacement or a finer mesh near the interface", num_inverted=inverted,
                                   step=step)


class InterfaceLoad:
    """Consistent fluid load on the solid: the nodal reactions of the fluid momentum residual.

    The fluid momentum residual tested with the velocity basis functions of the interface dofs is the
    discrete force the fluid exerts there (the same superconvergent reaction as the volume-integral drag:
    the reactions sum to :func:`cellmap.fsi.fluid.surface_force` with ``method="volume"``). The nodal forces are
    matched to the solid's P2 interface dofs by position in the reference configuration (gathered on every
    rank, so fluid and solid may be distributed differently) and turned into a reference traction field
    ``t₀`` (Pa) on the solid by a boundary mass solve, ``∫ t₀·φᵢ dA = fᵢ``; ``∫ t₀·v dA`` then reproduces
    the nodal forces exactly. Build it while the fluid mesh is in its reference position.

    Parameters
    ----------
    flow_problem : cellmap.fsi.fluid.FlowProblem
    fluid_facet_tags, fluid_interface_tags
        The fluid side of the interface.
    solid_space : dolfinx.fem.FunctionSpace
        The solid's displacement space (P2 vector, ``SolidProblem.V``).
    solid_facet_tags, solid_interface_tags
        The solid side of the interface.
    """

    def __init__(self, flow_problem: FlowProblem, fluid_facet_tags: dmesh.MeshTags,
                 fluid_interface_tags: Sequence[int], solid_space: fem.FunctionSpace,
                 solid_facet_tags: dmesh.MeshTags, solid_interface_tags: Sequence[int]):
        from petsc4py import PETSc
        from scipy.spatial import cKDTree

        from dolfinx.fem.petsc import assemble_matrix

        fluid_mesh, solid_mesh = flow_problem.mesh, solid_space.mesh
        gdim = fluid_mesh.geometry.dim
        fdim = fluid_mesh.topology.dim - 1
        V = flow_problem.V
        u, p = ufl.split(flow_problem.w)
        mu, rho = flow_problem.viscosity_pa_s, flow_problem.density_kg_m3
        phi = ufl.TestFunction(V)
        sigma = mu * (ufl.grad(u) + ufl.grad(u).T) - p * ufl.Identity(gdim)
        inertia = flow_problem.convection_factor * rho  # zero for Stokes: the residual that was solved
        self._reaction_form = fem.form((inertia * ufl.inner(ufl.grad(u) * u, phi)
                                        + ufl.inner(sigma, ufl.grad(phi))) * ufl.dx)
        fluid_facets = np.concatenate([fluid_facet_tags.find(t) for t in _as_tags(fluid_interface_tags)])
        dofs = fem.locate_dofs_topological(V, fdim, fluid_facets)
        owned = V.dofmap.index_map.size_local
        self._fluid_dofs = dofs[dofs < owned]
        fluid_coords = V.tabulate_dof_coordinates()[self._fluid_dofs, :gdim]
        comm = fluid_mesh.comm
        all_coords = np.vstack(comm.allgather(fluid_coords)) if comm.size > 1 else fluid_coords

        solid_mesh.topology.create_connectivity(fdim, solid_mesh.topology.dim)
        solid_facets = np.concatenate([solid_facet_tags.find(t) for t in _as_tags(solid_interface_tags)])
        solid_dofs = fem.locate_dofs_topological(solid_space, fdim, solid_facets)
        solid_coords = solid_space.tabulate_dof_coordinates()[solid_dofs, :gdim]
        scale = _global_extent(solid_mesh)
        distance, index = cKDTree(all_coords).query(solid_coords) if len(all_coords) else (np.zeros(0), None)
        if len(solid_dofs) and float(np.max(distance)) > 1e-8 * scale:
            from cellmap.fsi.errors import MeshError

            raise MeshError("fluid and solid interface nodes do not coincide (largest gap "
                            f"{float(np.max(distance)):.3g} m); expected meshes cut from one mesh")
        self._solid_dofs, self._match = solid_dofs, index
        self.traction = fem.Function(solid_space, name="fluid_traction_reference_pa")

        # boundary mass matrix of the solid interface, identity on every other dof
        t, v = ufl.TrialFunction(solid_space), ufl.TestFunction(solid_space)
        ds = ufl.Measure("ds", domain=solid_mesh, subdomain_data=solid_facet_tags)
        mass = sum(ufl.inner(t, v) * ds(tag) for tag in _as_tags(solid_interface_tags))
        # a zero volume term puts every dof in the sparsity pattern, so the identity rows can be inserted
        mass += fem.Constant(solid_mesh, 0.0) * ufl.inner(t, v) * ufl.dx
        num_local = solid_space.dofmap.index_map.size_local + solid_space.dofmap.index_map.num_ghosts
        others = np.setdiff1d(np.arange(num_local, dtype=np.int32), solid_dofs)
        self._mass_bc = fem.dirichletbc(fem.Function(solid_space), others)
        self._mass = assemble_matrix(fem.form(mass), bcs=[self._mass_bc])
        self._mass.assemble()
        self._ksp = PETSc.KSP().create(solid_mesh.comm)
        self._ksp.setOperators(self._mass)
        self._ksp.setType("preonly")
        self._ksp.getPC().setType("lu")
        self._ksp.getPC().setFactorSolverType("mumps")
        self._rhs = fem.Function(solid_space)
        self._block = solid_space.dofmap.index_map_bs
        self._comm = comm

    def nodal_forces(self) -> np.ndarray:
        """Force of the fluid on each interface dof of the fluid (N or N/m), shape (num_dofs, gdim)."""
        from dolfinx import la

        vector = fem.assemble_vector(self._reaction_form)
        vector.scatter_reverse(la.InsertMode.add)
        block = self._reaction_form.function_spaces[0].dofmap.index_map_bs
        return -vector.array.reshape(-1, block)[self._fluid_dofs]

    def update(self) -> fem.Function:
        """Recompute :attr:`traction` from the current flow state (the fluid mesh may be deformed)."""
        forces = self.nodal_forces()
        if self._comm.size > 1:
            forces = np.vstack(self._comm.allgather(forces))
        rhs = self._rhs.x.array.reshape(-1, self._block)
        rhs[:] = 0.0
        if len(self._solid_dofs):
            rhs[self._solid_dofs] = forces[self._match]
        # ghosts hold copies: keep owned values only so the PETSc vector is not double counted
        self._rhs.x.scatter_forward()
        self._ksp.solve(self._rhs.x.petsc_vec, self.traction.x.petsc_vec)
        if self._ksp.getConvergedReason() <= 0:
            raise SolverDivergedError("interface traction (boundary mass) solve failed",
                                      reason=self._ksp.getConvergedReason())
        self.traction.x.scatter_forward()
        return self.traction


def solve_one_way(flow_problem: FlowProblem, fluid_facet_tags: dmesh.MeshTags,
                  fluid_interface_tags: Sequence[int], solid_mesh: dmesh.Mesh, solid_facet_tags: dmesh.MeshTags,
                  material: SolidMaterial, *, clamped_tags: Sequence[int], solid_interface_tags: Sequence[int],
                  load_steps: int = 1, petsc_options: dict | None = None) -> SolidSolution:
    """One-way coupling: the solved flow (undeformed geometry) loads the solid with its consistent traction.

    ``flow_problem`` must have been solved (its current state is the flow used).
    """
    from cellmap.fsi.solid import displacement_space

    load = InterfaceLoad(flow_problem, fluid_facet_tags, fluid_interface_tags, displacement_space(solid_mesh),
                         solid_facet_tags, solid_interface_tags)
    load.update()
    problem = SolidProblem(solid_mesh, solid_facet_tags, material, clamped_tags=clamped_tags,
                           reference_traction=load.traction, load_tags=solid_interface_tags,
                           petsc_options=petsc_options)
    return problem.solve(load_steps=load_steps)


@dataclass(frozen=True)
class FsiSolution:
    """A converged steady two-way coupled state.

    Attributes
    ----------
    flow : FlowSolution
        Flow on the deformed fluid mesh (the mesh stays deformed after the solve).
    solid : SolidSolution
    coupling_iterations : int
    residual_history : list of float
        Relative interface-displacement change per iteration.
    num_dofs : int
        Fluid plus solid dofs (the mesh extension is not counted).
    wall_time_s : float
    """

    flow: FlowSolution
    solid: SolidSolution
    coupling_iterations: int
    residual_history: list[float] = field(default_factory=list)
    num_dofs: int = 0
    wall_time_s: float = 0.0


class SteadyFsi:
    """Two-way steady ALE coupling by fixed-point iterations with Aitken relaxation (see module docstring)."""

    def __init__(self, fluid_mesh: dmesh.Mesh, fluid_facet_tags: dmesh.MeshTags, solid_mesh: dmesh.Mesh,
                 solid_facet_tags: dmesh.MeshTags, *, flow_options: dict, material: SolidMaterial,
                 clamped_tags: Sequence[int], fluid_interface_tags: Sequence[int],
                 solid_interface_tags: Sequence[int], solid_options: dict | None = None):
        self.fluid_mesh, self.solid_mesh = fluid_mesh, solid_mesh
        self.fluid_interface_tags = _as_tags(fluid_interface_tags)
        self.solid_interface_tags = _as_tags(solid_interface_tags)
        self.x_reference = fluid_mesh.geometry.x.copy()
        self.reference_signs = np.sign(_jacobian_determinants(fluid_mesh)[:, -1])

        # fluid and solid problems (built once; re-solved with warm starts)
        self.flow_problem = FlowProblem(fluid_mesh, fluid_facet_tags, **flow_options)
        gdim = solid_mesh.geometry.dim
        from cellmap.fsi.solid import displacement_space

        solid_V = displacement_space(solid_mesh)
        self.load = InterfaceLoad(self.flow_problem, fluid_facet_tags, self.fluid_interface_tags, solid_V,
                                  solid_facet_tags, self.solid_interface_tags)
        self.solid_problem = SolidProblem(solid_mesh, solid_facet_tags, material, clamped_tags=clamped_tags,
                                          reference_traction=self.load.traction,
                                          load_tags=self.solid_interface_tags, **(solid_options or {}))

        # mesh extension on the fluid mesh, in the geometry's own Lagrange space
        degree = fluid_mesh.geometry.cmap.degree
        self.E = fem.functionspace(fluid_mesh, ("Lagrange", degree, (gdim,)))
        geometry_nodes = fluid_mesh.geometry.dofmap
        space_dofs = self.E.dofmap.list
        self._node_of_dof = np.empty(self.E.dofmap.index_map.size_local + self.E.dofmap.index_map.num_ghosts,
                                     dtype=np.int64)
        self._node_of_dof[space_dofs.reshape(-1)] = geometry_nodes.reshape(-1)
        fdim = fluid_mesh.topology.dim - 1
        fluid_mesh.topology.create_connectivity(fdim, fluid_mesh.topology.dim)
        interface_facets = np.concatenate([fluid_facet_tags.find(t) for t in self.fluid_interface_tags])
        exterior = dmesh.exterior_facet_indices(fluid_mesh.topology)
        fixed_facets = np.setdiff1d(exterior, interface_facets)
        self.interface_displacement = fem.Function(self.E, name="interface_displacement_m")
        self._interface_dofs = fem.locate_dofs_topological(self.E, fdim, interface_facets)
        fixed_dofs = np.setdiff1d(fem.locate_dofs_topological(self.E, fdim, fixed_facets), self._interface_dofs)
        bcs = [fem.dirichletbc(self.interface_displacement, self._interface_dofs),
               fem.dirichletbc(fem.Function(self.E), fixed_dofs)]
        stiffness = fem.Function(fem.functionspace(fluid_mesh, ("DG", 0)))
        stiffness.x.array[:] = 0.0
        num_cells = fluid_mesh.topology.index_map(fluid_mesh.topology.dim).size_local
        detj = np.abs(_jacobian_determinants(fluid_mesh)[:, -1])
        stiffness.x.array[:num_cells] = detj.min() / detj
        stiffness.x.scatter_forward()
        d, v = ufl.TrialFunction(self.E), ufl.TestFunction(self.E)
        self.extension_problem = LinearProblem(
            stiffness * ufl.inner(ufl.grad(d), ufl.grad(v)) * ufl.dx, ufl.inner(fem.Constant(
                fluid_mesh, np.zeros(gdim)), v) * ufl.dx, bcs=bcs, petsc_options=_EXTENSION_OPTIONS,
            petsc_options_prefix="fsi_mesh_extension_")
        fluid_cells = _cells_on_facets(fluid_mesh, fluid_facet_tags, self.fluid_interface_tags)
        self._fluid_interface_cells = fluid_cells.astype(np.int32)
        self._displacement_data = fem.create_interpolation_data(self.E, self.solid_problem.V,
                                                                self._fluid_interface_cells, padding=1e-10)
        self._solid_u_for_transfer = fem.Function(self.solid_problem.V)

    @property
    def num_dofs(self) -> int:
        return self.flow_problem.num_dofs + self.solid_problem.num_dofs

    def reset_mesh(self) -> None:
        """Move the fluid mesh back to its reference position."""
        self.fluid_mesh.geometry.x[:] = self.x_reference

    def move_fluid_mesh(self, solid_displacement: fem.Function, step: int | None = None) -> None:
        """Move the fluid mesh by the extension of a solid displacement (a Function on ``solid_problem.V``).

        Raises
        ------
        InvertedElementError
            When a fluid cell is inverted by the move.
        """
        self.reset_mesh()
        self._solid_u_for_transfer.x.array[:] = solid_displacement.x.array
        carrier = fem.Function(self.E)
        carrier.interpolate_nonmatching(self._solid_u_for_transfer, self._fluid_interface_cells,
                                        self._displacement_data)
        self.interface_displacement.x.array[:] = 0.0
        block = self.E.dofmap.index_map_bs
        values = carrier.x.array.reshape(-1, block)
        target = self.interface_displacement.x.array.reshape(-1, block)
        target[self._interface_dofs] = values[self._interface_dofs]
        self.interface_displacement.x.scatter_forward()
        extension = self.extension_problem.solve()
        gdim = self.fluid_mesh.geometry.dim
        moved = extension.x.array.reshape(-1, block)
        x = self.fluid_mesh.geometry.x
        x[self._node_of_dof, :gdim] = self.x_reference[self._node_of_dof, :gdim] + moved[:, :gdim]
        check_mesh_orientation(self.fluid_mesh, self.reference_signs, "steady FSI mesh extension", step=step)

    def solve(self, *, rtol: float = 1e-5, max_iterations: int = 50, initial_relaxation: float = 1.0,
              load_steps: int = 1, progress: Progress | None = None) -> FsiSolution:
        """Iterate fluid → solid → mesh until the relative interface-displacement change is below ``rtol``.

        ``progress`` (:class:`cellmap.core.progress.Progress`) is told of each iteration: (iteration,
        ``max_iterations``, ``"relative change 1.2e-03"``).

        Raises
        ------
        SolverDivergedError
            When the coupling does not converge in ``max_iterations`` (reason 0) or a sub-solve fails.
        InvertedElementError
            When the mesh extension inverts a fluid cell.
        """
        start = time.perf_counter()
        relaxed = fem.Function(self.solid_problem.V, name="relaxed_displacement_m")
        previous_residual = None
        omega = initial_relaxation
        history: list[float] = []
        comm = self.solid_mesh.comm
        flow = solid = None
        for iteration in range(1, max_iterations + 1):
            if iteration > 1:
                self.move_fluid_mesh(relaxed, step=iteration)
            flow = self.flow_problem.solve()
            self.load.update()  # nodal reactions on the deformed fluid mesh -> reference traction on the solid
            solid = self.solid_problem.solve(load_steps=load_steps if iteration == 1 else 1)
            residual = solid.u.x.array - relaxed.x.array
            norm = np.sqrt(comm.allreduce(float(residual @ residual), op=MPI.SUM))
            scale = np.sqrt(comm.allreduce(float(solid.u.x.array @ solid.u.x.array), op=MPI.SUM))
            relative = norm / max(scale, 1e-300)
            history.append(relative)
            report(progress, iteration, max_iterations, f"relative change {relative:.2e}")
            if relative < rtol:
                return FsiSolution(flow=flow, solid=solid, coupling_iterations=iteration,
                                   residual_history=history, num_dofs=self.num_dofs,
                                   wall_time_s=time.perf_counter() - start)
            if previous_residual is not None:
                change = residual - previous_residual
                denominator = comm.allreduce(float(change @ change), op=MPI.SUM)
                if denominator > 0:
                    omega = -omega * comm.allreduce(float(previous_residual @ change), op=MPI.SUM) / denominator
            relaxed.x.array[:] += omega * residual
            previous_residual = residual.copy()
        raise SolverDivergedError(f"steady FSI coupling did not reach rtol {rtol:g} in {max_iterations} "
                                  f"iterations (last relative change {history[-1]:.3g})", reason=0,
                                  iteration=max_iterations)
