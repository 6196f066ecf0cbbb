"""Errors raised by :mod:`cellmap.models`: one clear line naming what is wrong and what was expected."""

from __future__ import annotations


class ModelError(ValueError):
    """Base class of every error raised by :mod:`cellmap.models`."""


class CoverageError(ModelError):
    """A pair map was asked for a value outside the distances or angles it was calibrated for."""


class PairMapFormatError(ModelError):
    """A pair-map file (CSV or its JSON sidecar) does not follow the documented format."""


class LayoutError(ModelError):
    """Cell positions that no rule can use (wrong shape, non-finite values, too close together)."""
