"""Pair-map calibration: sweep ψ_pair(d, α) with the embedded solver, point by point through the cache.

One *point* is one pair simulation (:func:`cellmap.fsi.scene.simulate`) of an observed cell at the scene's origin and
a neighbour at distance ``d`` and direction ``α_sim`` (0° ≤ α_sim ≤ 90°), plus the single-cell references.
The neighbour of that same run sees the observed cell at α_sim + 180°, which folds to 180° − α_sim by the
mirror symmetry ψ(α) = ψ(360° − α): one run gives the map at two angles (α = 0° gives the anterior and the
posterior factor of an aligned pair at once; α = 90° gives 90° twice, a check of the symmetry).

The sweep is adaptive (:func:`calibrate`):

- in d, it walks outwards from the closest distance the mesher allows and stops once ψ_Mis lies within the
  tolerance of 1 at every angle at two consecutive distances (or at the end of the given list, or where the
  pair no longer fits the flow box);
- in α (3D only), it starts from 0°, 90° and 180° and bisects every interval while the map built from the
  coarser angles mispredicts the new midpoints by more than the tolerance (that misprediction is the map's
  own interpolation-error estimate in α; leave-one-out in d gives the one in d).

Every point goes through :class:`cellmap.cache.ResultCache` under a key of its canonical parameters, the mesh
settings and :data:`PHYSICS_SCHEMA_VERSION`. A point is stored the moment it is done, so a calibration that
is killed loses nothing and its restart computes only what is missing; two calibrations over the same points
at once only ever write whole, equal entries. Where ψ provably does not depend on the load or on E, those
parameters are normalised out of the key (see :func:`load_invariance`) and the entry says so.

Points run in a local process pool by default, or on a Dask distributed cluster (``scheduler=ADDRESS``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import socket
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cellmap.cache import ResultCache
from cellmap.core.progress import Progress, report
from cellmap.core.scene import DEFAULT_INFLOW, Inflow, ParameterError, from_mapping

#: Version of the physics behind a cached pair point, per flow model: bump it when the solver's forms,
#: measurands or the meaning of a result field change (not when unrelated code does). Stokes 2: forces and
#: interface reactions of Stokes flows without the inertia term (fsi commit 0585529). Navier–Stokes 2 and
#: Stokes 3: reference runs on the pair's own mesh (``Scene.reference_mesh="shared"``) and gap refinement
#: scaled with the mesh level (unchanged at the default level).
PHYSICS_SCHEMA_VERSIONS = {"navier-stokes": "pair-point-2", "stokes": "pair-point-3"}
PHYSICS_SCHEMA_VERSION = PHYSICS_SCHEMA_VERSIONS["navier-stokes"]


def physics_schema_version(fidelity: str) -> str:
    """The cache schema version of points solved at rung ``fidelity``."""
    return PHYSICS_SCHEMA_VERSIONS[fidelity.split("/")[0]]


#: Reference runs of a pair point on the pair's own mesh: its mesh scatter cancels in ψ (docs/benchmarks/fsi.md).
REFERENCE_MESH = "shared"
#: Load at which a load-invariant point (Stokes, linear elastic, one-way) is solved (m/s mean inlet velocity).
REFERENCE_VELOCITY_MEAN_M_S = 0.01
#: Young's modulus at which an E-invariant point (linear elastic, one-way) is solved (Pa).
REFERENCE_YOUNG_PA = 10e3
#: Gap between the footprints of the closest pair the sweep starts from (µm).
CLOSEST_GAP_UM = 1.0
#: Offsets (µm) from the closest distance that the default sweep visits in turn until ψ has reached 1.
DEFAULT_OFFSETS_UM = (0.0, 2.0, 5.0, 10.0, 15.0, 20.0, 30.0, 40.0, 55.0, 70.0, 90.0, 110.0, 130.0, 150.0)
#: Smallest angle step the α refinement goes down to (degrees).
MIN_ALPHA_STEP_DEG = 11.25
#: Solver rungs from the cheapest to the top (SPEC §7).
RUNG_ORDER = ("stokes/linear/one-way", "navier-stokes/linear/one-way", "navier-stokes/neo-hookean/one-way",
              "navier-stokes/neo-hookean/two-way")
#: Measurands a pair point records. Points solved before ψ of the wall shear stress was recorded lack it (adding
#: a field changes no stored value's meaning, so their schema version stands); a map built from any such point
#: leaves it out.
MEASURANDS = ("psi_mis", "psi_sz_ap", "psi_sz_bp", "psi_wall_shear_stress")


class CalibrationError(ParameterError):
    """A calibration request that cannot be carried out as asked (naming the parameters in ``parameters``)."""


# ----------------------------------------------------------------------------------------------------
# what is calibrated
# ----------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class CalibrationSpec:
    """Everything a pair map depends on except (d, α): dimension, shape, stiffness, flow, rung, mesh.

    Parameters
    ----------
    dim : {2, 3}
    shape : str
        A shape preset of :func:`cellmap.core.scene.shape_preset`.
    young_pa : float
    inflow : cellmap.core.scene.Inflow
        The load as given (default :data:`cellmap.core.scene.DEFAULT_INFLOW`, 0.2 m/s at 10 µm).
    fidelity : str
        A rung name ``FLOW/SOLID/COUPLING`` (see :class:`cellmap.core.scene.Fidelity`).
    mesh : str
        A mesh level name of :data:`cellmap.core.scene.MESH_LEVELS`.
    poisson_ratio : float

    Examples
    --------
    >>> from cellmap.core.scene import Inflow
    >>> spec = CalibrationSpec(dim=2, inflow=Inflow("mean", 0.05))
    >>> CalibrationSpec.from_dict(spec.to_dict()) == spec
    True
    >>> CalibrationSpec.from_dict({"dim": 2, "inflow_given": "mean", "inflow_value": 0.05,
    ...                            "inflow_height_um": None}) == spec  # the layout of older records
    True
    """

    dim: int
    shape: str = "hemisphere"
    young_pa: float = 10e3
    inflow: Inflow = DEFAULT_INFLOW
    fidelity: str = "navier-stokes/linear/one-way"
    mesh: str = "default"
    poisson_ratio: float = 0.49

    def __post_init__(self) -> None:
        from cellmap.core.scene import Fidelity, MeshLevel, shape_preset

        if self.dim not in (2, 3):
            raise CalibrationError(f"dim must be 2 or 3, got {self.dim!r}")
        if not isinstance(self.inflow, Inflow):
            raise CalibrationError(f"inflow must be a cellmap.core.scene.Inflow, got {type(self.inflow).__name__}")
        object.__setattr__(self, "fidelity", Fidelity.parse(self.fidelity).name)
        object.__setattr__(self, "shape", shape_preset(self.shape).name)
        MeshLevel.named(self.mesh, self.dim)
        if not (math.isfinite(self.young_pa) and self.young_pa > 0):
            raise CalibrationError(f"young_pa must be > 0, got {self.young_pa!r}")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> CalibrationSpec:
        """The spec of :meth:`to_dict`, or of the flat layout older records hold (``inflow_given``,
        ``inflow_value``, ``inflow_height_um``: the embedded maps' records)."""
        fields = dict(data)
        if "inflow_given" in fields:
            fields["inflow"] = {"given": fields.pop("inflow_given"), "value": fields.pop("inflow_value"),
                                "height_um": fields.pop("inflow_height_um", None)}
        if isinstance(fields.get("inflow"), Mapping):
            fields["inflow"] = Inflow.from_dict(fields["inflow"])
        return from_mapping(cls, fields)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON types, ``inflow`` as a mapping; :meth:`from_dict` reads it back."""
        return dataclasses.asdict(self)

    # the physical problem -----------------------------------------------------------------------

    def cell_shape(self):
        from cellmap.core.scene import shape_preset

        return shape_preset(self.shape)

    def flow_box(self):
        """The flow box of every point's scene (the default :class:`cellmap.core.scene.FlowBox`)."""
        from cellmap.core.scene import FlowBox

        return FlowBox()

    def fluid(self):
        """The fluid of every point's scene (the default :class:`cellmap.core.scene.Fluid`)."""
        from cellmap.core.scene import Fluid

        return Fluid()

    def velocity_mean_m_s(self) -> float:
        return self.inflow.mean_velocity_m_s(self.flow_box(), self.fluid())

    def flow_record(self) -> dict[str, Any]:
        """The flow as given and converted (SI, units in the keys)."""
        from cellmap.core.scene import flow_record

        return flow_record(self.inflow, self.flow_box(), self.fluid(), cell_height_um=self.cell_shape().height_um)

    def min_distance_um(self) -> float:
        """Closest centre distance of the sweep: footprints :data:`CLOSEST_GAP_UM` apart."""
        return 2.0 * self.cell_shape().max_radius_um + CLOSEST_GAP_UM

    def max_distance_um(self, alpha_sim_deg: float = 0.0) -> float:
        """Largest centre distance at which the pair still fits the flow box with a 5 µm margin per wall."""
        box, r = self.flow_box(), self.cell_shape().max_radius_um
        a = math.radians(alpha_sim_deg)
        limits = []
        if abs(math.cos(a)) > 1e-12:
            limits.append((box.length_um - 2 * (r + 5.0)) / abs(math.cos(a)))
        if self.dim == 3 and abs(math.sin(a)) > 1e-12:
            limits.append((box.width_um - 2 * (r + 5.0)) / abs(math.sin(a)))
        return min(limits)

    def scene(self, d_um: float, alpha_sim_deg: float):
        """The pair scene: observed cell at (0, 0), neighbour at d along α_sim (box-centred)."""
        from cellmap.core.scene import Fidelity, Material, MeshLevel
        from cellmap.fsi.problem import Cell, Scene  # pure Python

        shape = self.cell_shape()
        a = math.radians(alpha_sim_deg)
        nx = d_um * math.cos(a)
        nx = 0.0 if abs(nx) < 1e-9 * d_um else nx  # cos(90°) is 6e-17, not 0: keep the cells exactly abreast
        ny = 0.0 if self.dim == 2 or alpha_sim_deg in (0.0, 180.0) else d_um * math.sin(a)
        cells = (Cell(0.0, 0.0, shape), Cell(nx, ny, shape)) if d_um > 0 else (Cell(0.0, 0.0, shape),)
        invariance = load_invariance(self.fidelity)
        inflow = self.inflow
        if invariance["velocity"]:
            inflow = Inflow("mean", REFERENCE_VELOCITY_MEAN_M_S)
        young = REFERENCE_YOUNG_PA if invariance["young"] else self.young_pa
        return Scene(cells=cells, dim=self.dim, box=self.flow_box(), fluid=self.fluid(), inflow=inflow,
                     material=Material(young, self.poisson_ratio),
                     fidelity=Fidelity.parse(self.fidelity), mesh=MeshLevel.named(self.mesh, self.dim),
                     reference_mesh=REFERENCE_MESH)

    def point_parameters(self, d_um: float, alpha_sim_deg: float) -> dict[str, Any]:
        """Canonical cache parameters of one point: the physics, the mesh settings, and what is normalised.

        Read off the scene the point solves (:meth:`scene`): its shape, box, fluid, material, rung and mesh
        level, so that a changed default of any of those types changes the key. The layout (``box_um`` as a
        list, ``fluid`` as a mapping) is the one the cached points and the embedded maps' keys were made with.
        """
        invariance = load_invariance(self.fidelity)
        scene = self.scene(d_um, alpha_sim_deg)
        params: dict[str, Any] = {
            "kind": "pair-point" if d_um > 0 else "isolated-cell",
            "dim": scene.dim, "d_um": float(d_um), "alpha_sim_deg": float(alpha_sim_deg),
            "shape": dataclasses.asdict(scene.cells[0].shape), "fidelity": scene.fidelity.name,
            "poisson_ratio": scene.material.poisson_ratio, "mesh": dataclasses.asdict(scene.mesh),
            "reference_mesh": scene.reference_mesh,
            "box_um": list(dataclasses.astuple(scene.box)), "fluid": dataclasses.asdict(scene.fluid),
        }
        if invariance["velocity"]:
            params["inflow"] = f"normalised: solved at {REFERENCE_VELOCITY_MEAN_M_S} m/s mean; {invariance['why']}"
        else:
            params["inflow"] = {"velocity_mean_m_s": scene.inflow.mean_velocity_m_s(scene.box, scene.fluid)}
        if invariance["young"]:
            params["young_pa"] = f"normalised: solved at {REFERENCE_YOUNG_PA} Pa; {invariance['why']}"
        else:
            params["young_pa"] = scene.material.young_pa
        return params


def load_invariance(fidelity: str) -> dict[str, Any]:
    """Which parameters ψ provably does not depend on at a rung, and why.

    One-way coupling with a linear elastic cell: the stress field of a linear elastic body loaded by given
    tractions and clamped on its footprint does not depend on E (only on ν), so neither does ψ. With Stokes
    flow in addition, the traction is linear in the inflow, the stress linear in the traction, and ψ, a ratio
    of two such stresses, is independent of the load as well. Navier–Stokes (inertia), Neo-Hookean or
    two-way coupling break this (SPEC §7).
    """
    flow, solid, coupling = fidelity.split("/")
    young = solid == "linear" and coupling == "one-way"
    velocity = young and flow == "stokes"
    why = []
    if velocity:
        why.append("psi is independent of the load (Stokes flow: tractions linear in the inflow)")
    if young:
        why.append("psi is independent of E (linear elastic, one-way: the stress does not depend on E)")
    return {"velocity": velocity, "young": young, "why": "; ".join(why)}


# ----------------------------------------------------------------------------------------------------
# one point
# ----------------------------------------------------------------------------------------------------


def wetted_measure_um(shape, dim: int) -> float:
    """Area (3D, µm²) or section length (2D, µm) of a cell's fluid-wetted surface.

    Divides the von Mises surface integral into the mean von Mises stress on the surface (Pa).
    """
    if shape.kind == "truncated-sphere":
        r, zc = shape.sphere_radius_um, shape.sphere_centre_height_um
        polar_max = math.acos(-zc / r)  # polar angle from the top down to the substrate
        return 2.0 * r * polar_max if dim == 2 else 2.0 * math.pi * r * shape.height_um
    a, h = shape.footprint_radius_um, shape.height_um
    t = np.linspace(0.0, math.pi / 2, 2001)
    speed = np.sqrt((a * np.sin(t)) ** 2 + (h * np.cos(t)) ** 2)
    integrand = speed * 2.0 if dim == 2 else 2.0 * math.pi * a * np.cos(t) * speed
    return float(np.sum(0.5 * (integrand[1:] + integrand[:-1]) * np.diff(t)))


def _measurands_of(row: Mapping[str, Any], suffix: str, dim: int) -> dict[str, float]:
    key = "mises_surface_integral_pa_m2" if dim == 3 else "mises_surface_integral_pa_m"
    return {"mises_surface_integral": float(row[key + suffix]),
            "sigma_zz_ap_pa": float(row["sigma_zz_ap_pa" + suffix]),
            "sigma_zz_bp_pa": float(row["sigma_zz_bp_pa" + suffix]),
            "wall_shear_stress_mean_pa": float(row["wall_shear_stress_mean_pa" + suffix]),
            "displacement_max_m": float(row["displacement_max_m" + suffix])}


def solve_point(spec: CalibrationSpec, d_um: float, alpha_sim_deg: float) -> dict[str, Any]:
    """Run the solver for one point (no cache): ψ of the observed cell and of the neighbour, the lone values.

    ``d_um = 0`` solves the isolated cell at the box centre (the reference for effective stresses).
    """
    if "petsc4py.PETSc" not in sys.modules:  # signals stay Python's (see _restore_python_sigterm)
        os.environ["PETSC_OPTIONS"] = (os.environ.get("PETSC_OPTIONS", "") + " -no_signal_handler").strip()
    import dolfinx_solver  # noqa: F401  (must precede dolfinx: it finds the MPI library)

    from cellmap.fsi.scene import simulate

    _restore_python_sigterm()
    scene = spec.scene(d_um, alpha_sim_deg)
    started = time.perf_counter()
    shift_um = 0.0
    try:
        result = simulate(scene)
    except IndexError:
        # gmsh's OCC intersection of a cell body with its bounding box fails at a few exact positions
        # (e.g. a 3D cell centred at y = 87 µm): the same pair 0.01 µm aside meshes, and ψ cannot tell
        shift_um = 0.01
        placed = scene.placed_cells()
        scene = dataclasses.replace(scene, origin_um=(placed[0].x_um + shift_um, placed[0].y_um + shift_um))
        result = simulate(scene)
    finally:
        _restore_python_sigterm()
    cells = result["cells"]
    out: dict[str, Any] = {
        "wall_time_s": time.perf_counter() - started,
        "solver_run": {k: v for k, v in result["run"].items() if isinstance(v, (int, float, str))},
        "isolated": _measurands_of(cells[0], "_alone", spec.dim),
        "load": {"velocity_mean_m_s": scene.inflow.mean_velocity_m_s(scene.box, scene.fluid),
                 "young_pa": scene.material.young_pa},
        "computed_by": {"host": socket.gethostname(), "pid": os.getpid(), "finished_unix_s": time.time()},
        "origin_shift_um": shift_um,
    }
    if d_um > 0:
        out["psi_observed"] = {m: float(cells[0][m]) for m in MEASURANDS if m in cells[0]}  # at alpha_sim
        out["psi_neighbour"] = {m: float(cells[1][m]) for m in MEASURANDS if m in cells[1]}  # at 180 - alpha_sim
    return out


def _restore_python_sigterm() -> None:
    """Give SIGTERM back to Python after dolfinx's MPI/PETSc start-up took it over at the C level.

    Otherwise a SIGTERM prints PETSc's "Caught signal number 15" and aborts through MPI, skipping
    cellmap's cleanup (pool workers ended, temporary files removed) and, in a pool worker, its quiet end.
    """
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            handler = signal.getsignal(sig)
            if handler is not None:
                signal.signal(sig, handler)


def compute_point(spec_dict: Mapping[str, Any], d_um: float, alpha_sim_deg: float,
                  cache_root: str | None, mpi_processes: int = 1) -> dict[str, Any]:
    """The cached result of one point, solving it only when no calibration has stored it yet.

    Runs in a worker process (pool or Dask); returns ``{"result", "key", "computed", "duplicate"}``, where
    ``duplicate`` says another calibration stored the same point while this one was solving it (the work was
    done twice; the first entry is kept). A solver failure (:class:`cellmap.fsi.errors.FsiError`: divergence,
    meshing failure, inverted elements) is returned as ``{"failed": reason}``: the sweep records the point as
    failed and goes on; nothing is cached for it, so a later run tries it again. With ``mpi_processes > 1``
    the solve runs under ``mpiexec -n mpi_processes`` (:func:`solve_point_under_mpiexec`).
    """
    from cellmap.fsi.errors import FsiError  # pure Python

    try:
        return _compute_point(spec_dict, d_um, alpha_sim_deg, cache_root, mpi_processes)
    except FsiError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        return {"failed": f"{type(exc).__name__}: {first}"}


def _compute_point(spec_dict, d_um, alpha_sim_deg, cache_root, mpi_processes):
    spec = CalibrationSpec.from_dict(spec_dict)
    cache = ResultCache(cache_root)
    params = spec.point_parameters(d_um, alpha_sim_deg)
    schema = physics_schema_version(spec.fidelity)
    entry = cache.get(params, schema_version=schema)
    if entry is not None:
        return {"result": entry.result, "key": entry.key, "computed": False, "duplicate": False}
    if mpi_processes > 1:
        solve_point_under_mpiexec(spec, d_um, alpha_sim_deg, cache, processes=mpi_processes)
        entry = cache.get(params, schema_version=schema)
        if entry is None:
            raise CalibrationError(f"the mpiexec run of point d = {d_um:g} µm, alpha = {alpha_sim_deg:g} deg "
                                   "stored no result")
        return {"result": entry.result, "key": entry.key, "computed": True, "duplicate": False}
    result = solve_point(spec, d_um, alpha_sim_deg)
    entry = cache.put(params, result, schema_version=schema)
    return {"result": entry.result, "key": entry.key, "computed": True, "duplicate": entry.duplicate}


def solve_point_under_mpiexec(spec: CalibrationSpec, d_um: float, alpha_sim_deg: float, cache: ResultCache, *,
                              processes: int, timeout_s: float = 24 * 3600.0) -> None:
    """Solve one point on ``processes`` MPI ranks (a large 3D case); rank 0 stores it in ``cache``.

    Raises
    ------
    CalibrationError
        When mpiexec is missing or the run fails (its last line of stderr is in the message).
    """
    import subprocess

    from cellmap.fsi.parallel import find_mpiexec

    mpiexec = find_mpiexec()
    if mpiexec is None:
        raise CalibrationError("mpiexec not found next to the Python executable nor on PATH")
    command = [mpiexec, "-n", str(int(processes)), sys.executable, "-m", "cellmap.calibration",
               json.dumps(spec.to_dict()), repr(float(d_um)), repr(float(alpha_sim_deg)), str(cache.root)]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    done = subprocess.run(command, capture_output=True, text=True, timeout=timeout_s, env=env)
    if done.returncode != 0:
        lines = done.stderr.strip().splitlines() or ["no output"]
        failure = next((line for line in lines if _MPI_SOLVER_FAILURE in line), None)
        if failure is not None:  # the solver's own failure: a failed point, as in a local sweep
            from cellmap.fsi.errors import FsiError

            reason = failure.split(_MPI_SOLVER_FAILURE, 1)[1].strip()
            raise type("MpiPointSolverFailure", (FsiError,), {})(f"under mpiexec -n {processes}: {reason}")
        last = next((line for line in reversed(lines) if "error:" in line), lines[-1])  # ours, not MPI's
        raise CalibrationError(f"mpiexec -n {processes} run of point d = {d_um:g} µm, alpha = "
                               f"{alpha_sim_deg:g} deg failed: {last}")


#: Marks a rank's solver failure on stderr, so that the parent records the point as failed (not as a crash).
_MPI_SOLVER_FAILURE = "cellmap calibrate point: solver failure:"


def _mpi_point_main(argv: Sequence[str]) -> int:
    """Entry of one MPI rank of :func:`solve_point_under_mpiexec`: every rank solves, rank 0 stores."""
    from cellmap.fsi.parallel import abort_all_ranks, rank_label

    spec_json, d_text, alpha_text, root = argv
    try:
        from mpi4py import MPI

        spec = CalibrationSpec.from_dict(json.loads(spec_json))
        d_um, alpha_sim_deg = float(d_text), float(alpha_text)
        result = solve_point(spec, d_um, alpha_sim_deg)
        result["mpi_processes"] = MPI.COMM_WORLD.size
        if MPI.COMM_WORLD.rank == 0:
            ResultCache(root).put(spec.point_parameters(d_um, alpha_sim_deg), result,
                                  schema_version=physics_schema_version(spec.fidelity))
        MPI.COMM_WORLD.barrier()
    except Exception as exc:
        from cellmap.fsi.errors import FsiError

        if isinstance(exc, FsiError):
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
            print(f"{_MPI_SOLVER_FAILURE} {type(exc).__name__}: {first}{rank_label()}", file=sys.stderr)
        else:
            print(f"cellmap calibrate point: error: {exc}{rank_label()}", file=sys.stderr)
        abort_all_ranks(1)
        return 1
    return 0


# ----------------------------------------------------------------------------------------------------
# running many points
# ----------------------------------------------------------------------------------------------------


class PointRunner:
    """Computes points through the cache: cached ones at once, the rest in processes or on Dask.

    Parameters
    ----------
    spec : CalibrationSpec
    cache : ResultCache
    workers : int
        Local processes (1: in this process).
    scheduler : str, optional
        Address of a Dask distributed scheduler (``tcp://host:8786``); overrides ``workers``.
    progress : cellmap.core.progress.Progress, optional
        Told of every finished point: (done, total, ``"point"``). The total is what :meth:`plan` announced
        (points asked for beyond it are added as they come); a new plan says why in ``what``.
    mpi_processes : int
        MPI ranks per point (> 1: every point is solved under ``mpiexec -n``).
    """

    def __init__(self, spec: CalibrationSpec, cache: ResultCache, *, workers: int = 1,
                 scheduler: str | None = None, progress: Progress | None = None, mpi_processes: int = 1):
        self.spec, self.cache, self.workers, self.scheduler = spec, cache, max(1, int(workers)), scheduler
        self.mpi_processes = max(1, int(mpi_processes))
        self.progress = progress
        self.done = self.total = 0
        self.planned = 0  # points announced by plan() and not asked for yet
        self.computed: list[str] = []
        self.from_cache: list[str] = []
        self.duplicated: list[str] = []
        self.failed: dict[tuple[float, float], str] = {}
        self.wall_times_s: list[float] = []
        self.keys: dict[tuple[float, float], str] = {}
        self._pool = None
        self._client = None

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if self._pool is not None:
            if exc_type is not None:  # interrupted or failed: end the running solves now, leave no orphans
                terminate_pool(self._pool)
            self._pool.shutdown(wait=True, cancel_futures=True)
        if self._client is not None:
            self._client.close()

    def plan(self, points: int, what: str) -> None:
        """The work ahead is ``points`` more points: the total becomes the points done plus these, so that a
        plan's points that will not be asked for leave it, and ``what`` says why it changed."""
        self.planned = max(0, int(points))
        self.total = self.done + self.planned
        report(self.progress, self.done, self.total, what)

    def run(self, points: Sequence[tuple[float, float]]) -> dict[tuple[float, float], dict]:
        """Results of ``points`` (pairs of d_um, alpha_sim_deg), computing the missing ones.

        Points whose solve failed are left out of the answer and listed in :attr:`failed` with the reason.
        """
        results: dict[tuple[float, float], dict] = {}
        missing = []
        unplanned = max(0, len(points) - self.planned)
        self.planned = max(0, self.planned - len(points))
        if unplanned:  # asked for without a plan: the total grows
            self.total += unplanned
            report(self.progress, self.done, self.total, "point")
        for d, a in points:
            params = self.spec.point_parameters(d, a)
            entry = self.cache.get(params, schema_version=physics_schema_version(self.spec.fidelity))
            if entry is None:
                missing.append((d, a))
            else:
                results[(d, a)] = entry.result
                self.keys[(d, a)] = entry.key
                self.from_cache.append(entry.key)
                self._tick()
        for (d, a), answer in self._compute(missing):
            if "failed" in answer:
                self.failed[(d, a)] = answer["failed"]
                self._tick()
                continue
            self.failed.pop((d, a), None)
            results[(d, a)] = answer["result"]
            self.keys[(d, a)] = answer["key"]
            (self.computed if answer["computed"] else self.from_cache).append(answer["key"])
            if answer.get("duplicate"):
                self.duplicated.append(answer["key"])
            if answer["computed"]:
                self.wall_times_s.append(float(answer["result"]["wall_time_s"]))
            self._tick()
        return results

    def _tick(self) -> None:
        self.done += 1
        report(self.progress, self.done, self.total, "point")

    def _compute(self, missing: list[tuple[float, float]]) -> Iterable[tuple[tuple[float, float], dict]]:
        if not missing:
            return
        spec_dict, root, ranks = self.spec.to_dict(), str(self.cache.root), self.mpi_processes
        if self.scheduler:
            if self._client is None:
                from distributed import Client

                self._client = Client(self.scheduler)
            from distributed import as_completed

            futures = {self._client.submit(compute_point, spec_dict, d, a, root, ranks, pure=False): (d, a)
                       for d, a in missing}
            for future in as_completed(futures):
                yield futures[future], future.result()
        elif self.workers == 1 or len(missing) == 1:
            for d, a in missing:
                yield (d, a), compute_point(spec_dict, d, a, root, ranks)
        else:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor, as_completed

            if self._pool is None:  # spawn: a forked MPI/PETSc process is not safe
                self._pool = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"),
                                                 initializer=_pool_worker_init, initargs=(os.getpid(),))
            futures = {self._pool.submit(compute_point, spec_dict, d, a, root, ranks): (d, a) for d, a in missing}
            for future in as_completed(futures):
                yield futures[future], future.result()


