"""The geo-tagged store: one directory, no server.

Layout of a store directory (``FORMAT_VERSION`` 2)::

    STORE/
      manifest.json        format + version, model (name, config, sha256 of weights), descriptor size,
                           UTM zone/EPSG, tile size and stride, counts, source files (size + sha256),
                           creation time, FAISS index kind, graph parameters, and "files": the size and
                           sha256 of every other file of the store (the manifest itself excluded), "rasters"
                           (see rasters/), "skipped_sources": inputs left out as unreadable (``--skip-bad-files``)
      descriptors.npy      (M, C) float32, the raw descriptors in row order (``np.load(mmap_mode="r")``)
      faiss_ids.npy        (M,) int64, the FAISS id of each row, strictly increasing (rows are sorted by id)
      descriptors.faiss    ``IndexIDMap2`` over ``IndexFlatIP`` (exact inner product) on the L2-normalised
                           descriptors, ids = faiss ids; or over ``IndexIVFPQ`` (``index="ivfpq"``, or
                           automatically from ``IVFPQ_AUTO_MIN_TILES`` tiles). IVF-PQ only accelerates the
                           first search; re-ranking always uses ``descriptors.npy``.
      occupancy.npy        (M, K) uint8, each row's polar occupancy on the grid of the network that embedded it,
                           bit-packed (``model.visibility.pack``); ``manifest["occupancy"]`` holds the grid and K.
                           Only for a store indexed by a network that can score partial views (the stage of
                           ``model.visibility``: the default model); absent, and no ``occupancy`` key, otherwise
      tiles.sqlite         table ``tiles`` (one row per tile, ``row`` = descriptor row) and two R*Trees on the
                           tile footprints: ``tiles_utm_rtree`` (metres, the store's UTM zone) and
                           ``tiles_wgs84_rtree`` (degrees); the R*Tree ``id`` is the row.
      graph/               the database kNN graph, whatever ``model.rerank.DatabaseGraph.save`` writes
                           (absent, and ``manifest["graph"]`` null, for a store of fewer than 2 tiles)
      rasters/             dtm.tif, dsm.tif, ndsm.tif: city-wide height rasters in the store's UTM zone as Cloud
                           Optimized GeoTIFFs (format in ``indexer.raster``); ``manifest["rasters"]`` holds their
                           res, epsg, bands, bounds, size, transform and overviews. A store built without ALS
                           points (``build_store`` without ``rasters=``, e.g. the service tests' stores, or
                           ``agloc index --raster-res 0``) has no ``rasters/``, ``manifest["rasters"]`` null and
                           ``Store.rasters`` None.

Version 2 added the raster layer; :meth:`Store.open` refuses a version-1 store with a message that says how to
rebuild it (``agloc index ALS... --out STORE``). The manifest's fields are the typed model
:class:`indexer.manifest.StoreManifest` (what a manifest with a missing or unknown field gets: see there).

Rows are ordered by FAISS id, so the same tiles always give byte-identical files (``created_utc`` in the
manifest aside). A tile's FAISS id packs its UTM zone and grid indices (``indexer.tiling.faiss_id``), so ids
are stable across ``--resume`` and ``--append``.

Write side: :func:`build_store` writes a complete store into an empty directory (the manifest last); the
indexing job (``indexer.index_pipeline``) calls it inside a temporary directory and renames on success.
Read side: :meth:`Store.open` (read-only, memory-mapped where FAISS allows). :func:`verify_store` recomputes
every checksum and cross-checks the counts (``agloc verify``).
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import sqlite3
import threading
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from indexer.manifest import (
    FORMAT_NAME,
    FORMAT_VERSION,
    FileEntry,
    ManifestExtra,
    OccupancySection,
    SkippedSource,
    SourceRecord,
    StoreManifest,
)
from indexer.manifest import validation_problems as _validation_problems
from model.files import atomic_bytes, sha256_file
from model.rerank.er import DEFAULT_K, DEFAULT_K_MAX
from model.visibility import PackedOccupancy

MANIFEST = "manifest.json"
DESCRIPTORS = "descriptors.npy"
OCCUPANCY = "occupancy.npy"
FAISS_IDS = "faiss_ids.npy"
FAISS_INDEX = "descriptors.faiss"
TILES_DB = "tiles.sqlite"
GRAPH_DIR = "graph"
RASTER_DIR = "rasters"

IVFPQ_AUTO_MIN_TILES = 200_000
"""With ``index="auto"``, stores with at least this many tiles get an IVF-PQ first-stage index."""

EXACT_FILTER_MAX_ROWS = 16_384
"""Geo-filtered searches over at most this many allowed rows are done as an exact numpy dot product over
those rows of ``descriptors.npy`` (faster than a FAISS selector for small sets, and exact even with IVF-PQ);
larger allowed sets go through FAISS with an ``IDSelectorBatch``."""

REFINE_FACTOR = 10
"""An IVF-PQ search (:meth:`Store.search`) takes this many times the requested ``n`` candidates from the PQ codes
and keeps the ``n`` best by exact cosine over ``descriptors.npy`` (:func:`exact_rerank`). The 32-byte codes
reorder the tail of the exact top 100 (recall@100 ≈ 0.57 at 1 M tiles whatever ``nprobe`` is); re-ranking the
top 1,000 exactly gave 0.74 there (``bench/bench_scale.py ivfpq --tiles 1000000 --refine 10``, docs/capacity.md
§2). Its cost is ``REFINE_FACTOR · n`` descriptor rows read per query (1,000 rows, 1 MB, for 100 results), at
most :data:`REFINE_MAX_CANDIDATES`."""

REFINE_MAX_CANDIDATES = 16_384
"""The most IVF-PQ candidates one query re-ranks exactly (a cap for large ``n``)."""

DEFAULT_NPROBE = 16
"""The fewest IVF lists an IVF-PQ search visits (:func:`ivf_nprobe`'s floor; before the rule, every store's fixed
value, and what manifests written then record)."""

NPROBE_MAX = 256
"""The most IVF lists an IVF-PQ search visits by default (:func:`ivf_nprobe`'s ceiling)."""

NPROBE_LIST_DIVISOR = 16
""":func:`ivf_nprobe` visits one IVF list in this many (between its floor and ceiling)."""


def ivf_nprobe(nlist: int) -> int:
    """IVF lists an IVF-PQ search visits for an index of ``nlist`` lists: ``clamp(nlist // 16, 16, 256)``, at most
    ``nlist`` (the builder's nlist = min(65536, 4·sqrt(M), M/39): 111 at 200,000 tiles, 250 at 1 M, 256 from
    about 4.2 M). Written into the index and the manifest's ``index.nprobe`` by the builder.

    Measured with ``bench/bench_scale.py ivfpq --tiles 1000000 --nprobe 16 32 64 128 256 512 1024 --threads 1 2``
    (synthetic 256-d descriptors, 20,000 places of 50 rows; 32 × 8-bit PQ; 200 noisy-copy queries; 2 shared
    cores; docs/capacity.md §2), nlist 4,000, nprobe 16 → 250 → 512: the share of the exact top 100 that lies
    in the visited lists 0.57 → 0.79 → 0.86, the exact nearest row in the IVF-PQ top 100 0.990 → 1.000 →
    1.000, recall@100 of the returned (PQ-ordered) top 100 0.520 → 0.565 → 0.572, single-query p50 0.32 →
    1.47 → 2.71 ms (1 or 2 threads alike). recall@100 ≥ 0.9 is out of reach of ``nprobe`` there: the 32-byte PQ
    codes reorder the exact top 100's tail (the PQ-ordered recall stays at 0.57 with a quarter of the lists
    visited), so the rule stops where the first stage stays near a millisecond per million tiles (6.25 % of the
    lists; ≈ 5 ms expected at 10 M tiles with the ceiling, 2 % of 12,649 lists, not measured), far inside the
    /localize budget (ER's exact pass alone costs 85–140 ms per million tiles).
    """
    nlist = int(nlist)
    return max(1, min(nlist, max(DEFAULT_NPROBE, min(NPROBE_MAX, nlist // NPROBE_LIST_DIVISOR))))


def search_nprobe(nlist: int | None, recorded: int | None) -> int:
    """The ``nprobe`` a store's IVF-PQ searches use (opened index and geo-filtered searches): the larger of the
    manifest's ``index.nprobe`` (``recorded``) and :func:`ivf_nprobe` of its ``nlist``, at most ``nlist``.

    The rule overrides a smaller recorded value: ``nprobe`` is a search-time setting (the index bytes do not
    depend on it), and every store built before the rule records the fixed 16, which was no choice made for that
    store and loses the exact nearest tile from the top 100 for 14.5 % of the queries at 10 M tiles. A larger
    recorded value (a manifest edited to search more lists) is kept.
    """
    rule = ivf_nprobe(nlist) if nlist else DEFAULT_NPROBE
    used = max(rule, int(recorded)) if recorded else rule
    return min(used, int(nlist)) if nlist else used


def exact_rerank(descriptors: np.ndarray, query: np.ndarray, rows: np.ndarray, n: int, *,
                 normalised: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The ``n`` best candidate rows of each query by exact cosine distance.

    ``descriptors``: (M, C) rows (memory map or array), L2-normalised here unless ``normalised``; ``query``:
    (Q, C) float32, L2-normalised; ``rows``: (Q, R) int64 candidates per query, or (R,) candidates shared by
    every query (one product), -1 = none. Returns ``(distances, rows)``, both (Q, n): ``1 - cos`` float32
    ascending, ties broken by row; padded with +inf and -1 where fewer candidates exist.
    """
    nq = query.shape[0]
    dist = np.full((nq, n), np.inf, dtype=np.float32)
    out = np.full((nq, n), -1, dtype=np.int64)
    shared = rows.ndim == 1
    for i in range(1 if shared else nq):
        r = rows if shared else rows[i]
        cand = np.unique(r[r >= 0])  # sorted, so a stable sort breaks ties by row
        if cand.size == 0:
            continue
        sub = np.asarray(descriptors[cand], dtype=np.float32)
        if not normalised:
            sub = sub / np.maximum(np.linalg.norm(sub, axis=1, keepdims=True), 1e-12)
        at = slice(None) if shared else slice(i, i + 1)
        sims = query[at] @ sub.T  # (Q or 1, R)
        order = np.argsort(-sims, axis=1, kind="stable")[:, :n]
        k = order.shape[1]
        dist[at, :k] = 1.0 - np.take_along_axis(sims, order, axis=1)
        out[at, :k] = cand[order]
    return dist, out


class StoreError(Exception):
    """A store that cannot be used; the message is written for a user (missing file, version/model mismatch,
    checksum)."""


# --------------------------------------------------------------------------------------------- helpers


# --------------------------------------------------------------------------------------------- records


@dataclass
class TileRecord:
    """One tile's record: the store's row of metadata for one 100 m square (its points and descriptor live
    elsewhere). The indexer writes it with the UTM fields; :func:`build_store` fills in ``row`` and the WGS84
    fields, and every record read back from a store has them.

    ``easting``/``northing``: centre in metres (the store's UTM zone); ``footprint_utm``: (xmin, ymin, xmax, ymax)
    metres; ``n_points``/``n_nonground``: points in the square before/after ground removal; ``source_files``: the
    ALS files it was cut from; ``acquisition_date``: ISO date; ``date_source``: "gps_time" |
    "header_creation_date" | None. Filled in by the store: ``row`` (descriptor row, -1 before); ``lon``/``lat``:
    WGS84 centre, degrees; ``polygon_wgs84``: the footprint's corners, closed ring of (lon, lat).
    """

    tile_id: str
    faiss_id: int
    easting: float
    northing: float
    footprint_utm: tuple[float, float, float, float]
    n_points: int
    n_nonground: int
    source_files: list[str] = field(default_factory=list)
    acquisition_date: str | None = None
    date_source: str | None = None
    row: int = -1
    lon: float | None = None
    lat: float | None = None
    polygon_wgs84: list[tuple[float, float]] | None = None

    def to_json(self) -> dict[str, Any]:
        """A JSON-safe dict of the indexer's fields (used by the indexing job's checkpoint shards)."""
        return {
            "tile_id": self.tile_id,
            "faiss_id": int(self.faiss_id),
            "easting": float(self.easting),
            "northing": float(self.northing),
            "footprint_utm": [float(v) for v in self.footprint_utm],
            "n_points": int(self.n_points),
            "n_nonground": int(self.n_nonground),
            "source_files": list(self.source_files),
            "acquisition_date": self.acquisition_date,
            "date_source": self.date_source,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> TileRecord:
        """Inverse of :meth:`to_json` (``row`` and the WGS84 fields unset)."""
        return cls(
            tile_id=str(d["tile_id"]),
            faiss_id=int(d["faiss_id"]),
            easting=float(d["easting"]),
            northing=float(d["northing"]),
            footprint_utm=tuple(float(v) for v in d["footprint_utm"]),  # type: ignore[arg-type]
            n_points=int(d["n_points"]),
            n_nonground=int(d["n_nonground"]),
            source_files=[str(s) for s in d.get("source_files", [])],
            acquisition_date=d.get("acquisition_date"),
            date_source=d.get("date_source"),
        )


@dataclass
class ModelInfo:
    """The model that produced the descriptors: ``name``, ``config`` (JSON-safe dict), ``sha256`` of its
    weights, descriptor size ``dim``, and ``source``: what ``--model`` was given (a shipped name or a weights
    path) so that ``agloc serve`` can load the same model (None when unknown)."""

    name: str
    config: dict[str, Any]
    sha256: str
    dim: int
    source: str | None = None

    @classmethod
    def from_embedder(cls, embedder: Any, source: str | None = None) -> ModelInfo:
        """From an embedder with ``.name``, ``.config``, ``.model_hash`` and a descriptor size (``.dim``,
        ``.descriptor_dim`` or ``.config.descriptor_dim``), e.g. ``model.embed.Embedder``."""
        cfg = getattr(embedder, "config", {}) or {}
        dim = getattr(embedder, "dim", None) or getattr(embedder, "descriptor_dim", None) \
            or getattr(cfg, "descriptor_dim", None) or 0
        if hasattr(cfg, "to_dict"):
            cfg = cfg.to_dict()
        elif not isinstance(cfg, dict):
            cfg = dict(vars(cfg)) if hasattr(cfg, "__dict__") else {"repr": repr(cfg)}
        return cls(
            name=str(embedder.name),
            config=json.loads(json.dumps(cfg, default=str)),
            sha256=str(embedder.model_hash),
            dim=int(dim),
            source=source,
        )


# --------------------------------------------------------------------------------------------- graph


def _build_and_save_graph(descriptors: np.ndarray, out_dir: Path, k_max: int, default_k: int) -> dict[str, Any]:
    """Build the database kNN graph with ``model.rerank`` and save it under ``out_dir``.

    ``k_max`` and ``default_k`` are clipped to ``M - 1``. Returns the manifest's ``graph`` entry.
    """
    from model.rerank import build_database_graph

    m = int(descriptors.shape[0])
    k_eff = max(1, min(int(k_max), m - 1))
    k_def = max(1, min(int(default_k), k_eff))
    graph = build_database_graph(np.ascontiguousarray(descriptors, dtype=np.float32), k_max=k_eff, k_default=k_def)
    graph.save(out_dir)
    rows = _graph_rows(graph)
    return {"dir": GRAPH_DIR, "k_max": k_eff, "k_default": k_def, "rows": m if rows is None else rows}


def _load_graph(graph_dir: Path) -> Any:
    """Load the graph written by :func:`_build_and_save_graph` (memory-mapped)."""
    try:
        from model.rerank import DatabaseGraph
    except ImportError as exc:
        raise StoreError(f"{graph_dir}: this store has a kNN graph but model.rerank is not importable ({exc})") from exc
    return DatabaseGraph.load(graph_dir, mmap=True)


def _graph_rows(graph: Any) -> int | None:
    """Number of database rows a loaded graph covers (None when it cannot tell)."""
    for attr in ("n_rows", "num_rows", "m", "n"):
        v = getattr(graph, attr, None)
        if isinstance(v, (int, np.integer)):
            return int(v)
    for attr in ("neighbors", "neighbours", "knn", "indices", "rows"):
        v = getattr(graph, attr, None)
        if v is not None and hasattr(v, "shape") and len(v.shape) >= 1:
            return int(v.shape[0])
    try:
        return len(graph)
    except TypeError:
        return None


# --------------------------------------------------------------------------------------------- write


def _lonlat(easting: np.ndarray, northing: np.ndarray, utm_epsg: int) -> tuple[np.ndarray, np.ndarray]:
    from indexer.crs import utm_to_lonlat

    lon, lat = utm_to_lonlat(np.asarray(easting, dtype=np.float64), np.asarray(northing, dtype=np.float64), utm_epsg)
    return np.asarray(lon, dtype=np.float64), np.asarray(lat, dtype=np.float64)


def _build_faiss(normed: np.ndarray, ids: np.ndarray, kind: str) -> tuple[Any, dict[str, Any]]:
    import faiss

    m, c = normed.shape
    if kind == "ivfpq":
        nlist = int(max(1, min(65536, round(4 * math.sqrt(m)), m // 39)))
        n_sub = next(s for s in (c // 8, c // 4, c // 2, c, 1) if s >= 1 and c % s == 0)
        nbits = 8 if m >= 256 * 39 else 4 if m >= 16 * 39 else 0
        if nbits == 0:
            kind = "flat"
        else:
            quant = faiss.IndexFlatIP(c)
            ivf = faiss.IndexIVFPQ(quant, c, nlist, n_sub, nbits, faiss.METRIC_INNER_PRODUCT)
            rng = np.random.default_rng(0)
            n_train = min(m, max(nlist * 64, 256 * 64, 10_000), 200_000)
            train = normed[np.sort(rng.choice(m, size=n_train, replace=False))] if n_train < m else normed
            ivf.cp.seed = 1234
            ivf.train(np.ascontiguousarray(train))
            ivf.nprobe = ivf_nprobe(nlist)
            index = faiss.IndexIDMap2(ivf)
            index.add_with_ids(normed, ids)
            return index, {"type": "ivfpq", "nlist": nlist, "m": n_sub, "nbits": nbits, "nprobe": ivf.nprobe,
                           "metric": "inner_product"}
    index = faiss.IndexIDMap2(faiss.IndexFlatIP(c))
    if m:
        index.add_with_ids(normed, ids)
    return index, {"type": "flat", "metric": "inner_product"}


def _write_sqlite(path: Path, tiles: Sequence[TileRecord]) -> None:
    from indexer.tiling import faiss_id_to_grid

    con = sqlite3.connect(str(path))
    try:
        con.executescript(
            """
            CREATE TABLE tiles (
                row INTEGER PRIMARY KEY,
                faiss_id INTEGER NOT NULL UNIQUE,
                tile_id TEXT NOT NULL UNIQUE,
                grid_i INTEGER NOT NULL,
                grid_j INTEGER NOT NULL,
                easting REAL NOT NULL, northing REAL NOT NULL,
                xmin REAL NOT NULL, ymin REAL NOT NULL, xmax REAL NOT NULL, ymax REAL NOT NULL,
                lon REAL NOT NULL, lat REAL NOT NULL,
                polygon_wgs84 TEXT NOT NULL,
                n_points INTEGER NOT NULL, n_nonground INTEGER NOT NULL,
                source_files TEXT NOT NULL,
                acquisition_date TEXT, date_source TEXT
            );
            CREATE VIRTUAL TABLE tiles_utm_rtree USING rtree(id, min_x, max_x, min_y, max_y);
            CREATE VIRTUAL TABLE tiles_wgs84_rtree USING rtree(id, min_lon, max_lon, min_lat, max_lat);
            """
        )
        rows = []
        utm = []
        geo = []
        for t in tiles:
            _, gi, gj = faiss_id_to_grid(t.faiss_id)
            x0, y0, x1, y1 = t.footprint_utm
            rows.append((t.row, t.faiss_id, t.tile_id, gi, gj, t.easting, t.northing, x0, y0, x1, y1, t.lon, t.lat,
                         json.dumps([[round(a, 9), round(b, 9)] for a, b in t.polygon_wgs84]), t.n_points,
                         t.n_nonground, json.dumps(t.source_files), t.acquisition_date, t.date_source))
            utm.append((t.row, x0, x1, y0, y1))
            lons = [p[0] for p in t.polygon_wgs84]
            lats = [p[1] for p in t.polygon_wgs84]
            geo.append((t.row, min(lons), max(lons), min(lats), max(lats)))
        with con:
            con.executemany("INSERT INTO tiles VALUES (" + ",".join("?" * 19) + ")", rows)
            con.executemany("INSERT INTO tiles_utm_rtree VALUES (?,?,?,?,?)", utm)
            con.executemany("INSERT INTO tiles_wgs84_rtree VALUES (?,?,?,?,?)", geo)
    finally:
        con.close()


def _file_entries(root: Path) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.name != MANIFEST:
            rel = p.relative_to(root).as_posix()
            out[rel] = {"size": p.stat().st_size, "sha256": sha256_file(p)}
    return out


def _add_rasters(out: Path, src_dir: str | os.PathLike[str], utm_epsg: int) -> dict[str, Any]:
    """Link (else copy) the COGs of ``src_dir`` into ``out/rasters/``; returns the manifest's ``rasters`` section.

    Raises :class:`StoreError` when a band is missing or the rasters are not in ``utm_epsg`` (the store's CRS).
    """
    from indexer.raster import BANDS, RasterError, describe_rasters

    dst = out / RASTER_DIR
    dst.mkdir()
    for b in BANDS:
        f = Path(src_dir) / f"{b}.tif"
        if not f.is_file():
            raise StoreError(f"{src_dir}: missing raster {f.name}")
        try:
            os.link(f, dst / f.name)
        except OSError:
            import shutil

            shutil.copy2(f, dst / f.name)
    try:
        info = describe_rasters(dst, RASTER_DIR)
    except RasterError as exc:
        raise StoreError(str(exc)) from exc
    if int(info["epsg"]) != int(utm_epsg):
        raise StoreError(f"rasters are in EPSG:{info['epsg']}, the store in EPSG:{utm_epsg}")
    return info


def _empty_out_dir(out_dir: str | os.PathLike[str]) -> Path:
    """Create ``out_dir`` (parents too) and return it; raises :class:`StoreError` if it is not empty."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if any(out.iterdir()):
        raise StoreError(f"{out}: output directory is not empty")
    return out


def _sorted_by_faiss_id(descriptors: np.ndarray, tiles: Sequence[TileRecord], model: ModelInfo,
                        occupancy: PackedOccupancy | None = None
                        ) -> tuple[np.ndarray, np.ndarray, list[TileRecord], PackedOccupancy | None]:
    """Check the descriptors (and occupancy) against ``tiles`` and ``model`` and re-order them all by FAISS id.

    Returns ``(desc, ids, recs, occupancy)``: (M, C) float32 C-contiguous descriptors, (M,) int64 strictly
    increasing FAISS ids, the M records and the occupancy in the same order. Raises ``ValueError`` on a shape
    mismatch, non-finite values or a duplicate id.
    """
    desc = np.asarray(descriptors, dtype=np.float32)
    if desc.ndim != 2 or desc.shape[0] != len(tiles):
        raise ValueError(f"descriptors {desc.shape} do not match {len(tiles)} tiles")
    if model.dim and desc.shape[1] != model.dim:
        raise ValueError(f"descriptor size {desc.shape[1]} != model dim {model.dim}")
    if not np.all(np.isfinite(desc)):
        raise ValueError("non-finite descriptors")
    ids = np.array([t.faiss_id for t in tiles], dtype=np.int64)
    order = np.argsort(ids, kind="stable")
    ids = ids[order]
    if ids.size and np.any(np.diff(ids) == 0):
        raise ValueError("duplicate FAISS ids (the same grid cell twice)")
    if occupancy is not None and len(occupancy) != len(tiles):
        raise ValueError(f"occupancy of {len(occupancy)} tiles for {len(tiles)} tiles")
    desc = np.ascontiguousarray(desc[order])
    recs = [tiles[int(i)] for i in order]
    return desc, ids, recs, None if occupancy is None else occupancy.take(order)


def _tiles_with_wgs84(recs: Sequence[TileRecord], utm_epsg: int) -> list[TileRecord]:
    """Each record as the store holds it (``row`` = position in ``recs``), with the WGS84 centre (degrees)
    and footprint ring (4 corners + the first again) from one vectorised transform of the UTM metres."""
    m = len(recs)
    e = np.array([t.easting for t in recs], dtype=np.float64)
    n = np.array([t.northing for t in recs], dtype=np.float64)
    fp = np.array([t.footprint_utm for t in recs], dtype=np.float64).reshape(m, 4)
    corners_e = np.stack([fp[:, 0], fp[:, 2], fp[:, 2], fp[:, 0]], axis=1)
    corners_n = np.stack([fp[:, 1], fp[:, 1], fp[:, 3], fp[:, 3]], axis=1)
    if m:
        lon, lat = _lonlat(e, n, utm_epsg)
        clon, clat = _lonlat(corners_e.ravel(), corners_n.ravel(), utm_epsg)
        clon, clat = clon.reshape(m, 4), clat.reshape(m, 4)
    else:
        lon = lat = np.zeros(0)
        clon = clat = np.zeros((0, 4))
    full: list[TileRecord] = []
    for r, t in enumerate(recs):
        ring = [(float(clon[r, q]), float(clat[r, q])) for q in range(4)]
        ring.append(ring[0])
        full.append(TileRecord(t.tile_id, int(t.faiss_id), float(t.easting), float(t.northing),
                               tuple(float(v) for v in t.footprint_utm), int(t.n_points),  # type: ignore[arg-type]
                               int(t.n_nonground), list(t.source_files), t.acquisition_date, t.date_source,
                               row=r, lon=float(lon[r]), lat=float(lat[r]), polygon_wgs84=ring))
    return full


def _write_vectors(out: Path, desc: np.ndarray, ids: np.ndarray, index: str) -> tuple[int, dict[str, Any]]:
    """Write descriptors.npy ((M, C) float32 ``desc``), faiss_ids.npy ((M,) int64 ``ids``) and descriptors.faiss,
    an index of kind ``index`` ("flat" | "ivfpq" | "auto") over the L2-normalised rows, into ``out``.

    Returns ``(ntotal, manifest["index"])``.
    """
    np.save(out / DESCRIPTORS, desc)
    np.save(out / FAISS_IDS, ids)
    m = desc.shape[0]
    norms = np.linalg.norm(desc, axis=1, keepdims=True) if m else np.ones((0, 1), np.float32)
    normed = np.ascontiguousarray(desc / np.maximum(norms, 1e-12), dtype=np.float32)
    kind = index
    if kind == "auto":
        kind = "ivfpq" if m >= IVFPQ_AUTO_MIN_TILES else "flat"
    if kind not in ("flat", "ivfpq"):
        raise ValueError(f"unknown index kind {index!r} (flat, ivfpq, auto)")
    import faiss

    findex, index_info = _build_faiss(normed, ids, kind)
    faiss.write_index(findex, str(out / FAISS_INDEX))
    return int(findex.ntotal), index_info  # the index and normed copy are freed before the graph build


def _write_occupancy(out: Path, occupancy: PackedOccupancy) -> OccupancySection:
    """Write occupancy.npy ((M, K) uint8, rows in store order) into ``out``; returns ``manifest["occupancy"]``."""
    bits = np.ascontiguousarray(occupancy.bits, dtype=np.uint8)
    np.save(out / OCCUPANCY, bits)
    rings, sectors, heights = occupancy.grid
    return OccupancySection(file=OCCUPANCY, rings=int(rings), sectors=int(sectors),
                            heights_m=[float(h) for h in heights], bytes_per_tile=int(bits.shape[1]))


def _manifest(out: Path, *, model: ModelInfo, dim: int, m: int, city: str, utm_epsg: int, tile_size: float,
              stride: float, min_points: int, faiss_ntotal: int, index_info: dict[str, Any],
              graph_info: dict[str, Any] | None, raster_info: dict[str, Any] | None,
              occupancy_info: OccupancySection | None, default_k: int,
              sources: list[SourceRecord], skipped_sources: list[SkippedSource], extra: ManifestExtra,
              created_utc: str | None) -> StoreManifest:
    """The manifest of the store written in ``out`` (``dim``: descriptor size C, ``m``: tiles), "files" included:
    size and sha256 of every file already there."""
    from indexer.crs import utm_zone_label

    return StoreManifest(
        format=FORMAT_NAME,
        format_version=FORMAT_VERSION,
        created_utc=created_utc or _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        model={"name": model.name, "config": model.config, "sha256": model.sha256, "descriptor_dim": int(dim),
               "source": model.source},
        descriptor_dim=int(dim),
        city=city,
        utm_epsg=int(utm_epsg),
        utm_zone=utm_zone_label(int(utm_epsg)),
        tile_size_m=float(tile_size),
        stride_m=float(stride),
        min_points=int(min_points),
        counts={"tiles": m, "descriptors": m, "faiss_ntotal": faiss_ntotal,
                "graph_rows": graph_info["rows"] if graph_info else 0, "sources": len(sources)},
        index=index_info,
        graph=graph_info,
        rasters=raster_info,
        **({"occupancy": occupancy_info} if occupancy_info is not None else {}),
        rerank={"default_k": int(graph_info["k_default"] if graph_info else default_k),
                "k_max": graph_info["k_max"] if graph_info else 0},
        sources=sources,
        skipped_sources=skipped_sources,
        extra=extra,
        files=_file_entries(out),
    )


def build_store(
    out_dir: str | os.PathLike[str],
    *,
    descriptors: np.ndarray,
    tiles: Sequence[TileRecord],
    model: ModelInfo,
    city: str,
    utm_epsg: int,
    tile_size: float,
    stride: float,
    min_points: int,
    sources: Sequence[dict[str, Any]] = (),
    index: str = "auto",
    k_max: int = DEFAULT_K_MAX,
    default_k: int = DEFAULT_K,
    extra: ManifestExtra | dict[str, Any] | None = None,
    created_utc: str | None = None,
    timings: dict[str, float] | None = None,
    rasters: str | os.PathLike[str] | None = None,
    skipped_sources: Sequence[dict[str, Any]] = (),
    occupancy: PackedOccupancy | None = None,
) -> Path:
    """Write a complete store into ``out_dir`` (created; must be empty or absent) and return its path.

    ``descriptors``: (M, C) float32, row ``r`` describing ``tiles[r]``; rows are re-ordered by FAISS id.
    ``sources``: one dict per source file (:class:`indexer.manifest.SourceRecord`: path, size_bytes, sha256 and
    optionally the other keys of ``indexer.index_plan.SourceFile.record``), recorded as given. ``extra``: the
    manifest's open ``extra`` section (:class:`indexer.manifest.ManifestExtra` or a dict), recorded as given.
    ``index``: "flat" | "ivfpq" | "auto" (IVF-PQ from :data:`IVFPQ_AUTO_MIN_TILES` tiles).
    The manifest is written last, so a directory without one is never a store. ``timings``, when given, receives
    seconds per step (``faiss``, ``sqlite``, ``graph``, ``checksums``). ``rasters``: a directory written by
    ``indexer.raster.build_rasters``; its COGs are hard-linked (else copied) into ``rasters/`` (None: no raster
    layer, ``manifest["rasters"]`` null). ``skipped_sources``: input files left out as unreadable (path, name,
    reason), recorded as given in ``manifest["skipped_sources"]``. A source or skipped record, or ``extra``, of the
    wrong shape raises pydantic's ``ValidationError`` (a ``ValueError``) before anything is written. ``occupancy``:
    the tiles' polar occupancy, row ``r`` of ``tiles[r]`` (written as ``occupancy.npy``; None: none).
    """
    import time

    tm = timings if timings is not None else {}
    t0 = time.perf_counter()
    # the caller-given records first, so that a wrong one (pydantic's ValidationError) stops before any write
    srcs = [SourceRecord.model_validate(dict(s)) for s in sources]
    skipped = [SkippedSource.model_validate(dict(s)) for s in skipped_sources]
    extra_sec = extra if isinstance(extra, ManifestExtra) else ManifestExtra.model_validate(dict(extra or {}))
    out = _empty_out_dir(out_dir)
    desc, ids, recs, occ = _sorted_by_faiss_id(descriptors, tiles, model, occupancy)
    m, c = desc.shape
    full = _tiles_with_wgs84(recs, utm_epsg)
    faiss_ntotal, index_info = _write_vectors(out, desc, ids, index)
    occupancy_info = _write_occupancy(out, occ) if occ is not None else None
    t1 = time.perf_counter()
    tm["faiss"] = t1 - t0
    _write_sqlite(out / TILES_DB, full)
    del full
    t2 = time.perf_counter()
    tm["sqlite"] = t2 - t1
    graph_info = _build_and_save_graph(desc, out / GRAPH_DIR, k_max, default_k) if m > 1 else None
    t3 = time.perf_counter()
    tm["graph"] = t3 - t2
    raster_info = _add_rasters(out, rasters, utm_epsg) if rasters is not None else None
    manifest = _manifest(out, model=model, dim=c, m=m, city=city, utm_epsg=utm_epsg, tile_size=tile_size,
                         stride=stride, min_points=min_points, faiss_ntotal=faiss_ntotal, index_info=index_info,
                         graph_info=graph_info, raster_info=raster_info, occupancy_info=occupancy_info,
                         default_k=default_k, sources=srcs,
                         skipped_sources=skipped, extra=extra_sec, created_utc=created_utc)
    atomic_bytes(out / MANIFEST, manifest.dumps().encode("utf-8"))
    tm["checksums"] = time.perf_counter() - t3
    return out


# --------------------------------------------------------------------------------------------- read


def indexed_with(path: str | os.PathLike[str], model: str | os.PathLike[str]) -> bool:
    """Whether the store at ``path`` was indexed with the weights ``model`` (a shipped name or a
    .safetensors path): its manifest's ``model.sha256`` against the weights' sha256. Tools that cache a
    store (the demo, the benches) index again when this is False; ``agloc serve`` refuses such a store."""
    from model.embed import resolve_weights

    return read_manifest(path).model.sha256 == sha256_file(resolve_weights(model))


def read_json(path: Path, what: str, error: type[Exception]) -> Any:
    """The JSON document in the UTF-8 file ``path``; a file that cannot be read or parsed raises
    ``error("{path}: unreadable {what} ({reason})")``."""
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise error(f"{path}: unreadable {what} ({exc})") from exc


def read_manifest(path: str | os.PathLike[str]) -> StoreManifest:
    """The manifest of the store at ``path``, its format and version checked first (an older version gets how to
    rebuild the store), then its fields (:class:`indexer.manifest.StoreManifest`); raises :class:`StoreError`."""
    root = Path(path)
    if not root.is_dir():
        raise StoreError(f"{root}: no such store directory")
    mp = root / MANIFEST
    if not mp.is_file():
        raise StoreError(f"{root}: not an agloc store (no {MANIFEST}; an interrupted build leaves STORE.partial/)")
    manifest = read_json(mp, "manifest", StoreError)
    fmt = manifest.get("format") if isinstance(manifest, dict) else None
    if fmt != FORMAT_NAME:
        raise StoreError(f"{root}: not an agloc store (manifest format is {fmt!r})")
    ver = manifest.get("format_version")
    if isinstance(ver, int) and ver < FORMAT_VERSION:
        raise StoreError(
            f"{root}: store format version {ver} is older than this agloc's version {FORMAT_VERSION} (which adds the"
            f" raster layer); rebuild the store from its ALS files: agloc index ALS_FILES... --out {root}.v{FORMAT_VERSION}"
            " (the same --city/--model options; the source files are listed in its manifest.json)"
        )
    if ver != FORMAT_VERSION:
        raise StoreError(
            f"{root}: store format version {ver} is not supported by this agloc (it reads version {FORMAT_VERSION});"
            " re-index the city with this version"
        )
    try:
        return StoreManifest.model_validate(manifest)
    except ValidationError as exc:
        raise StoreError(f"{mp}: invalid manifest ({_validation_problems(exc)})") from None


def _open_rasters(root: Path, info: StoreManifest) -> Any:
    """The store's ``RasterLayer`` (None when the manifest's ``rasters`` is null), checked against the manifest."""
    sec = info.rasters
    if sec is None:
        return None
    from indexer.raster import RasterError, RasterLayer

    try:
        layer = RasterLayer.open(root / sec.dir)
    except RasterError as exc:
        raise StoreError(f"{root}: {exc}") from exc
    got = layer.section(sec.dir)
    for key in ("epsg", "res", "width", "height", "transform"):
        if got[key] != getattr(sec, key):
            layer.close()
            raise StoreError(f"{root}: rasters {key} {got[key]} differs from the manifest's {getattr(sec, key)}")
    if sec.epsg != info.utm_epsg:
        layer.close()
        raise StoreError(f"{root}: rasters are in EPSG:{sec.epsg}, the store in EPSG:{info.utm_epsg}")
    return layer


def _check_model(root: Path, info: StoreManifest, expected_hash: str | None, expected_name: str | None) -> None:
    """:class:`StoreError` when the manifest's model differs from the expected weights hash or name (None: any)."""
    mm = info.model
    if expected_hash is not None and mm.sha256 != expected_hash:
        raise StoreError(
            f"{root}: the store was indexed with model {mm.name!r} (weights sha256 {mm.sha256[:12]}…),"
            f" not with the loaded model (sha256 {expected_hash[:12]}…); re-index or load the store's model"
        )
    if expected_name is not None and mm.name != expected_name:
        raise StoreError(f"{root}: the store was indexed with model {mm.name!r}, not {expected_name!r}")


def _check_file_sizes(root: Path, info: StoreManifest) -> None:
    """:class:`StoreError` when a file the manifest lists is missing or resized, or a core file is missing."""
    for rel, ent in info.files.items():
        p = root / rel
        if not p.is_file():
            raise StoreError(f"{root}: missing store file {rel}")
        if p.stat().st_size != ent.size:
            raise StoreError(f"{root}: {rel} has {p.stat().st_size} bytes, the manifest says {ent.size}")
    for rel in (DESCRIPTORS, FAISS_IDS, FAISS_INDEX, TILES_DB):
        if not (root / rel).is_file():
            raise StoreError(f"{root}: missing store file {rel}")


def _open_vectors(root: Path, info: StoreManifest) -> tuple[np.ndarray, np.ndarray]:
    """descriptors.npy ((M, C)) and faiss_ids.npy ((M,)) memory-mapped, checked against the manifest's counts."""
    try:
        desc = np.load(root / DESCRIPTORS, mmap_mode="r")
        fids = np.load(root / FAISS_IDS, mmap_mode="r")
    except (OSError, ValueError) as exc:
        raise StoreError(f"{root}: unreadable descriptors ({exc})") from exc
    m = info.counts.tiles
    if desc.ndim != 2 or desc.shape[0] != m or desc.shape[1] != info.descriptor_dim:
        raise StoreError(f"{root}: descriptors {desc.shape} do not match the manifest ({m} tiles,"
                         f" {info.descriptor_dim} dims)")
    if fids.shape != (m,):
        raise StoreError(f"{root}: faiss_ids {fids.shape} do not match the manifest ({m} tiles)")
    return desc, fids


def _open_occupancy(root: Path, info: StoreManifest) -> PackedOccupancy | None:
    """occupancy.npy ((M, K) uint8) memory-mapped and checked against the manifest; None for a store without it."""
    sec = info.occupancy
    if sec is None:
        return None
    try:
        bits = np.load(root / sec.file, mmap_mode="r")
    except (OSError, ValueError) as exc:
        raise StoreError(f"{root}: unreadable {sec.file} ({exc})") from exc
    if bits.dtype != np.uint8 or bits.shape != (info.counts.tiles, sec.bytes_per_tile) \
            or 8 * sec.bytes_per_tile < math.prod(sec.shape):
        raise StoreError(f"{root}: {sec.file} {bits.dtype} {bits.shape} does not match the manifest"
                         f" ({info.counts.tiles} tiles of {sec.bytes_per_tile} bytes, grid {sec.shape})")
    return PackedOccupancy(bits, (sec.rings, sec.sectors, tuple(sec.heights_m)))


def _open_faiss(root: Path, info: StoreManifest) -> Any:
    """descriptors.faiss read-only (memory-mapped where FAISS allows), its size checked, the IVF ``nprobe`` set."""
    import faiss

    fpath = str(root / FAISS_INDEX)
    try:
        index = faiss.read_index(fpath, faiss.IO_FLAG_MMAP | faiss.IO_FLAG_READ_ONLY)
    except RuntimeError:
        try:
            index = faiss.read_index(fpath, faiss.IO_FLAG_READ_ONLY)
        except RuntimeError as exc:
            raise StoreError(f"{root}: unreadable {FAISS_INDEX} ({exc})") from exc
    if index.ntotal != info.counts.tiles:
        raise StoreError(f"{root}: {FAISS_INDEX} holds {index.ntotal} vectors, the manifest says {info.counts.tiles}")
    if info.index.type == "ivfpq":
        try:
            faiss.extract_index_ivf(index).nprobe = search_nprobe(info.index.nlist, info.index.nprobe)
        except RuntimeError:
            pass
    return index


def _tile_from_row(r: sqlite3.Row | tuple[Any, ...]) -> TileRecord:
    (row, fid, tid, _gi, _gj, e, n, x0, y0, x1, y1, lon, lat, poly, npts, nng, src, date, dsrc) = tuple(r)
    return TileRecord(tid, int(fid), float(e), float(n), (float(x0), float(y0), float(x1), float(y1)), int(npts),
                      int(nng), list(json.loads(src)), date, dsrc, row=int(row), lon=float(lon), lat=float(lat),
                      polygon_wgs84=[(float(a), float(b)) for a, b in json.loads(poly)])


_TILE_COLS = ("row, faiss_id, tile_id, grid_i, grid_j, easting, northing, xmin, ymin, xmax, ymax, lon, lat, "
              "polygon_wgs84, n_points, n_nonground, source_files, acquisition_date, date_source")


class Store:
    """A store opened read-only (see the module docstring for the layout).

    Thread-safe for concurrent searches, tile look-ups and raster windows (SQLite access is serialised by a lock;
    the raster layer lends each reader its own GDAL handle). ``rasters``: the ``indexer.raster.RasterLayer``, or None
    for a store without rasters. ``info``: the typed manifest (:class:`indexer.manifest.StoreManifest`);
    ``manifest``: the same as the JSON dict it was read from (``info.to_json()``), for callers that pass it on.
    ``occupancy``: the tiles' :class:`model.visibility.PackedOccupancy` (memory-mapped), None for a store without.
    """

    def __init__(self, path: Path, info: StoreManifest, descriptors: np.ndarray, faiss_ids: np.ndarray,
                 index: Any, con: sqlite3.Connection, graph: Any, rasters: Any = None,
                 occupancy: PackedOccupancy | None = None) -> None:
        self.path = path
        self.rasters = rasters
        self.occupancy = occupancy
        self.info = info
        self.manifest: dict[str, Any] = info.to_json()
        self.descriptors = descriptors
        self.faiss_ids = faiss_ids
        self.index = index
        self.graph = graph
        self._con = con
        self._lock = threading.Lock()
        self._coverage: dict[str, Any] | None = None
        self.utm_epsg: int = info.utm_epsg
        self.utm_zone: str = info.utm_zone
        self.city: str = info.city
        self.model_name: str = info.model.name
        self.model_hash: str = info.model.sha256
        self.model_config: dict[str, Any] = dict(info.model.config)
        self.dim: int = info.descriptor_dim
        self.tile_size: float = info.tile_size_m
        self.stride: float = info.stride_m
        self.default_k: int = info.rerank.default_k
        self.k_max: int = info.rerank.k_max

    # -- opening ------------------------------------------------------------------------------------
    @classmethod
    def open(cls, path: str | os.PathLike[str], *, expected_model_hash: str | None = None,
             expected_model_name: str | None = None) -> Store:
        """Open the store at ``path`` read-only and memory-mapped.

        Refuses (``StoreError``) a missing/foreign directory, another format version, an invalid manifest, missing
        or resized files, and, when given, a model hash (sha256 of the weights) or model name that differs from the
        manifest's. Full checksums are not recomputed here (see :func:`verify_store`); file sizes are.
        """
        root = Path(path).resolve()
        info = read_manifest(root)
        _check_model(root, info, expected_model_hash, expected_model_name)
        _check_file_sizes(root, info)
        m = info.counts.tiles
        desc, fids = _open_vectors(root, info)
        occupancy = _open_occupancy(root, info)
        index = _open_faiss(root, info)
        try:
            con = sqlite3.connect(f"{(root / TILES_DB).as_uri()}?mode=ro", uri=True, check_same_thread=False)
            n_db = con.execute("SELECT COUNT(*) FROM tiles").fetchone()[0]
        except sqlite3.Error as exc:
            raise StoreError(f"{root}: unreadable {TILES_DB} ({exc})") from exc
        if n_db != m:
            con.close()
            raise StoreError(f"{root}: {TILES_DB} holds {n_db} tiles, the manifest says {m}")
        graph = None
        if info.graph is not None:
            gdir = root / info.graph.dir
            if not gdir.is_dir():
                con.close()
                raise StoreError(f"{root}: missing the kNN graph directory {gdir.name}/")
            graph = _load_graph(gdir)
        try:
            rasters = _open_rasters(root, info)
        except StoreError:
            con.close()
            raise
        return cls(root, info, desc, fids, index, con, graph, rasters, occupancy)

    def close(self) -> None:
        """Close the SQLite connection and the raster handles (the memory maps go with the object)."""
        with self._lock:
            self._con.close()
        if self.rasters is not None:
            self.rasters.close()

    def raster_window(self, bounds: tuple[float, float, float, float], res: float, band: str = "ndsm") -> Any:
        """``indexer.raster.RasterLayer.window``: a ``model.registration.MapWindow`` of ``band`` over ``bounds``
        (x_min, y_min, x_max, y_max; metres, the store's UTM zone) at ``res`` metres. ``StoreError`` for a store
        without rasters."""
        if self.rasters is None:
            raise StoreError(f"{self.path}: this store has no raster layer (indexed with --raster-res 0 or built"
                             " without ALS points)")
        return self.rasters.window(bounds, res, band)

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __len__(self) -> int:
        return int(self.descriptors.shape[0])

    def __repr__(self) -> str:
        return f"Store({str(self.path)!r}, tiles={len(self)}, model={self.model_name!r}, zone={self.utm_zone})"

    # -- ids ----------------------------------------------------------------------------------------
    def rows_for_faiss_ids(self, ids: np.ndarray) -> np.ndarray:
        """Rows (int64, same shape) of FAISS ids; -1 for -1 or unknown ids."""
        ids = np.asarray(ids, dtype=np.int64)
        if len(self) == 0:
            return np.full(ids.shape, -1, dtype=np.int64)
        pos = np.searchsorted(self.faiss_ids, ids)
        pos_c = np.clip(pos, 0, len(self) - 1)
        ok = (ids >= 0) & (np.asarray(self.faiss_ids)[pos_c] == ids)
        return np.where(ok, pos_c, -1).astype(np.int64)

    # -- search -------------------------------------------------------------------------------------
    def search(self, query: np.ndarray, n: int, *, rows_allowed: np.ndarray | None = None,
               normalised: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """First-stage retrieval.

        ``query``: (Q, C) or (C,) float32 (L2-normalised here). Returns ``(distances, rows)``, both (Q, n):
        cosine distance ``1 - cos`` (float32, ascending) and descriptor rows (int64); when fewer than ``n``
        candidates exist, rows are padded with -1 and distances with +inf. ``rows_allowed`` restricts the search
        to those rows (a geo filter, see :meth:`rows_within`): at most :data:`EXACT_FILTER_MAX_ROWS` rows are
        scored exactly with numpy over ``descriptors.npy``, more through FAISS with an ``IDSelectorBatch``.
        With IVF-PQ the first :data:`REFINE_FACTOR` ``· n`` candidates of the codes are re-ranked by exact cosine
        (:func:`exact_rerank`), so every distance returned is exact; a larger ``n`` re-ranks a longer list, so
        ``search(q, 1)`` can differ from the first of ``search(q, 100)``. ``normalised``: the (M, C) L2-normalised
        descriptors, when the caller holds them (``indexer.localizer.StoreDatabase``), scored instead of rows
        read from ``descriptors.npy``. Ties are broken by row.
        """
        import faiss

        q = np.atleast_2d(np.asarray(query, dtype=np.float32))
        if q.shape[1] != self.dim:
            raise ValueError(f"query has {q.shape[1]} dims, the store {self.dim}")
        q = np.ascontiguousarray(q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12), dtype=np.float32)
        nq = q.shape[0]
        n = int(n)
        dist = np.full((nq, max(n, 0)), np.inf, dtype=np.float32)
        rows = np.full((nq, max(n, 0)), -1, dtype=np.int64)
        if n <= 0 or len(self) == 0:
            return dist, rows
        exact_rows = self.descriptors if normalised is None else normalised
        if rows_allowed is not None:
            allowed = np.unique(np.asarray(rows_allowed, dtype=np.int64).ravel())
            allowed = allowed[(allowed >= 0) & (allowed < len(self))]
            if allowed.size == 0:
                return dist, rows
            if allowed.size <= EXACT_FILTER_MAX_ROWS:
                return exact_rerank(exact_rows, q, allowed, n, normalised=normalised is not None)
            sel = faiss.IDSelectorBatch(np.ascontiguousarray(np.asarray(self.faiss_ids)[allowed]))
            if self.info.index.type == "ivfpq":
                params: Any = faiss.SearchParametersIVF(
                    sel=sel, nprobe=search_nprobe(self.info.index.nlist, self.info.index.nprobe))
            else:
                params = faiss.SearchParameters(sel=sel)
        else:
            params = None
        if self.info.index.type == "ivfpq":
            wide = min(len(self), max(n, min(n * REFINE_FACTOR, REFINE_MAX_CANDIDATES)))
            _, ids = self.index.search(q, wide, params=params)
            return exact_rerank(exact_rows, q, self.rows_for_faiss_ids(ids), n, normalised=normalised is not None)
        sims, ids = self.index.search(q, n, params=params)
        r = self.rows_for_faiss_ids(ids)
        valid = r >= 0
        dist = np.where(valid, 1.0 - sims, np.inf).astype(np.float32)
        return dist, r

    def search_within(self, query: np.ndarray, n: int, lon: float, lat: float, radius_m: float
                      ) -> tuple[np.ndarray, np.ndarray]:
        """Geo-filtered search: :meth:`search` restricted to :meth:`rows_within` ``(lon, lat, radius_m)``."""
        return self.search(query, n, rows_allowed=self.rows_within(lon, lat, radius_m))

    # -- geography ----------------------------------------------------------------------------------
    def _query(self, sql: str, params: Iterable[Any] = ()) -> list[tuple[Any, ...]]:
        with self._lock:
            return self._con.execute(sql, tuple(params)).fetchall()

    def rows_within(self, lon: float, lat: float, radius_m: float) -> np.ndarray:
        """Rows (sorted int64) of the tiles whose centre lies within ``radius_m`` metres of (lon, lat) (WGS84
        degrees): an R*Tree prefilter on the UTM footprints, then an exact circle test on the UTM centres."""
        from indexer.crs import lonlat_to_utm

        e, n = lonlat_to_utm(np.array([float(lon)]), np.array([float(lat)]), self.utm_epsg)
        e0, n0, r = float(np.asarray(e).ravel()[0]), float(np.asarray(n).ravel()[0]), float(radius_m)
        res = self._query(
            "SELECT t.row, t.easting, t.northing FROM tiles_utm_rtree AS q JOIN tiles AS t ON t.row = q.id"
            " WHERE q.max_x >= ? AND q.min_x <= ? AND q.max_y >= ? AND q.min_y <= ?",
            (e0 - r, e0 + r, n0 - r, n0 + r),
        )
        if not res:
            return np.zeros(0, dtype=np.int64)
        arr = np.array(res, dtype=np.float64)
        keep = (arr[:, 1] - e0) ** 2 + (arr[:, 2] - n0) ** 2 <= r * r
        return np.sort(arr[keep, 0].astype(np.int64))

    def tile(self, tile_id: str) -> TileRecord | None:
        """The tile with this readable id, or None."""
        res = self._query(f"SELECT {_TILE_COLS} FROM tiles WHERE tile_id = ?", (tile_id,))
        return _tile_from_row(res[0]) if res else None

    def tiles_by_rows(self, rows: Iterable[int]) -> list[TileRecord]:
        """Tiles for these rows, in the given order (``IndexError`` for a row outside the store; -1 not allowed)."""
        rl = [int(r) for r in rows]
        for r in rl:
            if not 0 <= r < len(self):
                raise IndexError(f"row {r} outside the store (0..{len(self) - 1})")
        found: dict[int, TileRecord] = {}
        uniq = sorted(set(rl))
        for s in range(0, len(uniq), 500):
            part = uniq[s:s + 500]
            res = self._query(f"SELECT {_TILE_COLS} FROM tiles WHERE row IN ({','.join('?' * len(part))})", part)
            for rr in res:
                t = _tile_from_row(rr)
                found[t.row] = t
        return [found[r] for r in rl]

    def tiles_in_bbox(self, west: float, south: float, east: float, north: float, *, limit: int = 100,
                      offset: int = 0) -> tuple[list[TileRecord], int]:
        """Tiles whose WGS84 footprint intersects the box (degrees), ordered by row; ``(page, total)``."""
        where = (" FROM tiles_wgs84_rtree AS q JOIN tiles AS t ON t.row = q.id"
                 " WHERE q.max_lon >= ? AND q.min_lon <= ? AND q.max_lat >= ? AND q.min_lat <= ?")
        box = (float(west), float(east), float(south), float(north))
        total = int(self._query("SELECT COUNT(*)" + where, box)[0][0])
        cols = ", ".join("t." + c.strip() for c in _TILE_COLS.split(","))
        res = self._query(f"SELECT {cols}{where} ORDER BY t.row LIMIT ? OFFSET ?", box + (int(limit), int(offset)))
        return [_tile_from_row(r) for r in res], total

    def coverage_geojson(self) -> dict[str, Any]:
        """The indexed footprint as a GeoJSON Feature (WGS84): a MultiPolygon of rectangles, one per run of
        consecutive grid columns in each grid row (the union of the tiles' footprints, as overlapping
        rectangles), with the store's bbox and tile count in its properties."""
        if self._coverage is not None:
            return self._coverage
        from indexer.crs import utm_to_lonlat

        res = self._query("SELECT grid_i, grid_j, xmin, ymin, xmax, ymax FROM tiles ORDER BY grid_j, grid_i")
        rects: list[tuple[float, float, float, float]] = []
        run: list[Any] | None = None
        for gi, gj, x0, y0, x1, y1 in res:
            if run is not None and run[0] == gj and run[1] == gi - 1:
                run[1] = gi
                run[4] = x1
            else:
                if run is not None:
                    rects.append((run[2], run[3], run[4], run[5]))
                run = [gj, gi, x0, y0, x1, y1]
        if run is not None:
            rects.append((run[2], run[3], run[4], run[5]))
        polys = []
        all_lon: list[float] = []
        all_lat: list[float] = []
        if rects:
            r = np.array(rects, dtype=np.float64)
            ce = np.stack([r[:, 0], r[:, 2], r[:, 2], r[:, 0], r[:, 0]], axis=1).ravel()
            cn = np.stack([r[:, 1], r[:, 1], r[:, 3], r[:, 3], r[:, 1]], axis=1).ravel()
            lon, lat = utm_to_lonlat(ce, cn, self.utm_epsg)
            lon = np.asarray(lon).reshape(-1, 5)
            lat = np.asarray(lat).reshape(-1, 5)
            for a in range(len(rects)):
                polys.append([[[float(lon[a, q]), float(lat[a, q])] for q in range(5)]])
            all_lon, all_lat = lon.ravel().tolist(), lat.ravel().tolist()
        bbox = [min(all_lon), min(all_lat), max(all_lon), max(all_lat)] if all_lon else None
        feat: dict[str, Any] = {
            "type": "Feature",
            "geometry": {"type": "MultiPolygon", "coordinates": polys},
            "properties": {"city": self.city, "tiles": len(self), "utm_zone": self.utm_zone,
                           "tile_size_m": self.tile_size, "stride_m": self.stride},
        }
        if bbox:
            feat["bbox"] = bbox
        self._coverage = feat
        return feat


# --------------------------------------------------------------------------------------------- verify


@dataclass
class VerifyReport:
    """Result of :func:`verify_store`: ``ok`` and one human-readable line per check (``problems`` the failures)."""

    ok: bool
    lines: list[str]
    problems: list[str]


_Check = Callable[[bool, str], None]
"""``check(ok, msg)``: record one verification line (a failure when ``ok`` is false)."""


def _verify_files(root: Path, files: dict[str, FileEntry], check: _Check) -> None:
    """Size and sha256 of every file the manifest lists, then no unlisted files under ``root``."""
    for rel, ent in sorted(files.items()):
        p = root / rel
        if not p.is_file():
            check(False, f"{rel}: missing")
            continue
        size = p.stat().st_size
        if size != ent.size:
            check(False, f"{rel}: {size} bytes, manifest {ent.size}")
            continue
        digest = sha256_file(p)
        check(digest == ent.sha256, f"{rel}: sha256 {'matches' if digest == ent.sha256 else 'differs'}")
    present = {p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file() and p.name != MANIFEST}
    extra = sorted(present - set(files))
    check(not extra, "no unlisted files" if not extra else f"files not in the manifest: {', '.join(extra)}")


def _verify_descriptors(root: Path, info: StoreManifest, got: dict[str, int | None],
                        check: _Check) -> np.ndarray | None:
    """Check descriptors.npy (dtype, descriptor size) and faiss_ids.npy (strictly increasing), recording their row
    counts in ``got``. Returns the (M,) int64 FAISS ids (memory-mapped), None when unreadable."""
    try:
        desc = np.load(root / DESCRIPTORS, mmap_mode="r")
        got["descriptors.npy rows"] = int(desc.shape[0])
        check(desc.ndim == 2 and desc.shape[1] == info.descriptor_dim and desc.dtype == np.float32,
              f"descriptors.npy {desc.dtype} {desc.shape}, descriptor_dim {info.descriptor_dim}")
        fids = np.load(root / FAISS_IDS, mmap_mode="r")
        got["faiss_ids.npy rows"] = int(fids.shape[0])
        check(bool(np.all(np.diff(fids) > 0)), "faiss ids strictly increasing")
    except (OSError, ValueError) as exc:
        check(False, f"descriptors unreadable: {exc}")
        fids = None
    return fids


def _verify_occupancy(root: Path, info: StoreManifest, got: dict[str, int | None], check: _Check) -> None:
    """Check occupancy.npy against the manifest (when the store has it), recording its rows in ``got``."""
    if info.occupancy is None:
        return
    try:
        got["occupancy.npy rows"] = len(_open_occupancy(root, info) or [])
        check(True, f"{info.occupancy.file}: grid {info.occupancy.shape}, {info.occupancy.bytes_per_tile} bytes per tile")
    except StoreError as exc:
        check(False, str(exc))


def _verify_faiss_index(faiss: Any, root: Path, fids: np.ndarray | None, got: dict[str, int | None],
                        check: _Check) -> None:
    """Read descriptors.faiss with the ``faiss`` module, record its ntotal in ``got`` and compare its ids with
    ``fids`` ((M,) int64, None: skipped)."""
    try:
        index = faiss.read_index(str(root / FAISS_INDEX), faiss.IO_FLAG_READ_ONLY)
        got["descriptors.faiss ntotal"] = int(index.ntotal)
        if fids is not None and hasattr(faiss, "vector_to_array") and hasattr(index, "id_map"):
            idmap = faiss.vector_to_array(index.id_map)
            check(bool(np.array_equal(np.sort(idmap), np.asarray(fids))), "FAISS ids == faiss_ids.npy")
    except RuntimeError as exc:
        check(False, f"{FAISS_INDEX} unreadable: {exc}")


def _verify_sqlite(root: Path, fids: np.ndarray | None, got: dict[str, int | None], check: _Check) -> None:
    """Open tiles.sqlite read-only: record the rows of ``tiles`` and both R*Trees in ``got``, compare its FAISS ids
    with ``fids`` ((M,) int64, None: skipped) and run ``PRAGMA integrity_check``."""
    try:
        con = sqlite3.connect(f"{(root / TILES_DB).resolve().as_uri()}?mode=ro", uri=True)
        try:
            got["tiles.sqlite rows"] = int(con.execute("SELECT COUNT(*) FROM tiles").fetchone()[0])
            got["tiles_utm_rtree rows"] = int(con.execute("SELECT COUNT(*) FROM tiles_utm_rtree").fetchone()[0])
            got["tiles_wgs84_rtree rows"] = int(con.execute("SELECT COUNT(*) FROM tiles_wgs84_rtree").fetchone()[0])
            if fids is not None:
                db_ids = np.array([r[0] for r in con.execute("SELECT faiss_id FROM tiles ORDER BY row")], dtype=np.int64)
                check(bool(np.array_equal(db_ids, np.asarray(fids))), "tiles.sqlite faiss ids == faiss_ids.npy")
            integ = con.execute("PRAGMA integrity_check").fetchone()[0]
            check(integ == "ok", f"tiles.sqlite integrity_check: {integ}")
        finally:
            con.close()
    except sqlite3.Error as exc:
        check(False, f"{TILES_DB} unreadable: {exc}")


def _verify_graph(root: Path, info: StoreManifest, got: dict[str, int | None], check: _Check) -> None:
    """When the manifest has a graph: record its ``counts`` entry and the loaded graph's rows in ``got``."""
    if info.graph is not None:
        got["manifest graph_rows"] = info.counts.graph_rows
        try:
            got["graph rows"] = _graph_rows(_load_graph(root / info.graph.dir))
        except Exception as exc:  # noqa: BLE001 - any failure to load is a verification failure
            check(False, f"graph unreadable: {exc}")


def _verify_rasters(root: Path, info: StoreManifest, check: _Check) -> None:
    """When the manifest has rasters: their EPSG is the store's, every band is in the manifest's ``files``, and
    ``indexer.raster.check_rasters`` passes."""
    sec = info.rasters
    if sec is not None:
        from indexer.raster import check_rasters

        if sec.epsg != info.utm_epsg:
            check(False, f"rasters: EPSG:{sec.epsg} in the manifest, the store is EPSG:{info.utm_epsg}")
        for b, ent in sorted(sec.bands.items()):
            if ent.path not in info.files:
                check(False, f"{ent.path}: raster band {b} not listed in the manifest's files")
        for ok, msg in check_rasters(root, sec.to_json()):
            check(ok, msg)


def _verify_sources(info: StoreManifest, check_sources: bool, check: _Check) -> None:
    """With ``check_sources``, size and sha256 of each source ALS file at its recorded path; always, the number of
    sources listed against ``counts``."""
    if check_sources:
        for src in info.sources:
            sp = Path(src.path)
            if not sp.is_file():
                check(False, f"source {sp}: missing")
                continue
            ok = sp.stat().st_size == src.size_bytes and sha256_file(sp) == src.sha256
            check(ok, f"source {sp}: sha256 {'matches' if ok else 'differs'}")
    n_src = len(info.sources)
    check(n_src == info.counts.sources, f"sources: {n_src} listed, counts say {info.counts.sources}")


def verify_store(path: str | os.PathLike[str], *, check_sources: bool = False) -> VerifyReport:
    """Recompute every file's size and sha256 against the manifest and cross-check the counts: descriptor rows
    == FAISS ntotal == faiss_ids == SQLite rows == R*Tree rows == graph rows == manifest counts. With
    ``check_sources`` also the source ALS files at their recorded paths (a missing one is a failure)."""
    import faiss

    root = Path(path)
    lines: list[str] = []
    problems: list[str] = []

    def check(ok: bool, msg: str) -> None:
        lines.append(("OK    " if ok else "FAIL  ") + msg)
        if not ok:
            problems.append(msg)

    try:
        info = read_manifest(root)
    except StoreError as exc:
        return VerifyReport(False, [f"FAIL  {exc}"], [str(exc)])
    check(True, f"manifest: format {FORMAT_NAME} v{FORMAT_VERSION}, model {info.model.name}")
    _verify_files(root, info.files, check)
    got: dict[str, int | None] = {"manifest tiles": info.counts.tiles,
                                  "manifest descriptors": info.counts.descriptors,
                                  "manifest faiss_ntotal": info.counts.faiss_ntotal}
    fids = _verify_descriptors(root, info, got, check)
    _verify_occupancy(root, info, got, check)
    _verify_faiss_index(faiss, root, fids, got, check)
    _verify_sqlite(root, fids, got, check)
    _verify_graph(root, info, got, check)
    _verify_rasters(root, info, check)
    _verify_sources(info, check_sources, check)
    known = {k: v for k, v in got.items() if v is not None}
    same = len(set(known.values())) == 1
    check(same, "counts agree: " + ", ".join(f"{k}={v}" for k, v in known.items()))
    return VerifyReport(not problems, lines, problems)
