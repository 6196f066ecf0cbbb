"""A finite-element JIT cache that a killed run cannot poison.

dolfinx compiles every form and expression through FFCx into a shared folder. FFCx marks a module as being
compiled by creating ``MODULE.c`` and as finished by creating ``MODULE.c.cached``; a process killed in between
leaves the ``.c`` without its marker, and every later process that needs that module waits for the marker and
fails with "JIT compilation timed out", whatever command it runs, until someone deletes the file by hand.

This module owns that failure mode. Importing it (every module of :mod:`cellmap.fsi` that imports dolfinx does, first)

- points dolfinx at cellmap's own JIT folder (:func:`jit_cache_dir`), so that no other program's compiles share
  the protocol below;
- makes a module's compilation happen only while its compiler holds an exclusive ``flock`` on ``MODULE.lock``.
  The kernel drops that lock when the process ends, however it ends (SIGKILL included), so the lock says
  exactly whether a compiler is alive: a ``.c`` without its marker whose lock can be taken is a stale compile
  of a dead process; it is removed (with one line on stderr) and compiled again. A live compiler is waited for
  (up to the JIT ``timeout``, raised here to :data:`WAIT_FOR_LIVE_COMPILER_S`, since a 3D form on a loaded
  machine compiles in more than dolfinx's default 10 s).

It wraps two functions of ``ffcx.codegeneration.jit`` (``get_cached_module``, and ``compile_forms`` /
``compile_expressions`` to release the lock when the compile ends); the wrapped signatures are checked on
import, so an FFCx that changed them fails loudly here instead of silently losing the protection.
"""

from __future__ import annotations

import fcntl
import functools
import inspect
import os
import sys
import time
from pathlib import Path

import dolfinx_solver  # noqa: F401  (must precede dolfinx: it locates the MPI library)
import dolfinx.jit
import ffcx.codegeneration.jit as ffcx_jit

JIT_DIR_ENV_VAR = "CELLMAP_JIT_DIR"
WAIT_FOR_LIVE_COMPILER_S = 900
_POLL_S = 0.1
_EXPECTED_SIGNATURE = ["module_name", "object_names", "cache_dir", "timeout"]

# Locks this process holds while it compiles, released when the compile call that took them ends.
_held_locks: list[tuple[str, int]] = []


def jit_cache_dir() -> Path:
    """cellmap's JIT folder: ``$CELLMAP_JIT_DIR``, else ``jit/`` in the user's cache folder for cellmap.

    Kept apart from the result cache (``CELLMAP_CACHE_DIR``): compiled forms belong to the installed
    dolfinx, results to the physics.
    """
    env = os.environ.get(JIT_DIR_ENV_VAR)
    if env:
        return Path(env).expanduser()
    import platformdirs

    return Path(platformdirs.user_cache_dir("cellmap", appauthor=False)) / "jit"


def _try_lock(path: Path) -> int | None:
    """An fd holding an exclusive flock on ``path`` (created if absent), or None if a live process holds it."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    return fd


def _release(fd: int) -> None:
    try:
        fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def _remove_stale_compile(cache_dir: Path, module_name: str, c_file: Path) -> None:
    """Remove what a dead compiler left of ``module_name`` (its ``.c`` and any half-written library)."""
    for leftover in [c_file, *cache_dir.glob(f"{module_name}.*.so"), *cache_dir.glob(f"{module_name}.so")]:
        leftover.unlink(missing_ok=True)
    print(f"cellmap: removed a JIT compile left unfinished by a killed run ({c_file.name}); compiling it again",
          file=sys.stderr, flush=True)


def _load_compiled(cache_dir: Path, module_name: str, object_names):
    return ffcx_jit._load_objects(cache_dir, module_name, object_names)


def get_cached_module(module_name, object_names, cache_dir, timeout):
    """FFCx's cache look-up, with compilation under the module's lock (see the module docstring).

    Returns the compiled objects and module when they are in the cache, or ``(None, None)`` when this
    process is to compile them (it then holds the module's lock until the compile call ends).
    """
    cache_dir = Path(cache_dir)
    cache_dir.mkdir(parents=True, exist_ok=True)
    c_file = cache_dir / f"{module_name}.c"
    ready = cache_dir / f"{module_name}.c.cached"
    lock_file = cache_dir / f"{module_name}.lock"
    deadline = time.monotonic() + max(float(timeout), 1.0)
    while True:
        if ready.exists():
            return _load_compiled(cache_dir, module_name, object_names)
        fd = _try_lock(lock_file)
        if fd is not None:
            if ready.exists():  # finished between the check and the lock
                _release(fd)
                return _load_compiled(cache_dir, module_name, object_names)
            if c_file.exists():  # no live compiler holds the lock, so it died mid-compile
                _remove_stale_compile(cache_dir, module_name, c_file)
            c_file.touch()
            _held_locks.append((module_name, fd))
            return None, None
        if time.monotonic() > deadline:
            raise TimeoutError(f"JIT compilation of {module_name} by another live process took longer than "
                               f"{timeout} s (its lock: {lock_file})")
        time.sleep(_POLL_S)


def _releasing_locks(compile_function):
    """Wrap an FFCx compile function so that the locks taken during the call are released when it ends."""

    @functools.wraps(compile_function)
    def wrapper(*args, **kwargs):
        first = len(_held_locks)
        try:
            return compile_function(*args, **kwargs)
        finally:
            while len(_held_locks) > first:
                _release(_held_locks.pop()[1])

    wrapper.__cellmap_wrapped__ = True
    return wrapper


def _install() -> None:
    if getattr(ffcx_jit.compile_forms, "__cellmap_wrapped__", False):
        return
    found = list(inspect.signature(ffcx_jit.get_cached_module).parameters)
    if found != _EXPECTED_SIGNATURE or not hasattr(ffcx_jit, "_load_objects"):
        raise ImportError(f"cellmap.fsi.jit: ffcx.codegeneration.jit.get_cached_module{tuple(found)} is not the "
                          f"{tuple(_EXPECTED_SIGNATURE)} this module wraps; update fsi/jit.py for this FFCx")
    ffcx_jit.get_cached_module = get_cached_module
    ffcx_jit.compile_forms = _releasing_locks(ffcx_jit.compile_forms)
    ffcx_jit.compile_expressions = _releasing_locks(ffcx_jit.compile_expressions)
    options = dolfinx.jit.DOLFINX_DEFAULT_JIT_OPTIONS
    options["cache_dir"] = (jit_cache_dir(), "cellmap's JIT folder (cellmap.fsi.jit)")
    options["timeout"] = (WAIT_FOR_LIVE_COMPILER_S, "seconds to wait for another live process's compile")


_install()