def _pool_worker_init(parent_pid: int) -> None:
    """Start of a pool worker: it leaves Ctrl-C to the parent and never outlives it.

    SIGINT is ignored (the terminal sends it to every process of the group; the parent ends the workers
    itself, so no worker prints a traceback). The worker ends when its parent does, even by SIGKILL:
    ``PR_SET_PDEATHSIG`` on Linux, and everywhere a watchdog thread that notices the parent is gone. A
    worker draws no progress bar (only the front end does), so it never makes tqdm's multiprocessing lock,
    whose semaphore a killed worker could not unregister.
    """
    import signal
    import threading

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG = 1
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:  # the parent died before the line above took effect
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(1.0)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, name="cellmap-parent-watchdog", daemon=True).start()


def terminate_pool(pool) -> None:
    """End the worker processes of a ``ProcessPoolExecutor`` now (SIGTERM, then SIGKILL after 5 s)."""
    processes = list(getattr(pool, "_processes", {}).values())
    for proc in processes:
        if proc.is_alive():
            proc.terminate()
    deadline = time.monotonic() + 5.0
    for proc in processes:
        proc.join(max(0.0, deadline - time.monotonic()))
        if proc.is_alive():
            proc.kill()
            proc.join(1.0)


# ----------------------------------------------------------------------------------------------------
# the adaptive sweep
# ----------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Calibration:
    """A finished sweep: the pair map, the isolated-cell values and the record of how it was made."""

    pair_map: Any
    isolated: dict[str, float]
    record: dict[str, Any]

    def save(self, path: str | os.PathLike, *, command: str | None = None) -> list[Path]:
        """Write ``MAP.csv`` + ``MAP.json`` (models format) and ``MAP.calibration.json`` beside them.

        All three appear together or none does (a failure leaves no partial map).
        """
        from cellmap.core.atomicio import atomic_paths

        csv_path, json_path, side = calibration_output_paths(path)
        record = dict(self.record)
        if command is not None:
            record["command"] = command
        record["isolated"] = self.isolated
        csv_text, json_text = self.pair_map.file_texts()
        with atomic_paths([csv_path, json_path, side]) as temps:
            for tmp, text in zip(temps, (csv_text, json_text, json.dumps(record, indent=1, sort_keys=True) + "\n")):
                tmp.write_text(text, encoding="utf-8")
        return [csv_path, json_path, side]


