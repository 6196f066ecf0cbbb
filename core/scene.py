"""The scene as data: cell shapes, flow box, fluid, inflow, material, fidelity rung and mesh level (SPEC §6).

Every object is a frozen dataclass validated on construction; ``from_dict`` rejects unknown keys. Lengths
are in µm (the unit of positions and shapes at the interface), everything else is SI. Pure Python: the image
pipeline, the influence models and the solver all describe a scene with these types, and none of them has to
import another to do so (:class:`cellmap.fsi.problem.Scene` puts cells of these shapes into a box with this flow).

Examples
--------
>>> round(shape_preset("flat ellipsoid").footprint_radius_um, 2)
20.0
>>> round(DEFAULT_INFLOW.mean_velocity_m_s(FlowBox(), Fluid()), 4)
0.5357
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

HEMISPHERE_RADIUS_UM = 10.0
#: Volume every preset conserves: the hemisphere of radius 10 µm, 2/3·π·10³ µm³ (SPEC §6).
CELL_VOLUME_UM3 = 2.0 / 3.0 * math.pi * HEMISPHERE_RADIUS_UM**3
#: Contact-patch radius of the "sphere" preset. A sphere touching the substrate in a point is a singular
#: mesh; a patch of 3 µm leaves a fluid wedge of about 22° at the contact line, which meshes cleanly.
SPHERE_CONTACT_RADIUS_UM = 3.0


class ParameterError(ValueError):
    """A parameter value that cannot be used, naming the parameter(s) in ``parameters``.

    Messages name parameters as the functions spell them (``height_um``); a front end (``cli.py``) that
    offers them under other names maps the names in :attr:`parameters` to its own (``--height-um``).
    """

    def __init__(self, message: str, *, parameters: tuple[str, ...] = ()):
        super().__init__(message)
        self.parameters = tuple(parameters)


class ProblemError(ParameterError):
    """A scene, shape, flow or material that is not physically meaningful or not supported."""


def from_mapping(cls, data: Mapping[str, Any]):
    """Build dataclass ``cls`` from a mapping, rejecting keys it does not know."""
    if not isinstance(data, Mapping):
        raise ProblemError(f"{cls.__name__}: expected a mapping, got {type(data).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ProblemError(f"{cls.__name__}: unknown key(s) {unknown}; expected some of {sorted(names)}")
    return cls(**data)


def _require_positive(owner: str, **values: float) -> None:
    for name, value in values.items():
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ProblemError(f"{owner}: {name} must be a finite number > 0, got {value!r}")


# ----------------------------------------------------------------------------------------------------
# shapes
# ----------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class CellShape:
    """Shape of one adherent cell, bonded to the substrate over its footprint.

    Parameters
    ----------
    footprint_radius_um : float
        Radius of the bonded footprint (µm). For ``kind="cap"`` also the widest radius.
    height_um : float
        Height of the cell top above the substrate (µm).
    kind : {"cap", "truncated-sphere"}
        ``"cap"``: half-spheroid with semi-axes (a, a, h). ``"truncated-sphere"``: a sphere of radius
        ``sphere_radius_um`` cut by the substrate in a contact disc of radius ``footprint_radius_um``.
    sphere_radius_um : float, optional
        Only for ``kind="truncated-sphere"``.
    name : str
        Preset name or ``"custom"``; recorded in outputs.
    """

    footprint_radius_um: float
    height_um: float
    kind: str = "cap"
    sphere_radius_um: float | None = None
    name: str = "custom"

    def __post_init__(self) -> None:
        _require_positive("CellShape", footprint_radius_um=self.footprint_radius_um, height_um=self.height_um)
        if self.kind == "cap":
            if self.sphere_radius_um is not None:
                raise ProblemError("CellShape: sphere_radius_um applies only to kind='truncated-sphere'")
        elif self.kind == "truncated-sphere":
            if self.sphere_radius_um is None:
                raise ProblemError("CellShape: kind='truncated-sphere' needs sphere_radius_um")
            r, c = self.sphere_radius_um, self.footprint_radius_um
            if not c < r:
                raise ProblemError(f"CellShape: contact radius {c} µm must be below the sphere radius {r} µm")
            expected = r + math.sqrt(r * r - c * c)
            if not math.isclose(self.height_um, expected, rel_tol=1e-9):
                raise ProblemError(
                    f"CellShape: a truncated sphere of radius {r} µm and contact radius {c} µm is "
                    f"{expected:.6g} µm high, got height_um={self.height_um}"
                )
        else:
            raise ProblemError(f"CellShape: kind must be 'cap' or 'truncated-sphere', got {self.kind!r}")

    @property
    def max_radius_um(self) -> float:
        """Largest horizontal radius (µm): where neighbours come closest."""
        return self.sphere_radius_um if self.kind == "truncated-sphere" else self.footprint_radius_um

    @property
    def sphere_centre_height_um(self) -> float:
        """Height of the sphere centre above the substrate (truncated sphere only)."""
        if self.kind != "truncated-sphere":
            raise ProblemError("CellShape: only a truncated sphere has a sphere centre")
        return self.height_um - self.sphere_radius_um

    @property
    def volume_um3(self) -> float:
        """Volume of the 3D cell (µm³)."""
        if self.kind == "cap":
            return 2.0 / 3.0 * math.pi * self.footprint_radius_um**2 * self.height_um
        r = self.sphere_radius_um
        cut = 2.0 * r - self.height_um  # height of the spherical cap below the substrate
        return 4.0 / 3.0 * math.pi * r**3 - math.pi * cut**2 * (3.0 * r - cut) / 3.0

    @property
    def section_area_um2(self) -> float:
        """Area of the x–z section through the cell centre (µm²): the 2D cell."""
        if self.kind == "cap":
            return 0.5 * math.pi * self.footprint_radius_um * self.height_um
        r, zc = self.sphere_radius_um, self.sphere_centre_height_um
        # circle minus the segment below z = 0 (chord at distance zc from the centre)
        theta = 2.0 * math.acos(zc / r)
        return math.pi * r * r - 0.5 * r * r * (theta - math.sin(theta))

    def half_width_at_um(self, z_um: float) -> float:
        """Horizontal radius of the cell at height ``z_um`` above the substrate (µm)."""
        if not 0 <= z_um <= self.height_um:
            return 0.0
        if self.kind == "cap":
            return self.footprint_radius_um * math.sqrt(max(0.0, 1.0 - (z_um / self.height_um) ** 2))
        dz = z_um - self.sphere_centre_height_um
        return math.sqrt(max(0.0, self.sphere_radius_um**2 - dz * dz))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> CellShape:
        return from_mapping(cls, data)


def cap_for_height(height_um: float, *, volume_um3: float = CELL_VOLUME_UM3, name: str = "custom") -> CellShape:
    """Half-spheroid cap of the given height with the given volume: a = √(3V / (2πh))."""
    _require_positive("cap_for_height", height_um=height_um, volume_um3=volume_um3)
    return CellShape(math.sqrt(3.0 * volume_um3 / (2.0 * math.pi * height_um)), height_um, name=name)


def truncated_sphere(contact_radius_um: float = SPHERE_CONTACT_RADIUS_UM, *,
                     volume_um3: float = CELL_VOLUME_UM3, name: str = "sphere") -> CellShape:
    """Sphere cut by the substrate in a contact disc, with the given volume (radius by bisection)."""
    _require_positive("truncated_sphere", contact_radius_um=contact_radius_um, volume_um3=volume_um3)

    def volume(r: float) -> float:
        cut = r - math.sqrt(r * r - contact_radius_um**2)
        return 4.0 / 3.0 * math.pi * r**3 - math.pi * cut**2 * (3.0 * r - cut) / 3.0

    lo, hi = contact_radius_um * (1 + 1e-12), max(2.0 * contact_radius_um, 2.0 * volume_um3 ** (1 / 3))
    if volume(lo) > volume_um3:
        raise ProblemError(f"truncated_sphere: contact radius {contact_radius_um} µm is too large for "
                           f"volume {volume_um3} µm³")
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if volume(mid) < volume_um3 else (lo, mid)
    r = 0.5 * (lo + hi)
    return CellShape(contact_radius_um, r + math.sqrt(r * r - contact_radius_um**2), kind="truncated-sphere",
                     sphere_radius_um=r, name=name)


SHAPE_PRESETS = ("sphere", "hemisphere", "high ellipsoid", "flat ellipsoid")


def shape_preset(name: str) -> CellShape:
    """One of the four volume-conserving shapes of SPEC §6 (V = 2094.4 µm³).

    ``"sphere"``: a truncated sphere of radius 7.95 µm with a 3 µm contact disc, 15.3 µm high (the quoted
    18 µm does not conserve the volume); ``"hemisphere"``: r = 10 µm; ``"high ellipsoid"``: h = 5 µm,
    a = 14.1 µm; ``"flat ellipsoid"``: h = 2.5 µm, a = 20 µm. Underscores and hyphens are accepted.
    """
    key = name.strip().lower().replace("_", " ").replace("-", " ")
    if key == "sphere":
        return truncated_sphere()
    if key == "hemisphere":
        return CellShape(HEMISPHERE_RADIUS_UM, HEMISPHERE_RADIUS_UM, name="hemisphere")
    if key == "high ellipsoid":
        return cap_for_height(5.0, name="high ellipsoid")
    if key == "flat ellipsoid":
        return cap_for_height(2.5, name="flat ellipsoid")
    raise ProblemError(f"unknown shape {name!r}; expected one of {list(SHAPE_PRESETS)} or a custom cap")


def shape_from_arguments(shape: str, *, cell_footprint_radius_um: float | None = None,
                         cell_height_um: float | None = None) -> CellShape:
    """A preset by name, or with ``shape="custom"`` the cap of the given footprint radius and height (µm).

    Examples
    --------
    >>> shape_from_arguments("hemisphere").height_um
    10.0
    >>> shape_from_arguments("custom", cell_footprint_radius_um=12.0, cell_height_um=4.0).name
    'custom'
    """
    sizes = ("cell_footprint_radius_um", "cell_height_um")
    if shape == "custom":
        if cell_footprint_radius_um is None or cell_height_um is None:
            raise ParameterError("shape custom needs cell_footprint_radius_um and cell_height_um",
                                 parameters=("shape", *sizes))
        return CellShape(cell_footprint_radius_um, cell_height_um)
    if cell_footprint_radius_um is not None or cell_height_um is not None:
        raise ParameterError("cell_footprint_radius_um and cell_height_um apply only to shape custom",
                             parameters=("shape", *sizes))
    return shape_preset(shape)


# ----------------------------------------------------------------------------------------------------
# box, fluid, flow, material
# ----------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class FlowBox:
    """The fluid box (µm): x from inlet to outlet, y across, z up from the substrate (SPEC §6)."""

    length_um: float = 200.0
    width_um: float = 200.0
    height_um: float = 75.0

    def __post_init__(self) -> None:
        _require_positive("FlowBox", length_um=self.length_um, width_um=self.width_um, height_um=self.height_um)


@dataclasses.dataclass(frozen=True)
class Fluid:
    """Newtonian fluid; defaults: water at 37 °C."""

    density_kg_m3: float = 993.3
    viscosity_pa_s: float = 0.6913e-3

    def __post_init__(self) -> None:
        _require_positive("Fluid", density_kg_m3=self.density_kg_m3, viscosity_pa_s=self.viscosity_pa_s)


INFLOW_KINDS = ("mean", "at-height", "wall-shear-stress")


@dataclasses.dataclass(frozen=True)
class Inflow:
    """The inlet load, given in one of three equivalent ways (SPEC §6); ``given`` records which.

    The developed profile under a free-slip top at height H is u(z) = 1.5·U_mean·(2z/H − z²/H²), so
    u(z) = U_mean·1.5·(2z/H − z²/H²) and the wall shear stress is τ_w = μ·du/dz(0) = 3·μ·U_mean/H.

    Parameters
    ----------
    given : {"mean", "at-height", "wall-shear-stress"}
    value : float
        m/s for the velocities, Pa for the wall shear stress.
    height_um : float, optional
        The height of the given velocity (only for ``"at-height"``).
    """

    given: str = "mean"
    value: float = 0.01
    height_um: float | None = None

    def __post_init__(self) -> None:
        if self.given not in INFLOW_KINDS:
            raise ProblemError(f"Inflow: given must be one of {list(INFLOW_KINDS)}, got {self.given!r}")
        _require_positive("Inflow", value=self.value)
        if self.given == "at-height":
            if self.height_um is None:
                raise ProblemError("Inflow: a velocity at a height needs height_um")
            _require_positive("Inflow", height_um=self.height_um)
        elif self.height_um is not None:
            raise ProblemError(f"Inflow: height_um applies only to given='at-height', not {self.given!r}")

    @staticmethod
    def profile_factor(z_um: float, box_height_um: float) -> float:
        """u(z) / U_mean of the developed free-slip-top profile."""
        s = z_um / box_height_um
        return 1.5 * (2.0 * s - s * s)

    def mean_velocity_m_s(self, box: FlowBox, fluid: Fluid) -> float:
        """The mean inlet velocity (m/s) this inflow amounts to."""
        if self.given == "mean":
            return self.value
        if self.given == "at-height":
            if self.height_um > box.height_um:
                raise ProblemError(f"Inflow: height {self.height_um} µm is above the box top {box.height_um} µm")
            return self.value / self.profile_factor(self.height_um, box.height_um)
        return self.value * box.height_um * 1e-6 / (3.0 * fluid.viscosity_pa_s)

    def velocity_at_height_m_s(self, z_um: float, box: FlowBox, fluid: Fluid) -> float:
        """Inlet velocity (m/s) at height ``z_um``."""
        return self.mean_velocity_m_s(box, fluid) * self.profile_factor(z_um, box.height_um)

    def wall_shear_stress_pa(self, box: FlowBox, fluid: Fluid) -> float:
        """Wall shear stress (Pa) of the undisturbed developed profile."""
        return 3.0 * fluid.viscosity_pa_s * self.mean_velocity_m_s(box, fluid) / (box.height_um * 1e-6)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Inflow:
        return from_mapping(cls, data)


#: The default load: the source study's headline 0.2 m/s inlet velocity at 10 µm height (the hemisphere's top).
DEFAULT_INFLOW = Inflow("at-height", 0.2, 10.0)


def inflow_from_arguments(*, velocity_mean_m_s: float | None = None, velocity_at_height_m_s: float | None = None,
                          wall_shear_stress_pa: float | None = None, height_um: float | None = None) -> Inflow:
    """The inflow from at most one of three ways of giving the load; none given: :data:`DEFAULT_INFLOW`.

    ``height_um`` goes with ``velocity_at_height_m_s`` (default: the height of :data:`DEFAULT_INFLOW`).

    Examples
    --------
    >>> inflow_from_arguments(velocity_mean_m_s=0.05)
    Inflow(given='mean', value=0.05, height_um=None)
    >>> inflow_from_arguments(velocity_at_height_m_s=0.1)
    Inflow(given='at-height', value=0.1, height_um=10.0)
    """
    loads = {"velocity_mean_m_s": velocity_mean_m_s, "velocity_at_height_m_s": velocity_at_height_m_s,
             "wall_shear_stress_pa": wall_shear_stress_pa}
    given = tuple(name for name, value in loads.items() if value is not None)
    if len(given) > 1:
        raise ParameterError(f"give the load one way only, got {' and '.join(given)}", parameters=given)
    if height_um is not None and velocity_at_height_m_s is None:
        raise ParameterError("height_um goes with velocity_at_height_m_s",
                             parameters=("height_um", "velocity_at_height_m_s"))
    if velocity_mean_m_s is not None:
        return Inflow("mean", velocity_mean_m_s)
    if wall_shear_stress_pa is not None:
        return Inflow("wall-shear-stress", wall_shear_stress_pa)
    return Inflow("at-height", DEFAULT_INFLOW.value if velocity_at_height_m_s is None else velocity_at_height_m_s,
                  DEFAULT_INFLOW.height_um if height_um is None else height_um)


def flow_record(inflow: Inflow, box: FlowBox, fluid: Fluid, *, cell_height_um: float | None = None) -> dict[str, Any]:
    """The flow as given and converted (SI, units in the keys); with the cell height also at the cell top."""
    record = {"given": inflow.given, "value": inflow.value, "height_um": inflow.height_um,
              "velocity_mean_m_s": inflow.mean_velocity_m_s(box, fluid),
              "velocity_at_10um_m_s": inflow.velocity_at_height_m_s(10.0, box, fluid)}
    if cell_height_um is not None:
        u_top = inflow.velocity_at_height_m_s(cell_height_um, box, fluid)
        record["velocity_at_cell_top_m_s"] = u_top
    record["wall_shear_stress_pa"] = inflow.wall_shear_stress_pa(box, fluid)
    if cell_height_um is not None:
        record["reynolds_cell"] = fluid.density_kg_m3 * u_top * cell_height_um * 1e-6 / fluid.viscosity_pa_s
    return record


@dataclasses.dataclass(frozen=True)
class Material:
    """The cell material: Young's modulus and Poisson ratio (quasi-incompressible by default).

    The solver's :class:`cellmap.fsi.solid.SolidMaterial` is this material with a constitutive model and a mass
    density; the moduli below serve both (λ and K are infinite at ν = 0.5, which only the solver's mixed
    models accept).
    """

    young_pa: float = 10e3
    poisson_ratio: float = 0.49

    def __post_init__(self) -> None:
        _require_positive("Material", young_pa=self.young_pa)
        if not (isinstance(self.poisson_ratio, (int, float)) and -1.0 < self.poisson_ratio < 0.5):
            raise ProblemError(f"Material: poisson_ratio must lie in (-1, 0.5), got {self.poisson_ratio!r}")

    @property
    def shear_modulus_pa(self) -> float:
        return self.young_pa / (2.0 * (1.0 + self.poisson_ratio))

    @property
    def lame_lambda_pa(self) -> float:
        nu = self.poisson_ratio
        if nu == 0.5:
            return math.inf
        return self.young_pa * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))

    @property
    def bulk_modulus_pa(self) -> float:
        if self.poisson_ratio == 0.5:
            return math.inf
        return self.young_pa / (3.0 * (1.0 - 2.0 * self.poisson_ratio))


# ----------------------------------------------------------------------------------------------------
# fidelity rung and mesh level
# ----------------------------------------------------------------------------------------------------

FLOW_MODELS = ("stokes", "navier-stokes")
SOLID_MODELS = ("linear", "neo-hookean")
COUPLINGS = ("one-way", "two-way")


@dataclasses.dataclass(frozen=True)
class Fidelity:
    """One rung of the fidelity ladder (SPEC §7): flow model, solid model, coupling.

    The name is ``"<flow>/<solid>/<coupling>"``, e.g. ``"navier-stokes/linear/one-way"``; short forms
    ``ns`` and ``nh`` are accepted by :meth:`parse`.
    """

    flow: str = "navier-stokes"
    solid: str = "linear"
    coupling: str = "one-way"

    def __post_init__(self) -> None:
        for field, allowed in (("flow", FLOW_MODELS), ("solid", SOLID_MODELS), ("coupling", COUPLINGS)):
            if getattr(self, field) not in allowed:
                raise ProblemError(f"Fidelity: {field} must be one of {list(allowed)}, got {getattr(self, field)!r}")

    @property
    def name(self) -> str:
        return f"{self.flow}/{self.solid}/{self.coupling}"

    @classmethod
    def parse(cls, text: str) -> Fidelity:
        """Parse ``"ns/nh/two-way"``, ``"stokes/linear/one-way"`` or a full name."""
        aliases = {"ns": "navier-stokes", "nh": "neo-hookean", "neohookean": "neo-hookean", "le": "linear",
                   "oneway": "one-way", "twoway": "two-way"}
        parts = [aliases.get(p.strip().lower(), p.strip().lower()) for p in text.split("/")]
        if len(parts) != 3:
            raise ProblemError(f"fidelity must read FLOW/SOLID/COUPLING (e.g. ns/linear/one-way), got {text!r}")
        return cls(*parts)


#: Mesh levels: element size at the cell surfaces and far away (µm), per dimension. Each level halves
#: (2D) or shrinks by ~1.4 (3D) the sizes of the one before, so convergence studies see a steady ratio.
#: The 2D default (1 µm at the cells) is the coarsest level within 0.5 % of the extrapolated ψ_Mis
#: (``cellmap bench fsi``). 3D "fine" (~270k fluid dof) needs ~8 GB and ~5 min for a ψ run on 2 cores;
#: "finer" and beyond need more memory than a 24 GB workstation has.
MESH_LEVELS: dict[int, dict[str, tuple[float, float]]] = {
    2: {"coarsest": (4.0, 40.0), "coarse": (2.0, 20.0), "default": (1.0, 10.0), "fine": (0.5, 5.0),
        "finer": (0.25, 2.5), "finest": (0.125, 1.25)},
    3: {"coarsest": (2.8, 28.0), "coarse": (2.0, 20.0), "default": (1.4, 14.0), "fine": (1.0, 10.0), "finer": (0.7, 7.0),
        "finest": (0.5, 5.0)},
}


@dataclasses.dataclass(frozen=True)
class MeshLevel:
    """A named mesh level with its element sizes (µm) at the cells and far from them."""

    name: str = "default"
    cell_size_um: float = 1.0
    far_size_um: float = 10.0

    def __post_init__(self) -> None:
        _require_positive("MeshLevel", cell_size_um=self.cell_size_um, far_size_um=self.far_size_um)
        if self.far_size_um < self.cell_size_um:
            raise ProblemError("MeshLevel: far_size_um must be at least cell_size_um")

    @classmethod
    def named(cls, name: str, dim: int) -> MeshLevel:
        if dim not in MESH_LEVELS:
            raise ProblemError(f"dim must be 2 or 3, got {dim!r}")
        if name not in MESH_LEVELS[dim]:
            raise ProblemError(f"unknown mesh level {name!r}; expected one of {list(MESH_LEVELS[dim])}")
        cell, far = MESH_LEVELS[dim][name]
        return cls(name, cell, far)


