"""Steady incompressible Navier–Stokes (Taylor–Hood P2–P1), Stokes as its creeping limit.

The solver knows nothing about the problem it solves: it takes a dolfinx mesh, its facet tags and which
tag plays which role.

Units: the forms hold in any consistent system of units. Keywords and field names give the SI units
(``density_kg_m3``, ``velocity_m_s``), and SI is what the public benchmarks (:mod:`cellmap.fsi.validation`) and the
tests use. A caller in another consistent system passes its values in that system and reads the names in
its units: :mod:`cellmap.fsi.scene` solves cell scenes in the µm system (lengths µm, velocities µm/s, viscosity
Pa·s, density Pa·s²/µm² = kg/m³ × 1e-12, stresses Pa; see there why), renames the fields it hands out
(``velocity_um_s``) and converts every reported number back to SI.

Public API
----------
``FlowProblem(mesh, facet_tags, *, density_kg_m3, viscosity_pa_s, inflow, inlet_tag, no_slip_tags=(),
free_slip_tags=(), outlet_tag=None, stokes=False, petsc_options=None)``
    Builds spaces, boundary conditions and forms once; ``.solve()`` returns a :class:`FlowSolution`.
    Call ``.solve()`` again after moving ``mesh.geometry.x`` in place (steady ALE): the forms are assembled
    on the current geometry and the previous solution is the Newton initial guess.
``solve_flow(mesh, facet_tags, **same keywords) -> FlowSolution``
    One-shot wrapper of the above.
``FlowSolution(u, p, newton_iterations, num_dofs, wall_time_s, density_kg_m3, viscosity_pa_s)``
    ``u`` velocity (m/s, P2 vector), ``p`` pressure (Pa, P1).
``surface_force(flow, facet_tags, tags, *, method="volume") -> np.ndarray``
    Force of the fluid on the body bounded by facets ``tags`` (N in 3D, N/m in 2D), shape ``(gdim,)``.
    ``method="volume"`` is the Babuška–Miller volume integral of the residual (most accurate on no-slip
    bodies), ``"surface"`` the direct traction integral ``-∫ σ n ds``.
``fluid_stress(flow) -> Function``
    Cauchy stress ``σ = μ(∇u + ∇uᵀ) − p I`` (Pa) interpolated exactly into a DG1 tensor space, for point
    evaluation and surface integrals (the load on a solid is :class:`cellmap.fsi.coupling.InterfaceLoad`).
``wall_shear_stress(flow, facet_tags, tags) -> float``
    Mean magnitude of the tangential traction over the facets ``tags`` (Pa).
``evaluate_at_points(function, points) -> np.ndarray``
    Values of any dolfinx Function at physical points ``(n, 3)``; NaN rows for points outside the mesh.
``check_converged(solver, what, step=None)``
    Raise :class:`cellmap.fsi.errors.SolverDivergedError` unless a PETSc SNES converged.

Boundary roles
--------------
- ``inflow``: callable ``x -> array (gdim, n)`` of the inlet velocity at points ``x`` (shape ``(3, n)``).
- ``no_slip_tags``: u = 0 (walls, rigid bodies, the fluid side of a fluid–solid interface in steady ALE).
- ``free_slip_tags``: u·n = 0 with zero shear; each tag must be a wall normal to a coordinate axis (the axis
  is found from the facet coordinates).
- ``outlet_tag``: do-nothing outlet ``μ ∂u/∂n − p n = 0`` (zero pressure level for developed flow).

Newton
------
PETSc SNES (Newton with line search). Continuation in the Reynolds number: a Stokes solve first, then the
convective term is switched on with a factor ramped to 1; a failed step is halved (down to 1/64) before
:class:`~cellmap.fsi.errors.SolverDivergedError` is raised. Options are a dict with prefix ``fsi_fluid_`` (keys
without the prefix), merged over :data:`DEFAULT_PETSC_OPTIONS`.

Linear solves: GMRES preconditioned by a MUMPS LU factorization that is *lagged*: it is computed at the
first Newton iteration of each continuation step and reused by the later iterations and by warm-started
solves on a moved mesh (two-way coupling). The factorization is most of the cost in 3D (~10 s at 115k dof
against ~0.2 s for one triangular solve), and the Jacobian of a converging Newton iteration changes little,
so GMRES needs ~5-10 iterations with the old factors; a linear solve that fails with stale factors is
retried with fresh ones. ``ksp_type: preonly`` restores a fresh factorization at every Newton iteration.

Examples
--------
>>> import dolfinx_solver, dolfinx  # doctest: +SKIP
>>> flow = solve_flow(mesh, tags, density_kg_m3=1.0, viscosity_pa_s=1e-3, inflow=profile,
...                   inlet_tag=1, no_slip_tags=[3, 5], outlet_tag=2)  # doctest: +SKIP
>>> drag, lift = surface_force(flow, tags, 5)  # doctest: +SKIP
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cellmap.fsi.jit  # noqa: F401  (first: it imports dolfinx_solver and guards the JIT cache against killed runs)
import basix.ufl
import numpy as np
import ufl
from dolfinx import default_scalar_type, fem, geometry, mesh as dmesh
from dolfinx.fem.petsc import NonlinearProblem
from mpi4py import MPI

from cellmap.fsi.errors import MeshError, SolverDivergedError

DEFAULT_PETSC_OPTIONS: dict[str, object] = {
    "snes_type": "newtonls",
    "snes_linesearch_type": "bt",
    "snes_rtol": 1e-10,
    "snes_atol": 1e-10,
    "snes_stol": 0.0,
    "snes_max_it": 30,
    "ksp_type": "gmres",
    "ksp_rtol": 1e-10,
    "ksp_gmres_restart": 30,
    "ksp_max_it": 30,
    "pc_type": "lu",
    "pc_factor_mat_solver_type": "mumps",
    "snes_lag_preconditioner_persists": True,
}
"""SNES/KSP options of the fluid solve (prefix ``fsi_fluid_``); the LU factors are lagged (module docstring)."""

#: PETSc SNES converged reason of a failed linear solve (SNES_DIVERGED_LINEAR_SOLVE).
_DIVERGED_LINEAR_SOLVE = -3

_problem_counter = itertools.count()


@dataclass(frozen=True)
class FlowSolution:
    """A converged steady flow.

    Attributes
    ----------
    u : dolfinx.fem.Function
        Velocity (m/s), P2 vector.
    p : dolfinx.fem.Function
        Pressure (Pa), P1.
    newton_iterations : int
        Newton iterations summed over all continuation steps.
    num_dofs : int
        Global number of degrees of freedom of the mixed space.
    wall_time_s : float
        Wall time of the solve (s).
    density_kg_m3, viscosity_pa_s : float
        The fluid properties solved with.
    stokes : bool
        Whether the convective term was dropped (forces then use the Stokes residual too).
    reynolds_steps : int
        Converged continuation steps with inertia (0 for Stokes; 1 when Newton went straight from the
        Stokes solution to the full Reynolds number; more when steps had to be halved).
    """

    u: fem.Function
    p: fem.Function
    newton_iterations: int
    num_dofs: int
    wall_time_s: float
    density_kg_m3: float
    viscosity_pa_s: float
    reynolds_steps: int = 0
    stokes: bool = False


def check_converged(solver, what: str, step: int | None = None) -> int:
    """Return the iteration count of a PETSc SNES, raising if it did not converge.

    Raises
    ------
    SolverDivergedError
        When the converged reason is not positive (the reason and iterations are in the error).
    """
    reason = solver.getConvergedReason()
    iterations = solver.getIterationNumber()
    if reason <= 0:
        raise SolverDivergedError(f"{what} did not converge", reason=reason, iteration=iterations, step=step)
    return iterations


def _set_lag_preconditioner(snes, lag: int) -> None:
    """SNESSetLagPreconditioner through the options database (petsc4py does not wrap it)."""
    from petsc4py import PETSc

    options = PETSc.Options()
    key = f"{snes.getOptionsPrefix()}snes_lag_preconditioner"
    options[key] = lag
    snes.setFromOptions()
    del options[key]


def solve_with_lagged_factors(problem: NonlinearProblem, state: fem.Function, *, fresh: bool, lagged: bool,
                              max_refreshes: int = 4) -> tuple[int, int, float | None]:
    """``problem.solve()`` with LU factors rebuilt at its first iteration only when ``fresh``.

    Otherwise the factors of the last solve precondition GMRES. When a linear solve fails with old
    factors (the Jacobian has moved too far from them: strong inertia, large strain), Newton goes on from
    its last iterate with new factors, towards the residual the first attempt aimed at, within the same
    total iteration budget. The caller checks the converged reason of the last attempt.

    Returns
    -------
    (int, int, float or None)
        Newton iterations of the attempts before the last one, LU factorizations computed, and the residual
        norm at the start (None if unknown).
    """
    snes = problem.solver
    snes.setConvergenceHistory(reset=True)
    if not lagged:  # a fresh LU at every Newton iteration
        problem.solve()
        history = snes.getConvergenceHistory()[0]
        return 0, max(1, snes.getIterationNumber()), float(history[0]) if len(history) else None
    rtol, atol, stol, max_it = snes.getTolerances()
    spent = factorizations = 0
    initial = None
    try:
        for _ in range(max_refreshes + 1):
            if fresh:
                _set_lag_preconditioner(snes, -2)  # rebuild at the first Jacobian, then keep (lag becomes -1)
                factorizations += 1
            start = state.x.array.copy()
            problem.solve()
            iterations = snes.getIterationNumber()
            if initial is None:
                history = snes.getConvergenceHistory()[0]
                initial = float(history[0]) if len(history) else None
            if snes.getConvergedReason() != _DIVERGED_LINEAR_SOLVE or (fresh and iterations == 0):
                break  # converged, or failed for another reason, or failed with new factors: the caller says
            if spent == 0 and initial is not None:  # aim where the first attempt aimed, not relative to a restart
                snes.setTolerances(atol=max(atol, rtol * initial))
            spent += iterations
            if iterations == 0:
                state.x.array[:] = start
            snes.setTolerances(max_it=max(1, max_it - spent))
            fresh = True
    finally:
        snes.setTolerances(rtol=rtol, atol=atol, stol=stol, max_it=max_it)
    return spent, factorizations, initial


def _as_tags(tags: int | Sequence[int] | None) -> list[int]:
    if tags is None:
        return []
    if isinstance(tags, (int, np.integer)):
        return [int(tags)]
    return [int(t) for t in tags]


def _facets_of(facet_tags: dmesh.MeshTags, tag: int, *, required: bool = True) -> np.ndarray:
    facets = facet_tags.find(tag)
    count = facet_tags.topology.comm.allreduce(len(facets), op=MPI.SUM)
    if required and count == 0:
        raise MeshError(f"facet tag {tag} has no facets; expected a tagged boundary (check the physical groups)")
    return facets


def wall_normal_axis(msh: dmesh.Mesh, facets: np.ndarray, *, tag: int | str = "?") -> int:
    """The coordinate axis normal to a flat axis-aligned wall made of ``facets``.

    Raises
    ------
    MeshError
        When the facets do not lie in one plane normal to a coordinate axis.
    """
    gdim = msh.geometry.dim
    fdim = msh.topology.dim - 1
    vertices = dmesh.entities_to_geometry(msh, fdim, facets)
    coords = msh.geometry.x[vertices.reshape(-1), :gdim] if len(facets) else np.zeros((0, gdim))
    comm = msh.comm
    # allgather, not allreduce(MIN): mpi4py's object MIN compares whole arrays and fails on several ranks
    lo = np.min(comm.allgather(coords.min(axis=0) if len(coords) else np.full(gdim, np.inf)), axis=0)
    hi = np.max(comm.allgather(coords.max(axis=0) if len(coords) else np.full(gdim, -np.inf)), axis=0)
    extent = hi - lo
    scale = max(float(extent.max()), 1e-300)
    flat = np.flatnonzero(extent <= 1e-9 * scale)
    if len(flat) != 1:
        raise MeshError(f"free-slip tag {tag} is not a flat wall normal to a coordinate axis "
                        f"(extent per axis {extent.tolist()}); expected an axis-aligned wall")
    return int(flat[0])


class FlowProblem:
    """Steady incompressible flow on a fixed (or in-place moved) mesh; see the module docstring.

    Parameters
    ----------
    mesh : dolfinx.mesh.Mesh
        Fluid mesh (2D or 3D, SI lengths in m).
    facet_tags : dolfinx.mesh.MeshTags
        Facet markers of ``mesh``.
    density_kg_m3, viscosity_pa_s : float
        Fluid density and dynamic viscosity.
    inflow : callable
        ``x -> (gdim, n)`` inlet velocity (m/s).
    inlet_tag : int
        Facet tag of the inlet.
    no_slip_tags, free_slip_tags : sequence of int
        Facet tags with u = 0, and with u·n = 0 on axis-aligned walls.
    outlet_tag : int, optional
        Facet tag of the do-nothing outlet (only used to check that it exists: it is a natural condition).
    stokes : bool
        Drop the convective term (creeping flow).
    petsc_options : dict, optional
        Overrides of :data:`DEFAULT_PETSC_OPTIONS` (keys without prefix).
    """

    def __init__(self, mesh: dmesh.Mesh, facet_tags: dmesh.MeshTags, *, density_kg_m3: float,
                 viscosity_pa_s: float, inflow: Callable[[np.ndarray], np.ndarray], inlet_tag: int,
                 no_slip_tags: Sequence[int] = (), free_slip_tags: Sequence[int] = (),
                 outlet_tag: int | None = None, stokes: bool = False, petsc_options: dict | None = None):
        if not density_kg_m3 > 0 or not viscosity_pa_s > 0:
            raise ValueError(f"density and viscosity must be > 0, got {density_kg_m3} kg/m3 and "
                             f"{viscosity_pa_s} Pa s")
        self.mesh = mesh
        self.facet_tags = facet_tags
        self.density_kg_m3 = float(density_kg_m3)
        self.viscosity_pa_s = float(viscosity_pa_s)
        self.stokes = bool(stokes)
        gdim = mesh.geometry.dim
        fdim = mesh.topology.dim - 1
        mesh.topology.create_connectivity(fdim, mesh.topology.dim)

        # function spaces: Taylor–Hood P2–P1
        cell = mesh.basix_cell()
        p2 = basix.ufl.element("Lagrange", cell, 2, shape=(gdim,))
        p1 = basix.ufl.element("Lagrange", cell, 1)
        self.W = fem.functionspace(mesh, basix.ufl.mixed_element([p2, p1]))
        self.V, _ = self.W.sub(0).collapse()
        self.Q, _ = self.W.sub(1).collapse()

        # boundary conditions
        bcs = []
        self.inflow_function = fem.Function(self.V, name="inflow_m_s")
        self.inflow_function.interpolate(inflow)
        dofs = fem.locate_dofs_topological((self.W.sub(0), self.V), fdim, _facets_of(facet_tags, inlet_tag))
        bcs.append(fem.dirichletbc(self.inflow_function, dofs, self.W.sub(0)))
        zero_vector = fem.Function(self.V)
        for tag in _as_tags(no_slip_tags):
            dofs = fem.locate_dofs_topological((self.W.sub(0), self.V), fdim, _facets_of(facet_tags, tag))
            bcs.append(fem.dirichletbc(zero_vector, dofs, self.W.sub(0)))
        for tag in _as_tags(free_slip_tags):
            facets = _facets_of(facet_tags, tag)
            axis = wall_normal_axis(mesh, facets, tag=tag)
            sub = self.W.sub(0).sub(axis)
            Vc, _ = sub.collapse()
            dofs = fem.locate_dofs_topological((sub, Vc), fdim, facets)
            bcs.append(fem.dirichletbc(fem.Function(Vc), dofs, sub))
        if outlet_tag is not None:
            _facets_of(facet_tags, outlet_tag)
        self.bcs = bcs

        # forms: the gradient (Laplace) form of viscosity makes the outlet the do-nothing condition
        self.w = fem.Function(self.W)
        u, p = ufl.split(self.w)
        v, q = ufl.TestFunctions(self.W)
        self.convection_factor = fem.Constant(mesh, default_scalar_type(0.0 if stokes else 1.0))
        rho = fem.Constant(mesh, default_scalar_type(self.density_kg_m3))
        mu = fem.Constant(mesh, default_scalar_type(self.viscosity_pa_s))
        residual = (mu * ufl.inner(ufl.grad(u), ufl.grad(v)) - p * ufl.div(v) - q * ufl.div(u)) * ufl.dx
        self._residual = residual + self.convection_factor * rho * ufl.inner(ufl.grad(u) * u, v) * ufl.dx
        options = dict(DEFAULT_PETSC_OPTIONS)
        options.update(petsc_options or {})
        self.petsc_options = options
        self._prefix = f"fsi_fluid_{next(_problem_counter)}_"
        self.problem = NonlinearProblem(self._residual, self.w, bcs=bcs, petsc_options_prefix=self._prefix,
                                        petsc_options=options)
        # lagged factors need a Krylov method around them; "preonly" means a fresh LU at every iteration
        self._lagged = options.get("ksp_type") != "preonly"
        self._has_solution = False
        #: LU factorizations computed so far (fresh preconditioners), for benchmarks.
        self.factorizations = 0
        self._warm_atol: float | None = None

    @property
    def num_dofs(self) -> int:
        index_map = self.W.dofmap.index_map
        return int(index_map.size_global * self.W.dofmap.index_map_bs)

    def _newton(self, step: int | None, *, warm: bool = False) -> int:
        """One SNES solve.

        ``warm``: a re-solve of a converged state on a moved mesh. It reuses the LU factors of the last solve
        and stops at the absolute residual the cold solve reached (a relative tolerance would ask a
        warm start, whose residual is already small, for far more digits than the cold solve has).
        """
        snes = self.problem.solver
        rtol, atol, stol, max_it = snes.getTolerances()
        if warm and self._warm_atol is not None:
            snes.setTolerances(atol=max(atol, self._warm_atol))
        try:
            wasted, factorizations, initial = solve_with_lagged_factors(
                self.problem, self.w, fresh=not warm or not self.factorizations, lagged=self._lagged)
        finally:
            snes.setTolerances(rtol=rtol, atol=atol, stol=stol, max_it=max_it)
        self.factorizations += factorizations
        iterations = check_converged(self.problem.solver, "Navier-Stokes Newton solve", step=step)
        if not np.all(np.isfinite(self.w.x.array)):
            raise SolverDivergedError("Navier-Stokes solve produced non-finite values", reason=0,
                                      iteration=iterations, step=step)
        iterations += wasted
        final_stage = self.stokes or self.convection_factor.value == 1.0
        if not warm and final_stage and initial is not None:
            self._warm_atol = rtol * initial
        return iterations

    def solve(self, *, max_halvings: int = 6) -> FlowSolution:
        """Solve (continuation in the Reynolds number from Stokes); returns the converged flow.

        Raises
        ------
        SolverDivergedError
            When Newton fails even with the continuation step halved ``max_halvings`` times.
        """
        start = time.perf_counter()
        total = 0
        self._steps = 0
        if self.stokes:  # a re-solve (moved mesh) starts from the old factors
            self.convection_factor.value = 0.0
            total += self._newton(step=0, warm=self._has_solution)
        else:
            if not self._has_solution:
                self.convection_factor.value = 0.0
                total += self._newton(step=0)
                factor, increment = 0.0, 1.0
            else:  # warm start (moved mesh): the previous solution at full Reynolds number
                factor, increment = 0.0 if self.convection_factor.value < 1 else 1.0, 1.0
                if factor == 1.0:
                    saved = self.w.x.array.copy()
                    try:
                        total += self._newton(step=1, warm=True)
                        self._steps = 1
                        return self._finish(total, start)
                    except SolverDivergedError:
                        self.w.x.array[:] = saved
                        self.convection_factor.value = 0.0
                        total += self._newton(step=0)
                        factor = 0.0
            step, halvings = 0, 0
            while factor < 1.0:
                trial = min(1.0, factor + increment)
                saved = self.w.x.array.copy()
                self.convection_factor.value = trial
                step += 1
                try:
                    total += self._newton(step=step)
                except SolverDivergedError:
                    self.w.x.array[:] = saved
                    halvings += 1
                    if halvings > max_halvings:
                        raise
                    increment /= 2
                    continue
                factor = trial
                self._steps += 1
        return self._finish(total, start)

    def _finish(self, iterations: int, start: float) -> FlowSolution:
        self._has_solution = True
        u = self.w.sub(0).collapse()
        p = self.w.sub(1).collapse()
        u.name, p.name = "velocity_m_s", "pressure_pa"
        return FlowSolution(u=u, p=p, newton_iterations=iterations, num_dofs=self.num_dofs,
                            wall_time_s=time.perf_counter() - start, density_kg_m3=self.density_kg_m3,
                            viscosity_pa_s=self.viscosity_pa_s, reynolds_steps=self._steps,
                            stokes=self.stokes)


def solve_flow(mesh: dmesh.Mesh, facet_tags: dmesh.MeshTags, **kwargs) -> FlowSolution:
    """Solve a steady flow once; keywords as :class:`FlowProblem`."""
    start = time.perf_counter()
    solution = FlowProblem(mesh, facet_tags, **kwargs).solve()
    return FlowSolution(**{**solution.__dict__, "wall_time_s": time.perf_counter() - start})


def _cauchy_stress(flow: FlowSolution):
    mu = flow.viscosity_pa_s
    u, p = flow.u, flow.p
    gdim = u.function_space.mesh.geometry.dim
    return mu * (ufl.grad(u) + ufl.grad(u).T) - p * ufl.Identity(gdim)


def _indicator(V: fem.FunctionSpace, facet_tags: dmesh.MeshTags, tags: list[int]) -> fem.Function:
    """Scalar P2 function equal to 1 at the dofs on the facets ``tags`` and 0 elsewhere."""
    msh = V.mesh
    fdim = msh.topology.dim - 1
    facets = np.concatenate([_facets_of(facet_tags, t) for t in tags]) if tags else np.zeros(0, np.int32)
    dofs = fem.locate_dofs_topological(V, fdim, facets)
    w = fem.Function(V)
    w.x.array[dofs] = 1.0
    w.x.scatter_forward()
    return w


def surface_force(flow: FlowSolution, facet_tags: dmesh.MeshTags, tags: int | Sequence[int], *,
                  method: str = "volume") -> np.ndarray:
    """Force of the fluid on the body bounded by facets ``tags`` (N in 3D, N/m in 2D).

    Parameters
    ----------
    flow : FlowSolution
    facet_tags : dolfinx.mesh.MeshTags
        The facet tags of the fluid mesh.
    tags : int or sequence of int
        Facets bounding the body (summed).
    method : {"volume", "surface"}
        ``"volume"``: minus the momentum residual tested with a function equal to the unit vector on the
        body and zero on every other boundary (Babuška–Miller; superconvergent on no-slip bodies).
        Dofs shared with another wall (a body standing on the substrate, the DFG 3D cylinder touching
        the channel walls) count as the body's, an O(h) share of the wall's shear near the contact line:
        on DFG 3D-1Z's default mesh it is +0.15 % of c_D (excluding them instead gives −0.48 %). Not for
        bodies touching the do-nothing outlet.
        ``"surface"``: ``-∫ σ n ds`` with n the outward normal of the fluid (converges more slowly than
        the volume integral: DFG 2D-1, body size 0.01 m, c_D −0.12 % against +0.02 %; exact for polynomial
        fields such as Poiseuille flow).

    Returns
    -------
    numpy.ndarray
        Force components ``(gdim,)`` in the mesh axes.
    """
    tags = _as_tags(tags)
    msh = flow.u.function_space.mesh
    gdim = msh.geometry.dim
    comm = msh.comm
    sigma = _cauchy_stress(flow)
    force = np.zeros(gdim)
    if method == "surface":
        ds = ufl.Measure("ds", domain=msh, subdomain_data=facet_tags)
        n = ufl.FacetNormal(msh)
        for t in tags:
            _facets_of(facet_tags, t)
        for i in range(gdim):
            e = ufl.unit_vector(i, gdim)
            integrand = -ufl.dot(ufl.dot(sigma, n), e)
            value = sum(fem.assemble_scalar(fem.form(integrand * ds(t))) for t in tags)
            force[i] = comm.allreduce(value, op=MPI.SUM)
        return force
    if method != "volume":
        raise ValueError(f"method must be 'volume' or 'surface', got {method!r}")
    scalar_space = fem.functionspace(msh, ("Lagrange", flow.u.function_space.ufl_element().embedded_superdegree))
    indicator = _indicator(scalar_space, facet_tags, tags)
    rho = 0.0 if flow.stokes else flow.density_kg_m3  # the residual that was solved
    u = flow.u
    for i in range(gdim):
        w = indicator * ufl.unit_vector(i, gdim)
        residual = (rho * ufl.inner(ufl.grad(u) * u, w) + ufl.inner(sigma, ufl.grad(w))) * ufl.dx
        force[i] = -comm.allreduce(fem.assemble_scalar(fem.form(residual)), op=MPI.SUM)
    return force


def fluid_stress(flow: FlowSolution) -> fem.Function:
    """Cauchy stress of the fluid (Pa) as a DG1 tensor Function (exact for P2–P1)."""
    msh = flow.u.function_space.mesh
    gdim = msh.geometry.dim
    T = fem.functionspace(msh, ("Discontinuous Lagrange", 1, (gdim, gdim)))
    sigma = fem.Function(T, name="fluid_stress_pa")
    sigma.interpolate(fem.Expression(_cauchy_stress(flow), T.element.interpolation_points))
    return sigma


def wall_shear_stress(flow: FlowSolution, facet_tags: dmesh.MeshTags, tags: int | Sequence[int]) -> float:
    """Area-weighted mean magnitude of the tangential traction on facets ``tags`` (Pa)."""
    tags = _as_tags(tags)
    msh = flow.u.function_space.mesh
    ds = ufl.Measure("ds", domain=msh, subdomain_data=facet_tags)
    n = ufl.FacetNormal(msh)
    traction = ufl.dot(_cauchy_stress(flow), n)
    tangential = traction - ufl.dot(traction, n) * n
    magnitude = ufl.sqrt(ufl.dot(tangential, tangential) + 1e-300)
    comm = msh.comm
    area = comm.allreduce(sum(fem.assemble_scalar(fem.form(1.0 * ds(t))) for t in tags), op=MPI.SUM)
    if area <= 0:
        raise MeshError(f"facet tags {tags} have zero area; expected a tagged surface")
    total = comm.allreduce(sum(fem.assemble_scalar(fem.form(magnitude * ds(t))) for t in tags), op=MPI.SUM)
    return float(total / area)


def evaluate_at_points(function: fem.Function, points: np.ndarray) -> np.ndarray:
    """Evaluate a Function at physical points.

    Parameters
    ----------
    function : dolfinx.fem.Function
    points : array_like, shape (n, 3) or (n, gdim)
        Points in the mesh's coordinates (m).

    Returns
    -------
    numpy.ndarray, shape (n, value_size)
        Values; rows of NaN for points outside the mesh. Identical on every MPI rank.
    """
    msh = function.function_space.mesh
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim == 1:
        pts = pts[None, :]
    if pts.shape[1] < 3:
        pts = np.hstack([pts, np.zeros((len(pts), 3 - pts.shape[1]))])
    tree = geometry.bb_tree(msh, msh.topology.dim)
    candidates = geometry.compute_collisions_points(tree, pts)
    colliding = geometry.compute_colliding_cells(msh, candidates, pts)
    value_size = int(np.prod(function.ufl_shape)) if function.ufl_shape else 1
    values = np.zeros((len(pts), value_size))
    found = np.zeros(len(pts))
    local_index, local_cells = [], []
    for i in range(len(pts)):
        links = colliding.links(i)
        if len(links):
            local_index.append(i)
            local_cells.append(links[0])
    if local_index:
        evaluated = function.eval(pts[local_index], np.asarray(local_cells, dtype=np.int32))
        values[local_index] = np.asarray(evaluated).reshape(len(local_index), value_size)
        found[local_index] = 1.0
    comm = msh.comm
    values = comm.allreduce(values, op=MPI.SUM)
    found = comm.allreduce(found, op=MPI.SUM)
    with np.errstate(invalid="ignore", divide="ignore"):
        values = values / found[:, None]
    values[found == 0] = np.nan
    return values
