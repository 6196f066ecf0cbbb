"""Many cells from pairs: the product rule and the neighbourhood rule (SPEC §4), for any cell layout.

Rules
-----
``product``
    psi_j = prod over every other cell k of psi_pair(d_jk, alpha_jk). Pairs beyond the map's largest
    distance contribute exactly 1 where the map says psi has reached 1 there, so only pairs within that
    reach are visited (KD-tree). If the map has not reached 1, the factor of a cell with any partner
    beyond the map is unknown: it is NaN and the result says so in ``notes``.
``nearest``
    Neighbourhood rule over the first shell: the neighbours adjacent to the cell in the Delaunay sense.
    By default (``first_shell="gabriel"``) a Delaunay edge only counts when no other cell lies inside or
    on the circle over it as diameter (the Gabriel graph): a cell hidden behind another cell, as on the
    thin hull triangles of an almost straight row, is not first shell, and a perfect square grid has its
    four lateral neighbours (not an arbitrary diagonal). Collinear layouts (rows) take their two adjacent
    cells; two cells are each other's first shell. On an aligned row this is exactly the row formula
    psi_j = psi_post(d_{j-1,j}) psi_ante(d_{j,j+1}).
``critical``
    Neighbourhood rule over every neighbour inside the critical area at the threshold, i.e. with
    psi_pair(d, alpha) < threshold (SPEC §3).

A cell is *influenced* when at least one neighbour lies inside its critical area, else *isolated*.
Exact duplicate positions are one cell listed twice: they are merged (every copy gets the same result)
and reported in ``notes``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from cellmap.models.critical import DEFAULT_THRESHOLD, CriticalArea, _check_threshold, critical_area
from cellmap.models.errors import CoverageError, LayoutError, ModelError
from cellmap.models.grid_search import grid_available, grouped_products, kd_tree, neighbour_rows, pairs_within
from cellmap.models.pair_map import PairMap

if TYPE_CHECKING:
    from scipy.spatial import cKDTree

RULES = ("product", "nearest", "critical")
INFLUENCE_STAGES = 4
_PAIR_CHUNK = 1 << 18
_RIGHT_ANGLE_TOL = 1e-9
_COLLINEAR_RTOL = 1e-10
_KNN_FROM = 20_000
_KNN_START, _KNN_MAX = 10, 160
_KNN_CHUNK = 4096
_KNN_SAMPLE = 2048
_SECTORS = 32
_REACH_BUCKET_DEG = 0.5
_REACH_MARGIN = 0.05
_SECTOR_MARGIN = 1e-9  # radians taken off every arc by the sector test (so that it never claims too much)


@dataclass(frozen=True, eq=False)
class Neighbours:
    """Neighbour lists in compressed form: the neighbours of row ``r`` are ``rows[indptr[r]:indptr[r+1]]``."""

    indptr: np.ndarray
    rows: np.ndarray

    def of(self, row: int) -> np.ndarray:
        """Rows of the neighbours of ``row`` that counted, sorted."""
        return self.rows[self.indptr[row]:self.indptr[row + 1]]

    def counts(self) -> np.ndarray:
        return np.diff(self.indptr)


@dataclass(frozen=True, eq=False)
class InfluenceResult:
    """Per-cell result of :func:`influence` (arrays in the order of the input positions).

    Attributes
    ----------
    psi : dict rule -> ndarray (n,)
        psi by each requested rule (NaN where the map cannot tell; see ``notes``).
    neighbours : dict rule -> Neighbours
        Rows of the neighbours that counted, for the rules in ``neighbours_for``: for ``product`` the
        partners whose pair factor differs from 1, for ``nearest`` the first shell, for ``critical`` the
        neighbours inside the critical area.
    n_relevant : ndarray (n,) of int, or None
        Number of neighbours inside the critical area at the threshold (None when ``state=False``).
    influenced : ndarray (n,) of bool, or None
        True when ``n_relevant > 0`` (else the cell is isolated).
    notes : tuple of str
        What the caller must know (merged duplicates, unknown factors, ...).
    """

    positions_um: np.ndarray
    flow_angle_deg: float
    threshold: float
    measurand: str
    psi: dict
    neighbours: dict
    n_relevant: np.ndarray
    influenced: np.ndarray
    notes: tuple[str, ...]

    @property
    def state(self) -> np.ndarray:
        """``"influenced"`` or ``"isolated"`` per cell."""
        return np.where(self.influenced, "influenced", "isolated")


#: Largest |x| or |y| of a cell (µm): 1 km, far beyond any flow chamber; beyond it distances lose their digits.
MAX_COORDINATE_UM = 1e9


def _validate_positions(positions_um) -> np.ndarray:
    pts = np.asarray(positions_um, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise LayoutError(f"positions must be an (n, 2) array of x_um, y_um; got shape {pts.shape}")
    if pts.shape[0] == 0:
        raise LayoutError("no cells given (positions is empty)")
    if not np.all(np.isfinite(pts)):
        row = int(np.flatnonzero(~np.isfinite(pts).all(axis=1))[0])
        raise LayoutError(f"cell position in row {row} is NaN or infinite")
    too_far = np.abs(pts) > MAX_COORDINATE_UM
    if too_far.any():
        row = int(np.flatnonzero(too_far.any(axis=1))[0])
        raise LayoutError(f"cell position in row {row} ({pts[row, 0]:.6g}, {pts[row, 1]:.6g}) lies beyond "
                          f"±{MAX_COORDINATE_UM:g} µm (1 km); expected positions in µm")
    return pts


def _merge_duplicates(pts: np.ndarray, with_knn: bool = False, workers: int = 2, apart: bool = False,
                      tree: cKDTree | None = None):
    """Representative row of each position (the first row with exactly that position), the KD-tree (None
    when none was given and none was needed), and the first-shell neighbour lists of :func:`_knn_lists` when ``with_knn`` and no two positions are equal
    (else None).

    Nearest-neighbour lists show duplicates as well (a position's copy is listed at distance 0), so when
    they are wanted anyway (the first shell) the pair search for duplicates is skipped, as it is when the caller
    knows that no two cells coincide (``apart``). ``tree``: a KD-tree of ``pts`` the caller has already.
    """
    if apart and not with_knn:  # the tree is built when something asks for it
        return np.arange(pts.shape[0]), tree, None
    tree = kd_tree(pts) if tree is None else tree
    if with_knn and pts.shape[0] > _KNN_START + 1:
        knn = _knn_lists(tree, pts, workers)
        if knn[0][:, 1].min() > 0.0:
            return np.arange(pts.shape[0]), tree, knn
    dup = tree.query_pairs(0.0, output_type="ndarray")
    rep = np.arange(pts.shape[0])
    if dup.size:
        np.minimum.at(rep, dup[:, 1], dup[:, 0])
    return rep, tree, None


class _Reach:
    """How far a pair can be (in map units) and still be inside the critical area, per folded angle.

    The critical distance d_crit(α) sampled by :func:`~cellmap.models.critical.critical_area` (every 0.5°; the largest
    of several areas), as an envelope: each bucket of width :data:`_REACH_BUCKET_DEG` takes the largest d_crit of the samples in and
    next to it, plus :data:`_REACH_MARGIN`. A pair farther than this in both directions has ψ ≥ the threshold
    both ways, so the critical rule and the influenced state need not evaluate it.
    """

    def __init__(self, areas: Sequence[CriticalArea]) -> None:
        n = int(np.ceil(180.0 / _REACH_BUCKET_DEG)) + 1
        lo = np.arange(n) * _REACH_BUCKET_DEG
        self.table = np.zeros(n)
        for area in areas:  # the envelope of several areas (a family's members)
            alpha, d_crit = np.asarray(area.alpha_deg, float), np.asarray(area.d_crit_um, float)
            # the samples next to a bucket reach into it: widen each bucket by the largest sample spacing
            pad = float(np.max(np.diff(alpha))) if alpha.size > 1 else 180.0
            table = np.array([d_crit[(alpha >= a - pad) & (alpha <= a + _REACH_BUCKET_DEG + pad)].max() for a in lo])
            self.table = np.maximum(self.table, table * (1 + _REACH_MARGIN))

    def __call__(self, folded_deg: np.ndarray) -> np.ndarray:
        b = (folded_deg * (1.0 / _REACH_BUCKET_DEG)).astype(np.intp)
        np.clip(b, 0, self.table.size - 1, out=b)
        return self.table[b]


class _PairEvaluator:
    """psi for both directions of undirected pairs (i, j), in chunks on a small thread pool."""

    def __init__(self, pts: np.ndarray, pair_map: PairMap, flow_angle_deg: float, measurand: str,
                 workers: int, radius_scale: np.ndarray | None = None, family=None,
                 reynolds: float | None = None, rows: np.ndarray | None = None) -> None:
        self.pts = pts
        self.rows = rows  # input rows of pts, for messages
        self.reach = None  # a _Reach: pairs beyond it in both directions are not evaluated (factor 1)
        self.map = pair_map
        self.radius_scale = radius_scale  # each cell's footprint radius over the map's, or None
        self.family = family  # a PairMapFamily read at each pair's own Re, or None
        self.reynolds = reynolds  # the scene's Re at the map's footprint radius
        self.flow_unit = (np.cos(np.radians(flow_angle_deg)), np.sin(np.radians(flow_angle_deg)))
        self.measurand = measurand
        self.workers = max(1, int(workers))

    def _chunk(self, i: np.ndarray, j: np.ndarray, beyond: str):
        dx = self.pts[j, 0] - self.pts[i, 0]
        dy = self.pts[j, 1] - self.pts[i, 1]
        d = np.sqrt(dx * dx + dy * dy)
        r_pair = None
        if self.radius_scale is not None:  # the map in units of the pair's mean footprint radius
            r_pair = 0.5 * (self.radius_scale[i] + self.radius_scale[j])
            d = d / r_pair
            if d.size and d.min() < self.map.d_min_um * (1 - 1e-9):
                self._too_close(i, j, d, r_pair)
        # direction from the observed cell i to its neighbour j against the flow, folded to 0..180° by
        # the mirror symmetry: atan2(|cross|, dot) is accurate at 0° and 180° (aligned rows)
        fx, fy = self.flow_unit
        folded = np.degrees(np.arctan2(np.abs(fx * dy - fy * dx), fx * dx + fy * dy))
        # seen from j, the neighbour i lies at alpha + 180°, whose folded angle is 180° - folded
        near = None
        if self.reach is not None:
            near = (d <= self.reach(folded)) | (d <= self.reach(180.0 - folded))
            d, folded = d[near], folded[near]
            r_pair = None if r_pair is None else r_pair[near]
        if self.family is not None and r_pair is not None:  # Re ∝ r² at the scene's shear rate
            fwd, bwd = self.family.evaluate_both_directions(d, folded, self.reynolds * r_pair * r_pair,
                                                            self.measurand, beyond=beyond)
        else:
            fwd, bwd = self.map.evaluate_both_directions(d, folded, self.measurand, beyond=beyond)
        if near is None:
            return fwd, bwd
        all_fwd, all_bwd = np.ones(near.size), np.ones(near.size)
        all_fwd[near], all_bwd[near] = fwd, bwd
        return all_fwd, all_bwd

    def _too_close(self, i, j, d_scaled, r_pair) -> None:
        k = int(np.argmin(d_scaled))
        a, b = int(i[k]), int(j[k])
        rows = self.rows if self.rows is not None else np.arange(self.pts.shape[0])
        r_um = float(self.map.footprint_radius_um)
        raise LayoutError(f"cells in rows {rows[a]} and {rows[b]} are {float(np.hypot(*(self.pts[b] - self.pts[a]))):.4g} "
                          f"µm apart with footprint radii {self.radius_scale[a] * r_um:.4g} and "
                          f"{self.radius_scale[b] * r_um:.4g} µm: closer in units of radius than the pair map's "
                          f"smallest distance ({self.map.d_min_um:g} µm at {r_um:g} µm, "
                          f"{int((d_scaled < self.map.d_min_um * (1 - 1e-9)).sum())} such pairs in this part of the "
                          "layout); the map never extrapolates")

    def stream(self, i: np.ndarray, j: np.ndarray, consume: Callable, beyond: str = "raise",
               prepare: Callable | None = None) -> None:
        """Evaluate the pairs chunk by chunk and hand each chunk to ``consume(sl, fwd, bwd)`` in pair order.

        Only a few chunks are in flight at once, so no arrays the size of the whole pair list are made (fresh
        memory is slow to fault in); ``consume`` runs in the calling thread, in order, so accumulations made
        there are exactly those of one pass over the whole list. With ``prepare``, ``consume(sl,
        *prepare(sl, fwd, bwd))`` instead: what depends on the chunk alone is worked out on the workers.
        """
        starts = range(0, i.size, _PAIR_CHUNK)

        def run(start):
            sl = slice(start, start + _PAIR_CHUNK)
            fwd, bwd = self._chunk(i[sl], j[sl], beyond)
            return sl, (fwd, bwd) if prepare is None else prepare(sl, fwd, bwd)

        if self.workers == 1 or i.size <= _PAIR_CHUNK:
            for s in starts:
                sl, chunk = run(s)
                consume(sl, *chunk)
            return
        window = 2 * self.workers
        with ThreadPoolExecutor(self.workers) as pool:
            pending = [pool.submit(run, s) for s in starts[:window]]
            nxt = window
            while pending:
                sl, chunk = pending.pop(0).result()
                if nxt < len(starts):
                    pending.append(pool.submit(run, starts[nxt]))
                    nxt += 1
                consume(sl, *chunk)

    def __call__(self, i: np.ndarray, j: np.ndarray, beyond: str = "raise"):
        fwd = np.empty(i.size)
        bwd = np.empty(i.size)
        starts = range(0, i.size, _PAIR_CHUNK)

        def run(start):
            sl = slice(start, start + _PAIR_CHUNK)
            fwd[sl], bwd[sl] = self._chunk(i[sl], j[sl], beyond)

        if self.workers == 1 or i.size <= _PAIR_CHUNK:
            for s in starts:
                run(s)
        else:  # numpy releases the GIL inside these array operations
            with ThreadPoolExecutor(self.workers) as pool:
                list(pool.map(run, starts))
        return fwd, bwd


def first_shell_edges(points_um, *, method: str = "gabriel", algorithm: str = "auto",
                      tree: cKDTree | None = None, knn: tuple | None = None, workers: int = 2) -> np.ndarray:
    """Undirected first-shell edges (k, 2) with ``i < j``, sorted, of distinct positions.

    Parameters
    ----------
    points_um : array (n, 2)
        Distinct positions (µm).
    method : {"gabriel", "delaunay"}
        ``"delaunay"``: every Delaunay edge. ``"gabriel"``: Delaunay edges with no other cell inside or
        on their diametral circle (see the module docstring).
    algorithm : {"auto", "delaunay", "knn"}
        How the Gabriel graph is found: filtering a Delaunay triangulation, or (same edges, faster for
        large layouts) testing each cell's nearest neighbours with a proof that no farther cell can be a
        Gabriel neighbour (see :func:`_gabriel_knn`). ``auto`` uses knn from 20 000 cells on.
    tree : cKDTree, optional
        A KD-tree of ``points_um`` already built (saves building it again).
    knn : tuple, optional
        The first neighbour lists of the knn algorithm, if already made (``_knn_lists``).
    workers : int
        Threads of the knn algorithm (the edges do not depend on it).

    Examples
    --------
    >>> first_shell_edges([[0, 0], [10, 0], [20, 0]]).tolist()
    [[0, 1], [1, 2]]
    """
    pts = np.asarray(points_um, dtype=float)
    if method not in ("gabriel", "delaunay"):
        raise ModelError(f"first-shell method must be 'gabriel' or 'delaunay', got {method!r}")
    n = pts.shape[0]
    if n < 2:
        return np.empty((0, 2), dtype=np.intp)
    if n == 2:
        return np.array([[0, 1]], dtype=np.intp)
    centred = pts - pts.mean(axis=0)
    # a row: neighbours are the adjacent cells along it. Singular values s1 <= _COLLINEAR_RTOL s0; the
    # eigenvalues of the 2x2 Gram matrix (cheap; rounding below n eps s0^2) settle the clear cases first
    gram = np.linalg.eigvalsh(centred.T @ centred)
    if not gram[0] > 1e-6 * gram[1]:
        s = np.linalg.svd(centred, compute_uv=False)
        if s[1] <= _COLLINEAR_RTOL * s[0]:
            return _row_edges(centred)
    if algorithm not in ("auto", "delaunay", "knn"):
        raise ModelError(f"first-shell algorithm must be 'auto', 'delaunay' or 'knn', got {algorithm!r}")
    if method == "gabriel" and (algorithm == "knn" or (algorithm == "auto" and n >= _KNN_FROM)):
        edges = _gabriel_knn(pts, tree, knn=knn, workers=workers)
        if edges is not None:
            return edges
    from scipy.spatial import Delaunay, QhullError

    try:
        tri = Delaunay(pts, qhull_options="Qbb Qz Q12")
    except QhullError:
        tri = Delaunay(pts, qhull_options="Qbb Qz Q12 QJ")  # nearly flat layouts: joggled triangulation
    simplices = tri.simplices
    edges = np.concatenate([simplices[:, [0, 1]], simplices[:, [1, 2]], simplices[:, [2, 0]]])
    opposite = np.concatenate([simplices[:, 2], simplices[:, 0], simplices[:, 1]])
    edges.sort(axis=1)
    key = edges[:, 0].astype(np.int64) * n + edges[:, 1]
    unique_key, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    unique_edges = edges[first]
    if method == "delaunay":
        return unique_edges
    pa, pb, pc = pts[edges[:, 0]], pts[edges[:, 1]], pts[opposite]
    va, vb = pa - pc, pb - pc
    dot = np.einsum("ij,ij->i", va, vb)
    # the opposite cell lies inside or on the diametral circle when its angle is >= 90° (the same
    # relative tolerance as in _gabriel_knn, so both find the same edges)
    blocked_here = dot <= _RIGHT_ANGLE_TOL * (np.einsum("ij,ij->i", va, va) + np.einsum("ij,ij->i", pb - pa, pb - pa))
    blocked = np.zeros(unique_key.size, dtype=bool)
    blocked[inverse[blocked_here]] = True
    return unique_edges[~blocked]


def _arcs_cover_circle(centre: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Whether the open arcs (centre ± half) (radians, rows of arcs) cover the whole circle, per row."""
    valid = half > 0
    start = np.where(valid, np.mod(centre - half, 2 * np.pi), np.inf)
    end = np.where(valid, start + 2 * half, -np.inf)
    starts = np.concatenate([start, start + 2 * np.pi], axis=1)  # doubled: arcs wrapping past 2π
    ends = np.concatenate([end, end + 2 * np.pi], axis=1)
    order = np.argsort(starts, axis=1)
    starts = np.take_along_axis(starts, order, axis=1)
    ends = np.maximum.accumulate(np.take_along_axis(ends, order, axis=1), axis=1)
    goal = starts[:, :1] + 2 * np.pi
    gap = (starts[:, 1:] > ends[:, :-1]) & (starts[:, 1:] <= goal)
    first_gap = np.where(gap.any(axis=1), np.argmax(gap, axis=1), ends.shape[1] - 1)
    return np.isfinite(goal[:, 0]) & (ends[np.arange(ends.shape[0]), first_gap] >= goal[:, 0])


def _sector_table() -> np.ndarray:
    """Bit masks of ``count`` consecutive sectors from sector ``first`` on, wrapped round the circle, at
    ``first * (_SECTORS + 1) + count``."""
    first, count = np.divmod(np.arange(_SECTORS * (_SECTORS + 1), dtype=np.uint64), np.uint64(_SECTORS + 1))
    bits = ((np.uint64(1) << count) - np.uint64(1)) << first
    return ((bits | (bits >> np.uint64(_SECTORS))) & np.uint64((1 << _SECTORS) - 1)).astype(np.uint32)


def _sectors_covered(centre: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Quick sufficient test of :func:`_arcs_cover_circle` for arcs given as rows ``(k, m)``, without sorting:
    each of :data:`_SECTORS` equal closed sectors of the circle lies inside one arc shrunk by
    :data:`_SECTOR_MARGIN` (so that the open arcs overlap at every sector boundary and cover the circle)."""
    scale = _SECTORS / (2 * np.pi)
    # sectors [j w, (j+1) w] inside the arc (c - h, c + h): j = floor((c - h)/w) + 1 .. ceil((c + h)/w) - 2
    lo = np.floor((centre - half + _SECTOR_MARGIN) * scale)
    count = np.ceil((centre + half - _SECTOR_MARGIN) * scale)
    count -= lo
    count -= 2
    np.clip(count, 0, _SECTORS, out=count)  # empty or degenerate arcs: no sector
    first = lo.astype(np.int32)
    first += 1
    first &= _SECTORS - 1  # modulo the number of sectors (a power of 2), also for negative numbers
    first *= _SECTORS + 1
    first += count.astype(np.int32)
    bits = np.bitwise_or.reduce(np.take(_SECTOR_BITS, first), axis=0)
    return bits == _SECTOR_BITS[_SECTORS]


_SECTOR_BITS = _sector_table()  # _SECTOR_BITS[_SECTORS]: every sector


def _gabriel_flags(qx: np.ndarray, qy: np.ndarray, r2: np.ndarray) -> np.ndarray:
    """Gabriel flags ``(kk, m)`` of the listed neighbours of m cells, from their offsets ``(kk, m)`` (rows
    sorted by distance, ``r2`` the squared distances).

    Listed cell t blocks candidate s when its angle over i-s is >= 90°, i.e. when |q_t|² - q_t.q_s <= 0, with
    a relative tolerance so that cells on the circle block: ``r2_t - (qx_t qx_s + qy_t qy_s) <= tol (r2_t +
    r2_s)``, evaluated in exactly this order. Only a nearer cell can block (t < s), so row t is tested against
    the farther rows at once: contiguous rows, no index temporaries.
    """
    kk, m = qx.shape
    blocked = np.zeros((kk, m), dtype=bool)
    buf = np.empty((3, kk - 1, m))
    hit = np.empty((kk - 1, m), dtype=bool)
    for t in range(kk - 1):
        n_s = kk - 1 - t
        lhs, rhs, tmp, h = buf[0, :n_s], buf[1, :n_s], buf[2, :n_s], hit[:n_s]
        np.multiply(qx[t], qx[t + 1:], out=lhs)
        np.multiply(qy[t], qy[t + 1:], out=tmp)
        np.add(lhs, tmp, out=lhs)
        np.subtract(r2[t], lhs, out=lhs)
        np.add(r2[t], r2[t + 1:], out=rhs)
        np.multiply(_RIGHT_ANGLE_TOL, rhs, out=rhs)
        np.less_equal(lhs, rhs, out=h)
        blocked[t + 1:] |= h
    return ~blocked


def _knn_lists(tree: cKDTree, pts: np.ndarray, workers: int = 2) -> tuple:
    """``tree.query(pts, k=_KNN_START + 1)`` searched only within a bound: (distances, indices, bound).

    A bound just above almost every cell's k-th neighbour distance (1.1 times its 99th percentile over an
    even sample of the cells) lets the KD-tree skip far branches early (about a third faster). The rows of
    cells with fewer than k neighbours inside the bound end in inf (index n); every complete row is the
    cell's k nearest neighbours, and column 1 is its nearest neighbour distance, or inf (none nearer than
    the bound).
    """
    n = pts.shape[0]
    k = _KNN_START + 1
    far = tree.query(pts[:: max(1, n // _KNN_SAMPLE)], k=k)[0][:, -1]
    bound = 1.1 * float(np.quantile(far, 0.99))
    dist, idx = tree.query(pts, k=k, workers=workers, distance_upper_bound=bound)
    return dist, idx, bound


def _gabriel_knn(pts: np.ndarray, tree: cKDTree | None = None, knn: tuple | None = None,
                 workers: int = 2) -> np.ndarray | None:
    """The Gabriel graph from nearest-neighbour lists, exact, or None when a fallback is needed.

    For cell i with its k nearest neighbours (the farthest at distance R), a listed neighbour j is a
    Gabriel neighbour iff no other listed cell lies inside or on the circle over i-j (every such cell is
    nearer to i than j, so it is listed). A cell beyond R in direction u is hidden by a listed cell q when
    cos(u, q) > |q|/R, and cannot exist where the circle of radius R around i leaves the convex hull
    (cos(u, n_f) > h_f/R for a hull side f at distance h_f). When those arcs cover every direction the
    list is complete; otherwise k is doubled for that cell. An edge counts when either of its cells finds
    it. The first lists are searched only within a bound (see :func:`_knn_lists`); a cell with fewer than k
    neighbours inside it goes straight on to the doubled k. ``knn``: the result of :func:`_knn_lists` if
    already computed. Chunks of cells run on ``workers`` threads (numpy releases the GIL); the result does
    not depend on their number.
    """
    from scipy.spatial import ConvexHull

    n = pts.shape[0]
    tree = kd_tree(pts) if tree is None else tree
    px, py = np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1])
    hull = None
    pending = np.arange(n)
    k = _KNN_START
    found = []
    first_round = True
    workers = max(1, int(workers))
    while pending.size:
        kk = min(k, n - 1)
        chunk = max(64, _KNN_CHUNK * _KNN_START**2 // kk**2)  # (k, m) temporaries stay in cache
        if first_round and kk == _KNN_START:
            if knn is None or knn[1].shape != (n, kk + 1):
                knn = _knn_lists(tree, pts, workers)
            all_dist, all_idx = knn[0], knn[1]
        else:
            all_dist, all_idx = tree.query(pts[pending], k=kk + 1, workers=workers)
        if not first_round and hull is None:
            hull = ConvexHull(pts)
            normals, offsets = hull.equations[:, :2], hull.equations[:, 2]
            normal_angle = np.arctan2(normals[:, 1], normals[:, 0])
        last = kk == n - 1

        def run(start, all_dist=all_dist, all_idx=all_idx, pending=pending, first_round=first_round,
                last=last):
            cells = pending[start:start + chunk]
            # column 0 is the cell itself (positions are distinct); rows below are neighbours by distance
            dist = all_dist[start:start + chunk, 1:].T
            idx = all_idx[start:start + chunk, 1:].T
            deferred = cells[:0]
            if first_round:  # lists cut short by the search bound (missing entries are inf): next round
                full = np.isfinite(dist[-1])
                if not full.all():
                    deferred, cells, dist, idx = cells[~full], cells[full], dist[:, full], idx[:, full]
            qx = px[idx] - px[cells]
            qy = py[idx] - py[cells]
            gabriel = _gabriel_flags(qx, qy, dist**2)
            s, c = np.nonzero(gabriel)
            a, b = cells[c], idx[s, c]
            keys = np.minimum(a, b).astype(np.int64) * n + np.maximum(a, b)
            if last:
                return keys, deferred  # every cell was listed: complete
            radius = dist[-1]
            centre = np.arctan2(qy, qx)
            half = np.arccos(np.clip(dist / radius, -1.0, 1.0))
            if first_round:  # interior cells: the listed cells' arcs alone usually cover the circle
                covered = _sectors_covered(centre, half)
                if not covered.all():
                    rest = ~covered
                    covered[rest] = _arcs_cover_circle(centre[:, rest].T, half[:, rest].T)
            else:  # hull sides within reach
                h = -(pts[cells] @ normals.T + offsets)  # distance to each hull side, >= 0 inside
                near = h < radius[:, None]
                centre = np.concatenate([centre.T, np.broadcast_to(normal_angle, h.shape)], axis=1)
                half = np.concatenate([half.T, np.where(near, np.arccos(np.clip(h / radius[:, None], 0.0, 1.0)),
                                                        0.0)], axis=1)
                covered = _arcs_cover_circle(centre, half)
            return keys, np.concatenate([deferred, cells[~covered]])

        starts = range(0, pending.size, chunk)
        if workers == 1 or len(starts) == 1:
            results = [run(s) for s in starts]
        else:
            with ThreadPoolExecutor(workers) as pool:
                results = list(pool.map(run, starts))
        found.extend(r[0] for r in results)
        still = [r[1] for r in results]
        pending = np.concatenate(still) if still else np.empty(0, dtype=np.intp)
        first_round = False
        if pending.size and k >= _KNN_MAX:
            return None
        k *= 2
    key = np.concatenate(found)
    key.sort()  # in place: no second array of this size to fault in
    key = key[np.r_[True, key[1:] != key[:-1]]]
    edges = np.empty((key.size, 2), dtype=np.intp)
    np.floor_divide(key, n, out=edges[:, 0])
    np.remainder(key, n, out=edges[:, 1])
    return edges


def _row_edges(centred: np.ndarray) -> np.ndarray:
    direction = np.linalg.svd(centred, full_matrices=False)[2][0]
    order = np.argsort(centred @ direction, kind="stable")
    edges = np.column_stack([order[:-1], order[1:]])
    edges.sort(axis=1)
    return edges[np.lexsort((edges[:, 1], edges[:, 0]))]


def _exact_products(obs: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """prod of ``values`` grouped by ``obs`` (1 where a cell has none), multiplied directly in input order (no
    logs: a cell with two factors gets exactly their product, as the row formula)."""
    out = grouped_products(obs, values, n)  # many: a compiled loop, the same products
    if out is None:
        out = np.ones(n)
        np.multiply.at(out, obs, values)
    return out


def _csr_order(obs: np.ndarray, nb: np.ndarray, n: int) -> np.ndarray:
    """The order sorting (obs, nb) pairs by observer, then neighbour (rows below ``n``): one sort of a
    combined key, quicker than a two-key lexsort."""
    if n < 1 << 31:
        return np.argsort(np.asarray(obs, dtype=np.int64) * n + nb, kind="stable")
    return np.lexsort((nb, obs))


def _csr(obs: np.ndarray, nb: np.ndarray, n: int) -> Neighbours:
    indptr = np.zeros(n + 1, dtype=np.intp)
    np.cumsum(np.bincount(obs, minlength=n), out=indptr[1:])
    rows = neighbour_rows(obs, nb, indptr)  # long lists: a compiled counting sort
    return Neighbours(indptr=indptr, rows=nb[_csr_order(obs, nb, n)] if rows is None else rows)


def _check_min_distance(tree: cKDTree, pts: np.ndarray, rows: np.ndarray, pair_map: PairMap,
                        nearest_um: np.ndarray | None = None, searched_um: float = np.inf) -> None:
    """LayoutError when two cells are closer than the map's smallest distance. ``nearest_um``: every cell's
    nearest-neighbour distance if known (inf: none within ``searched_um``); when all are clearly above that
    distance, no pair search is needed."""
    clear = pair_map.d_min_um * (1 - 1e-9) * (1 + 1e-9)
    if nearest_um is not None and searched_um > clear and nearest_um.min() > clear:
        return
    close = tree.query_pairs(pair_map.d_min_um * (1 - 1e-9), output_type="ndarray")
    close = close[np.hypot(*(pts[close[:, 1]] - pts[close[:, 0]]).T) < pair_map.d_min_um * (1 - 1e-9)] \
        if close.size else close
    if close.size:
        a, b = close[0]
        d = float(np.hypot(*(pts[b] - pts[a])))
        raise LayoutError(f"cells in rows {rows[a]} and {rows[b]} are {d:.4g} µm apart, below the pair map's smallest "
                          f"calibrated distance {pair_map.d_min_um:g} µm ({close.shape[0]} such pairs); the map "
                          "never extrapolates")


def _radius_scale(radii_um, pair_map: PairMap, n: int) -> np.ndarray | None:
    """Each cell's footprint radius over the map's, checked; None without radii."""
    if radii_um is None:
        return None
    radii = np.asarray(radii_um, dtype=float)
    if radii.shape != (n,):
        raise ModelError(f"radii_um must hold one radius per cell ({n}), got shape {radii.shape}")
    if not np.all(np.isfinite(radii)) or np.any(radii <= 0):
        raise ModelError("radii_um must be positive and finite (µm)")
    if pair_map.footprint_radius_um is None:
        raise ModelError("cells of their own sizes need a pair map that records its footprint_radius_um")
    return radii / float(pair_map.footprint_radius_um)


def _check_min_scaled_distance(tree: cKDTree, pts: np.ndarray, rows: np.ndarray, pair_map: PairMap,
                               scale: np.ndarray) -> None:
    """LayoutError when a pair, in units of its mean radius, is closer than the map's smallest distance."""
    limit = pair_map.d_min_um * (1 - 1e-9)
    close = tree.query_pairs(limit * float(scale.max()), output_type="ndarray")
    if not close.size:
        return
    d = np.hypot(*(pts[close[:, 1]] - pts[close[:, 0]]).T)
    r_pair = 0.5 * (scale[close[:, 0]] + scale[close[:, 1]])
    bad = d / r_pair < limit
    if np.any(bad):
        a, b = close[bad][0]
        r_um = float(pair_map.footprint_radius_um)
        raise LayoutError(f"cells in rows {rows[a]} and {rows[b]} are {float(np.hypot(*(pts[b] - pts[a]))):.4g} µm apart "
                          f"with footprint radii {scale[a] * r_um:.4g} and {scale[b] * r_um:.4g} µm: closer in units of "
                          f"radius than the pair map's smallest distance ({pair_map.d_min_um:g} µm at {r_um:g} µm, "
                          f"{int(bad.sum())} such pairs); the map never extrapolates")


