"""Benchmarks behind ``cellmap bench ...``: each measures, then writes a CSV and a chart.

Default output folder: ``bench-out/<name>/`` (ignored by git); results quoted in issue notes are copied
to ``docs/benchmarks/``.
"""
