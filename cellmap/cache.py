"""A content-addressed cache of simulation results.

Each entry is one JSON file named by the SHA-256 of its canonical parameters (sorted keys, floats rounded to
12 significant digits) together with an explicit physics schema version: bump the version when the forms
change, not when unrelated code does. Writes are atomic (temporary file + rename in the same folder), so
concurrent writers of the same key lose nothing and corrupt nothing; a reader never sees half an entry.

Location: ``--cache-dir``, else the environment variable ``CELLMAP_CACHE_DIR``, else the user's cache folder
(platformdirs).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

from core.atomicio import write_text_atomic

CACHE_ENV_VAR = "CELLMAP_CACHE_DIR"
_SIGNIFICANT_DIGITS = 12


class CacheError(ValueError):
    """A cache entry or key that is not what it should be."""


def default_cache_dir() -> Path:
    """The cache folder: ``$CELLMAP_CACHE_DIR`` if set, else the platform's user cache folder."""
    env = os.environ.get(CACHE_ENV_VAR)
    if env:
        return Path(env).expanduser()
    import platformdirs

    return Path(platformdirs.user_cache_dir("cellmap", appauthor=False))


def _canonical(value):
    """Turn ``value`` into plain JSON types with floats rounded, so equal inputs hash equally."""
    if isinstance(value, Mapping):
        return {str(k): _canonical(v) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, (int, float)):  # 25 and 25.0 are the same parameter
        value = float(value)
        if not math.isfinite(value):
            raise CacheError(f"cache parameters must be finite, got {value!r}")
        return float(f"{value:.{_SIGNIFICANT_DIGITS}g}") + 0.0  # + 0.0 folds -0.0 into 0.0
    if hasattr(value, "item"):  # numpy scalars
        return _canonical(value.item())
    raise CacheError(f"cannot use a {type(value).__name__} as a cache parameter: {value!r}")


def cache_key(parameters: Mapping, *, schema_version: str) -> str:
    """The SHA-256 hex key of ``parameters`` under a physics ``schema_version``.

    Examples
    --------
    >>> cache_key({"d_um": 25.0, "dim": 2}, schema_version="1") == cache_key({"dim": 2, "d_um": 25}, schema_version="1")
    True
    >>> cache_key({"d_um": 25.0}, schema_version="1") == cache_key({"d_um": 25.0}, schema_version="2")
    False
    >>> cache_key({"d_um": 25.0}, schema_version="1") == cache_key({"d_um": 25.0 + 1e-15}, schema_version="1")
    True
    """
    payload = json.dumps(
        {"schema_version": str(schema_version), "parameters": _canonical(parameters)},
        sort_keys=True,
        separators=(",", ":"),
    )
    return hashlib.sha256(payload.encode("utf-8")).hexdigest()


@dataclass(frozen=True)
class CacheEntry:
    """One stored result: its key, the parameters it was computed for, and the result."""

    key: str
    schema_version: str
    parameters: dict
    result: dict
    path: Path


class ResultCache:
    """Content-addressed store of JSON results under ``root`` (``<root>/<key[:2]>/<key>.json``)."""

    def __init__(self, root: str | os.PathLike | None = None):
        self.root = Path(root).expanduser() if root is not None else default_cache_dir()

    def _path(self, key: str) -> Path:
        if len(key) != 64 or any(c not in "0123456789abcdef" for c in key):
            raise CacheError(f"not a cache key (64 hex digits expected): {key!r}")
        return self.root / key[:2] / f"{key}.json"

    def get(self, parameters: Mapping, *, schema_version: str) -> CacheEntry | None:
        """The entry for ``parameters``, or None when it has not been computed."""
        key = cache_key(parameters, schema_version=schema_version)
        path = self._path(key)
        return self._read(path) if path.exists() else None

    def put(self, parameters: Mapping, result: Mapping, *, schema_version: str) -> CacheEntry:
        """Store ``result`` for ``parameters`` atomically and return the entry."""
        key = cache_key(parameters, schema_version=schema_version)
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        record = {
            "key": key,
            "schema_version": str(schema_version),
            "parameters": _canonical(parameters),
            "result": _canonical(result),
        }
        write_text_atomic(path, json.dumps(record, indent=1, sort_keys=True))
        return CacheEntry(key, record["schema_version"], record["parameters"], record["result"], path)

    def show(self, key: str) -> CacheEntry:
        """The entry stored under ``key``; a clear error if there is none."""
        path = self._path(key)
        if not path.exists():
            raise CacheError(f"no cache entry {key} in {self.root}")
        return self._read(path)

    def entries(self) -> Iterator[CacheEntry]:
        """Every readable entry, in key order."""
        if not self.root.is_dir():
            return
        for path in sorted(self.root.glob("??/*.json")):
            yield self._read(path)

    def clear(self) -> int:
        """Delete every entry; return how many were deleted."""
        count = 0
        if self.root.is_dir():
            for path in self.root.glob("??/*.json"):
                path.unlink(missing_ok=True)
                count += 1
        return count

    @staticmethod
    def _read(path: Path) -> CacheEntry:
        try:
            record = json.loads(path.read_text(encoding="utf-8"))
            return CacheEntry(
                record["key"], record["schema_version"], record["parameters"], record["result"], path
            )
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise CacheError(f"corrupt cache entry {path}: {exc}") from None