@dataclass(frozen=True, eq=False)
class _Layout:
    """The cells as the rules see them: exact duplicates merged into one position, with its KD-tree.

    ``representative`` holds, for every input row, the first row with exactly its position; ``unique_rows``
    the input rows of the distinct positions; ``to_unique`` every input row's index among them; ``scale``
    each distinct cell's footprint radius over the map's (None: every cell is the map's own) and
    ``reach_factor`` its largest value, by which the map's reach grows.
    """

    positions_um: np.ndarray
    representative: np.ndarray
    unique_rows: np.ndarray
    to_unique: np.ndarray
    points_um: np.ndarray
    given_tree: cKDTree | None
    scale: np.ndarray | None
    reach_factor: float
    notes: tuple[str, ...]

    @property
    def size(self) -> int:
        """Number of distinct positions."""
        return self.points_um.shape[0]

    @functools.cached_property
    def tree(self) -> cKDTree:
        """The KD-tree of the distinct positions, built when first asked for (the grid search needs none)."""
        return kd_tree(self.points_um) if self.given_tree is None else self.given_tree


@dataclass(frozen=True, eq=False)
class _Answer:
    """What one step of :func:`influence` finds per distinct position: psi and neighbour lists by rule."""

    psi: dict[str, np.ndarray]
    neighbours: dict[str, Neighbours]
    notes: tuple[str, ...] = ()
    n_relevant: np.ndarray | None = None


