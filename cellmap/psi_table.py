"""``cellmap psi``: ψ of a cell layout given as a table, as ``analyze`` answers it, and the links behind it.

:func:`layout_psi` gives every cell its ψ by the pair rules asked (by default all three) where the map can answer
them:

* a map that records its footprint radius and reaches below two radii answers crowded cells by the crowded
  model (:func:`cellmap.models.layer.layer_psi`), as ``analyze`` does;
* otherwise the pair rules as calibrated (:func:`cellmap.models.rules.influence`); a cell with a neighbour closer than
  the map's smallest distance gets no ψ (``psi_model = "none: ..."``) and its neighbours' ψ leave it out,
  instead of the whole layout being refused;
* a rule the map cannot answer (the critical area of a map that has not reached the threshold) leaves its
  column empty with a note; only the rule asked for must answer.

:func:`links_table` lists the neighbours that counted for the asked rule with their distance, angle and pair
factor (``id_a,id_b,d_um,alpha_deg,psi_pair``), the format ``cellmap overlay --links`` reads.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np

from cellmap.models.rules import RULES

if TYPE_CHECKING:
    import pandas as pd
    import pyarrow

_CLOSE_RTOL = 1e-9  # as cellmap.models.rules: a pair at the map's smallest distance (to rounding) is covered
_ARROW_FROM_ROWS = 10_000  # from this many cells the text columns are built by Arrow (pyarrow installed)


@dataclasses.dataclass(frozen=True)
class LayoutPsi:
    """ψ of a layout by each pair rule, which model answered each cell and the neighbours of the asked rule.

    ``psi_by_rule[rule]`` is None for a rule the map cannot answer (said in ``notes``); ``state`` is None when
    there is no critical area to tell influenced from isolated cells.
    """

    psi_by_rule: dict
    psi_model: np.ndarray
    state: np.ndarray | None
    neighbours: object  # cellmap.models.rules.Neighbours of the asked rule, rows of the input
    pair_radius_um: np.ndarray | None  # footprint radii the pairs were read at (None: the map's own)
    extra: dict
    notes: tuple[str, ...]


def layout_psi(positions_um: np.ndarray, pair_map, *, rule: str, threshold: float, flow_angle_deg: float,
               measurand: str, first_shell: str = "gabriel", cell_radius_um: float | None = None,
               progress: Callable[[str], None] | None = None, rules: Sequence[str] = RULES) -> LayoutPsi:
    """ψ of every cell at ``positions_um`` by ``rule`` and the other pair ``rules`` (see the module docstring).

    Only the rules asked are computed: on a crowded layer of a million cells the product rule alone costs
    several times the critical rule (it reads every pair out to where ψ reaches 1).
    """
    from cellmap.models import CoverageError, ModelError

    if rule not in RULES:
        raise ModelError(f"unknown rule {rule!r}; expected one of {', '.join(RULES)}")
    unknown = [r for r in rules if r not in RULES]
    if unknown:
        raise ModelError(f"unknown rule {unknown[0]!r}; expected one of {', '.join(RULES)}")
    rules = tuple(r for r in RULES if r in rules or r == rule)
    r_map = pair_map.footprint_radius_um
    notes: list[str] = []
    if r_map is not None and pair_map.d_min_um > 2.0 * r_map:
        try:
            return _crowded_layout(positions_um, pair_map, rule=rule, threshold=threshold,
                                   flow_angle_deg=flow_angle_deg, measurand=measurand,
                                   cell_radius_um=cell_radius_um or r_map, rules=rules)
        except (CoverageError, ModelError) as exc:
            if "critical area" not in str(exc) or rule == "critical":
                raise
            notes.append(f"the crowded and density models need the critical area, which this map cannot give "
                         f"({exc}); ψ by the pair rules as calibrated")
    return _calibrated_layout(positions_um, pair_map, rule=rule, threshold=threshold, flow_angle_deg=flow_angle_deg,
                              measurand=measurand, first_shell=first_shell, progress=progress, notes=notes,
                              rules=rules)


def _crowded_layout(positions_um, pair_map, *, rule, threshold, flow_angle_deg, measurand, cell_radius_um, rules):
    from cellmap.models.layer import layer_psi

    layer = layer_psi(positions_um, cell_radius_um, pair_map, bounds_um=None, rule=rule,
                      flow_angle_deg=flow_angle_deg, threshold=threshold, measurand=measurand, also=rules)
    state = np.where(np.isfinite(layer.psi), np.where(layer.influenced, "influenced", "isolated"), "no-psi")
    extra = {"footprint_radius_um": layer.footprint_radius_um, "density_per_mm2": layer.density_per_mm2,
             "density_at_border": layer.density_at_border, "psi_density": layer.psi_density}
    return LayoutPsi(psi_by_rule=dict(layer.psi_by_rule), psi_model=layer.psi_model, state=state,
                     neighbours=layer.neighbours, pair_radius_um=layer.footprint_radius_um, extra=extra,
                     notes=tuple(layer.notes))


def _calibrated_layout(positions_um, pair_map, *, rule, threshold, flow_angle_deg, measurand, first_shell, progress,
                       notes: list[str], rules: tuple[str, ...]) -> LayoutPsi:
    """The pair rules as calibrated, cells closer than the map's smallest distance flagged and left out."""
    from cellmap.models import CoverageError, influence
    from cellmap.models.grid_search import kd_tree, nearest_distances
    from cellmap.models.rules import Neighbours

    pts = np.asarray(positions_um, dtype=float)
    n = len(pts)
    limit = pair_map.d_min_um * (1 - _CLOSE_RTOL)
    # many cells: the compiled grid search (then no tree is needed), else one KD-tree for both searches
    on_grid = nearest_distances(pts, 1) if n > 1 else None
    tree = kd_tree(pts) if on_grid is None else None
    nearest = on_grid[:, 0] if on_grid is not None else \
        tree.query(pts, k=2, workers=2)[0][:, 1] if n > 1 else np.full(n, np.inf)
    # exact duplicates are merged by the rules (one cell, noted), so distance 0 is no "too close"
    too_close = (nearest < limit) & (nearest > 0)
    if np.any(nearest == 0) and too_close.any():
        tree = kd_tree(pts) if tree is None else tree
        pairs = tree.query_pairs(limit, output_type="ndarray")
        d = np.hypot(*(pts[pairs[:, 1]] - pts[pairs[:, 0]]).T)
        too_close = np.zeros(n, dtype=bool)
        too_close[pairs[d > 0].ravel()] = True
    # psi_model and state as codes into their texts, made text arrays at the end: a million Python strings in
    # an object array cost about 0.5 s to fill, assign and convert
    model_texts, model_codes = ["pair-rules"], np.zeros(n, dtype=np.intp)
    for i in np.flatnonzero(too_close):
        model_codes[i] = len(model_texts)
        model_texts.append(f"none: a cell {nearest[i]:.3g} µm away, closer than the pair data's smallest distance "
                           f"{pair_map.d_min_um:g} µm")
    keep = np.flatnonzero(~too_close)
    if too_close.any():
        notes.append(f"{int(too_close.sum())} cell(s) have a neighbour closer than the pair map's smallest distance "
                     f"{pair_map.d_min_um:g} µm: no ψ (psi_model says so), and their neighbours' ψ leaves them out")
    psi_by_rule: dict = {r: None for r in rules}
    neighbours = Neighbours(indptr=np.zeros(n + 1, dtype=np.intp), rows=np.empty(0, dtype=np.intp))
    state = None
    if keep.size:
        asked_rules = rules
        # what the search above knows: no two kept cells closer than their nearest distances; the same tree
        apart = float(nearest[keep].min()) if keep.size > 1 and nearest[keep].min() > 0 else None
        try:
            result = influence(pts[keep], pair_map, flow_angle_deg=flow_angle_deg, threshold=threshold, rules=rules,
                               measurand=measurand, neighbours_for=(rule,), first_shell=first_shell,
                               progress=progress, min_distance_um=apart, tree=tree if keep.size == n else None)
        except CoverageError as exc:
            if rule == "critical":
                raise
            rules = tuple(r for r in asked_rules if r != "critical")
            notes.append(f"psi_critical is not available: {exc}")
            result = influence(pts[keep], pair_map, flow_angle_deg=flow_angle_deg, threshold=threshold, rules=rules,
                               measurand=measurand, neighbours_for=(rule,), first_shell=first_shell)
        notes += list(result.notes)
        for r in rules:
            column = np.full(n, np.nan)
            column[keep] = result.psi[r]
            psi_by_rule[r] = column
        lists = result.neighbours[rule]
        per_cell = np.zeros(n, dtype=np.intp)
        per_cell[keep] = np.diff(lists.indptr)
        indptr = np.zeros(n + 1, dtype=np.intp)
        np.cumsum(per_cell, out=indptr[1:])
        neighbours = Neighbours(indptr=indptr, rows=keep[lists.rows])
        if result.influenced is not None:
            state_codes = np.zeros(n, dtype=np.int8)  # 0 no-psi, 1 influenced, 2 isolated
            state_codes[keep] = np.where(result.influenced, 1, 2)
            state_codes[keep[~np.isfinite(result.psi[rule])]] = 0
            state = np.array(["no-psi", "influenced", "isolated"])[state_codes]
    asked = psi_by_rule[rule]
    if asked is not None:
        unknown = np.flatnonzero(~np.isfinite(asked) & ~too_close)
        if unknown.size:
            model_codes[unknown] = len(model_texts)
            model_texts.append("none: a partner lies beyond the pair data, which have not reached psi = 1")
    return LayoutPsi(psi_by_rule=psi_by_rule, psi_model=np.array(model_texts)[model_codes], state=state,
                     neighbours=neighbours, pair_radius_um=None, extra={}, notes=tuple(notes))


