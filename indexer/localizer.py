"""Localisation of ground scans against a store, without HTTP: used by the service, the demo and eval.

Pipeline for one scan (:meth:`Localizer.localize`):

1. **preprocess** — :func:`model.preprocess.preprocess_submap` with ``ground="fast"`` (the method the
   ground submaps of the training set used), centred on the sensor: a scan is given in the sensor's
   local frame (metres, z up, origin at the sensor, no CRS).
2. **embed** — the store's embedder, ``(1, 4096, 3) → (1, 256)`` L2-normalised.
3. **search** — cosine search of the store (optionally restricted to the tiles whose centres lie
   within a geo prior circle) for a shortlist of ``max(shortlist, top_k)`` rows.
4. **rerank** — ``"er"``: Expanded Reciprocal re-ranking with S = {query} ∪ database on the store's
   precomputed database graph, over the shortlist (:func:`model.rerank.er_single`); ``"none"``: the
   cosine order; other names: the shortlist baselines of :mod:`model.rerank` (see
   :data:`RERANKERS`). :meth:`Localizer.localize_batch` re-ranks a batch jointly (S = all queries ∪
   database, :func:`model.rerank.er_batch`), as the paper evaluates.
5. **estimate** — :func:`estimate_position`: the rank-1 centre refined by the spatially consistent
   top candidates, a calibrated 90 % radius and a confidence in [0, 1], capped when the out-of-area
   test (:func:`model.estimate.density_ratio` of the cosine search against the store's database
   graph) says the scan probably lies outside the indexed area.

Distances in :class:`Match`: ``d_final`` for ER, the re-ranker's own distance for a baseline, the
cosine distance ``1 - cos`` for ``"none"``; smaller is better in every case.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from model.contract import POSITIVE_RADIUS_M, TILE_SIZE_M
from model.errors import InvalidPointCloud
from model.estimate import (
    DEFAULT_DENSITY_K,
    DEFAULT_LOW_CONFIDENCE,
    DEFAULT_SEPARATION_REF,
    density_ratio,
    fuse_position,
)

RERANK_ER = "er"
RERANK_NONE = "none"

DEFAULT_SHORTLIST: int = 100
"""Rows retrieved by cosine search and re-ranked for one query (at least ``top_k``)."""

ESTIMATE_TOP_N: int = 5
"""Top matches considered by the position estimate."""


QUERY_SEED_ID = "query"
"""``submap_id`` given to the preprocessing of every query (it seeds the downsampling)."""


class LocalizeParameterError(ValueError):
    """A parameter of a localisation request is out of range (HTTP 422)."""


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


@dataclass(frozen=True)
class Calibration:
    """Numbers the eval measures on the held-out synthetic city; read from the store or the model card.

    radius_m_90: radius (m) around the estimate that holds the truth for 90 % of held-out queries
    (key ``calibration.radius_m_90``; default :data:`model.contract.POSITIVE_RADIUS_M`).
    separation_ref: the distance separation (see :func:`model.estimate.fuse_position`) that counts as
    fully distinct (default 0.5). low_confidence: confidence below which the estimate is flagged as
    probably outside the indexed area / matching nothing (default 0.3). max_density_ratio: when set
    (the eval's :data:`model.estimate.AREA_TEST_KEEP` quantile of the density ratio of held-out
    queries answered correctly), a :func:`model.estimate.density_ratio` above it caps the confidence
    at half of ``low_confidence`` (default None: no out-of-area test). density_k: the ratio's k
    (default :data:`model.estimate.DEFAULT_DENSITY_K`). source: where these came from.
    """

    radius_m_90: float = POSITIVE_RADIUS_M
    separation_ref: float = DEFAULT_SEPARATION_REF
    low_confidence: float = DEFAULT_LOW_CONFIDENCE
    max_density_ratio: float | None = None
    density_k: int = DEFAULT_DENSITY_K
    source: str = "default"

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any] | None, source: str) -> Calibration | None:
        """Build from a ``calibration`` mapping; None when it holds no ``radius_m_90``."""
        if not data or data.get("radius_m_90") is None:
            return None
        return cls(
            radius_m_90=float(data["radius_m_90"]),
            separation_ref=float(data.get("separation_ref", cls.separation_ref)),
            low_confidence=float(data.get("low_confidence", cls.low_confidence)),
            max_density_ratio=None if data.get("max_density_ratio") is None else float(data["max_density_ratio"]),
            density_k=int(data.get("density_k", cls.density_k)),
            source=source,
        )

    @classmethod
    def resolve(cls, store: Any, embedder: Any = None) -> Calibration:
        """The store manifest's ``calibration`` (top level or under ``extra``), else the model card's
        (``embedder.card`` or a mapping ``embedder.config``), else the defaults."""
        manifest = getattr(store, "manifest", None) or {}
        found = cls.from_mapping(manifest.get("calibration"), "store manifest") or cls.from_mapping(
            (manifest.get("extra") or {}).get("calibration"), "store manifest"
        )
        for attr in ("card", "config"):
            card = getattr(embedder, attr, None)
            if found is None and isinstance(card, Mapping):
                found = cls.from_mapping(card.get("calibration"), "model card")
        return found or cls()


@dataclass
class Match:
    """One retrieved tile. rank and initial_rank are 1-based; easting/northing in metres (UTM)."""

    rank: int
    tile_id: str
    distance: float
    initial_rank: int
    easting: float
    northing: float
    epsg: int
    utm_zone: str
    lat: float
    lon: float


@dataclass
class Estimate:
    """Fused position: UTM metres and WGS84 degrees; radius_m (90 % calibrated); confidence in [0, 1]."""

    easting: float
    northing: float
    epsg: int
    lat: float
    lon: float
    radius_m: float
    confidence: float
    note: str


@dataclass
class QueryStats:
    """Point counts of the query: read from the file, left after ground removal, fed to the network."""

    points_read: int
    points_after_ground_removal: int
    points_used: int


@dataclass
class LocalizationResult:
    """The answer for one scan. estimate is None when no tile could be searched (empty prior area)."""

    matches: list[Match]
    estimate: Estimate | None
    query: QueryStats
    timing_ms: dict[str, float] = field(default_factory=dict)
    rerank: str = RERANK_ER
    k: int | None = None

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict."""
        return asdict(self)


