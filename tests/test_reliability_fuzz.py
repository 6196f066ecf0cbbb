"""Fuzzing the readers (issue 10, item 4): the image reader and the table, pair-map and sidecar readers under
hypothesis. Whatever the bytes, a reader either succeeds or raises one of cellmap's own clean errors: a
ValueError or OSError raised in cellmap's code (not passed through from a library), with a one-line message.

A bounded number of cases runs in CI (``CELLMAP_FUZZ_EXAMPLES``, default 40 per reader, derandomized so
CI is reproducible); by hand: ``CELLMAP_FUZZ_EXAMPLES=1000 pytest tests/test_reliability_fuzz.py`` (random).
"""

import io
import json
import os
import tempfile
import traceback
from pathlib import Path

import numpy as np
import pytest
import tifffile
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = int(os.environ.get("CELLMAP_FUZZ_EXAMPLES", "40"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize="CELLMAP_FUZZ_EXAMPLES" not in os.environ,
                suppress_health_check=list(HealthCheck), database=None)
PROJECT_DIRS = tuple(str(ROOT / d) for d in ("cellmap", "models", "fsi")) + (str(ROOT / "cli.py"),)


def assert_clean(call):
    """Run ``call``; anything but success or a clean project error fails the test."""
    try:
        call()
    except (ValueError, OSError) as exc:
        message = str(exc)
        assert message.strip(), f"{type(exc).__name__} without a message"
        assert "\n" not in message.strip(), f"more than one line: {message!r}"
        origin = traceback.extract_tb(exc.__traceback__)[-1].filename
        assert origin.startswith(PROJECT_DIRS), (
            f"{type(exc).__name__} passed through from {origin}: {message}")


# ------------------------------------------------------------------------------------------------
# seeds
# ------------------------------------------------------------------------------------------------


def _image_seeds() -> list[bytes]:
    rng = np.random.default_rng(1)
    plane = rng.integers(0, 4000, (24, 32)).astype(np.uint16)
    seeds = []
    for kwargs in ({"imagej": True, "resolution": (2.0, 2.0), "metadata": {"unit": "um"}},
                   {"ome": True, "metadata": {"PhysicalSizeX": 0.5, "PhysicalSizeY": 0.5}},
                   {"compression": "zlib", "resolution": (20000.0, 20000.0), "resolutionunit": "CENTIMETER"}):
        buffer = io.BytesIO()
        tifffile.imwrite(buffer, plane, **kwargs)
        seeds.append(buffer.getvalue())
    stack = io.BytesIO()
    tifffile.imwrite(stack, np.stack([plane, plane[::-1]]), imagej=True, metadata={"axes": "ZYX"})
    seeds.append(stack.getvalue())
    for fmt, mode in (("PNG", "I;16"), ("PNG", "RGB"), ("JPEG", "L")):
        img = Image.fromarray((plane // 16).astype(np.uint8)).convert(mode) if mode != "I;16" else \
            Image.fromarray(plane)
        buffer = io.BytesIO()
        img.save(buffer, format=fmt, dpi=(25400, 25400))
        seeds.append(buffer.getvalue())
    return seeds


IMAGE_SEEDS = _image_seeds()


@st.composite
def mutated(draw, seeds: list[bytes]):
    """A seed with random bytes overwritten, inserted or cut away (the header region is hit often)."""
    data = bytearray(draw(st.sampled_from(seeds)))
    for _ in range(draw(st.integers(0, 8))):
        if not data:
            break
        limit = len(data) - 1 if draw(st.booleans()) else min(len(data) - 1, 64)
        pos = draw(st.integers(0, limit))
        action = draw(st.sampled_from(["set", "insert", "delete", "cut", "int"]))
        if action == "set":
            data[pos] = draw(st.integers(0, 255))
        elif action == "insert":
            data[pos:pos] = draw(st.binary(min_size=1, max_size=16))
        elif action == "delete":
            del data[pos:pos + draw(st.integers(1, 16))]
        elif action == "cut":
            del data[pos:]
        else:  # a 32-bit field (an offset, a count, a size) set to a boundary value
            value = draw(st.sampled_from([0, 1, 0x7FFFFFFF, 0xFFFFFFFF, 65535, 2 ** 20]))
            data[pos:pos + 4] = value.to_bytes(4, draw(st.sampled_from(["little", "big"])))
    return bytes(data)


# ------------------------------------------------------------------------------------------------
# the image reader
# ------------------------------------------------------------------------------------------------


@FUZZ
@given(data=mutated(IMAGE_SEEDS), plane=st.sampled_from([{}, {"z": 0}, {"channel": 0}, {"frame": 1}]),
       suffix=st.sampled_from([".tif", ".png", ".jpg"]), with_size=st.booleans())
def test_fuzz_image_reader(data, plane, suffix, with_size):
    from cellmap.imageio import read_image

    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / f"fuzz{suffix}"
        path.write_bytes(data)
        assert_clean(lambda: read_image(path, pixel_size_um=0.5 if with_size else None, **plane))


@FUZZ
@given(data=mutated(IMAGE_SEEDS[:4]))
def test_fuzz_label_importer(data):
    from cellmap.importers import import_labels

    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "labels.tif"
        path.write_bytes(data)
        assert_clean(lambda: import_labels(path))


# ------------------------------------------------------------------------------------------------
# tables
# ------------------------------------------------------------------------------------------------

COLUMNS = ["id", "x_um", "y_um", "x_px", "y_px", "radius_um", "radius_px", "area_um2", "psi", "", "x_um ", "ø"]
VALUES = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-10 ** 20, 10 ** 20).map(str),
    st.sampled_from(["", "nan", "NaN", "inf", "-inf", "1e300", "-1e-300", "true", "None", "\"", "0x1F", "1,5",
                     "١٢", "\x00"]),
    st.text(max_size=6),
)


@st.composite
def tables(draw) -> bytes:
    if draw(st.integers(0, 9)) == 0:  # sometimes plain garbage
        return draw(st.binary(max_size=200))
    header = draw(st.lists(st.sampled_from(COLUMNS), min_size=0, max_size=5))
    if draw(st.booleans()):
        header = list(dict.fromkeys(["x_um", "y_um", *header]))
    rows = draw(st.lists(st.lists(VALUES, min_size=0, max_size=len(header) + 1), max_size=8))
    text = "\n".join([",".join(header)] + [",".join(r) for r in rows]) + draw(st.sampled_from(["", "\n", "\r\n"]))
    return text.encode("utf-8", "surrogatepass") if draw(st.booleans()) else text.encode("utf-8", "replace")


@FUZZ
@given(data=tables())
def test_fuzz_cell_table_of_psi(data):
    from cellmap import cli

    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "cells.csv"
        path.write_bytes(data)
        assert_clean(lambda: cli._models_read_cells(path))


@FUZZ
@given(data=tables(), sidecar=st.one_of(st.none(), st.binary(max_size=60),
                                         st.dictionaries(st.text(max_size=5), st.integers()).map(json.dumps),
                                         st.sampled_from(["[]", "null", "7", '{"pixel_size_um": "x"}'])))
def test_fuzz_cell_table_of_overlay_and_its_sidecar(data, sidecar):
    from cellmap.measure import read_cells_csv

    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "cells.csv"
        path.write_bytes(data)
        if sidecar is not None:
            Path(folder, "cells.csv.json").write_bytes(sidecar if isinstance(sidecar, bytes) else sidecar.encode())
        assert_clean(lambda: read_cells_csv(path))


@FUZZ
@given(data=tables())
def test_fuzz_points_importer(data):
    from cellmap.importers import import_points

    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "points.csv"
        path.write_bytes(data)
        assert_clean(lambda: import_points(path, pixel_size_um=0.65, image_shape=(64, 80)))


# ------------------------------------------------------------------------------------------------
# pair maps and their sidecars
# ------------------------------------------------------------------------------------------------

MAP_CSV = (ROOT / "examples" / "pair_map_synthetic.csv").read_bytes()
MAP_META = json.loads((ROOT / "examples" / "pair_map_synthetic.json").read_text())
JSON_VALUES = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(-2, 10 ** 6), st.floats(),
                                     st.text(max_size=8)),
                           lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                   st.dictionaries(st.text(max_size=6), inner, max_size=3)),
                           max_leaves=6)