def _check_request(pair_map: PairMap, *, flow_angle_deg: float, threshold: float, rules: Sequence[str],
                   neighbours_for: Sequence[str], measurand: str, critical: CriticalArea | None,
                   family) -> float:
    """ModelError for a request :func:`influence` cannot answer; the checked threshold."""
    threshold = _check_threshold(threshold)
    if not np.isfinite(flow_angle_deg):
        raise ModelError(f"flow angle must be finite, got {flow_angle_deg}")
    unknown = [r for r in (*rules, *neighbours_for) if r not in RULES]
    if unknown:
        raise ModelError(f"unknown rule {unknown[0]!r}; expected one of {', '.join(RULES)}")
    if measurand not in pair_map.psi:
        raise ModelError(f"the pair map has no {measurand!r}; it holds {', '.join(pair_map.measurands)}")
    if critical is not None and critical.threshold != threshold:
        raise ModelError(f"the critical area given is for threshold {critical.threshold}, not {threshold}")
    if critical is not None and family is not None:
        raise ModelError("a family of pair maps is read at the scene's Re: its critical area is computed here")
    return threshold


def _layout(pts_in: np.ndarray, pair_map: PairMap, *, radii_um, with_knn: bool, workers: int,
            min_distance_um: float | None, needs_pairs: bool, tree: cKDTree | None = None) -> tuple[_Layout, tuple | None]:
    """The distinct positions, checked against the map's smallest distance, and the first-shell neighbour
    lists when ``with_knn`` (made with the duplicate search; None otherwise)."""
    rep, tree, knn = _merge_duplicates(pts_in, with_knn, workers, apart=bool(min_distance_um and min_distance_um > 0),
                                       tree=tree)
    unique_rows = np.flatnonzero(rep == np.arange(rep.size))
    notes = ()
    if unique_rows.size < rep.size:
        notes = (f"{rep.size - unique_rows.size} cell(s) share the exact position of another cell and were merged "
                 f"with it (same result for every copy), e.g. row {int(np.flatnonzero(rep != np.arange(rep.size))[0])}",)
    to_unique = np.searchsorted(unique_rows, rep) if unique_rows.size < rep.size else unique_rows
    pts = pts_in[unique_rows]
    if pts.shape[0] < rep.size:
        tree = None  # of the distinct positions, when asked for
    scale = _radius_scale(radii_um, pair_map, rep.size)
    reach_factor = 1.0
    if scale is None:
        if min_distance_um is None or min_distance_um < pair_map.d_min_um * (1 - 1e-9):
            tree = kd_tree(pts) if tree is None else tree
            _check_min_distance(tree, pts, unique_rows, pair_map, None if knn is None else knn[0][:, 1],
                                np.inf if knn is None else knn[2])
    else:
        scale = scale[unique_rows]
        reach_factor = float(scale.max())
        if not needs_pairs:  # else the pass over the pairs within reach checks every close pair
            tree = kd_tree(pts) if tree is None else tree
            _check_min_scaled_distance(tree, pts, unique_rows, pair_map, scale)
    return _Layout(pts_in, rep, unique_rows, to_unique, pts, tree, scale, reach_factor, notes), knn