def psi_table(ids: Sequence, positions_um: np.ndarray, result: LayoutPsi) -> pd.DataFrame:
    """The table of ``cellmap psi``: one row per cell, ``relevant_ids`` a JSON list of the counted neighbours,
    a ``psi_<rule>`` column per rule computed (NaN where the map could not answer it).

    The text columns of large layouts are built without a Python string per cell: ``state`` and ``psi_model``
    as categoricals, ``relevant_ids`` by Arrow (:func:`relevant_id_texts`); the values are the same.
    """
    import pandas as pd

    id_values = ids if isinstance(ids, np.ndarray) else list(ids)
    relevant = relevant_id_texts(ids, result.neighbours.indptr, result.neighbours.rows)
    if not isinstance(relevant, list):
        relevant = pd.arrays.ArrowExtensionArray(relevant)
    return pd.DataFrame(_psi_columns(id_values, positions_um, result, relevant, few_values))


def psi_arrow_table(ids: np.ndarray, positions_um: np.ndarray, result: LayoutPsi) -> pyarrow.Table | None:
    """:func:`psi_table` as an Arrow table built without pandas (its import is half a second of a million-cell
    run), for Arrow's CSV writer (:func:`cellmap.tables.write_arrow_csv_exact` writes it as
    :func:`cellmap.tables.write_csv_exact` writes :func:`psi_table`); None where a column is not of the kinds
    this serves (then :func:`psi_table`). Needs pyarrow."""
    import pyarrow

    from cellmap.models.grid_search import id_list_texts
    from cellmap.tables import arrow_column

    ids = np.asarray(ids)
    if ids.dtype.kind not in "iu":
        return None
    relevant = id_list_texts(ids, result.neighbours.indptr, result.neighbours.rows)  # None without numba
    if relevant is None:
        return None
    columns = {}
    for name, values in _psi_columns(ids, positions_um, result, relevant, lambda v: v).items():
        column = arrow_column(values)
        if column is None:
            return None
        columns[name] = column
    return pyarrow.table(columns)