def calibration_output_paths(path: str | os.PathLike) -> tuple[Path, Path, Path]:
    """``MAP.csv`` -> (``MAP.csv``, ``MAP.json``, ``MAP.calibration.json``): the files a calibration writes."""
    from cellmap.models.pair_map import sidecar_path

    csv_path = Path(path)
    if csv_path.suffix.lower() != ".csv":
        raise CalibrationError(f"the pair map is written as MAP.csv, got {csv_path.name}")
    return csv_path, sidecar_path(csv_path), calibration_record_path(csv_path)


def calibration_record_path(csv_path: str | os.PathLike) -> Path:
    """``MAP.csv`` -> ``MAP.calibration.json`` (how the map was made, the isolated-cell values)."""
    p = Path(csv_path)
    return p.with_name(p.stem + ".calibration.json")


def default_distances_um(spec: CalibrationSpec) -> list[float]:
    d0 = spec.min_distance_um()
    d_max = spec.max_distance_um(0.0)
    return [d0 + o for o in DEFAULT_OFFSETS_UM if d0 + o <= d_max]


def _psi_grid(points: Mapping[tuple[float, float], dict], distances: Sequence[float],
              sim_angles: Sequence[float]) -> tuple[np.ndarray, dict[str, np.ndarray], float]:
    """Map angles (0..180) and ψ grids per measurand from the points; also the worst mirror mismatch."""
    angles = sorted({a for s in sim_angles for a in (s, 180.0 - s)})
    held = [m for m in MEASURANDS
            if all(m in points[(d, s)]["psi_observed"] for d in distances for s in sim_angles)]
    grids = {m: np.full((len(distances), len(angles)), np.nan) for m in held}
    mirror = 0.0
    for i, d in enumerate(distances):
        for s in sim_angles:
            res = points[(d, s)]
            for m in held:
                obs, nb = res["psi_observed"][m], res["psi_neighbour"][m]
                if s == 90.0:  # both cells see the other at 90° (mirror): the same value twice
                    if m == "psi_mis":
                        mirror = max(mirror, abs(obs - nb))
                    grids[m][i, angles.index(90.0)] = 0.5 * (obs + nb)
                else:
                    grids[m][i, angles.index(s)] = obs
                    grids[m][i, angles.index(180.0 - s)] = nb
    return np.array(angles), grids, mirror


