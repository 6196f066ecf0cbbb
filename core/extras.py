"""Optional parts of cellmap and the one line that says how to install them.

``pip install cellmap`` is the image side (segment, overlay, psi, density, and analyze with the embedded or a
given pair map); the solver stack (dolfinx, gmsh, pyvista, Dask distributed: 600 MB) is the extra
``cellmap[solver]``, needed only to calibrate, simulate, validate or render. Imports nothing of the project.
"""

from __future__ import annotations

import importlib.util

#: Extra name -> {import name: distribution it comes from}.
EXTRAS = {
    "solver": {"dolfinx_solver": "dolfinx-solver-real", "dolfinx": "dolfinx-solver-real", "gmsh": "gmsh"},
    "render": {"pyvista": "pyvista"},
    "cluster": {"distributed": "distributed"},
    "parquet": {"pyarrow": "pyarrow"},
}
#: The pip extra that installs each part (the render and cluster parts come with the solver).
PIP_EXTRA = {"solver": "solver", "render": "solver", "cluster": "solver", "parquet": "parquet"}


class MissingExtraError(ImportError):
    """An optional part of cellmap that a command needs is not installed."""


def missing(part: str) -> list[str]:
    """The distributions of ``part`` (a key of :data:`EXTRAS`) whose modules cannot be found."""
    absent = []
    for module, distribution in EXTRAS[part].items():
        try:
            found = importlib.util.find_spec(module) is not None
        except (ImportError, ValueError):
            found = False
        if not found and distribution not in absent:
            absent.append(distribution)
    return absent


def require(part: str, what: str) -> None:
    """Raise :class:`MissingExtraError` with one line naming the install command when ``part`` is absent.

    Parameters
    ----------
    part : {"solver", "render", "cluster", "parquet"}
    what : str
        What needs it, as the user asked for it (``"cellmap calibrate"``).
    """
    absent = missing(part)
    if absent:
        raise MissingExtraError(f"{what} needs the {part} part of cellmap, which is not installed "
                                f"(missing {', '.join(absent)}): pip install 'cellmap[{PIP_EXTRA[part]}]'")
