"""A content-addressed cache of simulation results.

Each entry is one JSON file named by the SHA-256 of its canonical parameters (sorted keys, floats rounded to
12 significant digits) together with an explicit physics schema version: bump the version when the forms
change, not when unrelated code does. Writes are atomic (temporary file + rename in the same folder), so
concurrent writers of the same key lose nothing and corrupt nothing; a reader never sees half an entry, and
the first intact entry of a key is never overwritten. Reads are verified like pooch's downloads: the stored
parameters must hash to the file name and the result to its checksum, or the entry is set aside and
computed again.

Location: ``--cache-dir``, else the environment variable ``CELLMAP_CACHE_DIR``, else the user's cache folder
(platformdirs).
"""

from __future__ import annotations

import dataclasses
import errno
import hashlib
import json
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

from cellmap.core.atomicio import current_umask, write_text_atomic
from cellmap.core.scene import ParameterError

CACHE_ENV_VAR = "CELLMAP_CACHE_DIR"
_SIGNIFICANT_DIGITS = 12


class CacheError(ParameterError):
    """A cache folder, entry or key that is not what it should be (a folder's error names ``root``)."""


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
    duplicate: bool = False
    """True when this process computed the entry too but another stored it first (work done twice)."""


class ResultCache:
    """Content-addressed store of JSON results under ``root`` (``<root>/<key[:2]>/<key>.json``).

    Every read is verified (pooch-style): the entry must parse, its stored key must be its file name, its
    stored parameters and schema version must hash to that name, and its result must match its checksum.
    An entry that fails is never used: it is moved aside to ``<key>.json.corrupt-<time>-<pid>`` (nothing is
    deleted), reported through ``report`` (default: one line on stderr), and treated as missing, so the
    point is computed again.
    """

    def __init__(self, root: str | os.PathLike | None = None, *, report: Callable[[str], None] | None = None):
        if root is not None and str(root).strip() == "":
            raise CacheError(f"the cache folder is an empty path; expected a folder as root (or ${CACHE_ENV_VAR})",
                             parameters=("root",))
        self.explicit = root is not None
        self.root = Path(root).expanduser() if root is not None else default_cache_dir()
        self.report = report or _report_on_stderr
        self.problems: list[tuple[Path, str]] = []

    def _path(self, key: str) -> Path:
        if not _is_key(key):
            raise CacheError(f"not a cache key (64 hex digits expected): {key!r}")
        return self.root / key[:2] / f"{key}.json"

    # -- location ---------------------------------------------------------------------------------

    def check_writable(self) -> None:
        """Create the cache folder if needed and prove it takes a file; a clear :class:`CacheError` if not.

        Called before any simulation starts, so a read-only, missing or full location is found before the
        first point is solved, not after.
        """
        root = self.root
        if root.exists() and not root.is_dir():
            raise CacheError(f"the cache folder {root} is a file; expected a folder as root", parameters=("root",))
        if not root.exists():
            if self.explicit and not root.parent.is_dir():
                raise CacheError(f"the cache folder {root} does not exist and neither does its parent "
                                 f"{root.parent}; expected an existing folder or one inside an existing folder")
            try:
                root.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise CacheError(f"cannot create the cache folder {root}: {exc.strerror or exc}") from None
        try:
            fd, probe = tempfile.mkstemp(prefix=".cellmap-write-probe.", dir=root)
        except OSError as exc:
            raise CacheError(f"the cache folder {root} is not writable ({exc.strerror or exc}); give a "
                             "writable one as root", parameters=("root",)) from None
        try:
            # an entry is a few kB: a probe of that size proves there is room for one
            _write_all(fd, b"\0" * _PROBE_BYTES)
            os.fsync(fd)
        except OSError as exc:
            full = exc.errno in (errno.ENOSPC, errno.EDQUOT)
            raise CacheError(f"the cache folder {root} is {'full' if full else 'not writable'} "
                             f"({exc.strerror or exc}); free space or give another as root",
                             parameters=("root",)) from None
        finally:
            os.close(fd)
            Path(probe).unlink(missing_ok=True)

    # -- entries ----------------------------------------------------------------------------------

    def get(self, parameters: Mapping, *, schema_version: str) -> CacheEntry | None:
        """The verified entry for ``parameters``, or None when it has not been computed (or was bad)."""
        key = cache_key(parameters, schema_version=schema_version)
        path = self._path(key)
        if not path.exists():
            return None
        try:
            return _read_verified(path)
        except FileNotFoundError:
            return None
        except CacheError as exc:
            self._set_aside(path, str(exc))
            return None

    def put(self, parameters: Mapping, result: Mapping, *, schema_version: str) -> CacheEntry:
        """Store ``result`` for ``parameters`` atomically and return the stored entry.

        When another process has stored an intact entry for the same key meanwhile, that entry is kept
        (nothing is overwritten) and returned with ``duplicate=True``: the work was done twice.
        """
        key = cache_key(parameters, schema_version=schema_version)
        path = self._path(key)
        canonical_result = _canonical(result)
        record = {
            "key": key,
            "schema_version": str(schema_version),
            "parameters": _canonical(parameters),
            "result": canonical_result,
            "result_sha256": _result_checksum(canonical_result),
        }
        text = json.dumps(record, indent=1, sort_keys=True)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            for _attempt in range(3):
                if _link_new(path, text):
                    break
                try:  # someone else stored this key first: keep theirs if it is intact
                    theirs = _read_verified(path)
                    return dataclasses.replace(theirs, duplicate=True)
                except FileNotFoundError:
                    continue
                except CacheError as exc:
                    self._set_aside(path, str(exc))
            else:
                write_text_atomic(path, text)
        except OSError as exc:
            raise CacheError(f"cannot write cache entry {path.name} in the cache folder {self.root}: "
                             f"{exc.strerror or exc}") from None
        return CacheEntry(key, record["schema_version"], record["parameters"], record["result"], path)

    def show(self, key: str) -> CacheEntry:
        """The entry stored under ``key``; a clear error if there is none or it is not intact."""
        path = self._path(key)
        if not path.exists():
            raise CacheError(f"no cache entry {key} in {self.root}")
        return _read_verified(path)

    def resolve_key(self, key_or_prefix: str) -> str:
        """The full key of a whole key or of a unique prefix of at least 6 hex digits (as ``cache list`` shows)."""
        text = key_or_prefix.strip().lower()
        if _is_key(text):
            return text
        if len(text) < 6 or any(c not in "0123456789abcdef" for c in text):
            raise CacheError(f"not a cache key or key prefix (6 to 64 hex digits): {key_or_prefix!r}")
        found = sorted(p.stem for p in (self.root / text[:2]).glob(f"{text}*.json") if _is_key(p.stem))
        if not found:
            raise CacheError(f"no cache entry starts with {text} in {self.root}")
        if len(found) > 1:
            raise CacheError(f"{len(found)} cache entries start with {text}; give more digits")
        return found[0]

    def entries(self) -> Iterator[CacheEntry]:
        """Every intact entry, in key order; the files that are not are listed in :attr:`problems`."""
        self.problems = []
        if not self.root.is_dir():
            return
        for path in sorted(self.root.glob("??/*.json")):
            try:
                yield _read_verified(path)
            except (CacheError, OSError) as exc:
                self.problems.append((path, str(exc)))

    def clear(self) -> int:
        """Delete every entry that proves to be cellmap's own (intact, named by its hash); return how many.

        Anything else under the folder is left alone and listed in :attr:`problems`.
        """
        count = 0
        for entry in list(self.entries()):
            entry.path.unlink(missing_ok=True)
            count += 1
        return count

    def _set_aside(self, path: Path, reason: str) -> None:
        """Move a bad entry out of the way (never delete it) and say so."""
        aside = path.with_name(f"{path.name}.corrupt-{int(time.time())}-{os.getpid()}")
        try:
            os.rename(path, aside)
        except FileNotFoundError:  # another process set it aside first
            return
        except OSError as exc:
            raise CacheError(f"{reason}; it cannot be moved aside ({exc.strerror or exc}): remove it") from None
        try:  # between our read and the rename another process may have stored an intact entry: put it back
            _read_verified(aside, expected_name=path.name)
        except (CacheError, OSError):
            self.problems.append((aside, reason))
            self.report(f"cellmap: warning: {reason}; not used, moved aside to {aside.name}, computed again")
            return
        try:
            os.link(aside, path)
        except OSError:
            pass
        aside.unlink(missing_ok=True)