def _psi_columns(ids, positions_um: np.ndarray, result: LayoutPsi, relevant, text_column) -> dict:
    """The columns of :func:`psi_table` in order, the texts ``state`` and ``psi_model`` through ``text_column``."""
    n = len(ids)
    columns = {"id": ids, "x_um": positions_um[:, 0], "y_um": positions_um[:, 1]}
    for r in RULES:
        if r not in result.psi_by_rule:
            continue
        values = result.psi_by_rule[r]
        columns[f"psi_{r}"] = np.full(n, np.nan) if values is None else values
    state = result.state if result.state is not None else np.full(n, "", dtype=object)
    columns.update({"n_relevant": np.diff(result.neighbours.indptr), "relevant_ids": relevant,
                    "state": text_column(state), "psi_model": text_column(result.psi_model), **result.extra})
    return columns


def few_values(values, *, at_most: int = 16):
    """``values`` as a categorical when it holds at most ``at_most`` distinct values and is large (one
    vectorised comparison per distinct value instead of hashing a million strings); else unchanged.

    >>> few_values(np.array(["b", "a", "b"]))
    array(['b', 'a', 'b'], dtype='<U1')
    >>> list(few_values(np.array(["b", "a"] * 10_000)).categories)
    ['a', 'b']
    """
    import pandas as pd

    from cellmap.tables import few_value_codes, sorted_categories

    values = np.asarray(values)
    if values.shape[0] < _ARROW_FROM_ROWS:
        return values
    codes, found = few_value_codes(values, at_most=at_most)
    if codes is None:
        return values
    return pd.Categorical.from_codes(*sorted_categories(codes, found))


