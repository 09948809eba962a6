"""The one query pipeline: a ground scan in, ranked tiles and a fused position out.

Used by the service and the demo (through :mod:`indexer.localizer`, which adapts the store and adds
lat/lon), by ``agloc eval`` and the calibration (:mod:`model.evaluate`, over an
:class:`InMemoryDatabase`) and the benches. It is written against :class:`QueryDatabase`, so the
same code answers against a store on disk or an evaluation set in memory.

Stages, each a function over numpy and the database protocol:

1. :func:`preprocess` — :func:`model.preprocess.preprocess_submap` with ``ground="fast"``, centred
   on the sensor (a scan is in its local frame: metres, z up, origin at the sensor, no CRS). The
   full-resolution scan stays in :attr:`Query.xyz` for the verification stage.
2. :func:`embed` — ``embedder.embed((B, 4096, 3) float32) -> (B, C)`` L2-normalised descriptors.
   With heading test-time augmentation (``QueryConfig.yaw_tta`` = R > 1, :func:`embed_query`) the
   preprocessed cloud is embedded turned about z by 2πr/R, r = 0..R-1 (:func:`embed_rotations`: the R
   copies of :func:`yaw_copies` in one batch, or one pass where the network turns by shifting its sectors).
   A network that is not heading invariant at all (``embedder.query_rotations`` > 1, e.g. an ensemble with
   a ``polar_oriented`` member) always gets at least its own R (:func:`query_rotations`). R = 1 is the
   plain path, unchanged.
3. :func:`search` — the database's own first-stage search (FAISS flat or IVF-PQ for a store, an
   exact product for an in-memory set), optionally restricted to allowed rows (a geo prior), for a
   shortlist of ``max(shortlist, top_k)`` rows per query; with R rotations each row is scored by the
   rotation closest to it (the rotations' searches merged; one rotation alone would lose every tile whose
   heading it misses), and the rotation of the first-ranked row is kept (:attr:`Candidates.rotation`; ties:
   the smallest r, so the scan as uploaded): its descriptor is the query's for the re-rankers. "Keep the
   best" rather than a mean of the R descriptors: the network is not rotation invariant, so a mean blurs
   the one heading that matches the map with R - 1 that do not. Also the out-of-area density ratio
   (:func:`model.estimate.density_ratio`) from those cosine distances.
   Then, for a query that saw only part of the circle (a solid-state scanner), :func:`rescore_visible` orders
   the first rows of the shortlist by what they hold in the sectors it saw (:mod:`model.visibility`; under
   ``rerank="none"`` only, as the other re-rankers score the shortlist afresh).
4. :func:`rerank` — ``"er"``: single-query Expanded Reciprocal re-ranking on the database graph
   (:func:`model.rerank.er_single`); ``"none"``: the cosine order; ``"alpha_qe"`` /
   ``"superglobal"``: the shortlist baselines. :func:`rerank_joint` re-ranks a batch jointly
   (S = all queries ∪ database, :func:`model.rerank.er_batch`) over each query's shortlist.
5. verify — :class:`RegistrationStage` (the default :data:`Verifier` when the database holds
   rasters; ``QueryConfig.verify``): the full-resolution scan is registered
   (:mod:`model.registration`) against the nDSM around each of the first ``verify_top`` matches —
   and over the whole map when it is small (``verify_max_blocks``) — the matches are re-ranked by
   their fit, the best fit becomes the metric :class:`model.estimate.Pose`, ``verified`` against the
   calibrated thresholds, and the tile nearest the pose becomes rank 1 (added from the database when
   the retrieval's shortlist missed it). With a prior of at most ``max_prior_radius_m`` the pose is
   registered over the prior circle itself, whatever the retrieval found.
6. :func:`estimate` — :func:`model.estimate.fuse_position` on the re-ranked shortlist's distances
   (so the retrieval's estimate is the same with or without verification), with the calibrated
   radius and the out-of-area cap, and a note in words.

Defaults live in :class:`QueryConfig` (one place); calibration in :class:`model.estimate.Calibration`.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol, runtime_checkable

import numpy as np

from model.contract import MAX_YAW_TTA, TILE_SIZE_M
from model.errors import InvalidPointCloud
from model.estimate import DEFAULT_TOP_N, Calibration, Estimate, Pose, density_ratio, fuse_and_explain
from model.registration import (
    DEFAULT_REGISTRATION,
    EdgeMap,
    MapWindow,
    Peak,
    ReadWindow,
    Registrar,
    Registration,
    RegistrationConfig,
    ScanStructure,
    candidate_fits,
    register_candidates,
    register_prior,
    scan_structure,
)
from model.rerank.er import DEFAULT_K

RERANK_ER = "er"
RERANK_NONE = "none"
RERANKERS: tuple[str, ...] = (RERANK_ER, RERANK_NONE, "alpha_qe", "superglobal")
"""Re-ranking methods by API name: ER (default), none (cosine order) and the shortlist baselines."""

MAX_TOP_K: int = 100
"""Most matches one query may ask for."""

MAX_VERIFY_TOP: int = 50
"""Most matches one query may have registered."""


YAW_TTA_SEED: int = 7919
"""Seeds the resampling of the corners a rotation moves outside ``[-1, 1]^2`` (per rotation index r, so the
copies of a scan are the same whatever batch it arrives in)."""

QUERY_SEED_ID = "query"
"""``submap_id`` given to the preprocessing of every query (it seeds the downsampling)."""


class LocalizeParameterError(ValueError):
    """A parameter of a localisation request is out of range (HTTP 422)."""


@dataclass(frozen=True)
class QueryConfig:
    """Every default of a query, in one place."""

    top_k: int = 10
    """Matches returned (1..:data:`MAX_TOP_K`)."""
    rerank: str | None = None
    """A name of :data:`RERANKERS`; None: the calibration's ``rerank`` (the one the model card was calibrated
    with), else ER when the database has its graph, else none (see :meth:`Pipeline.resolve`)."""
    er_k: int | None = None
    """ER neighbourhood k; None: the database's ``default_k`` (at most its ``k_max``)."""
    shortlist: int = 100
    """Rows retrieved by the first-stage search and re-ranked per query (at least ``top_k``)."""
    estimate_top_n: int = DEFAULT_TOP_N
    """Top candidates fused into the position."""
    verify: bool = True
    """Run the registration stage (when the database has rasters)."""
    verify_top: int = 20
    """Matches registered (1..:data:`MAX_VERIFY_TOP`), each over a square of ``verify_window_m`` around its
    centre."""
    verify_window_m: float = TILE_SIZE_M
    """Side of the square registered around each match, metres."""
    verify_max_blocks: int = 100
    """The pose is searched over the whole map when it spans at most this many coarse registration blocks
    (about 7 km²); else over the blocks the matches touch (:func:`model.registration.register_candidates`),
    and then it is never verified (mode ``"shortlist"``)."""
    max_prior_radius_m: float = 500.0
    """Largest prior radius registered directly over the prior circle, metres (larger priors only restrict
    the retrieval)."""
    yaw_tta: int = 1
    """Heading test-time augmentation: 1..:data:`MAX_YAW_TTA` rotations of the query embedded, each tile scored by
    the one closest to it (:func:`embed_query`, :func:`search`; 1 = off)."""
    visibility_coverage: float = 0.4
    """A query whose points fill fewer than this fraction of the polar sectors has its first ``visibility_top``
    rows scored on the sectors it saw (:func:`rescore_visible`, :mod:`model.visibility`; 0..1, 0 = never). 0.4:
    the default model's validation cities (data_plan.md, tenth use)."""
    visibility_top: int = 20
    """Rows re-ordered by :func:`rescore_visible` (1..``shortlist``; 20: as good on validation as the whole
    shortlist of 100 at a fifth of the cost)."""

    @property
    def n_short(self) -> int:
        """Rows searched per query: ``max(shortlist, top_k)``."""
        return max(int(self.shortlist), int(self.top_k))