def _critical_area_if_any(pair_map: PairMap, critical: CriticalArea | None, *, threshold: float, measurand: str,
                          rules: Sequence[str], neighbours_for: Sequence[str]) -> tuple[CriticalArea | None, str]:
    """The critical area (the given one, or computed), or None with the reason when the map cannot give one
    and no asked rule needs it (e.g. a map that has not reached the threshold: the other rules still answer)."""
    if critical is not None:
        return critical, ""
    try:
        return critical_area(pair_map, threshold=threshold, measurand=measurand), ""
    except CoverageError as exc:
        if "critical" in rules or "critical" in neighbours_for:
            raise
        return None, f"no critical area, so no n_relevant or influenced state: {exc}"


def _cat(parts: list[np.ndarray], dtype) -> np.ndarray:
    """The parts end to end, in one copy (fresh memory is slow to fault in: no intermediate arrays)."""
    return np.concatenate(parts) if parts else np.empty(0, dtype=dtype)


class _PairSums:
    """What the product and critical rules keep of the streamed pair factors, accumulated in pair order.

    Per chunk ``(sl, fwd, bwd)`` of the pairs ``(i, j)``: the log sums of the product rule, the count of
    relevant neighbours (factor below the threshold) and, when wanted, the lists of the critical and product
    neighbours. Accumulating in pair order makes every sum equal, bit for bit, its whole-list form:
    log_sum = bincount(i, log fwd) + bincount(j, log bwd), n_relevant = bincount(i_r) + bincount(j_r).
    """

    def __init__(self, i: np.ndarray, j: np.ndarray, m: int, *, threshold: float, product: bool,
                 product_lists: bool, critical: bool) -> None:
        self.i, self.j, self.m, self.threshold = i, j, m, threshold
        self.product, self.product_lists, self.critical = product, product_lists, critical
        self.log_i, self.log_j = np.zeros(m), np.zeros(m)
        # observers with a factor below the threshold, both directions (the relevant neighbours' counts), and
        # for the critical rule those factors and the neighbour seen
        self.crit_obs_fwd, self.crit_obs_bwd, self.crit_fwd, self.crit_bwd = [], [], [], []
        self.crit_nb_fwd, self.crit_nb_bwd = [], []
        # product: observers with a factor other than 1, both directions, and the neighbour seen
        self.prod_obs_fwd, self.prod_obs_bwd, self.prod_nb_fwd, self.prod_nb_bwd = [], [], [], []

    def select(self, sl: slice, fwd: np.ndarray, bwd: np.ndarray) -> tuple:
        """What one chunk gives, from the chunk alone (run on the stream's workers): the factors for the product
        rule, then the selections below the threshold and other than 1."""
        ii, jj = self.i[sl], self.j[sl]
        rf, rb = fwd < self.threshold, bwd < self.threshold
        below = (ii[rf], jj[rb], fwd[rf], bwd[rb], jj[rf], ii[rb]) if self.critical else (ii[rf], jj[rb])
        other = ()
        if self.product_lists:
            df, db = fwd != 1.0, bwd != 1.0
            other = (ii[df], jj[db], jj[df], ii[db])
        return fwd, bwd, below, other

    def __call__(self, sl: slice, fwd: np.ndarray, bwd: np.ndarray, below: tuple | None = None,
                 other: tuple = ()) -> None:
        if below is None:  # a chunk not prepared by select
            fwd, bwd, below, other = self.select(sl, fwd, bwd)
        if self.product:
            ii, jj = self.i[sl], self.j[sl]
            np.add.at(self.log_i, ii, np.log(fwd))
            np.add.at(self.log_j, jj, np.log(bwd))
        if other:
            for kept, found in zip((self.prod_obs_fwd, self.prod_obs_bwd, self.prod_nb_fwd, self.prod_nb_bwd), other):
                kept.append(found)
        self.crit_obs_fwd.append(below[0])
        self.crit_obs_bwd.append(below[1])
        if self.critical:
            for kept, found in zip((self.crit_fwd, self.crit_bwd, self.crit_nb_fwd, self.crit_nb_bwd), below[2:]):
                kept.append(found)

    def n_relevant(self) -> np.ndarray:
        """Per cell, how many neighbours give it a factor below the threshold."""
        return np.bincount(self.critical_observers(), minlength=self.m)

    def product_neighbours(self, m: int) -> Neighbours:
        i, j = self.i, self.j
        return _csr(_cat(self.prod_obs_fwd + self.prod_obs_bwd, i.dtype),
                    _cat(self.prod_nb_fwd + self.prod_nb_bwd, j.dtype), m)

    @functools.cached_property
    def _critical_observers(self) -> np.ndarray:
        return _cat(self.crit_obs_fwd + self.crit_obs_bwd, self.i.dtype)

    def critical_observers(self) -> np.ndarray:
        """Observer of each factor below the threshold, forward then backward (concatenated once, after the
        stream)."""
        return self._critical_observers

    def critical_psi(self, m: int) -> np.ndarray:
        return _exact_products(self.critical_observers(),
                               _cat(self.crit_fwd + self.crit_bwd, float), m)

    def critical_neighbours(self, m: int) -> Neighbours:
        return _csr(self.critical_observers(),
                    _cat(self.crit_nb_fwd + self.crit_nb_bwd, self.j.dtype), m)