@dataclass
class PreparedQuery:
    """A preprocessed scan: points (4096, 3) float32 in [-1, 1] plus counts and the preprocess time."""

    points: np.ndarray
    stats: QueryStats
    preprocess_ms: float


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1000.0


def _alpha_qe_shortlist(shortlist_desc: np.ndarray, query: np.ndarray) -> np.ndarray:
    """alpha-QE (model.rerank.baselines.alpha_qe, its default k and alpha) over the shortlist rows."""
    from model.rerank.baselines import alpha_qe

    return alpha_qe(query[None], shortlist_desc)[0]


def _superglobal_shortlist(shortlist_desc: np.ndarray, query: np.ndarray) -> np.ndarray:
    """SuperGlobal (model.rerank.baselines.superglobal) with M = the whole shortlist."""
    from model.rerank.baselines import superglobal

    return superglobal(query[None], shortlist_desc, m=len(shortlist_desc))[0]


def _baselines() -> dict[str, Callable[[np.ndarray, np.ndarray], np.ndarray]]:
    """Shortlist re-rankers by API name: ``fn(shortlist_desc (L, C), query (C,)) -> (L,)`` distances.

    k-reciprocal and ECN need kNN lists over all of S and are evaluation-only (not offered here).
    """
    try:
        import model.rerank.baselines  # noqa: F401
    except ImportError:  # pragma: no cover - part of the package
        return {}
    return {"alpha_qe": _alpha_qe_shortlist, "superglobal": _superglobal_shortlist}


RERANKERS: tuple[str, ...] = (RERANK_ER, RERANK_NONE, "alpha_qe", "superglobal")
"""Re-ranking methods by API name: ER (default), none (cosine order) and the shortlist baselines."""


