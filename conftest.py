"""pytest names the doctest modules of core/, fsi/ and models/ by their folders (``models.rules``); installed,
they are ``cellmap.models.rules`` and so on (pyproject.toml maps the folders). Registering the installed module
under pytest's name before pytest imports the file keeps every module imported once: one copy of its classes
and its state, whichever name reaches it."""

import importlib
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent
MAPPED_FOLDERS = ("core", "fsi", "models")  # installed as cellmap.core, cellmap.fsi, cellmap.models


def pytest_collect_file(file_path, parent):
    if file_path.suffix != ".py" or not parent.config.getoption("doctestmodules"):
        return None
    parts = file_path.resolve().relative_to(ROOT).with_suffix("").parts if file_path.is_relative_to(ROOT) else ()
    if not parts or parts[0] not in MAPPED_FOLDERS:
        return None
    name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
    for depth in range(1, name.count(".") + 2):  # the package first, then the module
        prefix = ".".join(name.split(".")[:depth])
        sys.modules.setdefault(prefix, importlib.import_module(f"cellmap.{prefix}"))
    return None
