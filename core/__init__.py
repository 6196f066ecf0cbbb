"""The bottom layer: the scene as data and the small I/O helpers that every other package shares.

It imports nothing of the project, so :mod:`cellmap.models`, :mod:`cellmap.fsi` and :mod:`cellmap` can all build on it
without import cycles: :mod:`cellmap.core.scene` (cell shapes, flow box, fluid, inflow, material, fidelity rung,
mesh level; pure Python), :mod:`cellmap.core.atomicio` (atomic file writes) and :mod:`cellmap.core.jsonable` (plain-JSON
conversion of numpy-laden records).
"""
