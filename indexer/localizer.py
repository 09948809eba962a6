"""Localisation of ground scans against a store: the store as a :class:`model.pipeline.QueryDatabase`
and the pipeline's answers in UTM and WGS84.

The query pipeline itself (preprocess → embed → search → rerank → [verify] → estimate) and its
defaults are :mod:`model.pipeline`; this module adds what needs the indexer: :class:`StoreDatabase`
(a :class:`indexer.store.Store` behind the database protocol), and :class:`Localizer`, which takes
point clouds, runs :class:`model.pipeline.Pipeline` and turns rows into tiles with lat/lon
(:class:`LocalizationResult`, the shape of the HTTP answer).

Distances in :class:`Match`: ``d_final`` for ER, the re-ranker's own distance for a baseline, the
cosine distance ``1 - cos`` for ``"none"``; smaller is better in every case.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from model.contract import TILE_SIZE_M
from model.estimate import Calibration, Estimate, Pose
from model.pipeline import (
    RERANK_ER,
    RERANK_NONE,
    RERANKERS,
    GeoPrior,
    LocalizeParameterError,
    Pipeline,
    Query,
    QueryConfig,
    QueryResult,
    QueryStats,
)
from model.registration import MapWindow

__all__ = ["RERANKERS", "RERANK_ER", "RERANK_NONE", "Calibration", "GeoPrior", "LocalizationResult",
           "LocalizeParameterError", "Localizer", "Match", "StoreDatabase"]


class StoreDatabase:
    """A :class:`indexer.store.Store` as a :class:`model.pipeline.QueryDatabase` (search is the store's:
    FAISS flat or IVF-PQ, exact over allowed rows). Tile centres and normalised descriptors are read
    once."""

    def __init__(self, store: Any) -> None:
        self.store = store
        self.descriptors = store.descriptors
        self.graph = getattr(store, "graph", None)
        self.default_k = int(store.default_k)
        self.k_max = int(store.k_max)
        self.tile_size = float(getattr(store, "tile_size", TILE_SIZE_M))
        self.has_rasters = getattr(store, "rasters", None) is not None
        m = len(store)
        tiles = store.tiles_by_rows(range(m)) if m else []
        self._xy = np.array([[t.easting, t.northing] for t in tiles], dtype=np.float64).reshape(-1, 2)
        db = np.asarray(store.descriptors, dtype=np.float32)
        self._fd = np.ascontiguousarray(db / np.maximum(np.linalg.norm(db, axis=1, keepdims=True), 1e-12))

    def __len__(self) -> int:
        return len(self.store)

    @property
    def centers(self) -> np.ndarray:
        """``(M, 2)`` float64 tile centres, metres UTM, by row."""
        return self._xy

    @property
    def normalised(self) -> np.ndarray:
        """``(M, C)`` float32 L2-normalised descriptors."""
        return self._fd

    def search(self, query: np.ndarray, n: int, *, rows_allowed: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`indexer.store.Store.search`."""
        return self.store.search(np.asarray(query, np.float32), n, rows_allowed=rows_allowed, normalised=self._fd)

    def rows_within(self, lon: float, lat: float, radius_m: float) -> np.ndarray:
        """:meth:`indexer.store.Store.rows_within`."""
        return self.store.rows_within(lon, lat, radius_m)

    def to_xy(self, lon: float, lat: float) -> tuple[float, float]:
        """(lon, lat) WGS84 degrees in the store's UTM zone (easting, northing, metres)."""
        from indexer.crs import lonlat_to_utm

        e, n = lonlat_to_utm(np.array([lon]), np.array([lat]), int(self.store.utm_epsg))
        return float(np.asarray(e).reshape(-1)[0]), float(np.asarray(n).reshape(-1)[0])

    def tiles_by_rows(self, rows: Sequence[int]) -> list[Any]:
        """:meth:`indexer.store.Store.tiles_by_rows` (:class:`indexer.store.TileRecord` s)."""
        return self.store.tiles_by_rows(rows)

    def raster_window(self, bounds: tuple[float, float, float, float], res: float, band: str) -> MapWindow | None:
        """:meth:`indexer.store.Store.raster_window` when the store has a raster layer (``store.rasters``),
        else None."""
        if getattr(self.store, "rasters", None) is None:
            return None
        return self.store.raster_window(bounds, res, band)

    def occupancy(self, rows: np.ndarray) -> np.ndarray | None:
        """The rows' polar occupancy from the store's ``occupancy.npy`` (:class:`model.visibility.PackedOccupancy`),
        None for a store without it."""
        packed = getattr(self.store, "occupancy", None)
        return None if packed is None else packed.unpacked(rows)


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
    registration: dict[str, float] | None = None
    """The best coarse fit in this tile (the first ``verify_top`` matches): dx, dy (m, sensor minus tile
    centre), yaw_deg (counter-clockwise from east), score (ZNCC)."""