def _unresolved_point_measurands(grids: Mapping[str, np.ndarray], dim: int, tolerance: float) -> dict[str, float]:
    """3D σ_zz measurands that have not settled at 1 where ψ_Mis has, with their largest deviation there.

    σ_zz at AP/BP is read 1 nm above the contact line, where the stress is singular. With reference runs on
    meshes of their own its 3D ratio swung by ±10 % even where the neighbour was 130 µm away and ψ_Mis was 1
    to 0.004; on the shared reference mesh it settles (within 0.004 in the embedded 3D map). Where it does not,
    the measurand is not resolved by the mesh, and a map that kept it would claim a coverage it does not
    have. The check is 3D only: in 2D the ratios settle smoothly with distance (ψ_σz,AP 0.97 at 151 µm in the
    embedded 2D map, the slow decay of a 2D disturbance), and that is kept.
    """
    if dim != 3:
        return {}
    far_mis = np.abs(grids["psi_mis"][-1] - 1.0)
    settled = far_mis <= tolerance
    out = {}
    for m in grids:
        if m == "psi_mis" or not np.any(settled):
            continue
        deviation = np.abs(grids[m][-1, settled] - 1.0)
        if np.any(~np.isfinite(deviation)) or float(np.max(deviation)) > 0.02:
            out[m] = float(np.nanmax(deviation)) if np.any(np.isfinite(deviation)) else math.inf
    return out