def links_table(ids: Sequence, positions_um: np.ndarray, result: LayoutPsi, pair_map, *, flow_angle_deg: float,
                measurand: str) -> pd.DataFrame:
    """One row per counted neighbour of the asked rule: ``id_a`` (the observed cell), ``id_b``, their distance
    ``d_um``, the angle ``alpha_deg`` from a to b counterclockwise from the flow (0..360) and the pair factor
    ``psi_pair`` a gets from b (NaN where the map cannot tell). ``cellmap overlay --links`` draws them."""
    from cellmap.models import CoverageError
    from cellmap.models.pair_map import fold_alpha_deg

    bounds, rows = result.neighbours.indptr, result.neighbours.rows
    a = np.repeat(np.arange(len(bounds) - 1), np.diff(bounds))
    b = np.asarray(rows, dtype=np.intp)
    delta = positions_um[b] - positions_um[a]
    d_um = np.hypot(delta[:, 0], delta[:, 1])
    alpha = np.mod(np.degrees(np.arctan2(delta[:, 1], delta[:, 0])) - flow_angle_deg, 360.0)
    read_at = d_um
    if result.pair_radius_um is not None:  # crowded cells: the pair read in units of its mean radius
        r_pair = 0.5 * (result.pair_radius_um[a] + result.pair_radius_um[b])
        read_at = d_um * float(pair_map.footprint_radius_um) / r_pair
    folded = fold_alpha_deg(alpha)
    try:
        psi_pair = pair_map.evaluate_folded(read_at, folded, measurand, beyond="nan")
    except CoverageError:  # some angle or distance outside the map (a 2D map, say): those links alone get NaN
        psi_pair = np.array([_pair_or_nan(pair_map, dd, aa, measurand) for dd, aa in zip(read_at, folded)])
    import pandas as pd

    id_values = np.array([_plain(v) for v in ids], dtype=object)
    return pd.DataFrame({"id_a": id_values[a], "id_b": id_values[b], "d_um": d_um, "alpha_deg": alpha,
                         "psi_pair": psi_pair})


def _pair_or_nan(pair_map, d_um: float, alpha_folded_deg: float, measurand: str) -> float:
    from cellmap.models import CoverageError

    try:
        return float(pair_map.evaluate_folded(np.array([d_um]), np.array([alpha_folded_deg]), measurand,
                                              beyond="nan")[0])
    except CoverageError:
        return float("nan")