def _pairs_within_reach(layout: _Layout, evaluate: _PairEvaluator, pair_map: PairMap,
                        radius_um: float) -> tuple[np.ndarray, np.ndarray]:
    """The pairs (i, j), i < j, at most ``radius_um`` apart: on the compiled grid for many cells (which also drops
    the pairs outside the evaluator's reach, keeping those too close for the map so that the pass reports them),
    else by the KD-tree."""
    if layout.size > 1 and grid_available(layout.size):
        reach = evaluate.reach
        found = pairs_within(layout.points_um, radius_um, scale=layout.scale,
                             reach_table=None if reach is None else reach.table, reach_bucket_deg=_REACH_BUCKET_DEG,
                             flow_unit=evaluate.flow_unit,
                             too_close=-np.inf if layout.scale is None else pair_map.d_min_um * (1 - 1e-9))
        if found is not None:
            return found
    if layout.size < 2:
        return np.empty(0, dtype=np.intp), np.empty(0, dtype=np.intp)
    pairs = layout.tree.query_pairs(radius_um, output_type="ndarray")
    return pairs[:, 0], pairs[:, 1]


def _pair_rules(layout: _Layout, evaluate: _PairEvaluator, pair_map: PairMap, family, area: CriticalArea | None, *,
                threshold: float, measurand: str, rules: Sequence[str], neighbours_for: Sequence[str],
                beyond: str) -> _Answer:
    """The product rule and the critical area (rule and influenced state) in one pass over the pairs within
    reach."""
    m = layout.size
    if area is None:  # no critical area (see the note): the product rule alone, over the map's reach
        areas = []
        crit_radius = pair_map.d_max_um * layout.reach_factor
    else:
        # pairs at their own Re have the critical area of their own Re: between the members' areas (ψ at any
        # Re of the family lies between two members' ψ, so it is below the threshold only where one of them is)
        areas = [area] if family is None or layout.scale is None else \
            [critical_area(member, threshold=threshold, measurand=measurand) for member in family.members]
        crit_radius = min(pair_map.d_max_um, max(a.d_crit_max_um for a in areas) * 1.05) * layout.reach_factor
    want_product = "product" in rules
    radius = pair_map.d_max_um * layout.reach_factor if want_product else crit_radius
    if not want_product and pair_map.alpha_coverage == "interval":
        evaluate.reach = _Reach(areas)  # only pairs that can lie inside the critical area are evaluated
    i, j = _pairs_within_reach(layout, evaluate, pair_map, radius)
    sums = _PairSums(i, j, m, threshold=threshold, product=want_product,
                     product_lists=want_product and "product" in neighbours_for,
                     critical="critical" in rules or "critical" in neighbours_for)
    # one streamed pass (no whole-list copies of the factors), the selections made on the workers
    evaluate.stream(i, j, sums, beyond=beyond, prepare=sums.select)

    psi: dict[str, np.ndarray] = {}
    neighbours: dict[str, Neighbours] = {}
    notes = []
    if want_product:
        # sum of logs per cell, from both sides of every pair (no concatenated copies of the pair list)
        psi_product = np.exp(sums.log_i + sums.log_j)
        if not pair_map.reaches_one_everywhere:
            partners_within = np.bincount(i, minlength=m) + np.bincount(j, minlength=m)
            unknown_cells = partners_within < m - 1
            if np.any(unknown_cells):
                psi_product[unknown_cells] = np.nan
                notes.append(f"psi_product is unknown (NaN) for {int(unknown_cells.sum())} cell(s): the pair map "
                             f"has not reached psi = 1 at its largest distance {pair_map.d_max_um:g} µm, so "
                             "partners beyond it have unknown factors (use a map that reaches 1, or the "
                             "neighbourhood rule)")
        psi["product"] = psi_product
        if "product" in neighbours_for:
            neighbours["product"] = sums.product_neighbours(m)
    if "critical" in rules:
        psi["critical"] = sums.critical_psi(m)
    if "critical" in neighbours_for:
        neighbours["critical"] = sums.critical_neighbours(m)
    return _Answer(psi, neighbours, tuple(notes), n_relevant=sums.n_relevant() if area is not None else None)