@dataclass
class LocalizationResult:
    """The answer for one scan. estimate (:class:`model.estimate.Estimate`, xy in UTM metres) is None when
    no tile could be searched (empty prior area); ``estimate_lonlat`` its WGS84 (lon, lat) degrees."""

    matches: list[Match]
    estimate: Estimate | None
    query: QueryStats
    timing_ms: dict[str, float] = field(default_factory=dict)
    rerank: str = RERANK_ER
    er_k: int | None = None
    epsg: int = 0
    estimate_lonlat: tuple[float, float] | None = None
    pose: Pose | None = None
    pose_lonlat: tuple[float, float] | None = None

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict (the HTTP ``/localize`` answer without parse timing)."""
        est = None
        if self.estimate is not None and self.estimate_lonlat is not None:
            e = self.estimate
            est = {"easting": round(float(e.xy[0]), 3), "northing": round(float(e.xy[1]), 3), "epsg": self.epsg,
                   "lat": self.estimate_lonlat[1], "lon": self.estimate_lonlat[0], "radius_m": float(e.radius_m or 0.0),
                   "confidence": round(float(e.confidence), 4), "note": e.note}
        return {"matches": [asdict(m) for m in self.matches], "estimate": est, "pose": self._pose_dict(),
                "query": asdict(self.query), "timing_ms": dict(self.timing_ms), "rerank": self.rerank, "k": self.er_k}

    def _pose_dict(self) -> dict[str, Any] | None:
        p = self.pose
        if p is None or self.pose_lonlat is None:
            return None
        return {"easting": round(p.easting, 3), "northing": round(p.northing, 3), "epsg": self.epsg,
                "lat": self.pose_lonlat[1], "lon": self.pose_lonlat[0], "heading_deg": round(p.heading_deg, 3) % 360.0,
                "radius_m": round(p.radius_m, 3), "heading_sigma_deg": round(p.heading_sigma_deg, 3),
                "score": round(p.score, 4), "peak_ratio": round(min(p.peak_ratio, 1e6), 4), "verified": p.verified,
                "mode": p.mode, "structure_cells": p.structure_cells}


class Localizer:
    """Localise ground scans (point clouds in the sensor frame) against a store with an embedder.

    store: an :class:`indexer.store.Store` (wrapped in :class:`StoreDatabase`). embedder: ``embed((B, 4096, 3)
    float32) -> (B, C)``. calibration: defaults to :meth:`model.estimate.Calibration.resolve`. shortlist:
    rows re-ranked per query (at least ``top_k``). visibility_coverage: below it a scan is a partial view
    (:attr:`model.pipeline.QueryConfig.visibility_coverage`). ``pipeline`` is the :class:`model.pipeline.Pipeline`
    (set ``localizer.pipeline.verify`` to add a verification stage). Thread-safe for concurrent
    :meth:`localize` calls as long as the store and embedder are.
    """

    def __init__(self, store: Any, embedder: Any, *, calibration: Calibration | None = None,
                 shortlist: int = QueryConfig.shortlist,
                 visibility_coverage: float = QueryConfig.visibility_coverage) -> None:
        self.store = store
        self.embedder = embedder
        self.calibration = calibration or Calibration.resolve(store, embedder)
        config = QueryConfig(shortlist=int(shortlist), visibility_coverage=float(visibility_coverage))
        self.pipeline = Pipeline(StoreDatabase(store), embedder, config=config, calibration=self.calibration)

    def available_rerankers(self) -> list[str]:
        """Names accepted by ``rerank=`` for this store (ER needs the store's database graph)."""
        return self.pipeline.available_rerankers()

    def default_rerank(self) -> str:
        """The re-ranker of a request that names none (:meth:`model.pipeline.Pipeline.default_rerank`)."""
        return self.pipeline.default_rerank()

    def check_params(self, top_k: int, rerank: str | None, er_k: int | None) -> int:
        """Validate parameters; return ER's k to use (``er_k`` None: the store's default). Raises
        LocalizeParameterError."""
        return int(self._config(top_k, rerank, er_k).er_k or 1)

    def _config(self, top_k: int, rerank: str | None, er_k: int | None, verify: bool = QueryConfig.verify,
                verify_top: int = QueryConfig.verify_top, yaw_tta: int = QueryConfig.yaw_tta,
                joint: bool = False) -> QueryConfig:
        return self.pipeline.resolve(top_k=int(top_k), rerank=rerank, er_k=er_k, verify=bool(verify),
                                     verify_top=int(verify_top), yaw_tta=int(yaw_tta), joint=joint)

    def localize(self, cloud: Any, *, top_k: int = QueryConfig.top_k, rerank: str | None = QueryConfig.rerank,
                 er_k: int | None = None, prior: GeoPrior | None = None, name: str = "query",
                 verify: bool = QueryConfig.verify, verify_top: int = QueryConfig.verify_top,
                 yaw_tta: int = QueryConfig.yaw_tta) -> LocalizationResult:
        """Localise one scan (a :class:`indexer.io.PointCloud` in the sensor frame, ``cloud.xyz (N, 3)`` m).

        Raises :class:`model.errors.InvalidPointCloud` (incl. TooSparse) for an unusable scan and
        ValueError for bad parameters. ``timing_ms`` holds preprocess, embed, search, rerank, estimate
        and total (ms). ``yaw_tta``: heading test-time augmentation (:func:`model.pipeline.embed_query`).
        """
        cfg = self._config(top_k, rerank, er_k, verify, verify_top, yaw_tta)
        res = self.pipeline.run(Query(xyz=cloud.xyz, name=name), cfg, prior)
        return self._result(res, add_to_total=True)

    def localize_batch(self, clouds: Sequence[Any], *, top_k: int = QueryConfig.top_k,
                       rerank: str | None = QueryConfig.rerank, er_k: int | None = None, prior: GeoPrior | None = None,
                       names: Sequence[str] | None = None, verify: bool = QueryConfig.verify,
                       verify_top: int = QueryConfig.verify_top,
                       yaw_tta: int = QueryConfig.yaw_tta) -> list[LocalizationResult]:
        """Localise several scans; ER re-ranks them jointly (S = all queries ∪ database) over each scan's
        shortlist from the store's search. Each result's timing_ms holds its own preprocess time and an
        equal share of the batch's other stages. A bad scan raises InvalidPointCloud naming it."""
        cfg = self._config(top_k, rerank, er_k, verify, verify_top, yaw_tta, joint=True)
        names = list(names) if names is not None else [f"query {i}" for i in range(len(clouds))]
        queries = [Query(xyz=c.xyz, name=n) for c, n in zip(clouds, names, strict=True)]
        return [self._result(r, add_to_total=False) for r in self.pipeline.run_batch(queries, cfg, prior)]

    def _result(self, res: QueryResult, *, add_to_total: bool) -> LocalizationResult:
        """Tiles, lat/lon and the result record of a pipeline answer; the time spent here joins ``estimate``."""
        t0 = time.perf_counter()
        epsg, zone = int(self.store.utm_epsg), str(self.store.utm_zone)
        cand = res.candidates
        tiles = self.store.tiles_by_rows(res.rows) if len(res.rows) else []
        fits = cand.verification.fits if cand.verification is not None else {}
        matches = [
            Match(rank=i + 1, tile_id=t.tile_id, distance=float(cand.distance[j]), initial_rank=int(j) + 1,
                  easting=float(t.easting), northing=float(t.northing), epsg=epsg, utm_zone=zone,
                  lat=float(t.lat), lon=float(t.lon), registration=_fit_dict(fits.get(int(j)), t))
            for i, (j, t) in enumerate(zip(res.top.tolist(), tiles, strict=True))
        ]
        lonlat = None if res.estimate is None else _lonlat(res.estimate.xy[0], res.estimate.xy[1], epsg)
        pose = res.pose
        pose_lonlat = None if pose is None else _lonlat(pose.easting, pose.northing, epsg)
        timing = res.query.timing_ms
        extra = (time.perf_counter() - t0) * 1000.0
        timing["estimate"] = timing.get("estimate", 0.0) + extra
        if add_to_total:
            timing["total"] = timing.get("total", 0.0) + extra
        stats = res.query.stats or QueryStats(0, 0, 0)
        return LocalizationResult(matches, res.estimate, stats, timing, res.config.rerank, res.config.er_k, epsg, lonlat,
                                  pose, pose_lonlat)


def _lonlat(easting: float, northing: float, epsg: int) -> tuple[float, float]:
    """(lon, lat) WGS84 degrees of a UTM point."""
    from indexer.crs import utm_to_lonlat

    lon, lat = utm_to_lonlat(np.array([easting]), np.array([northing]), epsg)
    return float(np.asarray(lon).reshape(-1)[0]), float(np.asarray(lat).reshape(-1)[0])


def _fit_dict(fit: Any, tile: Any) -> dict[str, float] | None:
    """A match's registration fields from its coarse fit (:class:`model.registration.Peak`)."""
    if fit is None:
        return None
    return {"dx": round(fit.easting - float(tile.easting), 3), "dy": round(fit.northing - float(tile.northing), 3),
            "yaw_deg": round(float(np.degrees(fit.yaw)), 3), "score": round(float(fit.zncc), 4)}