def _leave_one_out_error_d(distances: np.ndarray, psi: np.ndarray) -> float:
    """Largest change of ψ at an interior distance node when it is left out of the PCHIP in d."""
    from scipy.interpolate import PchipInterpolator

    worst = 0.0
    for i in range(1, len(distances) - 1):
        keep = np.arange(len(distances)) != i
        if keep.sum() < 2:
            continue
        pred = PchipInterpolator(distances[keep], psi[keep], axis=0)(distances[i])
        worst = max(worst, float(np.max(np.abs(pred - psi[i]))))
    return worst


@dataclasses.dataclass(frozen=True)
class SweepPlan:
    """Where a sweep may go: the distances in visiting order and the simulated angles to start from."""

    distances_um: tuple[float, ...]
    sim_angles_deg: tuple[float, ...]
    refine_alpha: bool


@dataclasses.dataclass(frozen=True)
class DistanceSweep:
    """The outward walk in d: the solved points, the distances with data at every angle, whether ψ reached 1."""

    points: Mapping[tuple[float, float], dict]
    distances_um: tuple[float, ...]
    reached_one: bool


@dataclasses.dataclass(frozen=True)
class AngleRefinement:
    """The α bisection: all solved points, the distances and simulated angles of the map, one record per step."""

    points: Mapping[tuple[float, float], dict]
    distances_um: tuple[float, ...]
    sim_angles_deg: tuple[float, ...]
    history: tuple[dict[str, Any], ...]

    @property
    def max_midpoint_error(self) -> float | None:
        return self.history[-1]["max_midpoint_error"] if self.history else None


