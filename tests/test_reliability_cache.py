"""Cache integrity (issue 10, items 0, 2 and 3): a corrupt, truncated or mis-keyed entry is detected, reported,
set aside (never deleted) and recomputed, never used; `cache list` survives it; `cache clear` deletes only
entries it can prove are its own; a read-only, missing or full cache is a clear error before any solve."""

import errno
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

import cellmap.cache
from cellmap.cache import CacheError, ResultCache, cache_key
from tests.test_reliability_inputs import assert_one_clean_error, run

PARAMS = {"kind": "pair-point", "dim": 2, "d_um": 34.0, "alpha_sim_deg": 0.0}
OTHER = {"kind": "pair-point", "dim": 2, "d_um": 42.0, "alpha_sim_deg": 0.0}


def _damage(path: Path, how: str, other: Path | None = None) -> None:
    text = path.read_text()
    if how == "truncated":
        path.write_text(text[: len(text) // 2])
    elif how == "binary":
        path.write_bytes(os.urandom(300) + b"\xff\xfe")
    elif how == "empty":
        path.write_bytes(b"")
    elif how == "result-edited":
        path.write_text(text.replace("0.81", "0.18"))
    elif how == "mis-keyed":  # another point's entry copied under this key
        shutil.copyfile(other, path)
    elif how == "key-rewritten":  # another point's entry with its "key" field edited to this name
        record = json.loads(other.read_text())
        record["key"] = path.stem
        path.write_text(json.dumps(record))
    elif how == "not-an-object":
        path.write_text("[1, 2, 3]")


@pytest.mark.parametrize("how", ["truncated", "binary", "empty", "result-edited", "mis-keyed", "key-rewritten",
                                 "not-an-object"])
def test_a_bad_entry_is_reported_set_aside_and_never_used(tmp_path, how):
    reports = []
    cache = ResultCache(tmp_path, report=reports.append)
    entry = cache.put(PARAMS, {"psi_mis": 0.81}, schema_version="s")
    other = cache.put(OTHER, {"psi_mis": 0.95}, schema_version="s")
    _damage(entry.path, how, other.path)
    damaged = entry.path.read_bytes()
    assert cache.get(PARAMS, schema_version="s") is None  # never used: the point is missing, so recomputed
    assert len(reports) == 1 and entry.path.name in reports[0] and "moved aside" in reports[0]
    aside = list(entry.path.parent.glob(entry.path.name + ".corrupt-*"))
    assert len(aside) == 1 and aside[0].read_bytes() == damaged  # kept, not deleted
    again = cache.put(PARAMS, {"psi_mis": 0.81}, schema_version="s")  # the recomputed value takes its place
    assert cache.get(PARAMS, schema_version="s").result == {"psi_mis": 0.81} and not again.duplicate
    with pytest.raises(CacheError):  # show names the file of a bad entry too
        _damage(entry.path, how, other.path)
        cache.show(entry.key)


def test_list_survives_stray_and_bad_files_and_names_them(tmp_path, capsys):
    cache = ResultCache(tmp_path)
    good = cache.put(PARAMS, {"psi_mis": 0.81}, schema_version="s")
    bad = cache.put(OTHER, {"psi_mis": 0.95}, schema_version="s")
    bad.path.write_bytes(b"\xff\xfe\x00\x01garbage")
    (tmp_path / "ab").mkdir()
    (tmp_path / "ab" / "notes.json").write_text("{}")
    (tmp_path / "README.txt").write_text("mine")
    code, out, err = run(capsys, "cache", "list", "--cache-dir", tmp_path, "--json")
    assert code == 0
    assert [row["key"] for row in json.loads(out)] == [good.key]
    assert len(err) == 2 and all(line.startswith("cellmap cache: warning:") for line in err)
    assert any(str(bad.path) in line and "binary" in line for line in err)
    assert any("notes.json" in line and "not a cache entry" in line for line in err)


def test_clear_deletes_only_what_it_can_prove_is_its_own(tmp_path, capsys):
    cache = ResultCache(tmp_path)
    good = cache.put(PARAMS, {"psi_mis": 0.81}, schema_version="s")
    bad = cache.put(OTHER, {"psi_mis": 0.95}, schema_version="s")
    bad.path.write_text("{truncated")
    (tmp_path / "ab").mkdir()
    stray = tmp_path / "ab" / "results.json"  # a user's file that happens to match ??/*.json
    stray.write_text('{"mine": true}')
    code, out, err = run(capsys, "cache", "clear", "--cache-dir", tmp_path)
    assert code == 0 and "deleted 1 entries" in out
    assert not good.path.exists() and bad.path.exists() and stray.exists()
    assert len(err) == 1 and "kept 2 file(s)" in err[0]


def test_clear_in_the_current_folder_with_an_empty_path_deletes_nothing(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "ab").mkdir()
    mine = tmp_path / "ab" / "data.json"
    mine.write_text("{}")
    code, _, err = run(capsys, "cache", "clear", "--cache-dir", "")
    assert_one_clean_error(code, err, "cache", "empty path")
    assert mine.exists()


def test_the_first_entry_of_a_key_is_never_overwritten_and_duplicates_are_counted(tmp_path):
    first = ResultCache(tmp_path).put(PARAMS, {"psi_mis": 0.81, "by": "a"}, schema_version="s")
    text = first.path.read_text()
    second = ResultCache(tmp_path).put(PARAMS, {"psi_mis": 0.81, "by": "b"}, schema_version="s")
    assert second.duplicate and second.result["by"] == "a" and first.path.read_text() == text
    assert not list(first.path.parent.glob(".*")), "no temporary file left"


def test_old_entries_without_a_checksum_still_verify_by_their_key(tmp_path):
    cache = ResultCache(tmp_path)
    entry = cache.put(PARAMS, {"psi_mis": 0.81}, schema_version="s")
    record = json.loads(entry.path.read_text())
    del record["result_sha256"]
    entry.path.write_text(json.dumps(record))
    assert cache.get(PARAMS, schema_version="s").result == {"psi_mis": 0.81}


def test_a_missing_parent_or_a_file_is_refused_before_any_solve(tmp_path, capsys):
    for where, fragment in ((tmp_path / "no" / "such" / "cache", "neither does its parent"),
                            (tmp_path / "afile", "is a file")):
        if where.name == "afile":
            where.write_text("x")
        code, _, err = run(capsys, "calibrate", "--dim", "2", "--mesh", "coarsest", "--fidelity", "ns/linear/one-way",
                           "--distances-um", "21,30", "--no-progress", "--cache-dir", where, "-o", tmp_path / "m.csv")
        assert len(err) == 2 and err[0].startswith("rung ")  # the rung line, then the error: no solve between
        assert_one_clean_error(code, err[1:], "calibrate", "cache folder", fragment)
    assert not (tmp_path / "m.csv").exists()


def test_a_read_only_cache_is_refused_before_any_solve(tmp_path, capsys):
    where = tmp_path / "ro"
    where.mkdir()
    where.chmod(0o500)
    try:
        probe = where / "probe"
        try:
            probe.write_text("x")
            probe.unlink()
            pytest.skip("this user can write into a read-only folder (root): no read-only location to test")
        except PermissionError:
            pass
        code, _, err = run(capsys, "calibrate", "--dim", "2", "--mesh", "coarsest", "--fidelity", "ns/linear/one-way",
                           "--distances-um", "21,30", "--no-progress", "--cache-dir", where, "-o", tmp_path / "m.csv")
        assert_one_clean_error(code, err[1:], "calibrate", "cache folder", "not writable")
    finally:
        where.chmod(0o700)


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs a read-only file system such as /proc")
def test_a_cache_on_a_read_only_file_system_is_refused(tmp_path):
    with pytest.raises(CacheError, match="cache folder /proc/cellmap-cache"):
        ResultCache("/proc/cellmap-cache").check_writable()


def test_a_full_cache_is_refused_before_any_solve(tmp_path, monkeypatch):
    """Fault injection: the write of the probe fails with ENOSPC, as on a full disk."""
    def full(fd, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(cellmap.cache, "_write_all", full)
    with pytest.raises(CacheError, match="is full"):
        ResultCache(tmp_path).check_writable()
    assert list(tmp_path.iterdir()) == [], "the probe file is removed"


def test_an_unwritable_entry_says_cache(tmp_path, monkeypatch):
    def refuse(path, text):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS))

    monkeypatch.setattr(cellmap.cache, "_link_new", refuse)
    with pytest.raises(CacheError, match="cannot write cache entry .* in the cache folder"):
        ResultCache(tmp_path).put(PARAMS, {"psi_mis": 0.8}, schema_version="s")


@pytest.mark.slow
def test_a_calibration_recomputes_a_corrupt_and_a_mis_keyed_point_and_gives_the_same_map(tmp_path):
    """The solver on the 2D coarsest mesh: damaged entries are recomputed, never used."""
    from cellmap.calibration import CalibrationSpec, calibrate
    from cellmap.core.scene import Inflow

    spec = CalibrationSpec(dim=2, inflow=Inflow("mean", 0.05), fidelity="navier-stokes/linear/one-way",
                           mesh="coarsest")
    reports = []
    cache = ResultCache(tmp_path, report=reports.append)
    first = calibrate(spec, distances_um=[21.0, 34.0, 42.0], workers=1, cache=cache, progress=False)
    keys = first.record["point_keys"]
    p34, p42 = (tmp_path / keys[k][:2] / f"{keys[k]}.json" for k in ("34,0", "42,0"))
    p42.write_text(p42.read_text()[:100])  # truncated
    shutil.copyfile(tmp_path / keys["21,0"][:2] / f"{keys['21,0']}.json", p34)  # 21 µm values under 34 µm's key
    again = calibrate(spec, distances_um=[21.0, 34.0, 42.0], workers=1, cache=cache, progress=False)
    assert again.record["computed"] == 2 and again.record["from_cache"] == 2
    assert len(reports) == 2 and all("moved aside" in r for r in reports)
    np.testing.assert_allclose(again.pair_map.psi["psi_mis"], first.pair_map.psi["psi_mis"], rtol=1e-9)
    assert all(cache_key(e.parameters, schema_version=e.schema_version) == e.key for e in cache.entries())
    assert cache.problems == []
