"""The embedded fluid-structure interaction solver (gmsh + dolfinx).

This is the only package that imports dolfinx and gmsh; import it lazily from anywhere else.
"""