@dataclasses.dataclass(frozen=True)
class MapGrids:
    """ψ grids per kept measurand over (distance, map angle), and the measurands left out with the reason."""

    angles_deg: np.ndarray
    psi: dict[str, np.ndarray]
    mirror_mismatch_90deg: float
    unresolved: dict[str, float]
    dropped: tuple[str, ...]
    psi_reaches_one: tuple[bool, ...]


def plan_sweep(spec: CalibrationSpec, distances_um: Sequence[float] | None,
               angles_deg: Sequence[float] | None) -> SweepPlan:
    """Check the requested distances and angles against the spec; the distances that fit the flow box."""
    d_min = spec.min_distance_um()
    if distances_um is None:
        distances = default_distances_um(spec)
    else:
        distances = sorted(float(d) for d in distances_um)
        if not distances:
            raise CalibrationError("distances_um is empty; expected at least two distances (µm)",
                                   parameters=("distances_um",))
        if not all(math.isfinite(d) for d in distances):
            raise CalibrationError(f"distances_um must be finite numbers in µm, got {distances}",
                                   parameters=("distances_um",))
        repeated = sorted({d for d in distances if distances.count(d) > 1})
        if repeated:
            raise CalibrationError(f"distances_um lists {repeated[0]:g} µm twice; expected distinct distances",
                                   parameters=("distances_um",))
        if distances[0] < d_min - 1e-9:
            raise CalibrationError(f"distance {distances[0]:g} µm of distances_um is closer than the sweep allows "
                                   f"for {spec.shape} cells ({d_min:g} µm: footprints {CLOSEST_GAP_UM:g} µm apart)",
                                   parameters=("distances_um",))
    if spec.dim == 2:
        if angles_deg is not None and sorted(set(float(a) for a in angles_deg)) != [0.0, 180.0]:
            raise CalibrationError("a 2D calibration is the x–z section: its angles_deg are 0° and 180° only",
                                   parameters=("angles_deg",))
        sim_angles, refine = [0.0], False
    elif angles_deg is not None:
        wanted = sorted(set(float(a) for a in angles_deg))
        if wanted[0] != 0.0 or wanted[-1] != 180.0 or any(not 0 <= a <= 180 for a in wanted):
            raise CalibrationError(f"angles_deg of a 3D map must lie in [0, 180] and include 0 and 180, got {wanted}",
                                   parameters=("angles_deg",))
        sim_angles, refine = sorted({min(a, 180.0 - a) for a in wanted}), False
    else:
        sim_angles, refine = [0.0, 90.0], True
    fits = [d for d in distances if all(d <= spec.max_distance_um(a) + 1e-9 for a in sim_angles)]
    if len(fits) < 2:
        raise CalibrationError(f"fewer than two of distances_um fit the 200 µm flow box for {spec.shape} cells "
                               f"(largest {spec.max_distance_um(0):g} µm)", parameters=("distances_um",))
    return SweepPlan(tuple(fits), tuple(sim_angles), refine)


def isolated_reference(runner: PointRunner) -> dict:
    """The solved isolated-cell point (d = 0): without it no pair point can be normalised."""
    point = runner.run([(0.0, 0.0)]).get((0.0, 0.0))
    if point is None:
        raise CalibrationError(f"the isolated-cell reference run failed, so no pair point can be "
                               f"normalised: {runner.failed[(0.0, 0.0)]}")
    return point


def sweep_distances(runner: PointRunner, plan: SweepPlan, *, tolerance: float, batch: int) -> DistanceSweep:
    """Walk outwards in d, ``batch`` distances at a time at the plan's angles, until ψ_Mis has been within
    ``tolerance`` of 1 at every angle at two consecutive distances (and at least three have data)."""
    distances, sim_angles = plan.distances_um, plan.sim_angles_deg
    points: dict[tuple[float, float], dict] = {}
    used: list[float] = []
    streak = 0

    def done() -> bool:
        return streak >= 2 and len(used) >= 3

    k = 0
    while k < len(distances) and not done():
        chunk = distances[k:k + batch]
        points.update(runner.run([(d, a) for d in chunk for a in sim_angles]))
        for d in chunk:
            if any((d, a) in runner.failed for a in sim_angles):
                streak = 0  # no data here: the walk goes on outwards
                continue
            used.append(d)
            _, grids, _ = _psi_grid(points, [d], sim_angles)
            streak = streak + 1 if bool(np.all(np.abs(grids["psi_mis"] - 1.0) <= tolerance)) else 0
            if done():
                break
        k += len(chunk)
    if len(used) < 2:
        raise CalibrationError(f"fewer than two distances have data ({len(runner.failed)} points failed; "
                               f"first: {_failure_text(runner.failed)})")
    return DistanceSweep(points, tuple(used), streak >= 2)


def refine_angles(runner: PointRunner, sweep: DistanceSweep, plan: SweepPlan, *, tolerance: float,
                  say: Callable[[str], None]) -> AngleRefinement:
    """Bisect every α interval while the map of the coarser angles mispredicts the new midpoints by more than
    ``tolerance``, down to :data:`MIN_ALPHA_STEP_DEG` (only when the plan refines; else the sweep as it is)."""
    from cellmap.models.pair_map import PairMap

    points, used, sim_angles = dict(sweep.points), list(sweep.distances_um), list(plan.sim_angles_deg)
    history: list[dict[str, Any]] = []
    while plan.refine_alpha:
        angles, grids, _ = _psi_grid(points, used, sim_angles)
        step = float(np.min(np.diff(angles)))
        if step / 2 < MIN_ALPHA_STEP_DEG - 1e-9:
            break
        coarse = PairMap(d_um=np.array(used), alpha_deg=angles, psi={"psi_mis": grids["psi_mis"]},
                         produced_by="refinement", psi_reaches_one=False)
        new_sim = sorted({a + step / 2 for a in sim_angles if a + step / 2 <= 90.0 + 1e-9})
        new_sim = [a for a in new_sim if a not in sim_angles]
        runner.plan(len(used) * len(new_sim), f"alpha step {step:g}° -> {step / 2:g}°: "
                                              f"{len(used) * len(new_sim)} more points")
        points.update(runner.run([(d, a) for d in used for a in new_sim]))
        sim_angles = sorted(sim_angles + new_sim)
        used = [d for d in used if all((d, a) in points for a in sim_angles)]  # drop failed rows
        if len(used) < 2:
            raise CalibrationError(f"fewer than two distances have data at every angle "
                                   f"({_failure_text(runner.failed)})")
        angles_new, grids_new, _ = _psi_grid(points, used, sim_angles)
        mids = [a for a in angles_new if a not in angles]
        cols = [list(angles_new).index(a) for a in mids]
        pred = coarse(np.repeat(used, len(mids)), np.tile(mids, len(used)))
        err = float(np.max(np.abs(pred.reshape(len(used), len(mids)) - grids_new["psi_mis"][:, cols])))
        history.append({"step_deg": step, "new_angles_deg": mids, "max_midpoint_error": err})
        say(f"alpha step {step:g}° -> {step / 2:g}°: midpoints mispredicted by up to {err:.3g}")
        if err <= tolerance:
            break
    return AngleRefinement(points, tuple(used), tuple(sim_angles), tuple(history))


