"""Cells in the flow box as one conforming gmsh mesh (OCC boolean fragments), read into dolfinx.

2D is the x–z section (gmsh's y is the physical z); 3D is the 200 × 200 × 75 µm box with the cells as
spheroidal caps (or truncated spheres) bonded to the substrate. Coordinates are in **µm**: the scene
solver works in µm for conditioning (element sizes of order one) and converts results to SI.

Physical groups are the members of :class:`Tag`; cell ``i`` gets ``Tag.CELL + i`` (its volume),
``Tag.INTERFACE + i`` (its wetted surface) and ``Tag.FOOTPRINT + i`` (its bonded base).

Examples
--------
>>> from cellmap.fsi.problem import MESH_LEVELS, Cell, Scene
>>> cm = build_cell_mesh(Scene(cells=(Cell(0.0, 0.0),), dim=2))   # doctest: +SKIP
>>> cm.mesh.topology.dim                                             # doctest: +SKIP
2
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import math

import numpy as np

from cellmap.fsi.errors import MeshError
from cellmap.fsi.problem import MESH_LEVELS, Cell, Scene


#: Thickness of the layer of uniformly fine elements on every cell surface (µm).
REFINED_LAYER_UM = 2.0
#: Distance from the cells over which the element size grows to the far-field size (µm).
GRADING_DISTANCE_UM = 40.0
#: Elements across the narrowest part of a gap between two cells at the default mesh level.
GAP_ELEMENTS = 4.0


class Tag(enum.IntEnum):
    """Physical group tags, named the same in gmsh (lower case).

    The two side walls (3D) are separate tags: a free-slip wall must be one plane.
    """

    FLUID = 1
    INLET = 2
    OUTLET = 3
    TOP = 4
    SIDE_Y0 = 5
    SUBSTRATE = 6
    SIDE_Y1 = 7
    CELL = 100
    INTERFACE = 200
    FOOTPRINT = 300


@dataclasses.dataclass
class SubMesh:
    """A fluid or solid submesh with its facet (and cell) tags carried over from the parent mesh."""

    mesh: object
    facet_tags: object
    cell_tags: object
    cell_map: object
    vertex_map: object


@dataclasses.dataclass
class CellMesh:
    """The conforming fluid + cells mesh of a scene (coordinates in µm).

    Attributes
    ----------
    mesh, cell_tags, facet_tags
        dolfinx mesh and its :class:`Tag` markers.
    cells : tuple of Cell
        The cells in box coordinates, index ``i`` matching ``Tag.CELL + i``.
    dim : int
    num_cells_gmsh : int
        Number of mesh cells (elements) written by gmsh.
    mesh_time_s : float
        Wall time of gmsh meshing.
    """

    mesh: object
    cell_tags: object
    facet_tags: object
    cells: tuple[Cell, ...]
    dim: int
    num_cells_gmsh: int
    mesh_time_s: float

    def _submesh(self, cell_markers: list[int]) -> SubMesh:
        import dolfinx.mesh

        tdim = self.mesh.topology.dim
        entities = np.unique(np.concatenate([self.cell_tags.find(m) for m in cell_markers])).astype(np.int32)
        sub, cell_map, vertex_map, _ = dolfinx.mesh.create_submesh(self.mesh, tdim, entities)
        self.mesh.topology.create_connectivity(tdim - 1, tdim)
        facets = dolfinx.mesh.transfer_meshtags_to_submesh(self.facet_tags, sub, vertex_map, cell_map)
        cells = dolfinx.mesh.transfer_meshtags_to_submesh(self.cell_tags, sub, vertex_map, cell_map)
        sub.topology.create_connectivity(tdim - 1, tdim)
        return SubMesh(sub, facets, cells, cell_map, vertex_map)

    def fluid_submesh(self) -> SubMesh:
        """The fluid subdomain with inlet, outlet, top, sides, substrate and interface tags."""
        return self._submesh([int(Tag.FLUID)])

    def solid_submesh(self) -> SubMesh:
        """All cells together, with footprint and interface tags."""
        return self._submesh([int(Tag.CELL) + i for i in range(len(self.cells))])


def _cell_entity(occ, cell: Cell, dim: int) -> int:
    """Create one cell body (above z = 0) and return its OCC tag."""
    s = cell.shape
    margin = s.max_radius_um + 1.0
    if dim == 2:
        if s.kind == "cap":
            # OCC disks need rx >= ry: build the tall ones lying down and turn them up
            rx, rz = s.footprint_radius_um, s.height_um
            body = occ.addDisk(cell.x_um, 0.0, 0.0, max(rx, rz), min(rx, rz))
            if rz > rx:
                occ.rotate([(2, body)], cell.x_um, 0.0, 0.0, 0.0, 0.0, 1.0, math.pi / 2)
        else:
            body = occ.addDisk(cell.x_um, s.sphere_centre_height_um, 0.0, s.sphere_radius_um, s.sphere_radius_um)
        keep = occ.addRectangle(cell.x_um - margin, 0.0, 0.0, 2 * margin, s.height_um + 1.0)
        out, _ = occ.intersect([(2, body)], [(2, keep)])
        if len(out) != 1:
            raise MeshError(f"gmsh could not cut the cell at x = {cell.x_um:g} µm at the substrate "
                            f"({len(out)} pieces); move it by a fraction of a µm")
        return out[0][1]
    # 3D: the part of the sphere above the substrate straight from its polar-angle limits, no boolean (an
    # OCC intersection with a box failed at some exact positions)
    if s.kind == "cap":
        body = occ.addSphere(cell.x_um, cell.y_um, 0.0, 1.0, angle1=0.0, angle2=math.pi / 2)
        occ.dilate([(3, body)], cell.x_um, cell.y_um, 0.0, s.footprint_radius_um, s.footprint_radius_um, s.height_um)
        return body
    zc = s.sphere_centre_height_um
    return occ.addSphere(cell.x_um, cell.y_um, zc, s.sphere_radius_um, angle1=-math.asin(zc / s.sphere_radius_um),
                         angle2=math.pi / 2)


def _body_surfaces(gmsh, dim: int, cell_children: list[list[int]], eps: float) -> list[tuple[list[int], list[int]]]:
    """(wetted surface, footprint) boundary entities of every cell body, solid or fluid-filled."""
    surfaces = []
    for children in cell_children:
        wetted, feet = [], []
        for _, b in gmsh.model.getBoundary([(dim, t) for t in children], combined=True, oriented=False):
            # OCC bounding boxes are loose; the centre of mass of a footprint lies on the substrate
            centre_z = gmsh.model.occ.getCenterOfMass(dim - 1, abs(b))[dim - 1]
            (feet if abs(centre_z) < eps else wetted).append(abs(b))
        surfaces.append((wetted, feet))
    return surfaces


def _classify_boundary(gmsh, scene: Scene, body_surfaces: list[tuple[list[int], list[int]]],
                       fluid: list[int]) -> dict[int, list[int]]:
    """Group the boundary entities of the fragments into :class:`Tag` physical groups.

    Solid cells are numbered in the order of :attr:`Scene.solid_indices`; a fluid-filled cell's wetted
    surface lies inside the fluid and its footprint is substrate.
    """
    dim = scene.dim
    box = scene.box
    length, width, height = box.length_um, box.width_um, box.height_um
    eps = 1e-6 * max(length, height)
    groups: dict[int, list[int]] = {}

    def add(tag: int, entity: int) -> None:
        groups.setdefault(int(tag), []).append(entity)

    cell_surface: set[int] = set()
    for i, body in enumerate(scene.solid_indices):
        wetted, feet = body_surfaces[body]
        cell_surface.update(wetted + feet)
        for b in wetted:
            add(Tag.INTERFACE + i, b)
        for b in feet:
            add(Tag.FOOTPRINT + i, b)
    for _, b in gmsh.model.getBoundary([(dim, t) for t in fluid], combined=True, oriented=False):
        b = abs(b)
        if b in cell_surface:
            continue
        # the box faces are planar: their centre of mass lies on their plane
        x, y, z = gmsh.model.occ.getCenterOfMass(dim - 1, b)
        vertical = y if dim == 2 else z  # the physical z
        if abs(x) < eps:
            add(Tag.INLET, b)
        elif abs(x - length) < eps:
            add(Tag.OUTLET, b)
        elif abs(vertical - height) < eps:
            add(Tag.TOP, b)
        elif abs(vertical) < eps:
            add(Tag.SUBSTRATE, b)
        elif dim == 3 and abs(y) < eps:
            add(Tag.SIDE_Y0, b)
        elif dim == 3 and abs(y - width) < eps:
            add(Tag.SIDE_Y1, b)
        else:
            raise MeshError(f"boundary entity {b} centred at ({x:.3g}, {y:.3g}, {z:.3g}) µm belongs to no known boundary")
    return groups


def _size_fields(gmsh, scene: Scene, cells: tuple[Cell, ...], body_surfaces: list[tuple[list[int], list[int]]]) -> None:
    """Fine at the cells, finer in narrow gaps and at contact lines, coarse far away.

    Every cell body counts, fluid-filled ones too: a reference run with the other cells filled with fluid
    gets the very mesh of its scene.
    """
    dim = scene.dim
    field = gmsh.model.mesh.field
    h_cell, h_far = scene.mesh.cell_size_um, scene.mesh.far_size_um
    interfaces = [e for wetted, _ in body_surfaces for e in wetted]
    fields = []

    dist = field.add("Distance")
    field.setNumbers(dist, "CurvesList" if dim == 2 else "SurfacesList", interfaces)
    field.setNumber(dist, "Sampling", 400 if dim == 2 else 60)
    grow = field.add("Threshold")
    field.setNumber(grow, "InField", dist)
    field.setNumber(grow, "SizeMin", h_cell)
    field.setNumber(grow, "SizeMax", h_far)
    # fixed distances (µm), so that every mesh level is a uniform refinement of the same grading
    field.setNumber(grow, "DistMin", REFINED_LAYER_UM)
    field.setNumber(grow, "DistMax", GRADING_DISTANCE_UM)
    fields.append(grow)

    # narrow gaps: GAP_ELEMENTS elements across the gap at its narrowest (the substrate) on the default
    # level, and the same fraction of the cell size on every level, so that each level stays a uniform
    # refinement of the others (a fixed gap size would leave the gap unrefined between coarse levels)
    h_default = MESH_LEVELS[dim]["default"][0]
    for i in range(len(cells)):
        for j in range(i + 1, len(cells)):
            a, b = cells[i], cells[j]
            d = math.hypot(a.x_um - b.x_um, a.y_um - b.y_um)
            gap = d - a.shape.max_radius_um - b.shape.max_radius_um
            size_fraction = gap / (GAP_ELEMENTS * h_default)
            if size_fraction >= 1.0:
                continue
            t = (a.shape.max_radius_um + 0.5 * gap) / d
            ball = field.add("Ball")
            field.setNumber(ball, "XCenter", a.x_um + t * (b.x_um - a.x_um))
            field.setNumber(ball, "YCenter", 0.0 if dim == 2 else a.y_um + t * (b.y_um - a.y_um))
            field.setNumber(ball, "ZCenter", 0.0)
            field.setNumber(ball, "Radius", max(2.0 * gap, 2.0 * h_default))
            field.setNumber(ball, "VIn", size_fraction * h_cell)
            field.setNumber(ball, "VOut", h_far)
            fields.append(ball)

    # the fluid wedge at the contact line of a truncated sphere
    for i, c in enumerate(cells):
        if c.shape.kind != "truncated-sphere":
            continue
        feet = body_surfaces[i][1]
        edges = {abs(e[1]) for e in gmsh.model.getBoundary([(dim - 1, f) for f in feet], combined=True,
                                                           oriented=False)}
        wedge = field.add("Distance")
        field.setNumbers(wedge, "PointsList" if dim == 2 else "CurvesList", sorted(edges))
        near = field.add("Threshold")
        field.setNumber(near, "InField", wedge)
        field.setNumber(near, "SizeMin", h_cell / 4.0)
        field.setNumber(near, "SizeMax", h_far)
        field.setNumber(near, "DistMin", 0.5 * c.shape.footprint_radius_um)
        field.setNumber(near, "DistMax", 3.0 * c.shape.footprint_radius_um)
        fields.append(near)

    smallest = field.add("Min")
    field.setNumbers(smallest, "FieldsList", fields)
    field.setAsBackgroundMesh(smallest)
    for option in ("Mesh.MeshSizeExtendFromBoundary", "Mesh.MeshSizeFromPoints", "Mesh.MeshSizeFromCurvature"):
        gmsh.option.setNumber(option, 0)


@contextlib.contextmanager
def gmsh_session(model_name: str = "cellmap"):
    """A quiet gmsh session holding one new model (``gmsh.model`` is yielded); the only way cellmap runs gmsh.

    gmsh is initialised here unless it already runs; a session started here is finalised at the end (so no
    option outlives it), inside a running one only the model is removed.
    """
    import cellmap.fsi.jit  # noqa: F401  (first: it imports dolfinx_solver and guards the JIT cache)
    import gmsh

    started_here = not gmsh.isInitialized()
    if started_here:
        gmsh.initialize(interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add(model_name)
        yield gmsh.model
    finally:
        if started_here:
            gmsh.finalize()
        elif gmsh.model.list():
            gmsh.model.remove()


def build_cell_mesh(scene: Scene, *, comm=None) -> CellMesh:
    """Mesh the flow box with the scene's cells (µm) and read it into dolfinx.

    Overlapping cells, gaps too thin to mesh and cells outside the box are rejected with a
    :class:`~cellmap.fsi.errors.MeshError` when the :class:`~cellmap.fsi.problem.Scene` is built, before gmsh runs.
    gmsh runs on rank 0; dolfinx distributes the mesh over ``comm``.

    Parameters
    ----------
    scene : Scene
    comm : mpi4py communicator, optional
        Defaults to ``MPI.COMM_WORLD``.

    Returns
    -------
    CellMesh
    """
    import time

    import cellmap.fsi.jit  # noqa: F401  (first: it imports dolfinx_solver and guards the JIT cache)
    import gmsh
    from dolfinx.io import gmsh as gmshio
    from mpi4py import MPI

    comm = MPI.COMM_WORLD if comm is None else comm
    cells = scene.placed_cells()
    dim = scene.dim
    box = scene.box
    started = time.perf_counter()
    num_elements = 0
    with gmsh_session("cellmap-scene"):
        if comm.rank == 0:
            occ = gmsh.model.occ
            if dim == 2:
                outer = occ.addRectangle(0.0, 0.0, 0.0, box.length_um, box.height_um)
            else:
                outer = occ.addBox(0.0, 0.0, 0.0, box.length_um, box.width_um, box.height_um)
            bodies = [_cell_entity(occ, c, dim) for c in cells]
            _, children = occ.fragment([(dim, outer)], [(dim, b) for b in bodies])
            occ.synchronize()
            cell_children = [[t for _, t in children[1 + i]] for i in range(len(cells))]
            inside = {t for ch in cell_children for t in ch}
            fluid = [t for _, t in children[0] if t not in inside]
            if not fluid or any(not ch for ch in cell_children):
                raise MeshError("gmsh fragments lost the fluid or a cell: check the cell positions")
            fluid += [t for i in scene.fluid_cells for t in cell_children[i]]
            body_surfaces = _body_surfaces(gmsh, dim, cell_children, 1e-6 * max(box.length_um, box.height_um))
            groups = _classify_boundary(gmsh, scene, body_surfaces, fluid)
            gmsh.model.addPhysicalGroup(dim, fluid, int(Tag.FLUID), name="fluid")
            for i, body in enumerate(scene.solid_indices):
                gmsh.model.addPhysicalGroup(dim, cell_children[body], int(Tag.CELL) + i, name=f"cell_{i}")
            for tag, entities in sorted(groups.items()):
                if tag >= Tag.CELL:
                    base = Tag(tag - (tag - 100) % 100)
                    name = f"{base.name.lower()}_{tag - base}"
                else:
                    name = Tag(tag).name.lower()
                gmsh.model.addPhysicalGroup(dim - 1, entities, tag, name=name)
            _size_fields(gmsh, scene, cells, body_surfaces)
            gmsh.option.setNumber("Mesh.Algorithm", 6)
            gmsh.option.setNumber("Mesh.Algorithm3D", 1)
            gmsh.model.mesh.generate(dim)
            _, tags, _ = gmsh.model.mesh.getElements(dim)
            num_elements = int(sum(len(t) for t in tags))
        num_elements = comm.bcast(num_elements, root=0)
        data = gmshio.model_to_mesh(gmsh.model, comm, 0, gdim=dim)
    mesh_time = time.perf_counter() - started
    solid_cells = tuple(cells[i] for i in scene.solid_indices)
    return CellMesh(data.mesh, data.cell_tags, data.facet_tags, solid_cells, dim, num_elements, mesh_time)