def _nearest_rule(layout: _Layout, evaluate: _PairEvaluator, edges: np.ndarray, pair_map: PairMap, *,
                  lists: bool) -> _Answer:
    """psi by the neighbourhood rule over the first shell ``edges`` (pairs of distinct positions)."""
    m = layout.size
    ei, ej = edges[:, 0], edges[:, 1]
    fwd, bwd = evaluate(ei, ej, beyond="nan")
    obs_n = np.concatenate([ei, ej])
    psi_nearest = _exact_products(obs_n, np.concatenate([fwd, bwd]), m)
    notes = ()
    if np.any(np.isnan(psi_nearest)):
        notes = (f"psi_nearest is unknown (NaN) for {int(np.isnan(psi_nearest).sum())} cell(s): a first-shell "
                 f"neighbour lies beyond the pair map's largest distance {pair_map.d_max_um:g} µm where the map "
                 "has not reached psi = 1",)
    neighbours = {"nearest": _csr(obs_n, np.concatenate([ej, ei]), m)} if lists else {}
    return _Answer({"nearest": psi_nearest}, neighbours, notes)


def _to_input_rows(layout: _Layout, lists: Neighbours) -> Neighbours:
    """Neighbour lists of the distinct positions for every input row, neighbours named by the representative
    row of their position."""
    rep, unique_rows, to_unique = layout.representative, layout.unique_rows, layout.to_unique
    counts = lists.counts()[to_unique]
    indptr = np.zeros(rep.size + 1, dtype=np.intp)
    np.cumsum(counts, out=indptr[1:])
    if unique_rows.size == rep.size:
        rows = unique_rows[lists.rows]
    else:
        rows = np.concatenate([unique_rows[lists.of(u)] for u in to_unique]) if counts.sum() else \
            np.empty(0, dtype=np.intp)
    return Neighbours(indptr=indptr, rows=rows)


