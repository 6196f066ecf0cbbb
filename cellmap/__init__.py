"""cellmap: per-cell hydrodynamic influence factor psi from microscopy images of adherent cells.

The image half (reading, segmentation, measurements, overlays) lives here; the influence models in
:mod:`cellmap.models`; the fluid-structure solver in :mod:`cellmap.fsi` (the only package importing dolfinx and gmsh).
"""

__version__ = "0.1.0"