def estimate_position(
    centers: np.ndarray,
    distances: np.ndarray,
    area_ratio: float | None,
    *,
    tile_size: float = TILE_SIZE_M,
    calibration: Calibration | None = None,
    top_n: int = ESTIMATE_TOP_N,
) -> tuple[np.ndarray, float, str]:
    """Fuse the shortlist into one position with a confidence and a note for people.

    centers: (L, 2) UTM metres of the shortlist in final order (best first); distances: (L,) the
    re-ranker's distances in that order; area_ratio: the query's :func:`model.estimate.density_ratio`
    (None: no out-of-area test).

    Position, consistency, separation, the out-of-area cap and the confidence are
    :func:`model.estimate.fuse_position` — the very function the eval calibrates ``radius_m_90`` and
    ``max_density_ratio`` with, on the same inputs. Returns (xy (2,), confidence, note).
    """
    cal = calibration or Calibration()
    est = fuse_position(centers, distances, tile_size=tile_size, top_n=top_n, separation_ref=cal.separation_ref,
                        density_ratio=area_ratio, max_density_ratio=cal.max_density_ratio,
                        low_confidence=cal.low_confidence)
    n = min(top_n, len(centers))
    confidence = est.confidence
    if est.out_of_area:
        note = (
            f"low confidence: the scan probably lies outside the indexed area (it lies {area_ratio:.1f}x farther "
            f"from its nearest tiles than they lie from their neighbours; correct answers on the held-out city "
            f"mostly stay below {cal.max_density_ratio:.1f}x)"
        )
    elif confidence < cal.low_confidence:
        note = (
            "low confidence: the scan probably lies outside the indexed area or matches nothing "
            f"(best match barely better than the other candidates: separation {est.separation:.2f}, "
            f"{est.n_support}/{n} top matches agree)"
        )
    else:
        note = f"{est.n_support}/{n} top matches agree within {tile_size:g} m; separation {est.separation:.2f}"
    return est.xy, round(float(confidence), 4), note


