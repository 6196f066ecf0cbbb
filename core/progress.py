"""One progress protocol for long work: ``progress(done, total, what)``.

Libraries report progress through a callable and never draw it; a front end (``cli.py``) adapts it to a
bar. ``total`` is the work known so far: it grows when an adaptive sweep asks for more (a calibration
adds points as it goes), and it is 0 where the amount of work is not known in advance (the stages of a
benchmark). ``what`` names the unit of work or the stage that is running.

Examples
--------
>>> lines = []
>>> def record(done: int, total: int, what: str) -> None:
...     lines.append(f"{done}/{total} {what}")
>>> report(record, 1, 3, "point")
>>> report(None, 2, 3, "point")  # no progress wanted: nothing happens
>>> lines
['1/3 point']
"""

from __future__ import annotations

from typing import Protocol


class Progress(Protocol):
    """``done`` of ``total`` units of work are finished; ``what`` names the unit or the current stage."""

    def __call__(self, done: int, total: int, what: str) -> None: ...


def report(progress: Progress | None, done: int, total: int, what: str) -> None:
    """Call ``progress`` unless it is None (or False: the old way of saying "no bar")."""
    if progress:
        progress(done, total, what)
