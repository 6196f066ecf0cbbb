"""Atomic file output: write to a temporary name in the target folder, then rename.

A reader never sees a half-written file and an error leaves no partial output behind. Files get the
ordinary permissions of the user's umask (``0666 & ~umask``), not the private 0600 of a temporary file.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path


def current_umask() -> int:
    """The process umask, read without changing it where the system allows (Linux ``/proc``)."""
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)  # elsewhere: set and restore (not thread-safe, but only a few calls)
    os.umask(mask)
    return mask


def check_output_target(path: str | os.PathLike) -> Path:
    """``path`` as a Path after checking it can be written as a file: its folder exists, it is no folder."""
    final = Path(path)
    if str(path) == "":
        raise ValueError("an output path is empty; expected a file name")
    if not final.parent.exists():
        raise FileNotFoundError(f"output folder does not exist: {final.parent}")
    if final.is_dir():
        raise IsADirectoryError(f"output {final} is a folder; expected a file name")
    return final


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it onto ``path`` if the block succeeds.

    Parameters
    ----------
    path : path-like
        Final destination. Its folder must exist.
    suffix : str, optional
        Suffix of the temporary file (some writers choose the format by extension); defaults to the
        suffix of ``path``.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> with atomic_path(d / "a.txt") as tmp:
    ...     _ = tmp.write_text("hello")
    >>> (d / "a.txt").read_text()
    'hello'
    """
    final = check_output_target(path)
    tmp = _temporary_beside(final, suffix)
    try:
        yield tmp
        os.replace(tmp, final)
    finally:
        if tmp.exists():
            tmp.unlink()


def _temporary_beside(final: Path, suffix: str | None) -> Path:
    fd, tmp_name = tempfile.mkstemp(
        prefix=f".{final.name}.", suffix=final.suffix if suffix is None else suffix, dir=final.parent
    )
    try:
        os.fchmod(fd, 0o666 & ~current_umask())  # mkstemp makes it 0600; an output is an ordinary file
    finally:
        os.close(fd)
    return Path(tmp_name)


@contextlib.contextmanager
def atomic_paths(paths: Sequence[str | os.PathLike | None]) -> Iterator[list[Path | None]]:
    """Temporary paths for several outputs that appear together or not at all.

    Every target is checked first (its folder exists, it is not a folder); the block writes the temporary
    files; only when it succeeds are they renamed onto their targets. A failure anywhere leaves none of
    the outputs (and no temporary file). ``None`` entries are passed through (an output not asked for).
    """
    finals = [None if p is None else check_output_target(p) for p in paths]
    if len({f.resolve() for f in finals if f is not None}) != sum(f is not None for f in finals):
        raise ValueError(f"two outputs share one path: {', '.join(str(f) for f in finals if f is not None)}")
    temps: list[Path | None] = []
    try:
        for final in finals:
            temps.append(None if final is None else _temporary_beside(final, None))
        yield temps
        for tmp, final in zip(temps, finals):
            if tmp is not None:
                os.replace(tmp, final)
    finally:
        for tmp in temps:
            if tmp is not None and tmp.exists():
                tmp.unlink()


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically (UTF-8)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_rows_csv_atomic(path: str | os.PathLike, rows: Sequence[dict]) -> None:
    """Write ``rows`` (dicts with the same keys; the first row's order is the header) as CSV, all or nothing."""
    import csv
    import io

    buf = io.StringIO(newline="")
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    write_text_atomic(path, buf.getvalue())

