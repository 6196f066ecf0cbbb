"""Cell tables on disk: CSV, or Parquet by extension, and nothing else under a name that promises it.

The format follows the file name (``.csv``, ``.parquet``/``.pq``), as pandas, napari and CellProfiler users
expect. Parquet needs pyarrow (``pip install 'cellmap[parquet]'``); without it, or for an unknown suffix, the
path is refused before any work, never written in another format than its name says.
"""

from __future__ import annotations

import importlib.util
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pandas as pd

#: File suffix (lower case) -> format.
TABLE_FORMATS = {".csv": "csv", ".parquet": "parquet", ".pq": "parquet"}
#: CSV digits: 8 significant, enough for positions in µm to 0.1 nm on a 10 mm field.
CSV_FLOAT_FORMAT = "%.8g"


class TableFormatError(ValueError):
    """A table path whose suffix names no format cellmap writes, or one whose writer is not installed."""


def table_format(path: str | os.PathLike) -> str:
    """The format of the table at ``path`` from its suffix, checked to be writable here.

    Examples
    --------
    >>> table_format("cells.CSV")
    'csv'
    >>> table_format("cells.xlsx")
    Traceback (most recent call last):
    ...
    cellmap.tables.TableFormatError: cannot write a table as cells.xlsx: the format follows the suffix, one of .csv, .parquet, .pq
    """
    suffix = Path(path).suffix.lower()
    fmt = TABLE_FORMATS.get(suffix)
    if fmt is None:
        raise TableFormatError(f"cannot write a table as {Path(path).name}: the format follows the suffix, one of "
                               f"{', '.join(TABLE_FORMATS)}")
    if fmt == "parquet" and importlib.util.find_spec("pyarrow") is None:
        raise TableFormatError(f"{Path(path).name}: Parquet needs pyarrow (pip install 'cellmap[parquet]'), or "
                               "write a .csv")
    return fmt


def write_table(table: pd.DataFrame, path: str | os.PathLike, *, fmt: str | None = None) -> None:
    """Write ``table`` to ``path`` (not atomically: give it a temporary path) in ``fmt`` or its suffix's format."""
    fmt = fmt or table_format(path)
    if fmt == "csv":
        table.to_csv(path, index=False, float_format=CSV_FLOAT_FORMAT, lineterminator="\n")
    elif fmt == "parquet":
        # the metadata travel in the JSON sidecar (as for CSV), not in pandas' private Parquet key
        # and no pandas dtype key either: the Arrow schema holds the types, list columns included
        import pyarrow
        import pyarrow.parquet

        plain = table.copy(deep=False)
        plain.attrs = {}
        arrow = _plain_text(pyarrow.Table.from_pandas(plain, preserve_index=False))
        pyarrow.parquet.write_table(arrow.replace_schema_metadata(None), str(path))
    else:
        raise TableFormatError(f"unknown table format {fmt!r}")


def write_csv_exact(table: pd.DataFrame, path: str | os.PathLike) -> None:
    """Write ``table`` as CSV whose floats read back exactly (shortest round-trip digits), not atomically.

    With pyarrow installed (``cellmap[parquet]``) Arrow's writer does it, about ten times quicker than pandas
    for a million rows (8 s instead of 80 s here for ``cellmap psi`` of 1e6 cells); Arrow quotes every text
    value, pandas only those that need it, and both read back the same. Booleans are written ``True``/``False``
    either way.
    """
    if importlib.util.find_spec("pyarrow") is None or len(table) < 10_000:
        table.to_csv(path, index=False, lineterminator="\n")
        return
    import numpy as np
    import pyarrow
    import pyarrow.csv

    plain = table.copy(deep=False)
    plain.attrs = {}
    arrow = pyarrow.Table.from_pandas(plain, preserve_index=False)
    for k, field in enumerate(arrow.schema):
        if pyarrow.types.is_boolean(field.type):  # as pandas writes them: True/False, not true/false
            flags = np.asarray(plain[field.name].to_numpy(), dtype=np.int8)
            arrow = arrow.set_column(k, field.name, pyarrow.DictionaryArray.from_arrays(flags, ["False", "True"]))
    # the rows in two halves formatted on two threads (Arrow lets go of the interpreter lock), then joined: the
    # same bytes as one write, in about half the time
    halves = [arrow.slice(0, len(arrow) // 2), arrow.slice(len(arrow) // 2)]

    def formatted(part: int):
        sink = pyarrow.BufferOutputStream()
        pyarrow.csv.write_csv(halves[part], sink, write_options=pyarrow.csv.WriteOptions(
            include_header=part == 0, quoting_header="none"))
        return sink.getvalue()

    with ThreadPoolExecutor(2) as pool:
        parts = list(pool.map(formatted, range(2)))
    with open(path, "wb") as out:
        for part in parts:
            out.write(memoryview(part))


def _plain_text(arrow):
    """Dictionary (categorical) columns of an Arrow table as plain strings: Parquet readers get text, as from
    the CSV."""
    import pyarrow

    for k, field in enumerate(arrow.schema):
        if pyarrow.types.is_dictionary(field.type):
            arrow = arrow.set_column(k, field.name, arrow.column(k).cast(field.type.value_type))
    return arrow


def read_table(path: str | os.PathLike) -> pd.DataFrame:
    """Read a CSV or Parquet table by its suffix (anything else is read as CSV)."""
    if TABLE_FORMATS.get(Path(path).suffix.lower()) == "parquet":
        if importlib.util.find_spec("pyarrow") is None:
            raise TableFormatError(f"{Path(path).name}: reading Parquet needs pyarrow "
                                   "(pip install 'cellmap[parquet]')")
        import pyarrow

        try:
            return pd.read_parquet(path, engine="pyarrow")
        except (OSError, pyarrow.ArrowException) as exc:
            raise ValueError(f"cannot read the Parquet table {Path(path).name}: "
                             f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
    return pd.read_csv(path)