def map_grids(points: Mapping[tuple[float, float], dict], distances_um: Sequence[float],
              sim_angles_deg: Sequence[float], *, dim: int, tolerance: float) -> MapGrids:
    """The map's ψ grids, without the measurands the mesh does not resolve or that change sign."""
    angles, grids, mirror = _psi_grid(points, distances_um, sim_angles_deg)
    unresolved = _unresolved_point_measurands(grids, dim, tolerance)
    for m in unresolved:
        del grids[m]
    reach = tuple(bool(abs(grids["psi_mis"][-1, j] - 1.0) <= min(tolerance, 0.02)
                       and all(abs(grids[m][-1, j] - 1.0) <= 0.02 or not grids[m][-1, j] > 0 for m in grids))
                  for j in range(len(angles)))
    dropped = tuple(m for m in grids if m != "psi_mis" and not np.all(np.isfinite(grids[m]) & (grids[m] > 0)))
    for m in dropped:  # a stress that changes sign between the runs has no meaningful ratio
        del grids[m]
    return MapGrids(angles, grids, mirror, unresolved, dropped, reach)


def isolated_values(spec: CalibrationSpec, isolated_point: Mapping[str, Any]) -> dict[str, float]:
    """The isolated cell's measurands at the spec's load and stiffness, and its mean von Mises stress (Pa).

    A load- or E-invariant point was solved at the reference load or E: its stresses are linear in the load
    and its displacement inversely proportional to E, so they are scaled to the spec's.
    """
    invariance = load_invariance(spec.fidelity)
    isolated = dict(isolated_point["isolated"])
    scale_v = spec.velocity_mean_m_s() / isolated_point["load"]["velocity_mean_m_s"]
    if invariance["velocity"]:  # stresses linear in the load: scale the reference run to this flow
        for key in ("mises_surface_integral", "sigma_zz_ap_pa", "sigma_zz_bp_pa", "wall_shear_stress_mean_pa",
                    "displacement_max_m"):
            isolated[key] *= scale_v
    if invariance["young"]:
        isolated["displacement_max_m"] *= isolated_point["load"]["young_pa"] / spec.young_pa
    measure = wetted_measure_um(spec.cell_shape(), spec.dim)
    isolated["mises_mean_pa"] = isolated["mises_surface_integral"] / (measure * 1e-6 ** (spec.dim - 1))
    isolated["wetted_measure_um" + ("2" if spec.dim == 3 else "")] = measure
    return isolated


def _map_notes(spec: CalibrationSpec, grids: MapGrids, *, num_distances: int, loo: float | None,
               alpha_err: float | None, tolerance: float, failed: Sequence[Mapping[str, Any]]) -> str:
    """The map's notes: its size, its interpolation error estimates, and what it lacks and why."""
    notes = (f"cellmap calibrate: {num_distances} distances x {len(grids.angles_deg)} angles; interpolation error "
             f"estimate: leave-one-out in d {loo if loo is None else round(loo, 4)}, alpha midpoints "
             f"{alpha_err if alpha_err is None else round(alpha_err, 4)}; tolerance {tolerance}")
    why = load_invariance(spec.fidelity)["why"]
    if why:
        notes += "; " + why
    if failed:
        notes += ("; NO DATA at " + ", ".join(f"d = {f['d_um']:g} um, alpha_sim {f['alpha_sim_deg']:g} deg "
                                              f"({f['reason']})" for f in failed)
                  + ": the solver failed there, those distances are not nodes (interpolated across, or outside "
                    "the map when at its ends)")
    if grids.unresolved:
        notes += (f"; left out {', '.join(grids.unresolved)}: at the largest distance, where psi_Mis is within the "
                  f"tolerance of 1, they still deviate from 1 by up to "
                  f"{max(grids.unresolved.values()):.3g} (sigma_zz 1 nm above the contact line is a singular point "
                  "value: its ratio is mesh noise, not physics)")
    if grids.dropped:
        notes += f"; left out {', '.join(grids.dropped)} (not positive everywhere)"
    return notes


def _runner_record(runner: PointRunner) -> dict[str, Any]:
    """What the point runner did: computed, cached, duplicated and failed points, solver time, point keys."""
    failed = [{"d_um": d, "alpha_sim_deg": a, "reason": why} for (d, a), why in sorted(runner.failed.items())]
    return {"computed": len(runner.computed), "from_cache": len(runner.from_cache),
            "duplicated": len(runner.duplicated), "failed_points": failed,
            "computed_keys": list(runner.computed),
            "solver_wall_time_s_per_point": (float(np.median(runner.wall_times_s)) if runner.wall_times_s else None),
            "point_keys": {f"{d:g},{a:g}": key for (d, a), key in sorted(runner.keys.items())}}