_PROBE_BYTES = 64 * 1024


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def _is_key(text: str) -> bool:
    return len(text) == 64 and all(c in "0123456789abcdef" for c in text)


def _report_on_stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _result_checksum(canonical_result) -> str:
    payload = json.dumps(canonical_result, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(payload.encode("utf-8")).hexdigest()


def _link_new(path: Path, text: str) -> bool:
    """Write ``text`` to a temporary file and hard-link it to ``path`` only if ``path`` does not exist.

    True when stored; False when ``path`` already existed. Where the file system has no hard links the
    entry is renamed into place (atomic, last writer wins: equal inputs give equal entries).
    """
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, 0o666 & ~current_umask())
        try:
            os.link(tmp, path)
        except FileExistsError:
            return False
        except OSError as exc:
            if exc.errno not in (errno.EPERM, errno.EOPNOTSUPP, errno.EXDEV, errno.EMLINK):
                raise
            os.replace(tmp, path)
        return True
    finally:
        tmp.unlink(missing_ok=True)


def _read_verified(path: Path, *, expected_name: str | None = None) -> CacheEntry:
    """Read one entry and prove it is what its name says; :class:`CacheError` naming the file otherwise."""
    file_name = expected_name or path.name
    name = file_name[: -len(".json")] if file_name.endswith(".json") else file_name
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise
    except OSError as exc:
        raise CacheError(f"cannot read cache entry {path}: {exc.strerror or exc}") from None
    if not _is_key(name) or path.parent.name != name[:2]:
        raise CacheError(f"{path} is not a cache entry (expected <root>/<2 hex>/<64 hex digits>.json)")
    try:
        record = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise CacheError(f"corrupt cache entry {path}: not UTF-8 text (binary garbage?)") from None
    except json.JSONDecodeError as exc:
        raise CacheError(f"corrupt cache entry {path}: not JSON ({exc.msg} at byte {exc.pos}; truncated?)") from None
    except RecursionError:
        raise CacheError(f"corrupt cache entry {path}: nested too deeply") from None
    if not isinstance(record, dict) or not {"key", "schema_version", "parameters", "result"} <= set(record):
        raise CacheError(f"corrupt cache entry {path}: expected an object with key, schema_version, parameters "
                         "and result")
    key, schema, params, result = (record["key"], record["schema_version"], record["parameters"],
                                   record["result"])
    if not (isinstance(schema, str) and isinstance(params, dict) and isinstance(result, dict)):
        raise CacheError(f"corrupt cache entry {path}: schema_version must be text, parameters and result objects")
    if key != name:
        raise CacheError(f"mis-keyed cache entry {path}: it says it is {str(key)[:16]}…")
    try:
        actual = cache_key(params, schema_version=schema)
    except (CacheError, RecursionError) as exc:
        raise CacheError(f"corrupt cache entry {path}: {exc}") from None
    if actual != name:
        raise CacheError(f"mis-keyed cache entry {path}: its parameters hash to {actual[:16]}…, not to its name")
    checksum = record.get("result_sha256")
    if checksum is not None and checksum != _result_checksum(result):
        raise CacheError(f"corrupt cache entry {path}: its result does not match its checksum")
    return CacheEntry(key, schema, params, result, path)
