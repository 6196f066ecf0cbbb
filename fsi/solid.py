"""Static hyperelastic and linear elastic solids (plane strain in 2D), loaded by gravity and fluid traction.

Models (:class:`SolidMaterial` ``model``):

- ``"linear"``: small-strain linear elasticity, mixed u–p (P2–P1, ``p = λ div u``), free of locking up to
  ν = 0.5 (then exactly incompressible).
- ``"svk"``: compressible St. Venant–Kirchhoff, ``S = λ tr(E) I + 2μE`` (the Turek–Hron solid),
  displacement-only P2.
- ``"neo-hookean"``: quasi-incompressible Neo-Hookean, mixed u–p (P2–P1) perturbed Lagrangian
  ``Ψ = μ/2 (J^(-2/3) I₁ − 3) + p (J − 1) − p²/(2κ)``; stable (inf-sup) and lock-free as ν → 0.5, κ = ∞ allowed.

In 2D the mesh is a section in plane strain: the deformation gradient is embedded in 3×3 with ``F₃₃ = 1``,
so every stress is a 3×3 tensor whose ``[2, 2]`` component is the out-of-plane normal stress.

Units as in :mod:`cellmap.fsi.fluid`: any consistent system, names in SI. In the µm system of :mod:`cellmap.fsi.scene`
the displacement is in µm (that module names it ``displacement_um``) and stresses stay in Pa.

Public API
----------
``SolidMaterial(model, young_pa, poisson_ratio, density_kg_m3=0.0)``
    A :class:`cellmap.core.scene.Material` with a model and a density; frozen, validated; ``shear_modulus_pa``,
    ``lame_lambda_pa``, ``bulk_modulus_pa`` (inf at ν = 0.5).
``SolidProblem(mesh, facet_tags, material, *, clamped_tags, gravity_m_s2=None, load_tags=(),
reference_traction=None, traction=None, pressure=None, symmetry_tags=(), petsc_options=None)``
    ``clamped_tags``: bonded (u = 0) facets. ``gravity_m_s2``: body acceleration vector (dead load
    ρ g per reference volume). ``reference_traction``: a vector Function on this mesh (Pa per reference
    area, e.g. :class:`cellmap.fsi.coupling.InterfaceLoad`), applied on ``load_tags`` as a dead load (the consistent
    fluid load). ``traction``: ``{tag: vector}`` constant dead tractions (Pa). ``pressure``: ``{tag: Pa}``
    normal pressure (follower for the nonlinear models). ``symmetry_tags``: roller walls, u·n = 0 on
    axis-aligned planes. ``.solve(load_steps=1)`` -> :class:`SolidSolution`; call again after changing the
    values of ``reference_traction``.
``solve_solid(mesh, facet_tags, material, *, load_steps=1, **same keywords) -> SolidSolution``
``SolidSolution(u, p, material, newton_iterations, num_dofs, wall_time_s)``
``cauchy_stress(solution)``, ``von_mises(solution)``: UFL expressions (Pa) for forms.
``stress_function(solution, kind="cauchy"|"von_mises", degree=1) -> Function``: DG interpolation for
    point evaluation (:func:`cellmap.fsi.fluid.evaluate_at_points`) and output.
``integrate_over_facets(solution, expression, facet_tags, tags) -> float``: ∫ expression ds (reference).
``volume_change(solution) -> float``: (V − V₀)/V₀.
``max_displacement_m(solution) -> float``: largest displacement magnitude at the dofs.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import cellmap.fsi.jit  # noqa: F401  (first: it imports dolfinx_solver and guards the JIT cache against killed runs)
import basix.ufl
import numpy as np
import ufl
from dolfinx import default_scalar_type, fem, mesh as dmesh
from dolfinx.fem.petsc import NonlinearProblem
from mpi4py import MPI

from cellmap.core.scene import Material
from cellmap.fsi.errors import SolverDivergedError
from cellmap.fsi.fluid import _as_tags, _facets_of, check_converged, solve_with_lagged_factors, wall_normal_axis

MODELS = ("linear", "svk", "neo-hookean")
"""Solid models, from the small-strain rung to the hyperelastic ones."""

DEFAULT_PETSC_OPTIONS: dict[str, object] = {
    "snes_type": "newtonls",
    "snes_linesearch_type": "none",
    "snes_rtol": 1e-9,
    "snes_atol": 1e-12,
    "snes_stol": 1e-12,
    "snes_max_it": 30,
    "ksp_type": "gmres",
    "ksp_rtol": 1e-10,
    "ksp_gmres_restart": 30,
    "ksp_max_it": 30,
    "pc_type": "lu",
    "pc_factor_mat_solver_type": "mumps",
    "snes_lag_preconditioner_persists": True,
}
"""SNES/KSP options of the solid solve (prefix ``fsi_solid_``): GMRES around LU factors computed at the
first Newton iteration and kept for later iterations, load steps and re-solves (new factors when GMRES
fails with the old ones; see :func:`cellmap.fsi.fluid.solve_with_lagged_factors`). ``ksp_type: preonly``: a fresh
LU at every iteration."""

_problem_counter = itertools.count()


@dataclass(frozen=True, init=False)
class SolidMaterial(Material):
    """A :class:`cellmap.core.scene.Material` with the constitutive model the solver uses and a mass density.

    The moduli (``shear_modulus_pa``, ``lame_lambda_pa``, ``bulk_modulus_pa``) are the material's.

    Attributes
    ----------
    model : {"linear", "svk", "neo-hookean"}
    young_pa : float
        Young's modulus E (Pa), > 0.
    poisson_ratio : float
        ν in [0, 0.5]; 0.5 (incompressible) only for the mixed models ``"linear"`` and ``"neo-hookean"``.
    density_kg_m3 : float
        Mass density (for gravity), >= 0.
    """

    model: str = "linear"
    density_kg_m3: float = 0.0

    def __init__(self, model: str, young_pa: float, poisson_ratio: float, density_kg_m3: float = 0.0):
        # the model first, as the solver's callers write it; the fields are the material's plus two
        for name, value in (("model", model), ("young_pa", young_pa), ("poisson_ratio", poisson_ratio),
                            ("density_kg_m3", density_kg_m3)):
            object.__setattr__(self, name, value)
        self.__post_init__()

    def __post_init__(self):
        if self.model not in MODELS:
            raise ValueError(f"solid model must be one of {', '.join(MODELS)}; got {self.model!r}")
        if not self.young_pa > 0:
            raise ValueError(f"young_pa must be > 0, got {self.young_pa}")
        upper_ok = self.poisson_ratio <= 0.5 if self.model != "svk" else self.poisson_ratio < 0.5
        if not (0.0 <= self.poisson_ratio and upper_ok):
            raise ValueError(f"poisson_ratio must be in [0, 0.5{']' if self.model != 'svk' else ')'} for "
                             f"{self.model}, got {self.poisson_ratio}")
        if self.density_kg_m3 < 0:
            raise ValueError(f"density_kg_m3 must be >= 0, got {self.density_kg_m3}")

    @property
    def mixed(self) -> bool:
        """Whether the model uses the u–p mixed formulation."""
        return self.model != "svk"


@dataclass(frozen=True)
class SolidSolution:
    """A converged static solid state.

    Attributes
    ----------
    u : dolfinx.fem.Function
        Displacement (m), P2 vector, on the reference mesh.
    p : dolfinx.fem.Function or None
        Mixed pressure (Pa, positive in tension: the hydrostatic stress), P1; None for ``"svk"``.
    material : SolidMaterial
    newton_iterations : int
    num_dofs : int
    wall_time_s : float
    """

    u: fem.Function
    p: fem.Function | None
    material: SolidMaterial
    newton_iterations: int
    num_dofs: int
    wall_time_s: float


def _grad_3d(u):
    """∇u as a 3×3 tensor (plane strain embedding in 2D: zero out-of-plane row and column)."""
    grad = ufl.grad(u)
    if grad.ufl_shape == (2, 2):
        grad = ufl.as_matrix([[grad[0, 0], grad[0, 1], 0], [grad[1, 0], grad[1, 1], 0], [0, 0, 0]])
    return grad


def _deformation_gradient_3d(u):
    """F = I + ∇u as a 3×3 tensor (plane strain embedding in 2D)."""
    return ufl.Identity(3) + _grad_3d(u)


def _first_piola(material: SolidMaterial, u, p):
    """First Piola–Kirchhoff stress P(u, p) (3×3), p the mixed pressure (None for svk)."""
    mu = material.shear_modulus_pa
    F = ufl.variable(_deformation_gradient_3d(u))
    if material.model == "linear":
        grad = F - ufl.Identity(3)
        eps = ufl.sym(grad)
        return 2 * mu * eps + p * ufl.Identity(3)
    if material.model == "svk":
        lam = material.lame_lambda_pa
        E = 0.5 * (F.T * F - ufl.Identity(3))
        S = lam * ufl.tr(E) * ufl.Identity(3) + 2 * mu * E
        return F * S
    J = ufl.det(F)
    psi = mu / 2 * (J ** (-2.0 / 3.0) * ufl.tr(F.T * F) - 3) + p * (J - 1)
    return ufl.diff(psi, F)


def cauchy_stress(solution: SolidSolution):
    """Cauchy stress σ (Pa) as a 3×3 UFL expression (σ = P Fᵀ / J; the small-strain σ for ``"linear"``)."""
    P = _first_piola(solution.material, solution.u, solution.p)
    if solution.material.model == "linear":
        return P
    F = _deformation_gradient_3d(solution.u)
    return P * F.T / ufl.det(F)


def von_mises(solution: SolidSolution):
    """Von Mises equivalent stress sqrt(3/2 s:s) of the Cauchy stress (Pa), a UFL expression."""
    sigma = cauchy_stress(solution)
    s = ufl.dev(sigma)
    return ufl.sqrt(1.5 * ufl.inner(s, s))


def stress_function(solution: SolidSolution, kind: str = "cauchy", degree: int = 1) -> fem.Function:
    """Interpolate the Cauchy stress (3×3) or the von Mises stress into a DG space of ``degree``."""
    msh = solution.u.function_space.mesh
    if kind == "cauchy":
        space = fem.functionspace(msh, ("Discontinuous Lagrange", degree, (3, 3)))
        expression, name = cauchy_stress(solution), "cauchy_stress_pa"
    elif kind == "von_mises":
        space = fem.functionspace(msh, ("Discontinuous Lagrange", degree))
        expression, name = von_mises(solution), "von_mises_stress_pa"
    else:
        raise ValueError(f"kind must be 'cauchy' or 'von_mises', got {kind!r}")
    function = fem.Function(space, name=name)
    function.interpolate(fem.Expression(expression, space.element.interpolation_points))
    return function


def integrate_over_facets(solution: SolidSolution, expression, facet_tags: dmesh.MeshTags,
                          tags: int | Sequence[int]) -> float:
    """∫ expression ds over the facets ``tags`` of the reference solid mesh (summed over MPI ranks)."""
    msh = solution.u.function_space.mesh
    ds = ufl.Measure("ds", domain=msh, subdomain_data=facet_tags)
    local = sum(fem.assemble_scalar(fem.form(expression * ds(t))) for t in _as_tags(tags))
    return float(msh.comm.allreduce(local, op=MPI.SUM))


def volume_change(solution: SolidSolution) -> float:
    """Relative volume change (V − V₀)/V₀ of the solid (linearised, div u, for ``"linear"``)."""
    msh = solution.u.function_space.mesh
    if solution.material.model == "linear":
        change = ufl.div(solution.u)
    else:
        change = ufl.det(_deformation_gradient_3d(solution.u)) - 1
    comm = msh.comm
    dv = comm.allreduce(fem.assemble_scalar(fem.form(change * ufl.dx(domain=msh))), op=MPI.SUM)
    v0 = comm.allreduce(fem.assemble_scalar(fem.form(1.0 * ufl.dx(domain=msh))), op=MPI.SUM)
    return float(dv / v0)


def max_displacement_m(solution: SolidSolution) -> float:
    """Largest displacement magnitude over the displacement dofs (m)."""
    values = solution.u.x.array.reshape(-1, solution.u.function_space.dofmap.index_map_bs)
    local = float(np.max(np.linalg.norm(values, axis=1))) if len(values) else 0.0
    return float(solution.u.function_space.mesh.comm.allreduce(local, op=MPI.MAX))


def displacement_space(msh: dmesh.Mesh) -> fem.FunctionSpace:
    """The P2 vector space of solid displacements (and of reference tractions) on ``msh``."""
    return fem.functionspace(msh, ("Lagrange", 2, (msh.geometry.dim,)))


class SolidProblem:
    """Static elastic solid; see the module docstring for the keywords."""

    def __init__(self, mesh: dmesh.Mesh, facet_tags: dmesh.MeshTags, material: SolidMaterial, *,
                 clamped_tags: Sequence[int] = (), gravity_m_s2: Sequence[float] | None = None,
                 load_tags: Sequence[int] = (),
                 reference_traction: fem.Function | None = None,
                 traction: dict[int, Sequence[float]] | None = None, pressure: dict[int, float] | None = None,
                 symmetry_tags: Sequence[int] = (), petsc_options: dict | None = None):
        self.mesh = mesh
        self.material = material
        gdim = mesh.geometry.dim
        fdim = mesh.topology.dim - 1
        mesh.topology.create_connectivity(fdim, mesh.topology.dim)

        # function spaces
        cell = mesh.basix_cell()
        p2 = basix.ufl.element("Lagrange", cell, 2, shape=(gdim,))
        if material.mixed:
            p1 = basix.ufl.element("Lagrange", cell, 1)
            self.W = fem.functionspace(mesh, basix.ufl.mixed_element([p2, p1]))
            self.V, _ = self.W.sub(0).collapse()
            displacement_space = self.W.sub(0)
        else:
            self.W = fem.functionspace(mesh, p2)
            self.V = self.W
            displacement_space = None

        # boundary conditions: bonded footprint / clamp
        zero = fem.Function(self.V)
        bcs = []
        for tag in _as_tags(clamped_tags):
            facets = _facets_of(facet_tags, tag)
            if displacement_space is None:
                dofs = fem.locate_dofs_topological(self.V, fdim, facets)
                bcs.append(fem.dirichletbc(zero, dofs))
            else:
                dofs = fem.locate_dofs_topological((displacement_space, self.V), fdim, facets)
                bcs.append(fem.dirichletbc(zero, dofs, displacement_space))
        for tag in _as_tags(symmetry_tags):
            facets = _facets_of(facet_tags, tag)
            axis = wall_normal_axis(mesh, facets, tag=tag)
            sub = (displacement_space if displacement_space is not None else self.W).sub(axis)
            Vc, _ = sub.collapse()
            dofs = fem.locate_dofs_topological((sub, Vc), fdim, facets)
            bcs.append(fem.dirichletbc(fem.Function(Vc), dofs, sub))
        if not bcs:
            raise ValueError("clamped_tags and symmetry_tags are empty; expected a bonded boundary "
                             "(else rigid motion)")
        self.bcs = bcs

        # forms: internal virtual work minus the external loads, scaled by the load factor
        self.w = fem.Function(self.W)
        if material.mixed:
            u, p = ufl.split(self.w)
            v, q = ufl.TestFunctions(self.W)
        else:
            u, p = self.w, None
            v, q = ufl.TestFunction(self.W), None
        self.load_factor = fem.Constant(mesh, default_scalar_type(1.0))
        P = _first_piola(material, u, p)
        grad_v = _grad_3d(v)
        residual = ufl.inner(P, grad_v) * ufl.dx
        if material.mixed:
            F = _deformation_gradient_3d(u)
            volumetric = ufl.tr(F - ufl.Identity(3)) if material.model == "linear" else ufl.det(F) - 1
            compliance = 0.0 if math.isinf(material.lame_lambda_pa) else (
                1 / material.lame_lambda_pa if material.model == "linear" else 1 / material.bulk_modulus_pa)
            residual += (volumetric - compliance * p) * q * ufl.dx
        ds = ufl.Measure("ds", domain=mesh, subdomain_data=facet_tags)
        if gravity_m_s2 is not None:
            g = fem.Constant(mesh, np.asarray(gravity_m_s2, dtype=default_scalar_type)[:gdim])
            residual -= self.load_factor * material.density_kg_m3 * ufl.dot(g, v) * ufl.dx
        if reference_traction is not None:
            for tag in _as_tags(load_tags):
                _facets_of(facet_tags, tag)
                residual -= self.load_factor * ufl.dot(reference_traction, v) * ds(tag)
        for tag, value in (pressure or {}).items():
            N = ufl.FacetNormal(mesh)
            if material.model == "linear":
                normal_load = -value * N
            else:  # follower pressure on the deformed surface, pulled back (Nanson)
                F2 = ufl.Identity(gdim) + ufl.grad(u)
                normal_load = -value * ufl.det(F2) * ufl.dot(ufl.inv(F2).T, N)
            residual -= self.load_factor * ufl.dot(normal_load, v) * ds(int(tag))
        for tag, vector in (traction or {}).items():
            t = fem.Constant(mesh, np.asarray(vector, dtype=default_scalar_type)[:gdim])
            residual -= self.load_factor * ufl.dot(t, v) * ds(int(tag))
        options = dict(DEFAULT_PETSC_OPTIONS)
        options.update(petsc_options or {})
        self.petsc_options = options
        self.problem = NonlinearProblem(residual, self.w, bcs=bcs,
                                        petsc_options_prefix=f"fsi_solid_{next(_problem_counter)}_",
                                        petsc_options=options)
        self._lagged = options.get("ksp_type") != "preonly"
        #: LU factorizations computed so far, for benchmarks.
        self.factorizations = 0

    @property
    def num_dofs(self) -> int:
        return int(self.W.dofmap.index_map.size_global * self.W.dofmap.index_map_bs)

    def solve(self, *, load_steps: int = 1, max_halvings: int = 6) -> SolidSolution:
        """Solve with the loads ramped in ``load_steps`` equal increments (a failed increment is halved).

        The current state is the initial guess, so a re-solve after a small load change is cheap.

        Raises
        ------
        SolverDivergedError
            When Newton fails even with the load increment halved ``max_halvings`` times.
        """
        if load_steps < 1:
            raise ValueError(f"load_steps must be >= 1, got {load_steps}")
        start = time.perf_counter()
        total, factor, increment, halvings, step = 0, 0.0, 1.0 / load_steps, 0, 0
        while factor < 1.0 - 1e-14:
            trial = min(1.0, factor + increment)
            saved = self.w.x.array.copy()
            self.load_factor.value = trial
            step += 1
            try:
                wasted, factorizations, _ = solve_with_lagged_factors(
                    self.problem, self.w, fresh=not self.factorizations, lagged=self._lagged)
                self.factorizations += factorizations
                iterations = check_converged(self.problem.solver, f"{self.material.model} solid Newton solve",
                                             step=step) + wasted
                if not np.all(np.isfinite(self.w.x.array)):
                    raise SolverDivergedError("solid solve produced non-finite values", iteration=iterations,
                                              step=step)
            except SolverDivergedError:
                self.w.x.array[:] = saved
                halvings += 1
                if halvings > max_halvings:
                    raise
                increment /= 2
                continue
            total += iterations
            factor = trial
        if self.material.mixed:
            u, p = self.w.sub(0).collapse(), self.w.sub(1).collapse()
            p.name = "solid_pressure_pa"
        else:
            u, p = self.w.copy(), None
        u.name = "displacement_m"
        return SolidSolution(u=u, p=p, material=self.material, newton_iterations=total,
                             num_dofs=self.num_dofs, wall_time_s=time.perf_counter() - start)


def solve_solid(mesh: dmesh.Mesh, facet_tags: dmesh.MeshTags, material: SolidMaterial, *,
                load_steps: int = 1, **kwargs) -> SolidSolution:
    """Solve a static solid once; keywords as :class:`SolidProblem`."""
    start = time.perf_counter()
    solution = SolidProblem(mesh, facet_tags, material, **kwargs).solve(load_steps=load_steps)
    return SolidSolution(**{**solution.__dict__, "wall_time_s": time.perf_counter() - start})