def influence(positions_um, pair_map: PairMap, *, flow_angle_deg: float = 0.0,
              threshold: float = DEFAULT_THRESHOLD, rules: Sequence[str] = RULES, measurand: str = "psi_mis",
              neighbours_for: Sequence[str] = (), first_shell: str = "gabriel", workers: int = 2,
              progress: Callable[[str], None] | None = None, state: bool = True,
              radii_um=None, reynolds: float | None = None, critical: CriticalArea | None = None,
              min_distance_um: float | None = None, tree: cKDTree | None = None) -> InfluenceResult:
    """psi of every cell by the product and neighbourhood rules (SPEC §4).

    Parameters
    ----------
    positions_um : array (n, 2)
        Cell centres (x_um, y_um) in the scene frame (µm).
    pair_map : PairMap
        psi_pair(d, alpha) for the cells' shape, flow and stiffness.
    flow_angle_deg : float
        Flow direction, counterclockwise from the scene's +x axis (degrees).
    threshold : float
        psi_thr of the critical area (default 0.95).
    rules : sequence of {"product", "nearest", "critical"}
        Rules to evaluate (the critical-area state is always evaluated).
    measurand : str
        Which measurand of the map (default ``psi_mis``).
    neighbours_for : sequence of rule names
        Rules whose counted neighbours are returned (lists for millions of cells cost memory and time).
    first_shell : {"gabriel", "delaunay"}
        First-shell definition of the ``nearest`` rule.
    workers : int
        Threads evaluating pair factors.
    progress : callable, optional
        Called with the name of each stage as it starts (``"layout"``, ``"pairs"``, ``"first shell"``,
        ``"output"``), e.g. to advance a progress bar; there are :data:`INFLUENCE_STAGES` stages.
    state : bool
        Also find every cell's neighbours inside its critical area (``n_relevant``, ``influenced``). Only
        ``rules=("nearest",)`` can skip it (``state=False``: both fields are None), saving the pass over all
        pairs within the critical radius.
    radii_um : array (n,), optional
        Each cell's footprint radius (µm), for cells that differ from the map's (crowded cells with
        footprints limited by their neighbours, or another cell size). A pair is then looked up at the same
        distance in units of radius, d · r_map / r_pair, with r_pair the mean radius of its two cells and
        r_map the map's ``footprint_radius_um``: the map read as the dimensionless ψ(d/r, α) of its shape.
        That is exact when the flow has the map's Reynolds number at the cell's size (the caller's to
        check); without ``radii_um`` every cell is the map's own.
    reynolds : float, optional
        With a :class:`~cellmap.models.family.PairMapFamily` as ``pair_map``: the scene's cell Reynolds number at the
        family's footprint radius. Each pair is then read at its own Re, reynolds · (r_pair / r_map)², so
        crowded (smaller) cells are read at their lower Re.
    critical : CriticalArea, optional
        The critical area of ``pair_map`` at ``threshold`` for ``measurand``, when the caller has it already
        (it is computed otherwise; not with a family of maps).
    min_distance_um : float, optional
        A lower bound of the distance between any two cells, when the caller knows one (µm): above 0 no two
        cells coincide, so the search for duplicate positions is skipped.
    tree : scipy.spatial.cKDTree, optional
        A KD-tree of ``positions_um`` when the caller has built one (a million cells: a second of building).

    Examples
    --------
    >>> m = PairMap.from_ante_post([10, 50], [0.9, 1.0], [0.6, 1.0], psi_reaches_one=True, produced_by="ex")
    >>> r = influence([[0, 0], [20, 0], [40, 0]], m, rules=("nearest",))
    >>> r.psi["nearest"].round(4).tolist()   # psi_ante(20), psi_post(20) psi_ante(20), psi_post(20)
    [0.925, 0.6475, 0.7]
    """
    from cellmap.models.family import PairMapFamily

    family = None
    if isinstance(pair_map, PairMapFamily):
        if reynolds is None:
            raise ModelError("a family of pair maps needs the scene's reynolds number")
        family, pair_map = pair_map, pair_map.at(reynolds)
    pts_in = _validate_positions(positions_um)
    threshold = _check_request(pair_map, flow_angle_deg=flow_angle_deg, threshold=threshold, rules=rules,
                               neighbours_for=neighbours_for, measurand=measurand, critical=critical, family=family)
    step = progress or (lambda stage: None)
    step("layout")
    want_nearest = "nearest" in rules or "nearest" in neighbours_for
    needs_pairs = state or bool({"product", "critical"} & {*rules, *neighbours_for})
    # the first shell starts from nearest-neighbour lists: made at once, they also show duplicates and
    # the smallest distance
    layout, knn = _layout(pts_in, pair_map, radii_um=radii_um,
                          with_knn=want_nearest and first_shell == "gabriel" and pts_in.shape[0] >= _KNN_FROM,
                          workers=workers, min_distance_um=min_distance_um, needs_pairs=needs_pairs, tree=tree)
    evaluate = _PairEvaluator(layout.points_um, pair_map, flow_angle_deg, measurand, workers, layout.scale, family,
                              reynolds, rows=layout.unique_rows)
    edges = None
    if knn is not None and needs_pairs:
        # the first shell at once, so that its neighbour lists (11 per cell) do not outlive the pair pass
        edges = first_shell_edges(layout.points_um, method=first_shell, tree=layout.tree, knn=knn, workers=workers)
        knn = None

    step("pairs")
    notes = list(layout.notes)
    answers: list[_Answer] = []
    n_relevant = None
    if needs_pairs:
        area, why_not = _critical_area_if_any(pair_map, critical, threshold=threshold, measurand=measurand,
                                              rules=rules, neighbours_for=neighbours_for)
        if why_not:
            notes.append(why_not)
            needs_pairs = "product" in rules
    if needs_pairs:
        by_pairs = _pair_rules(layout, evaluate, pair_map, family, area, threshold=threshold, measurand=measurand,
                               rules=rules, neighbours_for=neighbours_for,
                               # scaled pairs found within reach may lie beyond the map
                               beyond="raise" if layout.scale is None else "nan")
        answers.append(by_pairs)
        n_relevant = by_pairs.n_relevant

    step("first shell")
    if want_nearest:
        if edges is None:
            edges = first_shell_edges(layout.points_um, method=first_shell, tree=layout.tree, knn=knn,
                                      workers=workers)
            knn = None
        answers.append(_nearest_rule(layout, evaluate, edges, pair_map, lists="nearest" in neighbours_for))

    step("output")
    # back to the input rows; neighbours are named by the representative row of their position
    psi_u = {rule: psi for answer in answers for rule, psi in answer.psi.items()}
    notes += [note for answer in answers for note in answer.notes]
    to_unique = layout.to_unique
    n_rel = n_relevant[to_unique] if n_relevant is not None else None
    return InfluenceResult(positions_um=pts_in, flow_angle_deg=float(flow_angle_deg), threshold=threshold,
                           measurand=measurand, psi={r: psi_u[r][to_unique] for r in RULES if r in rules},
                           neighbours={rule: _to_input_rows(layout, lists) for answer in answers
                                       for rule, lists in answer.neighbours.items()},
                           n_relevant=n_rel, influenced=None if n_rel is None else n_rel > 0, notes=tuple(notes))


__all__ = ["RULES", "InfluenceResult", "Neighbours", "first_shell_edges", "influence"]
