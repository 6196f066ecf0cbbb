"""gmsh geometries of the public benchmarks (SPEC §8), with named physical groups and refined size fields.

- :func:`dfg_2d_mesh`: DFG 2D-1 channel 2.2 × 0.41 with a cylinder D = 0.1 at (0.2, 0.2); tags :class:`DfgTag`.
- :func:`dfg_3d_mesh`: DFG 3D-1Z channel 2.5 × 0.41 × 0.41 with a cylinder D = 0.1 at (0.5, 0.2) spanning z.
- :func:`turek_hron_meshes`: Turek–Hron channel 2.5 × 0.41, rigid cylinder r = 0.05 at (0.2, 0.2), elastic
  flag 0.35 × 0.02 behind it; returns the fluid mesh and the flag (solid) mesh cut from one gmsh mesh, so the
  interface nodes coincide; tags :class:`TurekHronTag`.

Each mesh function takes ``size_body_m`` (element size at the bodies), ``size_far_m`` (far field) and
``geometry_order`` (1: straight-sided, 2: curved cells that represent the cylinder to O(h³)). The size
grows linearly from ``size_body_m`` at distance 0 to ``size_far_m`` at ``grading_distance_m``.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import cellmap.fsi.jit  # noqa: F401  (first: it imports dolfinx_solver and guards the JIT cache against killed runs)
import gmsh
import numpy as np
from dolfinx import mesh as dmesh
from dolfinx.io import gmsh as gmshio
from mpi4py import MPI

from cellmap.fsi.errors import MeshError
from cellmap.fsi.geometry import gmsh_session


class DfgTag(IntEnum):
    """Physical groups of the DFG channels."""

    FLUID = 1
    INLET = 2
    OUTLET = 3
    WALLS = 4
    CYLINDER = 5


class TurekHronTag(IntEnum):
    """Physical groups of the Turek–Hron geometry."""

    FLUID = 1
    SOLID = 2
    INLET = 3
    OUTLET = 4
    WALLS = 5
    CYLINDER = 6  # fluid against the rigid cylinder
    INTERFACE = 7  # fluid against the flag
    CLAMP = 8  # flag against the cylinder (bonded)


@dataclass(frozen=True)
class TaggedMesh:
    """A dolfinx mesh with its cell and facet tags."""

    mesh: dmesh.Mesh
    cell_tags: dmesh.MeshTags
    facet_tags: dmesh.MeshTags


def _size_field(model, curves_or_surfaces: list[int], dim: int, size_body: float, size_far: float,
                distance: float) -> None:
    field = model.mesh.field
    dist = field.add("Distance")
    field.setNumbers(dist, "CurvesList" if dim == 1 else "SurfacesList", curves_or_surfaces)
    field.setNumber(dist, "Sampling", 200)
    threshold = field.add("Threshold")
    field.setNumber(threshold, "InField", dist)
    field.setNumber(threshold, "SizeMin", size_body)
    field.setNumber(threshold, "SizeMax", size_far)
    field.setNumber(threshold, "DistMin", 0.0)
    field.setNumber(threshold, "DistMax", distance)
    field.setAsBackgroundMesh(threshold)
    gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
    gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)
    gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 0)


def _to_dolfinx(model, gdim: int, comm: MPI.Comm = MPI.COMM_WORLD) -> TaggedMesh:
    data = gmshio.model_to_mesh(model, comm, 0, gdim=gdim)
    if data.facet_tags is None or data.cell_tags is None:
        raise MeshError("gmsh model lacks cell or facet physical groups; expected both")
    return TaggedMesh(data.mesh, data.cell_tags, data.facet_tags)


def _classify(model, dim: int, rules: dict[int, callable]) -> dict[int, list[int]]:
    """Group entities of dimension ``dim`` by the first rule that accepts their centre of mass."""
    groups: dict[int, list[int]] = {tag: [] for tag in rules}
    for _, entity in model.getEntities(dim):
        com = np.array(model.occ.getCenterOfMass(dim, entity))
        for tag, rule in rules.items():
            if rule(com):
                groups[tag].append(entity)
                break
        else:
            raise MeshError(f"benchmark geometry: unclassified entity {entity} (dim {dim}) at {com.tolist()}")
    return groups


def submesh(whole: TaggedMesh, cell_tag: int) -> TaggedMesh:
    """The cells of ``whole`` tagged ``cell_tag`` as a mesh of their own, with facet tags carried over."""
    msh = whole.mesh
    tdim = msh.topology.dim
    cells = whole.cell_tags.find(cell_tag)
    sub, cell_map, vertex_map, _ = dmesh.create_submesh(msh, tdim, cells)
    msh.topology.create_connectivity(tdim - 1, tdim)
    facet_tags = dmesh.transfer_meshtags_to_submesh(whole.facet_tags, sub, vertex_map, cell_map)
    cell_tags = dmesh.meshtags(sub, tdim, np.arange(len(cells), dtype=np.int32),
                               np.full(len(cells), cell_tag, dtype=np.int32))
    return TaggedMesh(sub, cell_tags, facet_tags)


def dfg_2d_mesh(size_body_m: float, size_far_m: float, *, geometry_order: int = 2,
                grading_distance_m: float = 0.6, comm: MPI.Comm = MPI.COMM_WORLD) -> TaggedMesh:
    """Mesh of the DFG 2D-1 channel (tags :class:`DfgTag`)."""
    length, height, cx, cy, radius = 2.2, 0.41, 0.2, 0.2, 0.05
    with gmsh_session() as model:
        if comm.rank == 0:
            occ = model.occ
            channel = occ.addRectangle(0, 0, 0, length, height)
            disk = occ.addDisk(cx, cy, 0, radius, radius)
            fluid, _ = occ.cut([(2, channel)], [(2, disk)])
            occ.synchronize()
            eps = 1e-6
            groups = _classify(model, 1, {
                DfgTag.INLET: lambda c: abs(c[0]) < eps,
                DfgTag.OUTLET: lambda c: abs(c[0] - length) < eps,
                DfgTag.WALLS: lambda c: abs(c[1]) < eps or abs(c[1] - height) < eps,
                DfgTag.CYLINDER: lambda c: np.hypot(c[0] - cx, c[1] - cy) < radius + eps,
            })
            model.addPhysicalGroup(2, [s for _, s in fluid], DfgTag.FLUID, name="fluid")
            for tag, curves in groups.items():
                model.addPhysicalGroup(1, curves, tag, name=tag.name.lower())
            _size_field(model, groups[DfgTag.CYLINDER], 1, size_body_m, size_far_m, grading_distance_m)
            model.mesh.generate(2)
            model.mesh.setOrder(geometry_order)
        return _to_dolfinx(model, 2, comm)


def dfg_3d_mesh(size_body_m: float, size_far_m: float, *, geometry_order: int = 2,
                grading_distance_m: float = 0.5, comm: MPI.Comm = MPI.COMM_WORLD) -> TaggedMesh:
    """Mesh of the DFG 3D-1Z channel (tags :class:`DfgTag`)."""
    length, height, cx, cy, radius = 2.5, 0.41, 0.5, 0.2, 0.05
    with gmsh_session() as model:
        if comm.rank == 0:
            occ = model.occ
            box = occ.addBox(0, 0, 0, length, height, height)
            cylinder = occ.addCylinder(cx, cy, 0, 0, 0, height, radius)
            fluid, _ = occ.cut([(3, box)], [(3, cylinder)])
            occ.synchronize()
            eps = 1e-6
            groups = _classify(model, 2, {
                DfgTag.INLET: lambda c: abs(c[0]) < eps,
                DfgTag.OUTLET: lambda c: abs(c[0] - length) < eps,
                DfgTag.CYLINDER: lambda c: np.hypot(c[0] - cx, c[1] - cy) < radius + eps
                and eps < c[2] < height - eps,
                DfgTag.WALLS: lambda c: True,
            })
            model.addPhysicalGroup(3, [v for _, v in fluid], DfgTag.FLUID, name="fluid")
            for tag, surfaces in groups.items():
                model.addPhysicalGroup(2, surfaces, tag, name=tag.name.lower())
            _size_field(model, groups[DfgTag.CYLINDER], 2, size_body_m, size_far_m, grading_distance_m)
            model.mesh.generate(3)
            model.mesh.setOrder(geometry_order)
        return _to_dolfinx(model, 3, comm)


TUREK_HRON_POINT_A = (0.6, 0.2)
"""Point A at the flag tip (m)."""


def turek_hron_meshes(size_body_m: float, size_far_m: float, *, size_solid_m: float | None = None,
                      geometry_order: int = 1, grading_distance_m: float = 0.6, fluid: bool = True,
                      solid: bool = True, comm: MPI.Comm = MPI.COMM_WORLD
                      ) -> tuple[TaggedMesh | None, TaggedMesh | None]:
    """Fluid and flag meshes of the Turek–Hron geometry (tags :class:`TurekHronTag`).

    Both are cut (:func:`submesh`) from the same mesh, so their interface nodes coincide. ``size_solid_m`` is the element
    size inside the flag (default ``size_body_m``).
    """
    length, height, cx, cy, radius = 2.5, 0.41, 0.2, 0.2, 0.05
    flag_end, flag_low, flag_high = 0.6, 0.19, 0.21
    size_solid_m = size_body_m if size_solid_m is None else size_solid_m
    result: list[TaggedMesh | None] = [None, None]
    with gmsh_session() as model:
        if comm.rank == 0:
            occ = model.occ
            channel = occ.addRectangle(0, 0, 0, length, height)
            disk = occ.addDisk(cx, cy, 0, radius, radius)
            box = occ.addRectangle(cx, flag_low, 0, flag_end - cx, flag_high - flag_low)
            flag, _ = occ.cut([(2, box)], [(2, disk)], removeTool=False)
            fluid_region, _ = occ.cut([(2, channel)], [(2, disk)] + flag, removeTool=False)
            occ.fragment(fluid_region, flag)
            occ.synchronize()
            eps = 1e-6
            surfaces = _classify(model, 2, {
                TurekHronTag.SOLID: lambda c: flag_low < c[1] < flag_high and c[0] > cx + radius * 0.5
                and abs(c[0] - 0.42) < 0.05,
                TurekHronTag.FLUID: lambda c: True,
            })
            curves = _classify(model, 1, {
                TurekHronTag.INLET: lambda c: abs(c[0]) < eps,
                TurekHronTag.OUTLET: lambda c: abs(c[0] - length) < eps,
                TurekHronTag.WALLS: lambda c: abs(c[1]) < eps or abs(c[1] - height) < eps,
                TurekHronTag.CLAMP: lambda c: abs(np.hypot(c[0] - cx, c[1] - cy) - radius) < 2e-3
                and flag_low - eps < c[1] < flag_high + eps,
                TurekHronTag.CYLINDER: lambda c: np.hypot(c[0] - cx, c[1] - cy) < radius + eps,
                TurekHronTag.INTERFACE: lambda c: flag_low - eps < c[1] < flag_high + eps and c[0] > cx,
            })
            body = curves[TurekHronTag.CYLINDER] + curves[TurekHronTag.INTERFACE]
            field = model.mesh.field
            dist = field.add("Distance")
            field.setNumbers(dist, "CurvesList", body)
            field.setNumber(dist, "Sampling", 400)
            threshold = field.add("Threshold")
            field.setNumber(threshold, "InField", dist)
            field.setNumber(threshold, "SizeMin", size_body_m)
            field.setNumber(threshold, "SizeMax", size_far_m)
            field.setNumber(threshold, "DistMin", 0.0)
            field.setNumber(threshold, "DistMax", grading_distance_m)
            in_solid = field.add("Constant")
            field.setNumber(in_solid, "VIn", size_solid_m)
            field.setNumber(in_solid, "VOut", 1e22)
            field.setNumbers(in_solid, "SurfacesList", surfaces[TurekHronTag.SOLID])
            field.setNumber(in_solid, "IncludeBoundary", 1)
            combined = field.add("Min")
            field.setNumbers(combined, "FieldsList", [threshold, in_solid])
            field.setAsBackgroundMesh(combined)
            gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
            gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)
            gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 0)
            model.mesh.generate(2)
            model.mesh.setOrder(geometry_order)
            model.addPhysicalGroup(2, surfaces[TurekHronTag.FLUID], TurekHronTag.FLUID, name="fluid")
            model.addPhysicalGroup(2, surfaces[TurekHronTag.SOLID], TurekHronTag.SOLID, name="solid")
            for tag, entities in curves.items():
                model.addPhysicalGroup(1, entities, tag, name=tag.name.lower())
        whole = _to_dolfinx(model, 2, comm)
    for index, (wanted, region) in enumerate([(fluid, TurekHronTag.FLUID), (solid, TurekHronTag.SOLID)]):
        if wanted:
            result[index] = submesh(whole, region)
    return result[0], result[1]
