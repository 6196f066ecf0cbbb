"""Fields of a solved scene for the eye: VTK files for ParaView and an off-screen pyvista picture.

:func:`scene_grids` turns the solution into pyvista grids (computation); :func:`render_scene` draws the
grids (σ_zz on the cells, the velocity magnitude on the fluid: the whole section in 2D, the x–z slice
through the cells in 3D) and returns the image as an array; :func:`write_png` saves it atomically.
Coordinates are shown in µm (the mesh unit of :mod:`cellmap.fsi.scene`), σ_zz in Pa, the velocity in m/s: the
scene's fields in µm/s and µm are converted to SI here.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from cellmap.core.atomicio import atomic_path


def _p1(function, shape=()):
    """Interpolate a Function into the P1 space of its mesh (for VTK, whose cells are linear)."""
    from dolfinx import fem

    msh = function.function_space.mesh
    space = fem.functionspace(msh, ("Lagrange", 1, shape) if shape else ("Lagrange", 1))
    out = fem.Function(space, name=function.name)
    out.interpolate(function)
    return out


def _sigma_zz(solution, dim: int):
    """σ_zz of the solid (Pa) as a DG1 scalar Function."""
    from dolfinx import fem

    from cellmap.fsi.solid import cauchy_stress

    msh = solution.u.function_space.mesh
    space = fem.functionspace(msh, ("Discontinuous Lagrange", 1))
    out = fem.Function(space, name="sigma_zz_pa")
    axis = dim - 1 if dim == 3 else 1  # the physical z is the last mesh axis
    out.interpolate(fem.Expression(cauchy_stress(solution)[axis, axis], space.element.interpolation_points))
    return out


def write_vtk(solution, folder: str | os.PathLike) -> list[Path]:
    """Write velocity (m/s), pressure (Pa), displacement (m) and σ_zz (Pa) as VTK (``.pvd`` + ``.vtu``).

    Lengths in the files are µm (the mesh unit). Files are written to a temporary folder next to
    ``folder`` and moved in when complete, so a failure leaves nothing half-written.
    """
    import gc
    import shutil
    import tempfile

    from dolfinx.io import VTKFile

    flow, solid = solution.fields["flow"], solution.fields["solid"]
    dim = solution.scene.dim
    comm = flow.u.function_space.mesh.comm
    target = Path(folder)
    tmp = None
    if comm.rank == 0:
        target.mkdir(parents=True, exist_ok=True)
        tmp = tempfile.mkdtemp(prefix=".vtk-", dir=target)
    tmp = Path(comm.bcast(tmp, root=0))
    velocity = _p1(flow.u, (dim,))
    velocity.x.array[:] *= 1e-6  # µm/s -> m/s
    velocity.name = "velocity_m_s"
    displacement = _p1(solid.u, (dim,))
    displacement.x.array[:] *= 1e-6  # µm -> m
    displacement.name = "displacement_m"
    sigma_zz = _p1(_sigma_zz(solid, dim))
    sigma_zz.name = "sigma_zz_pa"
    pressure = flow.p
    pressure.name = "pressure_pa"
    names = []
    for name, function in (("fluid_velocity", velocity), ("fluid_pressure", pressure),
                           ("cells_displacement", displacement), ("cells_sigma_zz", sigma_zz)):
        vtk = VTKFile(comm, str(tmp / f"{name}.pvd"), "w")
        vtk.write_function(function, 0.0)
        vtk.close()
        del vtk  # the writer rewrites its .pvd when destroyed: destroy it before the files move
        names.append(name)
    gc.collect()
    comm.barrier()
    written = []
    if comm.rank == 0:
        for item in sorted(tmp.iterdir()):
            os.replace(item, target / item.name)
            written.append(target / item.name)
        shutil.rmtree(tmp, ignore_errors=True)
    return comm.bcast(written, root=0)


def scene_grids(solution):
    """pyvista grids of one process: the cells with ``sigma_zz_pa`` and the fluid with ``speed_m_s``."""
    import pyvista
    from dolfinx import plot

    flow, solid = solution.fields["flow"], solution.fields["solid"]
    dim = solution.scene.dim
    sigma_zz = _sigma_zz(solid, dim)
    cells = pyvista.UnstructuredGrid(*plot.vtk_mesh(sigma_zz.function_space))
    cells.point_data["sigma_zz_pa"] = sigma_zz.x.array.real
    velocity = _p1(flow.u, (dim,))
    fluid = pyvista.UnstructuredGrid(*plot.vtk_mesh(velocity.function_space))
    values = velocity.x.array.reshape(-1, dim) * 1e-6
    fluid.point_data["speed_m_s"] = np.linalg.norm(values, axis=1)
    return cells, fluid


def render_scene(cells, fluid, *, dim: int, slice_y_um: float | None = None,
                 window_size: tuple[int, int] = (1400, 700)) -> np.ndarray:
    """Draw σ_zz on the cells and the fluid speed (a slice in 3D); return the RGB image array."""
    plotter = scene_plotter(cells, fluid, dim=dim, slice_y_um=slice_y_um, window_size=window_size)
    image = plotter.screenshot(return_img=True)
    plotter.close()
    return image


def scene_plotter(cells, fluid, *, dim: int, slice_y_um: float | None = None,
                  window_size: tuple[int, int] = (1400, 700)):
    """The off-screen pyvista plotter of :func:`render_scene`: σ_zz (Pa) on the cells on a range symmetric about
    0, the fluid speed (m/s) from 0, an x–y–z orientation triad (x the flow, z up), a scale bar in µm on the
    substrate and colour bars with three significant digits."""
    import pyvista
    from vtkmodules.vtkCommonCore import vtkLogger

    # off screen VTK first tries an X display and logs "bad X server connection" where there is none, then
    # renders all the same: only errors reach stderr
    vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_ERROR)
    pyvista.OFF_SCREEN = True
    plotter = pyvista.Plotter(off_screen=True, window_size=list(window_size))
    bounds = cells.bounds
    # the footprint edges carry stress peaks: a robust symmetric range shows the rest of the cell
    limit = float(np.percentile(np.abs(cells.point_data["sigma_zz_pa"]), 98)) or 1.0
    stress = {"scalars": "sigma_zz_pa", "cmap": "coolwarm", "clim": (-limit, limit)}
    # the speed is 0 on every wall: its bar starts at 0, not at a rounding residue such as 4.46e-21
    top_speed = float(np.max(fluid.point_data["speed_m_s"])) or 1.0
    speed = {"scalars": "speed_m_s", "cmap": "viridis", "clim": (0.0, top_speed)}
    speed_bar = {"title": "speed (m/s)", "vertical": True, "position_x": 0.88, "position_y": 0.1, "fmt": "%.3g",
                 "n_labels": 5}
    stress_bar = {"title": "sigma_zz (Pa)", "vertical": True, "position_x": 0.02, "position_y": 0.1,
                  "fmt": "%.3g", "n_labels": 5}
    if dim == 2:
        plotter.add_mesh(fluid, **speed, scalar_bar_args=speed_bar)
        plotter.add_mesh(cells, **stress, scalar_bar_args=stress_bar)
        plotter.view_xy()
        cx, cz = 0.5 * (bounds[0] + bounds[1]), 0.5 * (bounds[2] + bounds[3])
        width = bounds[1] - bounds[0] + 40.0
        plotter.camera.focal_point = (cx, cz + 5.0, 0.0)
        plotter.camera.position = (cx, cz + 5.0, 2.0 * width)
        plotter.camera.parallel_projection = True
        plotter.camera.parallel_scale = 0.3 * width
        bar_from, bar_axis = (bounds[0], bounds[2] - 3.0, 0.0), 0  # below the cells, along x
        plotter.add_axes(xlabel="x (flow)", ylabel="z", zlabel="", line_width=3, viewport=_TRIAD_VIEWPORT)
    else:
        y = 0.5 * (bounds[2] + bounds[3]) if slice_y_um is None else slice_y_um
        section = fluid.slice(normal="y", origin=(0.5 * (bounds[0] + bounds[1]), y, 10.0))
        plotter.add_mesh(section, **speed, opacity=0.85, scalar_bar_args=speed_bar)
        plotter.add_mesh(cells, **stress, scalar_bar_args=stress_bar)
        cx, cy = 0.5 * (bounds[0] + bounds[1]), 0.5 * (bounds[2] + bounds[3])
        plotter.camera.focal_point = (cx, cy, 5.0)
        plotter.camera.position = (cx - 35.0, cy - 90.0, 55.0)
        plotter.camera.up = (0.0, 0.0, 1.0)
        bar_from, bar_axis = (bounds[0], bounds[2] - 5.0, 0.0), 0  # on the substrate in front of the cells
        plotter.add_axes(xlabel="x (flow)", ylabel="y", zlabel="z", line_width=3, viewport=_TRIAD_VIEWPORT)
    length_um = _round_length(0.3 * (bounds[1] - bounds[0]))
    bar_to = list(bar_from)
    bar_to[bar_axis] += length_um
    plotter.add_mesh(pyvista.Line(bar_from, bar_to), color="black", line_width=5, name="scale_bar")
    label_at = list(bar_from)
    label_at[bar_axis] += length_um / 2
    label_at[1 if dim == 2 else 2] += 1.5  # just above the bar
    plotter.add_point_labels([label_at], [f"{length_um:g} µm"],
                             font_size=14, shape=None, show_points=False, always_visible=True, name="scale_bar_label")
    plotter.add_text("flow along +x; lengths in µm", font_size=10)
    return plotter


#: Where the orientation triad goes (fractions of the window: x0, y0, x1, y1): beside the speed bar.
_TRIAD_VIEWPORT = (0.7, 0.0, 0.87, 0.3)


def _round_length(target_um: float) -> float:
    """1, 2 or 5 × 10^k µm, the largest not above ``target_um`` (scale bars)."""
    power = 10 ** np.floor(np.log10(max(target_um, 1e-9)))
    return float(next(step * power for step in (5, 2, 1) if step * power <= target_um))


def write_png(image: np.ndarray, path: str | os.PathLike) -> None:
    """Save an RGB(A) image array as PNG, atomically."""
    import matplotlib.image

    with atomic_path(path, suffix=".png") as tmp:
        matplotlib.image.imsave(tmp, image)