@dataclass(frozen=True)
class GeoPrior:
    """A prior position: only tiles whose centres lie within ``radius_m`` of (lat, lon) are searched."""

    lat: float
    lon: float
    radius_m: float

    def __post_init__(self) -> None:
        if not (-90.0 <= self.lat <= 90.0 and -180.0 <= self.lon <= 180.0):
            raise LocalizeParameterError(f"prior ({self.lat}, {self.lon}) is not a WGS84 latitude/longitude")
        if not (self.radius_m > 0 and math.isfinite(self.radius_m)):
            raise LocalizeParameterError(f"prior radius must be a positive number of metres, got {self.radius_m}")


# ------------------------------------------------------------------------------------- database


class QueryDatabase(Protocol):
    """What the pipeline needs of a database of tiles (rows ``0..M-1``).

    descriptors: ``(M, C)`` raw descriptors. graph: the ER database graph
    (:class:`model.rerank.DatabaseGraph`) or None. default_k / k_max: the graph's default and largest
    ER k (k_max 0: no graph). tile_size: tile edge, metres. has_rasters: :meth:`raster_window` serves the
    ``ndsm`` band (the registration stage needs it).
    """

    descriptors: np.ndarray
    graph: Any
    default_k: int
    k_max: int
    tile_size: float
    has_rasters: bool

    def __len__(self) -> int: ...

    @property
    def centers(self) -> np.ndarray:
        """``(M, 2)`` float64 tile centres, metres (UTM easting, northing), by row."""
        ...

    @property
    def normalised(self) -> np.ndarray:
        """``(M, C)`` float32 L2-normalised descriptors (computed once)."""
        ...

    def search(self, query: np.ndarray, n: int, *, rows_allowed: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
        """``query (Q, C)`` -> ``(distances, rows)``, both ``(Q, n)``: cosine distance ascending, rows
        int64, padded with +inf / -1."""
        ...

    def rows_within(self, lon: float, lat: float, radius_m: float) -> np.ndarray:
        """Sorted int64 rows whose centre lies within ``radius_m`` metres of (lon, lat) WGS84."""
        ...

    def to_xy(self, lon: float, lat: float) -> tuple[float, float]:
        """(lon, lat) WGS84 degrees in the centres' frame (UTM easting, northing, metres)."""
        ...

    def tiles_by_rows(self, rows: Sequence[int]) -> list[Any]:
        """Tile records (with ``row``, ``easting``, ``northing``: :class:`TileRef` or more) in the given order."""
        ...

    def raster_window(self, bounds: tuple[float, float, float, float], res: float, band: str) -> MapWindow | None:
        """The ``band`` raster over ``bounds`` (x_min, y_min, x_max, y_max; metres UTM) at ``res`` m, or
        None when the database holds no such raster."""
        ...

    def occupancy(self, rows: np.ndarray) -> np.ndarray | None:
        """``(L, C, rings, sectors)`` bool: the polar occupancy of the rows' tiles on the grid of the network that
        embedded them (:mod:`model.visibility`), or None when the database holds none."""
        ...


@runtime_checkable
class DenseDatabase(Protocol):
    """A database that scores every row exactly; its similarities also feed ER's threshold test."""

    def similarities(self, query: np.ndarray) -> np.ndarray:
        """``query (Q, C)`` L2-normalised -> ``(Q, M)`` float32 cosine similarities."""
        ...


@dataclass(frozen=True)
class TileRef:
    """A tile as the pipeline reads it from :meth:`QueryDatabase.tiles_by_rows`: its row and centre (metres). An
    :class:`InMemoryDatabase` answers with these; a store answers with its full ``indexer.store.TileRecord``
    (which has the same fields; ``model`` cannot import it)."""

    row: int
    easting: float
    northing: float


class InMemoryDatabase:
    """An evaluation set's database as a :class:`QueryDatabase`: exact (dense) search in memory.

    descriptors: ``(M, C)`` float32, **already L2-normalised** (used as given, so the eval's numbers
    are those of its own normalisation). centers: ``(M, 2)`` metres (None: unknown, zeros). graph: the
    ER database graph or None. lonlat_to_xy: maps (lon, lat) to the centres' frame for a geo prior
    (None: priors are refused). ndsm: a :data:`model.registration.ReadWindow` of the nDSM in the centres'
    frame (e.g. :func:`model.registration.array_reader`; None: no rasters, no verification). occupancy: ``(M, C,
    rings, sectors)`` bool, the tiles' polar occupancy (``Embedder.occupancy``; None: no partial-view re-scoring).
    """

    def __init__(self, descriptors: np.ndarray, centers: np.ndarray | None = None, graph: Any = None, *,
                 tile_size: float = TILE_SIZE_M, default_k: int = DEFAULT_K,
                 lonlat_to_xy: Callable[[float, float], tuple[float, float]] | None = None,
                 ndsm: ReadWindow | None = None, occupancy: np.ndarray | None = None) -> None:
        self.descriptors = np.asarray(descriptors, np.float32)
        m = len(self.descriptors)
        if occupancy is not None and len(occupancy) != m:
            raise ValueError(f"occupancy of {len(occupancy)} tiles for {m} descriptors")
        self._occupancy = occupancy
        self._xy = np.zeros((m, 2)) if centers is None else np.asarray(centers, np.float64).reshape(m, 2)
        self.graph = graph
        self.tile_size = float(tile_size)
        self.k_max = int(graph.k_max) if graph is not None else 0
        self.default_k = int(min(default_k, self.k_max)) if self.k_max else int(default_k)
        self._to_xy = lonlat_to_xy
        self._ndsm = ndsm
        self.has_rasters = ndsm is not None

    def __len__(self) -> int:
        return len(self.descriptors)

    @property
    def centers(self) -> np.ndarray:
        return self._xy

    @property
    def normalised(self) -> np.ndarray:
        return self.descriptors

    def similarities(self, query: np.ndarray) -> np.ndarray:
        return np.asarray(query, np.float32) @ self.descriptors.T

    def search(self, query: np.ndarray, n: int, *, rows_allowed: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
        return dense_search(self.similarities(np.atleast_2d(query)), n, rows_allowed)

    def to_xy(self, lon: float, lat: float) -> tuple[float, float]:
        if self._to_xy is None:
            raise LocalizeParameterError("this database has no coordinate reference: a prior cannot be used")
        return self._to_xy(lon, lat)

    def rows_within(self, lon: float, lat: float, radius_m: float) -> np.ndarray:
        x, y = self.to_xy(lon, lat)
        d = np.hypot(self._xy[:, 0] - x, self._xy[:, 1] - y)
        return np.flatnonzero(d <= radius_m).astype(np.int64)

    def tiles_by_rows(self, rows: Sequence[int]) -> list[TileRef]:
        return [TileRef(int(r), float(self._xy[r, 0]), float(self._xy[r, 1])) for r in rows]

    def raster_window(self, bounds: tuple[float, float, float, float], res: float, band: str) -> MapWindow | None:
        return self._ndsm(bounds, res) if self._ndsm is not None and band == "ndsm" else None

    def occupancy(self, rows: np.ndarray) -> np.ndarray | None:
        return None if self._occupancy is None else np.asarray(self._occupancy[np.asarray(rows, np.int64)], bool)


def top_rows(scores: np.ndarray, n: int) -> np.ndarray:
    """``(Q, min(n, M))`` columns of the ``n`` largest of each row of ``scores (Q, M)``, largest first, ties by
    column: the first ``n`` of a stable descending sort, found by a partition (a row with ties at its n-th value
    is sorted whole)."""
    q, m = scores.shape
    if n >= m:
        return np.argsort(-scores, axis=1, kind="stable")
    if n <= 0:
        return np.zeros((q, 0), np.int64)
    part = np.argpartition(-scores, n - 1, axis=1)[:, :n]
    vals = np.take_along_axis(scores, part, axis=1)
    order = np.take_along_axis(part, np.lexsort((part, -vals), axis=1), axis=1)
    tied = np.flatnonzero((scores >= vals.min(axis=1, keepdims=True)).sum(axis=1) > n)
    if len(tied):
        order[tied] = np.argsort(-scores[tied], axis=1, kind="stable")[:, :n]
    return order


def dense_search(sims: np.ndarray, n: int, rows_allowed: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Top-``n`` of ``sims (Q, M)`` (ties by row) as ``(cosine distances, rows)``, both ``(Q, n)``,
    padded with +inf / -1; ``rows_allowed``: only those rows compete."""
    q, m = sims.shape
    n = max(int(n), 0)
    s = np.asarray(sims, np.float64)
    if rows_allowed is not None:
        mask = np.zeros(m, bool)
        mask[np.asarray(rows_allowed, np.int64)] = True
        s = np.where(mask[None], s, -np.inf)
    order = top_rows(s, n)
    dist = np.full((q, n), np.inf, np.float32)
    rows = np.full((q, n), -1, np.int64)
    kk = order.shape[1]
    picked = np.take_along_axis(s, order, axis=1)
    ok = np.isfinite(picked)
    dist[:, :kk] = np.where(ok, 1.0 - np.take_along_axis(sims, order, axis=1), np.inf)
    rows[:, :kk] = np.where(ok, order, -1)
    return dist, rows


# -------------------------------------------------------------------------------- query objects


@dataclass
class QueryStats:
    """Point counts of the query: read from the file, left after ground removal, fed to the network."""

    points_read: int
    points_after_ground_removal: int
    points_used: int


@dataclass
class Query:
    """One scan through the pipeline.

    xyz: ``(N, 3)`` float64 metres, the full-resolution scan in the sensor frame (kept for verify).
    points: ``(4096, 3)`` float32 in [-1, 1] after :func:`preprocess`. descriptor: ``(C,)`` float32
    after :func:`embed`. timing_ms: per-stage milliseconds.
    """

    xyz: np.ndarray
    name: str = "query"
    structure: ScanStructure | None = None
    points: np.ndarray | None = None
    stats: QueryStats | None = None
    descriptor: np.ndarray | None = None
    timing_ms: dict[str, float] = field(default_factory=dict)


@dataclass
class Candidates:
    """A query's shortlist: ``rows (L,)`` int64 in the search's order (initial rank = index + 1),
    ``cosine (L,)`` float32 ascending (but for the first rows of a partial view, :func:`rescore_visible`),
    ``distance (L,)`` float32 after re-ranking (smaller is better),
    ``area_ratio``: the out-of-area density ratio (None without a graph), ``sims``: ``(M,)`` cosine
    similarities to every row when the database scored them all (dense), else None; ``rotation``: the query's
    rotation kept (r of 2πr/R, :func:`search`; 0 without rotations); ``verification``: what the verify stage
    found (:class:`Verification`; None without one)."""

    rows: np.ndarray
    cosine: np.ndarray
    distance: np.ndarray
    area_ratio: float | None = None
    sims: np.ndarray | None = None
    rotation: int = 0
    verification: Verification | None = None

    @property
    def initial_rank(self) -> np.ndarray:
        """``(L,)`` 1-based ranks in the search's order."""
        return np.arange(1, len(self.rows) + 1, dtype=np.int64)

    def order(self) -> np.ndarray:
        """``(L,)`` indices into the shortlist in final order: ascending distance, ties by database row
        (the order the eval's metrics rank by, so its figures describe this order; the first-stage search
        breaks cosine ties by row too); after verification, the order it re-ranked to."""
        if self.verification is not None:
            return self.verification.order
        return np.lexsort((self.rows, self.distance))


@dataclass
class Verification:
    """What the registration stage found for one query: ``fits`` maps shortlist indices (of the first
    ``verify_top`` in retrieval order) to the best coarse fit within that tile's square (None: nothing
    to register), ``order`` the shortlist's final order (the registered matches by fit score, best
    first, then the rest in retrieval order), ``pose`` the refined best pose (None: the scan holds too
    little structure or the database no raster there)."""

    fits: dict[int, Peak | None]
    order: np.ndarray
    pose: Pose | None


@dataclass
class QueryResult:
    """The pipeline's answer for one query: ``top (≤ top_k,)`` indices into ``candidates`` in final order,
    the estimate (None when no tile could be searched) and the resolved config (``er_k`` filled in)."""

    query: Query
    candidates: Candidates
    top: np.ndarray
    estimate: Estimate | None
    config: QueryConfig

    @property
    def rows(self) -> np.ndarray:
        """``(≤ top_k,)`` database rows of the matches, best first."""
        return self.candidates.rows[self.top]

    @property
    def pose(self) -> Pose | None:
        """The metric pose of the verify stage (None without one)."""
        v = self.candidates.verification
        return None if v is None else v.pose


Verifier = Callable[["QueryDatabase", Query, Candidates, QueryConfig, "GeoPrior | None"], Candidates]
"""The verification stage: ``(database, query with its full-resolution xyz, re-ranked shortlist, resolved
config, prior) ->`` the shortlist with ``verification`` set (which re-orders it); the estimate follows."""


def map_threads(fn: Callable[[Any], Any], items: Sequence[Any]) -> list[Any]:
    """``[fn(x) for x in items]`` on up to ``os.cpu_count()`` threads (the per-scan stages of a batch:
    numpy, SciPy's FFT and the registration release the GIL); results and the first exception in input
    order, as the loop would give them."""
    if len(items) < 2:
        return [fn(x) for x in items]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=min(len(items), os.cpu_count() or 1)) as pool:
        return list(pool.map(fn, items))


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1000.0


# ----------------------------------------------------------------------------------------- stages


def preprocess(query: Query) -> Query:
    """Stage 1: fill ``query.points`` / ``query.stats`` from ``query.xyz`` (fast ground filter, sensor-centred).

    Raises :class:`model.errors.InvalidPointCloud` (incl. TooSparse) naming ``query.name``; the
    downsampling seed is :data:`QUERY_SEED_ID` for every query (same scan, same answer, whatever its name).
    """
    from model.preprocess import preprocess_submap

    t0 = time.perf_counter()
    xyz = np.asarray(query.xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[0] == 0:
        raise InvalidPointCloud(f"{query.name}: the scan holds no points")
    try:
        sub = preprocess_submap(xyz, (0.0, 0.0), ground="fast", submap_id=QUERY_SEED_ID, sensor_z=0.0)
    except InvalidPointCloud as exc:
        msg = str(exc).removeprefix(f"submap {QUERY_SEED_ID}: ")
        raise type(exc)(f"{query.name}: {msg}") from exc
    query.xyz = xyz
    query.points = sub.points
    query.stats = QueryStats(points_read=len(xyz), points_after_ground_removal=int(sub.n_nonground),
                             points_used=int(sub.n_real))
    query.timing_ms["preprocess"] = _ms(t0)
    return query


def embed(embedder: Any, points: np.ndarray) -> np.ndarray:
    """Stage 2: ``points (B, 4096, 3)`` -> ``(B, C)`` float32 descriptors (``embedder.embed``)."""
    desc = np.asarray(embedder.embed(np.ascontiguousarray(points, dtype=np.float32)), dtype=np.float32)
    return np.ascontiguousarray(desc.reshape(points.shape[0], -1))


def yaw_copies(points: np.ndarray, n_rot: int) -> np.ndarray:
    """``points (B, N, 3)`` -> ``(B, R, N, 3)`` float32: each cloud rotated about z by 2πr/R, r = 0..R-1
    (r = 0: the cloud itself) with :func:`model.train.rotate_z`, the augmentation and the eval's "unknown
    heading" rotation (corners moved outside ``[-1, 1]^2`` replaced by copies of inside points, seeded by
    :data:`YAW_TTA_SEED` and r)."""
    from model.preprocess import rotate_z

    pts = np.asarray(points, np.float32)
    out = np.repeat(pts[:, None], int(n_rot), axis=1)
    for r in range(1, int(n_rot)):
        yaw = 2.0 * math.pi * r / int(n_rot)
        for b in range(len(pts)):
            out[b, r] = rotate_z(pts[b], yaw, np.random.default_rng([YAW_TTA_SEED, r]))
    return out


def embed_rotations(embedder: Any, points: np.ndarray, n_rot: int) -> np.ndarray:
    """``points (B, N, 3)`` -> ``(B, R, C)``: the :func:`yaw_copies` of every cloud, embedded in one batch (by the
    embedder's ``embed_copies`` when it has one: an ensemble turns only its members that are not invariant), or,
    where the network turns by shifting its sectors (``embedder.turns_by_shift``), from one pass of each cloud
    (``embedder.embed_turns``: the same descriptors but for points on a sector edge)."""
    b, n_rot = len(points), int(n_rot)
    if getattr(embedder, "turns_by_shift", lambda _: False)(n_rot):
        return np.ascontiguousarray(embedder.embed_turns(np.asarray(points, np.float32), n_rot), dtype=np.float32)
    copies = yaw_copies(points, n_rot)
    if hasattr(embedder, "embed_copies"):
        return np.ascontiguousarray(embedder.embed_copies(copies), dtype=np.float32)
    return embed(embedder, copies.reshape(b * n_rot, *np.shape(points)[1:])).reshape(b, n_rot, -1)


def query_rotations(embedder: Any, yaw_tta: int) -> int:
    """The rotations a query is embedded under: ``yaw_tta``, but at least what the embedder needs at an unknown
    heading (``embedder.query_rotations``: 16 for a network that keeps its sectors, else 1)."""
    return max(int(yaw_tta), int(getattr(embedder, "query_rotations", 1)))


def kept_rotation(nearest: np.ndarray) -> np.ndarray:
    """``nearest (B, R)`` each rotation's cosine distance to its nearest row (+inf: none) -> ``(B,)`` int64 the
    rotation kept: the smallest distance, ties (and nothing to search) to the smallest r."""
    return np.argmin(np.asarray(nearest, np.float64), axis=1).astype(np.int64)


def _first_distance(dist: np.ndarray, rows: np.ndarray, n_rot: int) -> np.ndarray:
    """A search of ``B * R`` rotations (``(B * R, n)`` distances and rows, -1 = none) -> ``(B, R)`` each one's
    distance to its first row (+inf: none), what :func:`kept_rotation` takes."""
    return np.where(rows[:, 0] >= 0, np.asarray(dist[:, 0], np.float64), np.inf).reshape(-1, int(n_rot))


def pick_rotation(db: QueryDatabase, desc: np.ndarray, rows_allowed: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """``desc (B, R, C)`` -> ``(B, C)`` the descriptor of each query's kept rotation (:func:`kept_rotation` of the
    database's own top-1 search of each: the rotation :func:`search` keeps) and ``(B,)`` its r."""
    b, n_rot = desc.shape[:2]
    pick = np.zeros(b, np.int64)
    if len(db) and (rows_allowed is None or len(rows_allowed)):
        dist, rows = db.search(np.asarray(desc, np.float32).reshape(b * n_rot, -1), 1, rows_allowed=rows_allowed)
        pick = kept_rotation(_first_distance(dist, rows, n_rot))
    return np.ascontiguousarray(desc[np.arange(b), pick]), pick


def embed_query(embedder: Any, points: np.ndarray, yaw_tta: int = 1) -> np.ndarray:
    """Stage 2 with heading test-time augmentation: ``points (B, N, 3)`` -> ``(B, C)`` descriptors, or ``(B, R,
    C)`` those of R rotations (:func:`embed_rotations`; R = :func:`query_rotations`: ``yaw_tta``, at least
    what the embedder needs), which :func:`search` scores each row by."""
    n_rot = query_rotations(embedder, yaw_tta)
    return embed(embedder, points) if n_rot <= 1 else embed_rotations(embedder, points, n_rot)


def kept_descriptors(desc: np.ndarray, cands: Sequence[Candidates]) -> np.ndarray:
    """``desc (Q, C)``, or ``(Q, R, C)`` rotations -> ``(Q, C)``: each query's rotation that :func:`search` kept."""
    if desc.ndim == 2:
        return desc
    return np.ascontiguousarray(desc[np.arange(len(desc)), [c.rotation for c in cands]])


def search(db: QueryDatabase, desc: np.ndarray, n_short: int, rows_allowed: np.ndarray | None = None, *,
           density_k: int = 20) -> list[Candidates]:
    """Stage 3: the database's first-stage search for ``desc (Q, C)``, ``n_short`` rows per query.

    A :class:`DenseDatabase` is scored once for the batch and each query keeps its ``(M,)`` similarities
    (ER's threshold test reuses them); any other database answers through its ``search`` (IVF-PQ
    honoured). ``distance`` starts as the cosine distance; ``area_ratio`` is
    :func:`model.estimate.density_ratio` of the shortlist (``density_k`` nearest) on the database graph.
    With ``desc (Q, R, C)``, each query's R rotations (:func:`embed_query`), a row's cosine is that of the
    rotation closest to it and the rotation of the first row is kept (:attr:`Candidates.rotation`,
    :func:`kept_rotation`; the similarities kept for ER are that rotation's).
    """
    desc = np.asarray(desc, np.float32)
    desc = desc if desc.ndim == 3 else np.atleast_2d(desc)[:, None]
    if rows_allowed is not None and len(rows_allowed) == 0:
        return [_candidates(db, np.zeros(0), np.zeros(0, np.int64), None, density_k) for _ in desc]
    if desc.shape[1] > 1:
        return _search_turns(db, desc, n_short, rows_allowed, density_k)
    desc = desc[:, 0]
    if isinstance(db, DenseDatabase):
        sims = db.similarities(desc)
        dist, rows = dense_search(sims, n_short, rows_allowed)
        return [_candidates(db, dist[i], rows[i], sims[i], density_k) for i in range(len(desc))]
    dist, rows = db.search(desc, n_short, rows_allowed=rows_allowed)
    return [_candidates(db, dist[i], rows[i], None, density_k) for i in range(len(desc))]


def _search_turns(db: QueryDatabase, turns: np.ndarray, n_short: int, rows_allowed: np.ndarray | None,
                  density_k: int) -> list[Candidates]:
    """:func:`search` scoring each row by the best of the ``turns (Q, R, C)``: a dense database maximises the
    ``(Q, R, M)`` similarities; any other searches every rotation and keeps each row's smallest distance."""
    q, r, c = turns.shape
    if isinstance(db, DenseDatabase):
        sims = db.similarities(turns.reshape(q * r, c)).reshape(q, r, -1)
        allowed = sims if rows_allowed is None else sims[:, :, np.asarray(rows_allowed, np.int64)]
        pick = kept_rotation(1.0 - allowed.max(axis=2)) if allowed.shape[2] else np.zeros(q, np.int64)
        dist, rows = dense_search(sims.max(axis=1), n_short, rows_allowed)
        own = sims[np.arange(q), pick]  # (Q, M), a copy: the (Q, R, M) products are not kept
        return [_candidates(db, dist[i], rows[i], own[i], density_k, int(pick[i])) for i in range(q)]
    dist, rows = db.search(turns.reshape(q * r, c), n_short, rows_allowed=rows_allowed)
    pick = kept_rotation(_first_distance(dist, rows, r))
    dist, rows = dist.reshape(q, r * dist.shape[1]), rows.reshape(q, r * rows.shape[1])
    out = []
    for i in range(q):
        ok = rows[i] >= 0
        d, w = dist[i][ok], rows[i][ok]
        order = np.lexsort((w, d))  # distance, then row
        _, first = np.unique(w[order], return_index=True)
        keep = order[np.sort(first)][:n_short]  # each row once, at its smallest distance
        out.append(_candidates(db, d[keep], w[keep], None, density_k, int(pick[i])))
    return out


def _candidates(db: QueryDatabase, dist: np.ndarray, rows: np.ndarray, sims: np.ndarray | None,
                density_k: int, rotation: int = 0) -> Candidates:
    keep = rows >= 0
    rows, cos = np.asarray(rows[keep], np.int64), np.asarray(dist[keep], np.float32)
    ratio = density_ratio(cos, rows, db.graph.sims, density_k) if db.graph is not None and len(rows) else None
    return Candidates(rows=rows, cosine=cos, distance=cos.copy(), area_ratio=ratio, sims=sims, rotation=rotation)


def rescore_visible(db: QueryDatabase, embedder: Any, query: Query, turns: np.ndarray, cand: Candidates,
                    config: QueryConfig) -> Candidates:
    """Stage 3b, partial views: when ``query.points`` fill fewer than ``config.visibility_coverage`` of the polar
    sectors, the first ``config.visibility_top`` rows of the shortlist are scored on the sectors the query saw
    (:func:`model.visibility.masked_similarities` with the query's rotations ``turns (R, C)``) and re-ordered by
    that score, best first (ties by row). They keep their own ``cosine`` and, in the new order, the ascending
    distances the search gave those ranks, so the estimate's confidence reads the same scale. The rotation kept for
    the re-rankers stays the search's. Nothing changes without an embedder that can score partial views
    (:func:`model.visibility.scores_partial_views`), rotations by whole sectors, or the rows' occupancy in the
    database. In place; returned."""
    from model.visibility import masked_similarities, scores_partial_views, visible_sectors

    if not scores_partial_views(embedder) or len(cand.rows) == 0 or query.points is None:
        return cand
    grid = embedder.grid
    if len(turns) < 2 or grid[1] % len(turns):
        return cand
    seen = visible_sectors(query.points, grid[1])
    if seen.mean() >= config.visibility_coverage or not seen.any():  # nothing inside the disc: nothing to mask by
        return cand
    n = min(int(config.visibility_top), len(cand.rows))
    occupancy = db.occupancy(cand.rows[:n])
    if occupancy is None or occupancy.shape[1:] != (len(grid[2]), grid[0], grid[1]):
        return cand
    sims = masked_similarities(embedder, occupancy, turns, db.normalised[cand.rows[:n]], seen)
    new = np.lexsort((cand.rows[:n], -sims))
    cand.distance[:n] = np.sort(cand.distance[:n])
    cand.rows[:n], cand.cosine[:n] = cand.rows[:n][new], cand.cosine[:n][new]
    return cand


def _alpha_qe(shortlist_desc: np.ndarray, query: np.ndarray) -> np.ndarray:
    """alpha-QE (model.rerank.baselines.alpha_qe, its default k and alpha) over the shortlist rows."""
    from model.rerank.baselines import alpha_qe

    return alpha_qe(query[None], shortlist_desc)[0]


def _superglobal(shortlist_desc: np.ndarray, query: np.ndarray) -> np.ndarray:
    """SuperGlobal (model.rerank.baselines.superglobal) with M = the whole shortlist."""
    from model.rerank.baselines import superglobal

    return superglobal(query[None], shortlist_desc, m=len(shortlist_desc))[0]


SHORTLIST_BASELINES: dict[str, Callable[[np.ndarray, np.ndarray], np.ndarray]] = {
    "alpha_qe": _alpha_qe, "superglobal": _superglobal}
"""Shortlist re-rankers by API name: ``fn(shortlist_desc (L, C), query (C,)) -> (L,)`` distances (k-reciprocal
and ECN need kNN lists over all of S and are evaluation-only)."""


def rerank(db: QueryDatabase, cand: Candidates, desc: np.ndarray, method: str, er_k: int) -> Candidates:
    """Stage 4: set ``cand.distance`` for one query (``desc (C,)``) under ``method`` (in place; returned)."""
    if method == RERANK_NONE or len(cand.rows) == 0:
        return cand
    if method == RERANK_ER:
        from model.rerank import er_single

        d = er_single(db.graph, db.descriptors, desc, int(er_k), cand.rows, fd=db.normalised, sims=cand.sims)
    else:
        d = SHORTLIST_BASELINES[method](db.normalised[cand.rows], desc)
    cand.distance = np.asarray(d, dtype=np.float32)
    return cand


def joint_distances(db: QueryDatabase, desc: np.ndarray, er_k: int) -> np.ndarray:
    """``(Q, M)`` float32 joint ER distances ``d_final`` of ``desc (Q, C)`` to every row (S = Q ∪ database,
    :func:`model.rerank.er_batch` on the database graph)."""
    from model.rerank import er_batch

    return np.asarray(er_batch(db.graph, db.descriptors, np.atleast_2d(desc), int(er_k)), dtype=np.float32)


def rerank_joint(db: QueryDatabase, cands: Sequence[Candidates], desc: np.ndarray, er_k: int) -> None:
    """Stage 4, batch: joint ER over all queries (:func:`joint_distances`); each query's shortlist gets its
    rows' ``d_final`` (in place)."""
    final = joint_distances(db, desc, er_k)
    for i, c in enumerate(cands):
        c.distance = final[i, c.rows]


def make_pose(reg: Registration | None, calibration: Calibration, mode: str) -> Pose | None:
    """A :class:`model.estimate.Pose` from a registration, verified against ``calibration.pose``. A
    ``"shortlist"`` pose (searched only around the matches of a map too large to search whole) is never
    verified: its ``peak_ratio`` has not seen the places left out, and on a 4.4 km² town of repeated
    houses (seed 401) 7 of 150 such poses passed the thresholds 0.9–1.7 km from the truth; the whole-map
    search placed all 7 within 0.6 m."""
    if reg is None:
        return None
    pc = calibration.pose
    ok = bool(mode != "shortlist" and reg.score >= pc.min_score and reg.peak_ratio >= pc.min_ratio
              and reg.n_structure >= pc.min_cells)
    return Pose(easting=reg.easting, northing=reg.northing, yaw_rad=reg.yaw_rad, score=reg.score,
                peak_ratio=reg.peak_ratio, verified=ok,
                radius_m=float(pc.radius_m_90 if ok else calibration.radius_m_90),
                heading_sigma_deg=float(pc.heading_deg_90 if ok else 180.0), mode=mode,
                structure_cells=int(reg.n_structure))


class RegistrationStage:
    """Stage 5, the default :data:`Verifier` of a database with rasters: registration of the scan
    (:mod:`model.registration`) against the database's nDSM. One per database: it holds the map side's
    cache (:class:`model.registration.EdgeMap`); thread-safe."""

    def __init__(self, db: QueryDatabase, calibration: Calibration,
                 cfg: RegistrationConfig = DEFAULT_REGISTRATION) -> None:
        self.calibration = calibration
        self.edges = EdgeMap(lambda bounds, res: _ndsm_window(db, bounds, res), cfg)
        c, h = db.centers, float(db.tile_size) / 2
        self.extent = (float(c[:, 0].min() - h), float(c[:, 1].min() - h), float(c[:, 0].max() + h),
                       float(c[:, 1].max() + h)) if len(c) else None
        """Bounds of the database's tiles (UTM metres): small maps are searched whole."""

    def structure(self, query: Query) -> ScanStructure:
        """The scan's structure cells (computed once per query)."""
        if query.structure is None:
            query.structure = scan_structure(query.xyz, self.edges.cfg)
        return query.structure

    def __call__(self, db: QueryDatabase, query: Query, cand: Candidates, config: QueryConfig,
                 prior: GeoPrior | None = None) -> Candidates:
        """Register the first ``config.verify_top`` matches (or, with a small prior, the prior circle) and
        re-rank the matches by their fit; sets ``cand.verification``."""
        if not config.verify or len(cand.rows) == 0:
            return cand
        order = cand.order()
        top = order[: int(config.verify_top)]
        reg = Registrar(self.structure(query), self.edges)
        centers, half = db.centers[cand.rows[top]], config.verify_window_m / 2
        if prior is not None and prior.radius_m <= config.max_prior_radius_m:
            fits = candidate_fits(reg, centers, half)
            best, mode = register_prior(reg, db.to_xy(prior.lon, prior.lat), prior.radius_m), "prior"
        else:
            fits, best, whole = register_candidates(reg, centers, half, extent=self.extent,
                                                    max_blocks=config.verify_max_blocks)
            mode = "candidates" if whole else "shortlist"
        score = np.array([f.zncc if f is not None else -np.inf for f in fits])
        ranked = top[np.argsort(-score, kind="stable")]
        fitted: dict[int, Peak | None] = {int(i): f for i, f in zip(top, fits, strict=True)}
        final = np.concatenate([ranked, order[len(top):]])
        pose = make_pose(best, self.calibration, mode)
        if pose is not None:
            final = _promote_pose_tile(db, query, cand, pose, final, fitted)
        cand.verification = Verification(fits=fitted, order=final, pose=pose)
        return cand


def _promote_pose_tile(db: QueryDatabase, query: Query, cand: Candidates, pose: Pose, order: np.ndarray,
                       fits: dict[int, Peak | None]) -> np.ndarray:
    """Put the tile whose centre lies nearest the pose first (appending it to the shortlist, with
    its cosine distance, when retrieval missed it); returns the new order."""
    row = int(np.argmin(np.hypot(db.centers[:, 0] - pose.easting, db.centers[:, 1] - pose.northing)))
    hit = np.flatnonzero(cand.rows == row)
    if len(hit):
        i = int(hit[0])
    else:
        cos = 1.0 - float(db.normalised[row] @ np.asarray(query.descriptor, np.float32)) if query.descriptor is not None else 1.0
        i = len(cand.rows)
        cand.rows = np.append(cand.rows, row).astype(np.int64)
        cand.cosine = np.append(cand.cosine, np.float32(cos))
        cand.distance = np.append(cand.distance, np.float32(cos))  # not re-ranked: its cosine distance
    fits[i] = Peak(pose.easting, pose.northing, pose.yaw_rad, pose.score)
    return np.concatenate([[i], order[order != i]]).astype(np.int64)


def _ndsm_window(db: QueryDatabase, bounds: tuple[float, float, float, float], res: float) -> MapWindow:
    """The database's nDSM window; all no-data where it has none (outside its rasters)."""
    win = db.raster_window(bounds, res, "ndsm")
    if win is None:
        raise LocalizeParameterError("this database holds no nDSM raster to register against")
    return win


def estimate(db: QueryDatabase, cand: Candidates, calibration: Calibration,
             top_n: int = DEFAULT_TOP_N) -> Estimate | None:
    """Stage 6: the fused position of the shortlist in final order (None for an empty shortlist)."""
    if len(cand.rows) == 0:
        return None
    order = cand.order()
    return fuse_and_explain(db.centers[cand.rows[order]], cand.distance[order], cand.area_ratio,
                            tile_size=float(db.tile_size), calibration=calibration, top_n=top_n)


# --------------------------------------------------------------------------------------- pipeline


class Pipeline:
    """The stages above over one database and one embedder.

    db: a :class:`QueryDatabase`. embedder: ``embed((B, 4096, 3) float32) -> (B, C)``. config: the
    defaults of every query (:class:`QueryConfig`). calibration: default :class:`Calibration`.
    verify: the verification stage (:data:`Verifier`; default a :class:`RegistrationStage` when the
    database has rasters, else none), run after the estimate. Thread-safe for concurrent :meth:`run` calls as long as the database and embedder are.
    """

    def __init__(self, db: QueryDatabase, embedder: Any = None, *, config: QueryConfig | None = None,
                 calibration: Calibration | None = None, verify: Verifier | None = None) -> None:
        self.db = db
        self.embedder = embedder
        self.config = config or QueryConfig()
        self.calibration = calibration or Calibration()
        if verify is None and getattr(db, "has_rasters", False):
            verify = RegistrationStage(db, self.calibration)
        self.verify = verify

    def available_rerankers(self) -> list[str]:
        """Names accepted as ``rerank`` for this database (ER needs its graph)."""
        er = [RERANK_ER] if self.db.graph is not None and int(self.db.k_max) > 0 else []
        return [*er, RERANK_NONE, *SHORTLIST_BASELINES]

    def default_rerank(self) -> str:
        """The re-ranker of a query that names none: the calibration's, else ER, of those available."""
        available = self.available_rerankers()
        for name in (self.calibration.rerank, RERANK_ER):
            if name in available:
                return str(name)
        return RERANK_NONE

    def resolve(self, config: QueryConfig | None = None, *, joint: bool = False, **overrides: Any) -> QueryConfig:
        """``config`` (default: the pipeline's) with ``overrides``, validated, ``rerank`` and ``er_k`` filled
        in (``joint``: for a batch re-ranked jointly, whose default k is the calibration's ``joint_er_k``,
        else the database's ``default_k``). Raises :class:`LocalizeParameterError`."""
        cfg = replace(config or self.config, **overrides)
        if cfg.rerank is None:
            cfg = replace(cfg, rerank=self.default_rerank())
        if not 1 <= int(cfg.top_k) <= MAX_TOP_K:
            raise LocalizeParameterError(f"top_k must be between 1 and {MAX_TOP_K}, got {cfg.top_k}")
        if not 1 <= int(cfg.verify_top) <= MAX_VERIFY_TOP:
            raise LocalizeParameterError(f"verify_top must be between 1 and {MAX_VERIFY_TOP}, got {cfg.verify_top}")
        if not 1 <= int(cfg.yaw_tta) <= MAX_YAW_TTA:
            raise LocalizeParameterError(f"yaw_tta must be between 1 and {MAX_YAW_TTA}, got {cfg.yaw_tta}")
        if not 0.0 <= float(cfg.visibility_coverage) <= 1.0:
            raise LocalizeParameterError(f"visibility_coverage must be between 0 and 1, got {cfg.visibility_coverage}")
        if int(cfg.visibility_top) < 1:
            raise LocalizeParameterError(f"visibility_top must be at least 1, got {cfg.visibility_top}")
        if cfg.rerank not in self.available_rerankers():
            raise LocalizeParameterError(f"rerank {cfg.rerank!r} is not available for this store; "
                                         f"available: {', '.join(self.available_rerankers())}")
        k_max = int(self.db.k_max)
        if k_max <= 0:
            return replace(cfg, er_k=int(cfg.er_k or 1))
        default_k = self.calibration.joint_er_k if joint and self.calibration.joint_er_k else self.db.default_k
        er_k = int(min(default_k, k_max) if cfg.er_k is None else cfg.er_k)
        if not 1 <= er_k <= k_max:
            raise LocalizeParameterError(f"k must be between 1 and the store graph's K_max={k_max}, got {er_k}")
        return replace(cfg, er_k=er_k)

    def allowed_rows(self, prior: GeoPrior | None) -> np.ndarray | None:
        """Rows inside the prior circle (None: no prior, every row)."""
        if prior is None:
            return None
        return np.asarray(self.db.rows_within(prior.lon, prior.lat, prior.radius_m), dtype=np.int64)

    def locate(self, desc: np.ndarray, config: QueryConfig, rows_allowed: np.ndarray | None = None, *,
               joint: bool = False, queries: Sequence[Query] | None = None, prior: GeoPrior | None = None,
               timing: dict[str, float] | None = None) -> list[tuple[Candidates, Estimate | None]]:
        """Stages 3-6 for ``desc (Q, C)``, or ``(Q, R, C)`` the queries' rotations (:func:`embed_query`), under a
        resolved ``config``: search, re-rank with each query's kept rotation (jointly over the batch when
        ``joint`` and ``config.rerank`` is ER), estimate, verify (when set, ``config.verify`` and ``queries`` are
        given; each query's ``descriptor`` becomes the one kept). ``timing`` receives the batch's search / rerank
        / estimate / [verify] milliseconds."""
        timing = {} if timing is None else timing
        t0 = time.perf_counter()
        cands = search(self.db, desc, config.n_short, rows_allowed, density_k=self.calibration.density_k)
        timing["search"] = _ms(t0)
        if queries is not None and np.ndim(desc) == 3 and config.visibility_coverage > 0 and config.rerank == RERANK_NONE:
            t0 = time.perf_counter()
            for q, turns, c in zip(queries, desc, cands, strict=True):
                rescore_visible(self.db, self.embedder, q, turns, c, config)
            timing["visibility"] = _ms(t0)
        desc = kept_descriptors(np.asarray(desc, np.float32), cands)
        for q, d in zip(queries or [], desc, strict=False):
            q.descriptor = d
        t0 = time.perf_counter()
        if joint and config.rerank == RERANK_ER and any(len(c.rows) for c in cands):
            rerank_joint(self.db, cands, desc, int(config.er_k or 1))
        else:
            for c, d in zip(cands, desc, strict=True):
                rerank(self.db, c, d, config.rerank, int(config.er_k or 1))
        timing["rerank"] = _ms(t0)
        t0 = time.perf_counter()
        ests = [estimate(self.db, c, self.calibration, config.estimate_top_n) for c in cands]
        timing["estimate"] = _ms(t0)
        if self.verify is not None and config.verify and queries is not None:
            t0 = time.perf_counter()
            verify = self.verify
            cands = map_threads(lambda qc: verify(self.db, qc[0], qc[1], config, prior) if len(qc[1].rows) else qc[1],
                                list(zip(queries, cands, strict=True)))
            timing["verify"] = _ms(t0)
        return list(zip(cands, ests, strict=True))

    def run(self, query: Query, config: QueryConfig | None = None, prior: GeoPrior | None = None) -> QueryResult:
        """All stages for one scan (``query.xyz``); ``query.timing_ms`` gets every stage and ``total``."""
        t_total = time.perf_counter()
        cfg = self.resolve(config)
        preprocess(query)
        t0 = time.perf_counter()
        allowed = self.allowed_rows(prior)
        t_allowed = _ms(t0)
        t0 = time.perf_counter()
        desc = embed_query(self.embedder, query.points[None], int(cfg.yaw_tta))
        query.timing_ms["embed"] = _ms(t0)
        [(cand, est)] = self.locate(desc, cfg, allowed, queries=[query], prior=prior, timing=query.timing_ms)
        query.timing_ms["search"] += t_allowed
        query.timing_ms["total"] = _ms(t_total)
        return QueryResult(query, cand, cand.order()[: cfg.top_k], est, cfg)

    def run_batch(self, queries: Sequence[Query], config: QueryConfig | None = None,
                  prior: GeoPrior | None = None) -> list[QueryResult]:
        """All stages for several scans; ER re-ranks them jointly (S = all queries ∪ database). Each query's
        timing holds its own preprocess time and an equal share of the batch's other stages; ``total`` is
        their sum, ``batch_total`` the whole call."""
        t_total = time.perf_counter()
        cfg = self.resolve(config, joint=True)
        map_threads(preprocess, queries)
        if not queries:
            return []
        shared: dict[str, float] = {}
        t0 = time.perf_counter()
        allowed = self.allowed_rows(prior)
        t_allowed = _ms(t0)
        t0 = time.perf_counter()
        desc = embed_query(self.embedder, np.stack([q.points for q in queries]), int(cfg.yaw_tta))
        shared["embed"] = _ms(t0)
        answers = self.locate(desc, cfg, allowed, joint=True, queries=queries, prior=prior, timing=shared)
        shared["search"] += t_allowed
        results = []
        for q, (cand, est) in zip(queries, answers, strict=True):
            q.timing_ms.update({key: v / len(queries) for key, v in shared.items()})
            q.timing_ms["total"] = sum(q.timing_ms.values())
            results.append(QueryResult(q, cand, cand.order()[: cfg.top_k], est, cfg))
        batch_ms = _ms(t_total)
        for q in queries:
            q.timing_ms["batch_total"] = batch_ms
        return results
