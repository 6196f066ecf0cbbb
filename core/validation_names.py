"""Names of the public FSI benchmarks of SPEC §8 and of their mesh levels, known without the solver installed
(``cellmap --help`` lists them; :mod:`cellmap.fsi.validation` runs them)."""

BENCHMARKS = ("dfg-2d1", "dfg-3d1z", "turek-hron-csm1", "turek-hron-cfd1", "turek-hron-fsi1")
"""Benchmark names accepted by :func:`cellmap.fsi.validation.run_benchmark` and ``cellmap validate``."""

MESH_LEVEL_NAMES = ("coarse", "default", "fine")
