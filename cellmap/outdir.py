"""An output folder that cellmap fills as a whole, without touching anything it did not write.

``cellmap analyze -o OUTDIR`` builds its outputs in a temporary sibling folder and swaps it in only when
everything succeeded. This module decides, before any work, whether OUTDIR may be used at all:

- a new folder, an empty one, or one that holds only cellmap's own outputs (a previous run) is fine;
- a folder with anything else in it (the input image, notes) is refused: cellmap never deletes what the
  user did not ask it to;
- the current folder (``-o .``) or a folder that contains it is refused;
- temporary folders left by a killed run (``.NAME.cellmap-tmp-HOST-PID-*`` of a process that is gone, on
  this host, holding only cellmap's own files or their atomic temporaries) are removed: they provably are
  cellmap's.
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import tempfile
from collections.abc import Iterable
from pathlib import Path


class OutputFolderError(ValueError):
    """An output folder that cellmap may not fill (it would delete or overwrite the user's files)."""


def _host() -> str:
    return re.sub(r"[^A-Za-z0-9_]", "_", socket.gethostname())[:40] or "host"


def check_output_folder(out_dir: str | os.PathLike, own_files: Iterable[str]) -> Path:
    """``out_dir`` as a Path once it is safe to fill; :class:`OutputFolderError` otherwise (before any work)."""
    if str(out_dir).strip() == "":
        raise OutputFolderError("the output folder is an empty path; expected a folder name, e.g. -o cellmap-out")
    out = Path(out_dir)
    resolved = out.resolve()
    cwd = Path.cwd().resolve()
    if resolved == cwd or resolved in cwd.parents:
        raise OutputFolderError(f"the output folder {out_dir} is the current folder or contains it; cellmap "
                                "replaces its output folder as a whole: give a new folder, e.g. -o cellmap-out")
    if not resolved.parent.is_dir():
        raise OutputFolderError(f"output folder's parent does not exist: {resolved.parent}")
    if out.exists() and not out.is_dir():
        raise OutputFolderError(f"{out} exists and is not a folder; expected a new or empty folder")
    own = set(own_files)
    if out.is_dir():
        foreign = sorted(p.name for p in out.iterdir() if p.name not in own or not p.is_file())
        if foreign:
            shown = ", ".join(foreign[:3]) + (f" and {len(foreign) - 3} more" if len(foreign) > 3 else "")
            raise OutputFolderError(f"the output folder {out} holds files cellmap did not write ({shown}); "
                                    "cellmap never deletes them: give a new or empty folder")
    remove_stale_temporaries(resolved, own)
    return out


def temporary_folder(out_dir: Path) -> Path:
    """A fresh temporary sibling of ``out_dir`` named so that a later run can prove it is cellmap's."""
    parent = out_dir.resolve().parent
    return Path(tempfile.mkdtemp(prefix=f".{out_dir.resolve().name}.cellmap-tmp-{_host()}-{os.getpid()}-",
                                 dir=parent))


def old_folder_name(out_dir: Path) -> Path:
    """Where the previous OUTDIR waits while the new one is swapped in."""
    resolved = out_dir.resolve()
    return resolved.with_name(f".{resolved.name}.cellmap-tmp-{_host()}-{os.getpid()}-old")


def remove_stale_temporaries(out_dir: Path, own: set[str]) -> list[Path]:
    """Remove the temporary folders of ``out_dir`` left by cellmap processes on this host that are gone."""
    pattern = re.compile(re.escape(f".{out_dir.name}.cellmap-tmp-{_host()}-") + r"(\d+)-")
    removed = []
    for candidate in out_dir.parent.glob(f".{glob_escape(out_dir.name)}.cellmap-tmp-*"):
        match = pattern.match(candidate.name)
        if not match or not candidate.is_dir() or _alive(int(match.group(1))):
            continue
        if all(p.is_file() and _is_own(p.name, own) for p in candidate.iterdir()):
            shutil.rmtree(candidate, ignore_errors=True)
            removed.append(candidate)
    return removed


def _is_own(name: str, own: set[str]) -> bool:
    """One of cellmap's outputs, or the atomic temporary of one (``.NAME.<random>.<suffix>``)."""
    return name in own or any(name.startswith(f".{o}.") for o in own)


def glob_escape(name: str) -> str:
    return re.sub(r"([*?\[])", r"[\1]", name)


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