class Localizer:
    """Localise ground scans against a :class:`indexer.store.Store` with an embedder.

    store: provides ``descriptors``, ``graph``, ``search``, ``rows_within``, ``tiles_by_rows``,
    ``utm_epsg``, ``utm_zone``, ``default_k``, ``k_max``, ``tile_size``. embedder: ``embed((B, 4096, 3)
    float32) -> (B, C) float32``. calibration: defaults to :meth:`Calibration.resolve`. shortlist: rows
    re-ranked per query (at least ``top_k``). Thread-safe for concurrent :meth:`localize` calls as long
    as the store and embedder are.
    """

    def __init__(
        self,
        store: Any,
        embedder: Any,
        *,
        calibration: Calibration | None = None,
        shortlist: int = DEFAULT_SHORTLIST,
    ) -> None:
        self.store = store
        self.embedder = embedder
        self.calibration = calibration or Calibration.resolve(store, embedder)
        self.shortlist = int(shortlist)
        self._baselines = _baselines()
        self._fd: np.ndarray | None = None
        self._normalised_db()
        m = len(store)
        tiles = store.tiles_by_rows(range(m)) if m else []
        self._xy = np.array([[t.easting, t.northing] for t in tiles], dtype=np.float64).reshape(-1, 2)
        """(M, 2) tile centres, metres UTM, by row."""

    # -- parameters -------------------------------------------------------------------------------
    def available_rerankers(self) -> list[str]:
        """Names accepted by ``rerank=`` for this store (ER needs the store's database graph)."""
        er = [RERANK_ER] if getattr(self.store, "graph", None) is not None and int(self.store.k_max) > 0 else []
        return [*er, RERANK_NONE, *[n for n in RERANKERS[2:] if n in self._baselines]]

    def check_params(self, top_k: int, rerank: str, k: int | None) -> int:
        """Validate parameters; return the ER neighbourhood k to use. Raises LocalizeParameterError."""
        if not 1 <= int(top_k) <= 100:
            raise LocalizeParameterError(f"top_k must be between 1 and 100, got {top_k}")
        if rerank not in self.available_rerankers():
            raise LocalizeParameterError(
                f"rerank {rerank!r} is not available for this store; available: {', '.join(self.available_rerankers())}"
            )
        k_max = int(self.store.k_max)
        k_eff = int(min(self.store.default_k, k_max) if k is None else k) if k_max > 0 else int(k or 1)
        if k_max > 0 and not 1 <= k_eff <= k_max:
            raise LocalizeParameterError(f"k must be between 1 and the store graph's K_max={k_max}, got {k_eff}")
        return k_eff

    # -- stages -----------------------------------------------------------------------------------
    def prepare(self, cloud: Any, *, name: str = "query") -> PreparedQuery:
        """Preprocess a scan in its sensor frame (``cloud.xyz`` (N, 3) float64 m) with the fast ground filter.

        ``name`` labels error messages only; the downsampling seed is :data:`QUERY_SEED_ID` for all queries.
        """
        from model.preprocess import preprocess_submap

        t0 = time.perf_counter()
        xyz = np.asarray(cloud.xyz, dtype=np.float64)
        if xyz.ndim != 2 or xyz.shape[0] == 0:
            raise InvalidPointCloud(f"{name}: the scan holds no points")
        try:
            # one fixed seed id for every query: the same scan gives the same answer whatever its name
            sub = preprocess_submap(xyz, (0.0, 0.0), ground="fast", submap_id=QUERY_SEED_ID, sensor_z=0.0)
        except InvalidPointCloud as exc:
            msg = str(exc).removeprefix(f"submap {QUERY_SEED_ID}: ")
            raise type(exc)(f"{name}: {msg}") from exc
        stats = QueryStats(points_read=len(xyz), points_after_ground_removal=int(sub.n_nonground), points_used=int(sub.n_real))
        return PreparedQuery(points=sub.points, stats=stats, preprocess_ms=_ms(t0))

    def _embed(self, points: np.ndarray) -> np.ndarray:
        desc = np.asarray(self.embedder.embed(np.ascontiguousarray(points, dtype=np.float32)), dtype=np.float32)
        return np.ascontiguousarray(desc.reshape(points.shape[0], -1))

    def _allowed(self, prior: GeoPrior | None) -> np.ndarray | None:
        if prior is None:
            return None
        return np.asarray(self.store.rows_within(prior.lon, prior.lat, prior.radius_m), dtype=np.int64)

    def _normalised_db(self) -> np.ndarray:
        """(M, C) float32 L2-normalised database descriptors (computed once, then shared by all threads)."""
        if self._fd is None:
            db = np.asarray(self.store.descriptors, dtype=np.float32)
            self._fd = np.ascontiguousarray(db / np.maximum(np.linalg.norm(db, axis=1, keepdims=True), 1e-12))
        return self._fd

    def _cosine_all(self, desc: np.ndarray) -> np.ndarray:
        """(Q, M) cosine distances of the (Q, C) queries to the whole database."""
        q = desc / np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
        return (1.0 - q @ self._normalised_db().T).astype(np.float32)

    def _rerank_shortlist(self, method: str, desc: np.ndarray, rows: np.ndarray, k: int) -> np.ndarray:
        """Distances (L,) of one query (desc (C,)) to the shortlist rows under ``method``."""
        from model import rerank as rr

        if method == RERANK_ER:
            d = rr.er_single(self.store.graph, self.store.descriptors, desc, k, rows, fd=self._normalised_db())
            return np.asarray(d, dtype=np.float32)
        fn = self._baselines[method]
        return np.asarray(fn(self._normalised_db()[rows], desc), dtype=np.float32)

    def _area_ratio(self, cos: np.ndarray, rows: np.ndarray) -> float | None:
        """Out-of-area statistic (:func:`model.estimate.density_ratio`) of one query from its cosine
        distances ``cos (L,)`` to rows ``rows (L,)``, ascending; None without a database graph."""
        graph = getattr(self.store, "graph", None)
        if graph is None or len(rows) == 0:
            return None
        return density_ratio(cos, rows, graph.sims, self.calibration.density_k)

    def _finish(
        self,
        rows: np.ndarray,
        order_dist: np.ndarray,
        cos: np.ndarray,
        initial_rank: np.ndarray,
        top_k: int,
        stats: QueryStats,
        timing: dict[str, float],
        rerank: str,
        k: int,
        area_ratio: float | None = None,
    ) -> LocalizationResult:
        """Sort candidates (rows (L,), re-ranked distances (L,), cosine (L,), initial ranks (L,)) and estimate;
        ``area_ratio``: the query's out-of-area statistic (see :meth:`_area_ratio`)."""
        t0 = time.perf_counter()
        if len(rows) == 0:
            timing["estimate"] = _ms(t0)
            return LocalizationResult([], None, stats, timing, rerank, k)
        order = np.lexsort((initial_rank, order_dist))  # stable: ties keep the initial order
        top = order[:top_k]
        tiles = dict(zip(top.tolist(), self.store.tiles_by_rows(rows[top]), strict=True))
        centers_all = self._xy[rows]
        epsg, zone = int(self.store.utm_epsg), str(self.store.utm_zone)
        matches = [
            Match(
                rank=i + 1,
                tile_id=tiles[j].tile_id,
                distance=float(order_dist[j]),
                initial_rank=int(initial_rank[j]),
                easting=float(tiles[j].easting),
                northing=float(tiles[j].northing),
                epsg=epsg,
                utm_zone=zone,
                lat=float(tiles[j].lat),
                lon=float(tiles[j].lon),
            )
            for i, j in enumerate(top)
        ]
        xy, confidence, note = estimate_position(
            centers_all[order],
            order_dist[order],
            area_ratio,
            tile_size=float(getattr(self.store, "tile_size", TILE_SIZE_M)),
            calibration=self.calibration,
        )
        from indexer.crs import utm_to_lonlat

        lon, lat = utm_to_lonlat(np.array([xy[0]]), np.array([xy[1]]), epsg)
        est = Estimate(
            easting=round(float(xy[0]), 3),
            northing=round(float(xy[1]), 3),
            epsg=epsg,
            lat=float(np.asarray(lat).reshape(-1)[0]),
            lon=float(np.asarray(lon).reshape(-1)[0]),
            radius_m=float(self.calibration.radius_m_90),
            confidence=confidence,
            note=note,
        )
        timing["estimate"] = _ms(t0)
        return LocalizationResult(matches, est, stats, timing, rerank, k)

    # -- entry points -----------------------------------------------------------------------------
    def localize(
        self,
        cloud: Any,
        *,
        top_k: int = 10,
        rerank: str = RERANK_ER,
        k: int | None = None,
        prior: GeoPrior | None = None,
        name: str = "query",
    ) -> LocalizationResult:
        """Localise one scan (a :class:`indexer.io.PointCloud` in the sensor frame).

        Raises :class:`model.errors.InvalidPointCloud` (incl. TooSparse) for an unusable scan and
        ValueError for bad parameters. ``timing_ms`` holds preprocess, embed, search, rerank, estimate
        and total (ms).
        """
        t_total = time.perf_counter()
        k_eff = self.check_params(top_k, rerank, k)
        prep = self.prepare(cloud, name=name)
        timing: dict[str, float] = {"preprocess": prep.preprocess_ms}
        t0 = time.perf_counter()
        desc = self._embed(prep.points[None])
        timing["embed"] = _ms(t0)
        result = self._search_rerank_one(desc[0], top_k, rerank, k_eff, prior, prep.stats, timing)
        timing["total"] = _ms(t_total)
        return result

    def _search_rerank_one(
        self,
        desc: np.ndarray,
        top_k: int,
        rerank: str,
        k: int,
        prior: GeoPrior | None,
        stats: QueryStats,
        timing: dict[str, float],
    ) -> LocalizationResult:
        t0 = time.perf_counter()
        allowed = self._allowed(prior)
        if allowed is not None and len(allowed) == 0:
            timing["search"] = _ms(t0)
            timing["rerank"] = 0.0
            return self._finish(np.zeros(0, np.int64), *(np.zeros(0),) * 3, top_k, stats, timing, rerank, k)
        n_short = max(self.shortlist, top_k)
        dist, rows = self.store.search(desc[None].astype(np.float32), n_short, rows_allowed=allowed)
        keep = rows[0] >= 0
        rows, cos = rows[0][keep].astype(np.int64), dist[0][keep].astype(np.float32)
        initial = np.arange(1, len(rows) + 1, dtype=np.int64)
        timing["search"] = _ms(t0)
        t0 = time.perf_counter()
        final = cos if rerank == RERANK_NONE or len(rows) == 0 else self._rerank_shortlist(rerank, desc, rows, k)
        timing["rerank"] = _ms(t0)
        return self._finish(rows, final, cos, initial, top_k, stats, timing, rerank, k, self._area_ratio(cos, rows))

    def localize_batch(
        self,
        clouds: Sequence[Any],
        *,
        top_k: int = 10,
        rerank: str = RERANK_ER,
        k: int | None = None,
        prior: GeoPrior | None = None,
        names: Sequence[str] | None = None,
    ) -> list[LocalizationResult]:
        """Localise several scans; ER re-ranks them jointly (S = all queries ∪ database).

        Each result's timing_ms holds its own preprocess time and an equal share of the batch's embed,
        search, rerank and estimate times. A bad scan raises InvalidPointCloud naming it.
        """
        t_total = time.perf_counter()
        k_eff = self.check_params(top_k, rerank, k)
        names = list(names) if names is not None else [f"query {i}" for i in range(len(clouds))]
        preps = [self.prepare(c, name=n) for c, n in zip(clouds, names, strict=True)]
        if not preps:
            return []
        q = len(preps)
        t0 = time.perf_counter()
        desc = self._embed(np.stack([p.points for p in preps]))
        embed_ms = _ms(t0)
        if rerank != RERANK_ER:
            results = []
            for i, p in enumerate(preps):
                timing = {"preprocess": p.preprocess_ms, "embed": embed_ms / q}
                results.append(self._search_rerank_one(desc[i], top_k, rerank, k_eff, prior, p.stats, timing))
                results[-1].timing_ms["total"] = sum(v for kk, v in timing.items() if kk != "total")
            return results
        from model import rerank as rr

        t0 = time.perf_counter()
        allowed = self._allowed(prior)
        cos_all = self._cosine_all(desc)
        m = cos_all.shape[1]
        mask = np.ones(m, dtype=bool)
        if allowed is not None:
            mask[:] = False
            mask[allowed] = True
        search_ms = _ms(t0)
        t0 = time.perf_counter()
        final_all = np.asarray(rr.er_batch(self.store.graph, self.store.descriptors, desc, k_eff), dtype=np.float32)
        rerank_ms = _ms(t0)
        results = []
        n_short = max(self.shortlist, top_k)
        for i, p in enumerate(preps):
            timing = {"preprocess": p.preprocess_ms, "embed": embed_ms / q, "search": search_ms / q, "rerank": rerank_ms / q}
            cand = np.flatnonzero(mask)
            cos_i = cos_all[i, cand]
            init_order = np.lexsort((cand, cos_i))
            initial = np.empty(len(cand), dtype=np.int64)
            initial[init_order] = np.arange(1, len(cand) + 1)
            # candidates for the estimate's statistics: the best n_short by final distance
            best = np.lexsort((initial, final_all[i, cand]))[:n_short]
            nearest = init_order[: self.calibration.density_k]
            res = self._finish(cand[best], final_all[i, cand[best]], cos_i[best], initial[best], top_k, p.stats, timing,
                               rerank, k_eff, self._area_ratio(cos_i[nearest], cand[nearest]))
            res.timing_ms["total"] = sum(v for kk, v in res.timing_ms.items() if kk != "total")
            results.append(res)
        batch_ms = _ms(t_total)
        for r in results:
            r.timing_ms["batch_total"] = batch_ms
        return results