@st.composite
def sidecars(draw) -> bytes:
    meta = json.loads(json.dumps(MAP_META))
    for _ in range(draw(st.integers(0, 3))):
        key = draw(st.sampled_from(sorted(meta) + ["extra"]))
        if draw(st.integers(0, 3)) == 0:
            meta.pop(key, None)
        else:
            meta[key] = draw(JSON_VALUES)
    text = json.dumps(meta)
    if draw(st.integers(0, 5)) == 0:
        cut = draw(st.integers(0, len(text)))
        text = text[:cut]
    return text.encode()


@FUZZ
@given(csv=mutated([MAP_CSV]), meta=sidecars())
def test_fuzz_pair_map_reader(csv, meta):
    from cellmap.models.pair_map import PairMap

    with tempfile.TemporaryDirectory() as folder:
        Path(folder, "m.csv").write_bytes(csv)
        Path(folder, "m.json").write_bytes(meta)
        assert_clean(lambda: PairMap.load(Path(folder, "m.csv")))


@FUZZ
@given(meta=sidecars(), record=st.one_of(JSON_VALUES.map(json.dumps), st.binary(max_size=40).map(bytes.hex)))
def test_fuzz_pair_map_sidecars_and_calibration_record(meta, record):
    from cellmap.pipeline import load_calibrated_map

    with tempfile.TemporaryDirectory() as folder:
        Path(folder, "m.csv").write_bytes(MAP_CSV)
        Path(folder, "m.json").write_bytes(meta)
        Path(folder, "m.calibration.json").write_text(record)
        assert_clean(lambda: load_calibrated_map(Path(folder, "m.csv")))


# ------------------------------------------------------------------------------------------------
# cache entries
# ------------------------------------------------------------------------------------------------


@FUZZ
@given(entry=st.one_of(st.binary(max_size=120), JSON_VALUES.map(lambda v: json.dumps(v).encode()),
                       st.builds(lambda r: json.dumps({"key": "0" * 64, "schema_version": "s",
                                                       "parameters": r, "result": r}).encode(), JSON_VALUES)))
def test_fuzz_cache_entries(entry):
    from cellmap.cache import ResultCache

    with tempfile.TemporaryDirectory() as folder:
        cache = ResultCache(folder, report=lambda line: None)
        good = cache.put({"d_um": 1.0}, {"psi_mis": 0.9}, schema_version="s")
        good.path.write_bytes(entry)
        stray = Path(folder, "ab", "x" * 62 + "ab.json")
        stray.parent.mkdir(exist_ok=True)
        stray.write_bytes(entry)
        assert_clean(lambda: list(cache.entries()))
        got = cache.get({"d_um": 1.0}, schema_version="s")
        assert got is None or got.result == {"psi_mis": 0.9}  # never a wrong value
        assert_clean(lambda: cache.clear())
