"""The solver's problem: cells of given shapes placed in a flow box, with everything needed to solve it.

The parts of a scene (shapes, box, fluid, inflow, material, fidelity rung, mesh level) are the pure types of
:mod:`cellmap.core.scene`, re-exported here; this module adds the placed cells and the :class:`Scene` that
:mod:`cellmap.fsi.scene` turns into meshes and forms. The solver does not know which problem it solves.

Examples
--------
>>> scene = Scene(cells=(Cell(0.0, 0.0), Cell(25.0, 0.0)), dim=2)
>>> [round(c.x_um, 1) for c in scene.placed_cells()]
[87.5, 112.5]
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

from cellmap.core.scene import (CELL_VOLUME_UM3, COUPLINGS, FLOW_MODELS, HEMISPHERE_RADIUS_UM, INFLOW_KINDS,
                                MESH_LEVELS, SHAPE_PRESETS, SOLID_MODELS, SPHERE_CONTACT_RADIUS_UM, CellShape,
                                Fidelity, FlowBox, Fluid, Inflow, Material, MeshLevel, ProblemError, cap_for_height,
                                from_mapping, shape_preset, truncated_sphere)

__all__ = [
    "CELL_VOLUME_UM3", "COUPLINGS", "FLOW_MODELS", "HEMISPHERE_RADIUS_UM", "INFLOW_KINDS", "MESH_LEVELS",
    "MIN_GAP_UM", "REFERENCE_MESHES", "SHAPE_PRESETS", "SOLID_MODELS", "SPHERE_CONTACT_RADIUS_UM", "Cell",
    "CellShape", "Fidelity", "FlowBox", "Fluid", "Inflow", "Material", "MeshLevel", "ProblemError", "Scene",
    "cap_for_height", "shape_preset", "truncated_sphere",
]

#: Ways to mesh the single-cell reference runs of ψ (:attr:`Scene.reference_mesh`).
REFERENCE_MESHES = ("shared", "own")
#: Smallest gap between two cells, or between a cell and a side wall, that the mesher is asked to resolve.
MIN_GAP_UM = 0.5


@dataclasses.dataclass(frozen=True)
class Cell:
    """One cell at (x, y) µm in the scene's frame (x along the flow, y across)."""

    x_um: float
    y_um: float
    shape: CellShape = dataclasses.field(default_factory=lambda: shape_preset("hemisphere"))

    def __post_init__(self) -> None:
        for name in ("x_um", "y_um"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise ProblemError(f"Cell: {name} must be a finite number, got {value!r}")
        if not isinstance(self.shape, CellShape):
            raise ProblemError(f"Cell: shape must be a CellShape, got {type(self.shape).__name__}")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Cell:
        data = dict(data)
        if isinstance(data.get("shape"), Mapping):
            data["shape"] = CellShape.from_dict(data["shape"])
        elif isinstance(data.get("shape"), str):
            data["shape"] = shape_preset(data["shape"])
        return from_mapping(cls, data)


# ----------------------------------------------------------------------------------------------------
# the scene
# ----------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Scene:
    """Cells in a flow box with everything needed to solve it.

    Positions are relative: the midpoint of the cells' bounding box sits at the middle of the box floor
    unless ``origin_um`` gives the box position (µm from the inlet-side corner) of the scene's (0, 0).
    In 2D (the x–z section) every cell must have the same y.
    """

    cells: tuple[Cell, ...]
    dim: int = 2
    box: FlowBox = dataclasses.field(default_factory=FlowBox)
    fluid: Fluid = dataclasses.field(default_factory=Fluid)
    inflow: Inflow = dataclasses.field(default_factory=Inflow)
    material: Material = dataclasses.field(default_factory=Material)
    fidelity: Fidelity = dataclasses.field(default_factory=Fidelity)
    mesh: MeshLevel | None = None
    origin_um: tuple[float, float] | None = None
    #: How the single-cell reference runs of ψ are meshed: ``"shared"`` keeps the scene's own mesh with the
    #: other cells filled with fluid (the mesh around the cell is the same in both runs, so its mesh-to-mesh
    #: scatter cancels in the ratio); ``"own"`` meshes the lone cell afresh.
    reference_mesh: str = "shared"
    #: Indices of cells that are meshed but filled with fluid (set by :meth:`reference_scene`).
    fluid_cells: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.dim not in (2, 3):
            raise ProblemError(f"Scene: dim must be 2 or 3, got {self.dim!r}")
        cells = tuple(self.cells)
        if not cells:
            raise ProblemError("Scene: needs at least one cell")
        if len(cells) > 99:
            raise ProblemError(f"Scene: at most 99 cells, got {len(cells)}")
        if not all(isinstance(c, Cell) for c in cells):
            raise ProblemError("Scene: cells must be Cell objects")
        object.__setattr__(self, "cells", cells)
        if self.mesh is None:
            object.__setattr__(self, "mesh", MeshLevel.named("default", self.dim))
        if self.origin_um is not None:
            origin = tuple(float(v) for v in self.origin_um)
            if len(origin) != 2:
                raise ProblemError(f"Scene: origin_um must be (x, y), got {self.origin_um!r}")
            object.__setattr__(self, "origin_um", origin)
        if self.dim == 2 and len({c.y_um for c in cells}) > 1:
            raise ProblemError("Scene: 2D is the x–z section, every cell needs the same y_um; "
                               f"got {sorted({c.y_um for c in cells})}")
        if self.reference_mesh not in REFERENCE_MESHES:
            raise ProblemError(f"Scene: reference_mesh must be one of {REFERENCE_MESHES}, got {self.reference_mesh!r}")
        fluid_cells = tuple(sorted({int(i) for i in self.fluid_cells}))
        if any(not 0 <= i < len(cells) for i in fluid_cells) or len(fluid_cells) >= len(cells):
            raise ProblemError(f"Scene: fluid_cells {self.fluid_cells!r} must name some, not all, of the "
                               f"{len(cells)} cells")
        object.__setattr__(self, "fluid_cells", fluid_cells)
        self._check_placement()

    @property
    def solid_indices(self) -> tuple[int, ...]:
        """Indices of the cells that are solid (all but :attr:`fluid_cells`), in the order of their tags."""
        return tuple(i for i in range(len(self.cells)) if i not in self.fluid_cells)

    def placed_cells(self) -> tuple[Cell, ...]:
        """The cells in box coordinates (µm from the inlet-side corner of the substrate)."""
        if self.origin_um is None:
            xs, ys = [c.x_um for c in self.cells], [c.y_um for c in self.cells]
            ox = 0.5 * self.box.length_um - 0.5 * (min(xs) + max(xs))
            oy = 0.5 * self.box.width_um - 0.5 * (min(ys) + max(ys))
        else:
            ox, oy = self.origin_um
        if self.dim == 2:
            oy = 0.5 * self.box.width_um - self.cells[0].y_um  # the section through the cell centres
        return tuple(dataclasses.replace(c, x_um=c.x_um + ox, y_um=c.y_um + oy) for c in self.cells)

    def reference_scene(self, index: int) -> Scene:
        """The same scene with only cell ``index`` solid, at the same box position (for ψ).

        With ``reference_mesh="shared"`` the other cells stay in the mesh, filled with fluid; with
        ``"own"`` they are left out and the lone cell gets a mesh of its own.
        """
        if self.reference_mesh == "shared":
            return dataclasses.replace(self, fluid_cells=tuple(j for j in range(len(self.cells)) if j != index))
        placed = self.placed_cells()[index]
        return dataclasses.replace(self, cells=(placed,), origin_um=(0.0, 0.0), fluid_cells=())

    def _check_placement(self) -> None:
        """Overlaps, gaps too thin to mesh and cells outside the box: one clear error, before gmsh."""
        from cellmap.fsi.errors import MeshError  # part A's error hierarchy

        placed = self.placed_cells()
        box = self.box
        for i, c in enumerate(placed):
            r = c.shape.max_radius_um
            if c.shape.height_um > box.height_um - MIN_GAP_UM:
                raise MeshError(f"cell {i} is {c.shape.height_um:g} µm high: it does not fit under the box top "
                                f"at {box.height_um:g} µm")
            walls = {"inlet": c.x_um - r, "outlet": box.length_um - c.x_um - r}
            if self.dim == 3:
                walls.update({"side y=0": c.y_um - r, f"side y={box.width_um:g}": box.width_um - c.y_um - r})
            for wall, gap in walls.items():
                if gap < MIN_GAP_UM:
                    raise MeshError(f"cell {i} at ({c.x_um:g}, {c.y_um:g}) µm in the box leaves a gap of {gap:.3g} µm "
                                    f"to the {wall} wall; at least {MIN_GAP_UM} µm is needed (check origin_um)")
        for i in range(len(placed)):
            for j in range(i + 1, len(placed)):
                a, b = placed[i], placed[j]
                d = math.hypot(a.x_um - b.x_um, a.y_um - b.y_um) if self.dim == 3 else abs(a.x_um - b.x_um)
                gap = d - a.shape.max_radius_um - b.shape.max_radius_um
                if gap <= 0:
                    raise MeshError(f"cells {i} and {j} overlap: centres {d:.3g} µm apart, gap {gap:.3g} µm; "
                                    f"they need a gap of at least {MIN_GAP_UM} µm")
                if gap < MIN_GAP_UM:
                    raise MeshError(f"cells {i} and {j} leave a gap of {gap:.3g} µm, too thin to mesh; "
                                    f"at least {MIN_GAP_UM} µm is needed")

    def to_dict(self) -> dict[str, Any]:
        """Canonical JSON-ready parameters (for outputs and cache keys)."""
        return dataclasses.asdict(self) | {"fidelity": self.fidelity.name}
