"""The content-addressed result cache: keys, atomic writes, concurrent writers."""

import doctest
import json
import multiprocessing

import pytest

import cellmap.cache
from cellmap.cache import CacheError, ResultCache, cache_key

PARAMS = {"dim": 2, "shape": "hemisphere", "d_um": 25.0, "alpha_deg": 180.0, "mesh": {"level": "coarse"}}


def test_doctests():
    assert doctest.testmod(cellmap.cache).failed == 0


def test_key_depends_on_parameters_and_schema_not_on_order():
    reordered = dict(reversed(list(PARAMS.items())))
    assert cache_key(PARAMS, schema_version="1") == cache_key(reordered, schema_version="1")
    assert cache_key(PARAMS, schema_version="1") != cache_key(PARAMS, schema_version="2")
    assert cache_key(PARAMS, schema_version="1") != cache_key({**PARAMS, "d_um": 25.001}, schema_version="1")


def test_non_finite_and_unknown_types_are_rejected():
    with pytest.raises(CacheError, match="finite"):
        cache_key({"d_um": float("nan")}, schema_version="1")
    with pytest.raises(CacheError, match="cannot use a object"):
        cache_key({"x": object()}, schema_version="1")


def test_put_get_show_list_clear(tmp_path):
    cache = ResultCache(tmp_path / "c")
    assert cache.get(PARAMS, schema_version="1") is None
    entry = cache.put(PARAMS, {"psi_mis": 0.8123}, schema_version="1")
    assert cache.get(PARAMS, schema_version="1").result == {"psi_mis": 0.8123}
    assert cache.show(entry.key).parameters["shape"] == "hemisphere"
    assert [e.key for e in cache.entries()] == [entry.key]
    assert not list(entry.path.parent.glob(".*")), "temporary files left behind"
    assert cache.clear() == 1 and cache.get(PARAMS, schema_version="1") is None
    with pytest.raises(CacheError, match="no cache entry"):
        cache.show(entry.key)
    with pytest.raises(CacheError, match="not a cache key"):
        cache.show("../etc/passwd")


def test_environment_variable_sets_location(tmp_path, monkeypatch):
    monkeypatch.setenv("CELLMAP_CACHE_DIR", str(tmp_path / "env-cache"))
    assert ResultCache().root == tmp_path / "env-cache"


def _writer(root, n):
    cache = ResultCache(root)
    for i in range(n):
        cache.put(PARAMS, {"psi_mis": 0.5, "payload": list(range(2000)), "i": 0}, schema_version="1")


def test_concurrent_writers_of_one_key_corrupt_nothing(tmp_path):
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_writer, args=(tmp_path, 40)) for _ in range(3)]
    for p in procs:
        p.start()
    reads = 0
    while any(p.is_alive() for p in procs):
        entry = ResultCache(tmp_path).get(PARAMS, schema_version="1")
        if entry is not None:
            assert entry.result["payload"][-1] == 1999
            reads += 1
    for p in procs:
        p.join()
        assert p.exitcode == 0
    files = list(tmp_path.glob("??/*"))
    assert len(files) == 1 and json.loads(files[0].read_text())["result"]["psi_mis"] == 0.5


def test_cache_command(tmp_path, capsys):
    from cellmap import cli

    entry = ResultCache(tmp_path).put(PARAMS, {"psi_mis": 0.9}, schema_version="1")
    assert cli.main(["cache", "list", "--cache-dir", str(tmp_path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)[0]["key"] == entry.key
    assert cli.main(["cache", "show", entry.key, "--cache-dir", str(tmp_path)]) == 0
    assert json.loads(capsys.readouterr().out)["result"] == {"psi_mis": 0.9}
    assert cli.main(["cache", "show", "f" * 64, "--cache-dir", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("cellmap cache: error: no cache entry") and len(err.splitlines()) == 1
    assert cli.main(["cache", "clear", "--cache-dir", str(tmp_path)]) == 0
    assert "deleted 1 entries" in capsys.readouterr().out


def test_records_are_strict_json():
    import numpy as np

    from cellmap.core.jsonable import to_jsonable

    assert doctest.testmod(__import__("cellmap.core.jsonable", fromlist=["x"])).failed == 0
    text = json.dumps(to_jsonable({"a": np.array([1.0, np.inf]), "b": (np.int32(2),)}), allow_nan=False)
    assert json.loads(text) == {"a": [1.0, None], "b": [2]}
