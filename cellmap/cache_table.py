"""``cellmap cache list`` as a short table: one line per entry that a person can read, JSON for the full record.

Columns: the key's first 12 hex digits (enough for ``cache show``, which takes a unique prefix too), the kind
of result, the cell shape, the dimension, the flow (``any`` where ψ does not depend on the load, else the
mean inlet velocity), the pair distance and angle, the rung, the mesh, the date written and the file size.
"""

from __future__ import annotations

import datetime as _dt
from collections.abc import Iterable, Mapping
from typing import Any

KEY_PREFIX_DIGITS = 12
COLUMNS = ("key", "kind", "shape", "dim", "flow", "d_um", "alpha_deg", "fidelity", "mesh", "written", "size")


def entry_row(key: str, parameters: Mapping[str, Any], *, mtime_s: float, size_bytes: int) -> dict[str, str]:
    """The table row of one cache entry (every value a short string).

    Examples
    --------
    >>> row = entry_row("ab" * 32, {"kind": "pair-point", "shape": {"name": "hemisphere"}, "dim": 3.0,
    ...                 "inflow": {"velocity_mean_m_s": 0.133}, "d_um": 25.0, "alpha_sim_deg": 45.0,
    ...                 "fidelity": "stokes/linear/one-way", "mesh": {"name": "coarse"}}, mtime_s=0, size_bytes=2048)
    >>> row["key"], row["dim"], row["flow"], row["d_um"], row["alpha_deg"], row["size"]
    ('abababababab', '3D', '0.133 m/s', '25', '45', '2.0 kB')
    """
    shape = parameters.get("shape")
    inflow = parameters.get("inflow")
    if isinstance(inflow, str):
        flow = "any" if inflow.startswith("normalised") else inflow[:16]
    elif isinstance(inflow, Mapping) and "velocity_mean_m_s" in inflow:
        flow = f"{float(inflow['velocity_mean_m_s']):.3g} m/s"
    else:
        flow = "-"
    dim = parameters.get("dim")
    mesh = parameters.get("mesh")
    written = _dt.datetime.fromtimestamp(mtime_s, tz=_dt.timezone.utc).strftime("%Y-%m-%d %H:%M")
    return {
        "key": key[:KEY_PREFIX_DIGITS],
        "kind": str(parameters.get("kind", "-")),
        "shape": str(shape.get("name", "-")) if isinstance(shape, Mapping) else str(shape or "-"),
        "dim": f"{int(dim)}D" if isinstance(dim, (int, float)) else "-",
        "flow": flow,
        "d_um": _number(parameters.get("d_um")),
        "alpha_deg": _number(parameters.get("alpha_sim_deg", parameters.get("alpha_deg"))),
        "fidelity": str(parameters.get("fidelity", "-")),
        "mesh": str(mesh.get("name", "-")) if isinstance(mesh, Mapping) else str(mesh or "-"),
        "written": written,
        "size": f"{size_bytes / 1024:.1f} kB",
    }


def format_table(rows: Iterable[Mapping[str, str]]) -> str:
    """Rows as aligned text columns under a header (UTC dates)."""
    rows = list(rows)
    header = {c: c.upper() for c in COLUMNS}
    header["written"] = "WRITTEN (UTC)"
    widths = {c: max(len(header[c]), *(len(r[c]) for r in rows)) if rows else len(header[c]) for c in COLUMNS}
    lines = ["  ".join(header[c].ljust(widths[c]) for c in COLUMNS).rstrip()]
    lines += ["  ".join(r[c].ljust(widths[c]) for c in COLUMNS).rstrip() for r in rows]
    return "\n".join(lines) + "\n"


def _number(value) -> str:
    return "-" if not isinstance(value, (int, float)) else f"{float(value):g}"
