"""Plain-JSON conversion of the numpy-laden records cellmap writes (sidecars, run.json)."""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np


def to_jsonable(value):
    """``value`` with numpy scalars and arrays turned into Python types and non-finite floats into None.

    Examples
    --------
    >>> to_jsonable({"n": np.int64(3), "psi": [np.float32(0.5), float("nan")], "ok": np.bool_(True)})
    {'n': 3, 'psi': [0.5, None], 'ok': True}
    """
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, (np.floating, float)):
        number = float(value)
        return number if math.isfinite(number) else None  # strict JSON has no NaN
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    return value