def json_lists(ids: Sequence, indptr: np.ndarray, rows: np.ndarray) -> list[str]:
    """Per row ``r``, the JSON list of ``ids[rows[indptr[r]:indptr[r + 1]]]`` (``json.dumps`` of each list).

    Built as one string and split, not one ``json.dumps`` per row: a second instead of ten for 1e6 cells.

    >>> json_lists(["a", "b", "c"], np.array([0, 2, 2, 3]), np.array([1, 2, 0]))
    ['["b", "c"]', '[]', '["a"]']
    """
    ids_array = np.asarray(ids)
    texts = np.empty(ids_array.shape[0], dtype=object)
    if ids_array.dtype.kind in "iu":  # integers print as JSON does
        texts[:] = list(map(str, ids_array.tolist()))
    else:
        texts[:] = [json.dumps(_plain(v)) for v in ids]
    n = len(indptr) - 1
    counts = np.diff(indptr)
    filled = counts > 0
    out = np.empty(n, dtype=object)
    if not filled.all():
        out[~filled] = "[]"
    if filled.any():
        tokens = texts[np.asarray(rows, dtype=np.intp)]
        separators = np.full(tokens.size, ", ", dtype=object)
        separators[indptr[1:][filled] - 1] = "]\x00["  # after each row's last id
        pieces = np.empty(2 * tokens.size, dtype=object)
        pieces[0::2], pieces[1::2] = tokens, separators
        out[filled] = ("[" + "".join(pieces.tolist())[:-2]).split("\x00")
    return out.tolist()


def relevant_id_texts(ids: Sequence, indptr: np.ndarray, rows: np.ndarray):
    """:func:`json_lists` as a table column: for integer ids of large layouts an Arrow string array built by
    Arrow's string kernels (pyarrow installed; the same text, a fraction of the time), else the list of
    :func:`json_lists`."""
    ids_array = np.asarray(ids)
    if ids_array.dtype.kind not in "iu" or len(indptr) <= _ARROW_FROM_ROWS or \
            importlib.util.find_spec("pyarrow") is None:
        return json_lists(ids, indptr, rows)
    import pyarrow
    import pyarrow.compute

    from cellmap.models.grid_search import id_list_texts

    compiled = id_list_texts(ids_array, indptr, rows)  # with numba: one compiled pass
    if compiled is not None:
        return compiled
    lists = _arrow_id_lists(ids_array, indptr, rows)
    tokens = pyarrow.ListArray.from_arrays(lists.offsets, pyarrow.compute.cast(lists.values, pyarrow.string()))
    return pyarrow.compute.binary_join_element_wise("[", pyarrow.compute.binary_join(tokens, ", "), "]", "")


def _arrow_id_lists(ids_array: np.ndarray, indptr: np.ndarray, rows: np.ndarray):
    """Per row, ``ids_array[rows[indptr[r]:indptr[r + 1]]]`` as an Arrow list array, built from the offsets."""
    import pyarrow

    return pyarrow.ListArray.from_arrays(pyarrow.array(np.asarray(indptr, dtype=np.int64)),
                                         pyarrow.array(ids_array[np.asarray(rows, dtype=np.intp)]))


def relevant_id_lists(ids: Sequence, indptr: np.ndarray, rows: np.ndarray):
    """Per row, the list of ``ids[rows[indptr[r]:indptr[r + 1]]]`` as a column for Parquet: an Arrow list array
    built from the offsets for integer ids (no Python list per cell), else lists of plain values."""
    import pandas as pd

    ids_array = np.asarray(ids)
    if ids_array.dtype.kind in "iu":
        return pd.arrays.ArrowExtensionArray(_arrow_id_lists(ids_array, indptr, rows))
    return [json.loads(v) for v in json_lists(ids, indptr, rows)]


def _plain(value):
    """A table value as a JSON-able Python scalar (numpy ints and floats included)."""
    return value.item() if hasattr(value, "item") else value