def calibrate(spec: CalibrationSpec, *, distances_um: Sequence[float] | None = None,
              angles_deg: Sequence[float] | None = None, tolerance: float = 0.01, workers: int | None = None,
              scheduler: str | None = None, cache: ResultCache | None = None, progress: Progress | None = None,
              log: Callable[[str], None] | None = None, mpi_processes: int = 1) -> Calibration:
    """Sweep (d, α) adaptively and return the pair map with its isolated-cell values and record.

    Steps: :func:`plan_sweep` → :func:`isolated_reference` → :func:`sweep_distances` → :func:`refine_angles`
    → :func:`map_grids` and :func:`isolated_values` → the map and its record.

    Parameters
    ----------
    spec : CalibrationSpec
    distances_um : sequence of float, optional
        Distances to visit in order (default: from touching + 1 µm outwards, see
        :data:`DEFAULT_OFFSETS_UM`); the sweep stops early once ψ has reached 1.
    angles_deg : sequence of float, optional
        Fixed map angles in [0, 180] (3D; no α refinement then). 2D maps have 0° and 180° only.
    tolerance : float
        Allowed |ψ − 1| for "reached 1" and allowed α-midpoint misprediction before refining.
    workers : int, optional
        Local processes (default: the number of CPUs).
    scheduler : str, optional
        Dask scheduler address.
    cache : ResultCache, optional
    progress : cellmap.core.progress.Progress, optional
        Told of every finished point: (done, total, ``"point"``). The total is known before the first solve:
        the isolated cell and every distance of the sweep at every starting angle. When the sweep stops early
        (ψ has reached 1) the total drops to the points done, and each α refinement step adds its points; both
        say so in ``what``.
    log : callable, optional
        Receives one line per stage.
    mpi_processes : int
        MPI ranks per point: each missing point runs under ``mpiexec -n mpi_processes`` (large 3D cases).
    """
    from cellmap.models.pair_map import PairMap

    if not 0 < tolerance < 0.5:
        raise CalibrationError(f"tolerance must lie in (0, 0.5), got {tolerance}", parameters=("tolerance",))
    say = log or (lambda line: None)
    cache = cache or ResultCache()
    workers = workers or (os.cpu_count() or 1)
    plan = plan_sweep(spec, distances_um, angles_deg)
    cache.check_writable()  # a read-only, missing or full cache is found before the first solve
    started = time.perf_counter()
    with PointRunner(spec, cache, workers=workers, scheduler=scheduler, progress=progress,
                     mpi_processes=mpi_processes) as runner:
        runner.plan(1 + len(plan.distances_um) * len(plan.sim_angles_deg), "point")  # the sweep at the most
        isolated_point = isolated_reference(runner)
        sweep = sweep_distances(runner, plan, tolerance=tolerance, batch=max(1, workers if not scheduler else 4))
        say(f"distances {sweep.distances_um[0]:g}..{sweep.distances_um[-1]:g} µm ({len(sweep.distances_um)} "
            f"nodes){'; psi reached 1' if sweep.reached_one else ''}")
        if runner.planned and not plan.refine_alpha:  # (a refinement's own plan replaces what is left)
            runner.plan(0, f"psi reached 1 at {sweep.distances_um[-1]:g} µm: {runner.planned} planned points "
                           "not needed")
        refined = refine_angles(runner, sweep, plan, tolerance=tolerance, say=say)
        stats = _runner_record(runner)
        for f in stats["failed_points"]:
            say(f"warning: point d = {f['d_um']:g} µm, alpha_sim = {f['alpha_sim_deg']:g} deg failed "
                f"({f['reason']}); the map has no node there")
    used, sim_angles = list(refined.distances_um), list(refined.sim_angles_deg)
    grids = map_grids(refined.points, used, sim_angles, dim=spec.dim, tolerance=tolerance)
    loo = _leave_one_out_error_d(np.array(used), grids.psi["psi_mis"]) if len(used) >= 3 else None
    alpha_err = refined.max_midpoint_error
    flow = spec.flow_record()
    shape = spec.cell_shape()
    schema = physics_schema_version(spec.fidelity)
    pair_map = PairMap(
        d_um=np.array(used), alpha_deg=grids.angles_deg, psi=grids.psi, psi_reaches_one=grids.psi_reaches_one,
        alpha_coverage="nodes" if spec.dim == 2 else "interval",
        produced_by=f"cellmap calibrate ({spec.dim}D, {spec.fidelity}, mesh {spec.mesh}, physics {schema})",
        shape=spec.shape, flow={k: v for k, v in flow.items() if v is not None}, stiffness_pa=spec.young_pa,
        # the size the image sees (the outline), the one cells are sized by: for the sphere its radius, not its
        # bonded contact disc
        footprint_radius_um=shape.max_radius_um,
        notes=_map_notes(spec, grids, num_distances=len(used), loo=loo, alpha_err=alpha_err, tolerance=tolerance,
                         failed=stats["failed_points"]))
    record = {
        "unresolved_measurands": grids.unresolved,
        "spec": spec.to_dict(), "flow": flow, "tolerance": tolerance, "physics_schema_version": schema,
        "distances_um": used, "angles_deg": grids.angles_deg.tolist(), "sim_angles_deg": sim_angles,
        "interpolation_error": {"leave_one_out_d": loo, "alpha_midpoints": alpha_err,
                                "alpha_history": list(refined.history)},
        "mirror_mismatch_90deg": grids.mirror_mismatch_90deg if 90.0 in sim_angles else None,
        "psi_reaches_one": list(grids.psi_reaches_one), "load_invariance": load_invariance(spec.fidelity),
        "isolated_key": runner.keys.get((0.0, 0.0)), "wall_time_s": time.perf_counter() - started,
        "scheduler": scheduler, "workers": workers, "mpi_processes": mpi_processes, **stats,
    }
    return Calibration(pair_map, isolated_values(spec, isolated_point), record)


def check_options(*, dim: int, mesh: str | None, fidelity: str, tolerance: float,
                  distances_um: Sequence[float] | None = None) -> None:
    """Check calibration options before any work (also where a calibration may only be needed later).

    One :class:`CalibrationError` naming the parameter (in the message and in ``parameters``), what it was
    and what is expected.
    """
    from cellmap.core.scene import MESH_LEVELS, Fidelity, ProblemError

    if mesh is not None and mesh not in MESH_LEVELS[dim]:
        raise CalibrationError(f"mesh {mesh!r} is not a level; expected one of {', '.join(MESH_LEVELS[dim])}",
                               parameters=("mesh",))
    if fidelity != "auto":
        try:
            Fidelity.parse(fidelity)
        except ProblemError as exc:
            why = str(exc).removeprefix("fidelity ")  # "fidelity must read ...": the parameter is named once
            raise CalibrationError(f"fidelity {fidelity!r}: {why}; or auto", parameters=("fidelity",)) from None
    if not (isinstance(tolerance, (int, float)) and 0 < tolerance < 0.5):
        raise CalibrationError(f"tolerance must lie in (0, 0.5) (an allowed error of psi), got {tolerance!r}",
                               parameters=("tolerance",))
    if distances_um is not None:
        D = ("distances_um",)
        values = [float(d) for d in distances_um]
        if len(values) < 2:
            raise CalibrationError(f"distances_um needs at least two distances, got {values}", parameters=D)
        if not all(math.isfinite(d) and d > 0 for d in values):
            raise CalibrationError(f"distances_um must be positive finite distances in µm, got {values}",
                                   parameters=D)
        repeated = sorted({d for d in values if values.count(d) > 1})
        if repeated:
            raise CalibrationError(f"distances_um lists {repeated[0]:g} µm twice; expected distinct distances",
                                   parameters=D)


def _failure_text(failed: Mapping[tuple[float, float], str]) -> str:
    if not failed:
        return "none failed"
    (d, a), why = next(iter(sorted(failed.items())))
    return f"d = {d:g} µm, alpha_sim = {a:g} deg: {why}"


def estimate_points(spec: CalibrationSpec, *, distances_um: Sequence[float] | None = None,
                    cache: ResultCache | None = None) -> dict[str, Any]:
    """How many points of the first d sweep are missing from the cache (a lower bound on the work)."""
    cache = cache or ResultCache()
    distances = list(distances_um) if distances_um is not None else default_distances_um(spec)
    sims = [0.0] if spec.dim == 2 else [0.0, 90.0]
    wanted = [(0.0, 0.0)] + [(d, a) for d in distances for a in sims]
    missing = [p for p in wanted if cache.get(spec.point_parameters(*p), schema_version=physics_schema_version(spec.fidelity)) is None]
    return {"points_at_most": len(wanted), "missing_at_most": len(missing)}


if __name__ == "__main__":  # one rank of an mpiexec point run (solve_point_under_mpiexec)
    sys.exit(_mpi_point_main(sys.argv[1:]))
