"""A sharded store: a catalog of ordinary agloc stores (shards) served as one database.

Layout of a catalog directory (``CATALOG_VERSION`` 1)::

    CATALOG/
      collection.json      a STAC Collection (``"agloc:format": "agloc-catalog"``): the union WGS84 bbox and one
                           bbox per shard (``extent.spatial.bbox``), the model (name, sha256, descriptor size), tile
                           size and stride, the total tile count, and one ``"item"`` link per shard
      graph/               (``graph="global"`` only) the ER kNN graph over all shards' tiles in catalog row order,
                           the format of ``model.rerank.DatabaseGraph.save``; ``agloc:graph`` in the collection
                           holds its k_max, k_default, rows and each file's size and sha256 (null: per-shard graphs)
      items/<shard>.json   a STAC Item per shard: its tiles' WGS84 footprint bbox (``bbox``, ``geometry``), its UTM
                           bbox (``proj:bbox``, metres) and ``proj:code`` (EPSG), ``agloc:tiles``, ``agloc:city``,
                           ``agloc:utm_zone``, ``agloc:manifest_sha256`` (sha256 of the shard's ``manifest.json``)
                           and the asset ``store``: the shard store's directory, relative to the item file
      shards/<shard>/      (written by :func:`split_store` only) the shard stores; any store path works

Each shard is a complete store (``indexer.store``): its own FAISS index, SQLite R*Tree, rasters and ER graph,
servable alone with ``agloc serve SHARD``. :func:`build_catalog` writes a catalog over existing stores
(``agloc catalog build``); :func:`split_store` cuts one store into blocks of ``block_m`` metres anchored at
multiples of ``block_m`` in UTM (by tile centre; ``agloc catalog split``), the same descriptors and raster cells.

Tile ids. A tile id is ``<city>-<zone>-<E>-<N>`` (``indexer.tiling.tile_id``): one per grid cell and city. Shards
that partition the grid never share a cell, so ids stay those of the single store (a client's id still resolves);
:func:`build_catalog` refuses shards that hold the same tile id (overlapping shards, e.g. stores indexed from
overlapping ALS files) instead of namespacing them, because serving two descriptors of one cell would count
that place twice.

Serving (:class:`Catalog`, a drop-in for :class:`indexer.store.Store` behind :class:`indexer.localizer.StoreDatabase`):
global rows are the shards' rows one after the other (shard order of the collection). A search with allowed rows
(a prior) runs only in the shards holding them (:meth:`Catalog.rows_within` asks only the shards whose UTM bbox
meets the circle); a search without one runs in every shard and the shortlists are merged by cosine distance
(ties by global row), so with flat shards the merged shortlist is exactly the single store's. ER re-ranks the
merged shortlist over one database graph, of one of two kinds, chosen when the catalog is built:

* ``graph="shards"`` (default): the block-diagonal union of the shards' own kNN graphs (:func:`union_graph`): each
  tile keeps the neighbours it has in its shard, the query's own neighbourhood is over all shards. Descriptor
  neighbours are not geographic — most of a tile's nearest descriptors lie anywhere in the city — so nearly every
  tile's neighbourhood changes, not only those at shard edges: ER's answers differ from the single store's
  (measured in ``docs/capacity.md``). Costs nothing to build; ``k_max`` is the smallest shard's.
* ``graph="global"``: the exact kNN graph over all shards' descriptors, built once by :func:`build_catalog` (the
  single store's own builder, ``O(M²·C)``: a city, not a country, on one machine) and stored in ``graph/``: ER
  then equals the single store's.

With either graph, ER's threshold test scores the query against every tile of the catalog (one product over the
``(M, C)`` normalised descriptors), as for a single store, prior or not. The registration stage reads a mosaic
of the shards' rasters (:class:`RasterMosaic`: per cell the NaN-ignoring max over the shards that cover it;
cells in two shards are equal when they come from one build).

UTM zones. Shards may lie in different zones (a country across a zone boundary: each shard indexed in its own).
A catalog answers in one frame, the zone holding most of its tiles (:func:`frame_epsg`, ``Catalog.utm_epsg``):
tile records of the other zones come with their centre and footprint bbox converted into it (their ids keep
their own zone and grid), their rasters are read through :class:`ReprojectedLayer`, and a prior is routed to
each shard in the shard's own zone. Positions, poses and tiles are then all in the frame's EPSG, extended UTM
where a shard lies beyond the frame's six degrees. The scale error that brings (pyproj's point scale at 52° N,
``pyproj.Proj("EPSG:32631").get_factors(3 + d, 52).meridional_scale`` d degrees from the central meridian) is
0.17 % three degrees of longitude past the zone's edge (d = 6) and 0.43 % six degrees past (d = 9; 17 and 43 cm
over a 100 m tile), against at most 0.04 % inside the zone; beyond that, serve one catalog per region.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import sqlite3
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from indexer.crs import utm_to_utm, utm_zone_label
from indexer.manifest import StoreManifest
from indexer.store import MANIFEST, Store, StoreError, TileRecord, build_store, read_json, read_manifest
from model.files import sha256_file
from model.visibility import PackedOccupancy

COLLECTION = "collection.json"
ITEMS_DIR = "items"
SHARDS_DIR = "shards"
GRAPH_DIR = "graph"
CATALOG_FORMAT = "agloc-catalog"
CATALOG_VERSION = 1
STAC_VERSION = "1.1.0"
PROJECTION_V2 = "https://stac-extensions.github.io/projection/v2.0.0/schema.json"
DEFAULT_BLOCK_M = 10_000.0
"""Edge of a shard's block (metres, UTM) for :func:`split_store`."""
RASTER_MARGIN_M = 100.0
"""Raster kept around a shard's tile footprints by :func:`split_store` (metres; the grid snaps outward to whole
raster blocks), so the registration's reads near the shard edge see the same cells as the single store."""


class CatalogError(StoreError):
    """A catalog that cannot be built or served; the message is written for a user."""


def is_catalog(path: str | os.PathLike[str]) -> bool:
    """True when ``path`` is a catalog directory (holds ``collection.json``)."""
    return (Path(path) / COLLECTION).is_file()


# --------------------------------------------------------------------------------------------- build


@dataclass(frozen=True)
class ShardInfo:
    """One shard as the collection describes it: ``bbox_wgs84`` (west, south, east, north; degrees) and
    ``bbox_utm`` (xmin, ymin, xmax, ymax; metres) of its tiles' footprints, ``path`` its store directory
    (absolute once read), ``manifest_sha256`` the sha256 of its ``manifest.json``."""

    shard_id: str
    path: Path
    epsg: int
    utm_zone: str
    city: str
    tiles: int
    bbox_wgs84: tuple[float, float, float, float]
    bbox_utm: tuple[float, float, float, float]
    manifest_sha256: str


def _shard_bboxes(store_dir: Path) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(WGS84 bbox, UTM bbox) of a store's tile footprints, from its R*Trees."""
    con = sqlite3.connect(f"{(store_dir / 'tiles.sqlite').resolve().as_uri()}?mode=ro", uri=True)
    try:
        utm = con.execute("SELECT MIN(min_x), MIN(min_y), MAX(max_x), MAX(max_y) FROM tiles_utm_rtree").fetchone()
        geo = con.execute("SELECT MIN(min_lon), MIN(min_lat), MAX(max_lon), MAX(max_lat) FROM tiles_wgs84_rtree"
                          ).fetchone()
    finally:
        con.close()
    if utm[0] is None:
        raise CatalogError(f"{store_dir}: the store holds no tiles")
    return tuple(float(v) for v in geo), tuple(float(v) for v in utm)


def _ids_in(store_dir: Path, box: tuple[float, float, float, float]) -> set[str]:
    """Tile ids of a store whose UTM footprint meets ``box`` (xmin, ymin, xmax, ymax; metres)."""
    con = sqlite3.connect(f"{(store_dir / 'tiles.sqlite').resolve().as_uri()}?mode=ro", uri=True)
    try:
        res = con.execute("SELECT t.tile_id FROM tiles_utm_rtree AS q JOIN tiles AS t ON t.row = q.id WHERE"
                          " q.max_x >= ? AND q.min_x <= ? AND q.max_y >= ? AND q.min_y <= ?",
                          (box[0], box[2], box[1], box[3])).fetchall()
    finally:
        con.close()
    return {r[0] for r in res}


def _shard_id(store_dir: Path, taken: set[str]) -> str:
    """A file-name-safe shard id from the store's directory name, unique in ``taken``."""
    base = re.sub(r"[^A-Za-z0-9._-]+", "-", store_dir.name).strip("-.") or "shard"
    sid, n = base, 2
    while sid in taken:
        sid, n = f"{base}-{n}", n + 1
    return sid


def _shard_item(info: ShardInfo, rel: str, created: str | None) -> dict[str, Any]:
    """The STAC Item of one shard (``rel``: its store directory relative to the catalog)."""
    w, s, e, n = info.bbox_wgs84
    return {
        "type": "Feature", "stac_version": STAC_VERSION, "stac_extensions": [PROJECTION_V2], "id": info.shard_id,
        "collection": None,
        "geometry": {"type": "Polygon", "coordinates": [[[w, s], [e, s], [e, n], [w, n], [w, s]]]},
        "bbox": [w, s, e, n],
        "properties": {
            "datetime": created, "proj:code": f"EPSG:{info.epsg}", "proj:bbox": list(info.bbox_utm),
            "agloc:tiles": info.tiles, "agloc:city": info.city, "agloc:utm_zone": info.utm_zone,
            "agloc:manifest_sha256": info.manifest_sha256,
        },
        "links": [{"rel": "collection", "href": f"../{COLLECTION}", "type": "application/json"}],
        "assets": {
            "store": {"href": rel, "type": "application/x-agloc-store", "roles": ["data"],
                      "title": "agloc store directory (manifest.json, descriptors, FAISS, SQLite, graph, rasters)"},
            "manifest": {"href": f"{rel}/{MANIFEST}", "type": "application/json", "roles": ["metadata"]},
        },
    }


def build_catalog(out_dir: str | os.PathLike[str], stores: Sequence[str | os.PathLike[str]], *,
                  name: str | None = None, description: str | None = None, graph: str = "shards") -> Path:
    """Write ``collection.json`` and ``items/`` into ``out_dir`` (created; an existing catalog there is replaced)
    over the shard ``stores`` (paths recorded relative to the item files) and return ``out_dir``.

    ``graph``: ``"shards"`` (ER over the union of the shards' graphs) or ``"global"`` (build the kNN graph over all
    tiles into ``graph/``, with the k_max / k_default of the first shard's manifest). Refuses (:class:`CatalogError`)
    no stores, a store that is not one, stores of different models, descriptor sizes, tile sizes or strides, an
    empty store, and two shards holding the same tile id.
    """
    out = Path(out_dir)
    if graph not in ("shards", "global"):
        raise CatalogError(f"unknown graph kind {graph!r} (shards, global)")
    if not stores:
        raise CatalogError("a catalog needs at least one shard store")
    out.mkdir(parents=True, exist_ok=True)
    infos: list[ShardInfo] = []
    manifests: list[StoreManifest] = []
    taken: set[str] = set()
    for s in stores:
        root = Path(s).resolve()
        m = read_manifest(root)
        geo, utm = _shard_bboxes(root)
        sid = _shard_id(root, taken)
        taken.add(sid)
        infos.append(ShardInfo(sid, root, m.utm_epsg, m.utm_zone, m.city, m.counts.tiles, geo, utm,
                               sha256_file(root / MANIFEST)))  # type: ignore[arg-type]
        manifests.append(m)
    ref = manifests[0]
    for info, m in zip(infos[1:], manifests[1:], strict=True):
        for a, b, what in ((ref.model.sha256, m.model.sha256, "model weights"),
                           (ref.descriptor_dim, m.descriptor_dim, "descriptor size"),
                           (ref.tile_size_m, m.tile_size_m, "tile size"), (ref.stride_m, m.stride_m, "stride")):
            if a != b:
                raise CatalogError(f"{info.path}: {what} {b!r} differs from {infos[0].path}'s {a!r}; a catalog's"
                                   " shards share one model and grid")
    _check_unique_ids(infos)
    items_dir = out / ITEMS_DIR
    if items_dir.exists():
        shutil.rmtree(items_dir)
    items_dir.mkdir()
    links: list[dict[str, Any]] = [{"rel": "self", "href": f"./{COLLECTION}", "type": "application/json"},
                                   {"rel": "root", "href": f"./{COLLECTION}", "type": "application/json"}]
    for info, m in zip(infos, manifests, strict=True):
        rel = Path(os.path.relpath(info.path, items_dir.resolve())).as_posix()  # STAC: relative to the item
        item = _shard_item(info, rel, m.created_utc)
        item["collection"] = name or out.resolve().name
        (items_dir / f"{info.shard_id}.json").write_text(json.dumps(item, indent=1) + "\n", encoding="utf-8")
        links.append({"rel": "item", "href": f"./{ITEMS_DIR}/{info.shard_id}.json", "type": "application/geo+json",
                      "title": info.shard_id})
    boxes = np.array([i.bbox_wgs84 for i in infos], dtype=np.float64)
    union = [float(boxes[:, 0].min()), float(boxes[:, 1].min()), float(boxes[:, 2].max()), float(boxes[:, 3].max())]
    cities = sorted({i.city for i in infos})
    coll = {
        "type": "Collection", "stac_version": STAC_VERSION, "stac_extensions": [PROJECTION_V2],
        "id": name or out.resolve().name,
        "description": description or f"agloc sharded store: {len(infos)} shard stores of {', '.join(cities)}",
        "license": "other",
        "extent": {"spatial": {"bbox": [union, *[list(i.bbox_wgs84) for i in infos]]},
                   "temporal": {"interval": [[None, None]]}},
        "summaries": {"proj:code": sorted({f"EPSG:{i.epsg}" for i in infos}), "agloc:city": cities},
        "agloc:format": CATALOG_FORMAT, "agloc:format_version": CATALOG_VERSION,
        "agloc:model": {"name": ref.model.name, "sha256": ref.model.sha256, "descriptor_dim": ref.descriptor_dim},
        "agloc:tile_size_m": ref.tile_size_m, "agloc:stride_m": ref.stride_m,
        "agloc:tiles": int(sum(i.tiles for i in infos)),
        "agloc:graph": _build_global_graph(out, infos, ref) if graph == "global" else _no_global_graph(out),
        "links": links,
    }
    tmp = out / (COLLECTION + ".tmp")
    tmp.write_text(json.dumps(coll, indent=1) + "\n", encoding="utf-8")
    os.replace(tmp, out / COLLECTION)
    return out


def _build_global_graph(out: Path, infos: Sequence[ShardInfo], ref: StoreManifest) -> dict[str, Any]:
    """Build the ER kNN graph over every shard's descriptors (catalog row order) into ``out/graph/``; returns the
    collection's ``agloc:graph`` entry."""
    from model.rerank import build_database_graph

    desc = np.concatenate([np.load(i.path / "descriptors.npy", mmap_mode="r") for i in infos]).astype(np.float32)
    m = len(desc)
    k_max = max(1, min(ref.graph.k_max if ref.graph else 64, m - 1))
    k_def = max(1, min(ref.graph.k_default if ref.graph else 30, k_max))
    gdir = out / GRAPH_DIR
    if gdir.exists():
        shutil.rmtree(gdir)
    build_database_graph(desc, k_max=k_max, k_default=k_def).save(gdir)
    files = {p.name: {"size": p.stat().st_size, "sha256": sha256_file(p)} for p in sorted(gdir.iterdir())}
    return {"dir": GRAPH_DIR, "k_max": k_max, "k_default": k_def, "rows": m, "files": files}


def _no_global_graph(out: Path) -> None:
    """Remove a global graph left by an earlier build (the collection's ``agloc:graph`` is null)."""
    if (out / GRAPH_DIR).is_dir():
        shutil.rmtree(out / GRAPH_DIR)


def _load_global_graph(root: Path, entry: dict[str, Any], rows: int) -> Any:
    """The catalog's own graph, its files checked against the collection (size and sha256) and its rows."""
    from model.rerank import DatabaseGraph

    gdir = root / str(entry.get("dir", GRAPH_DIR))
    for name, ent in (entry.get("files") or {}).items():
        p = gdir / name
        if not p.is_file() or p.stat().st_size != int(ent["size"]) or sha256_file(p) != ent["sha256"]:
            raise CatalogError(f"{root}: catalog graph file {p.name} is missing or differs from the collection"
                               " (rebuild it: agloc catalog build --graph global)")
    g = DatabaseGraph.load(gdir, mmap=True)
    if g.n_rows != rows:
        raise CatalogError(f"{root}: the catalog graph covers {g.n_rows} tiles, the shards hold {rows}")
    return g


def _check_unique_ids(infos: Sequence[ShardInfo]) -> None:
    """Refuse two shards (same EPSG, UTM bboxes that meet) that hold the same tile id."""
    for a in range(len(infos)):
        for b in range(a + 1, len(infos)):
            p, q = infos[a], infos[b]
            if p.epsg != q.epsg:
                continue
            box = (max(p.bbox_utm[0], q.bbox_utm[0]), max(p.bbox_utm[1], q.bbox_utm[1]),
                   min(p.bbox_utm[2], q.bbox_utm[2]), min(p.bbox_utm[3], q.bbox_utm[3]))
            if box[0] > box[2] or box[1] > box[3]:
                continue
            both = _ids_in(p.path, box) & _ids_in(q.path, box)
            if both:
                raise CatalogError(f"shards {p.path} and {q.path} both hold tile {sorted(both)[0]} ({len(both)} shared"
                                   " tiles): shards must not overlap (cut one store with `agloc catalog split`, or"
                                   " index disjoint blocks)")


def block_of(easting: np.ndarray, northing: np.ndarray, block_m: float,
             origin: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """``(N, 2)`` int64 block indices of centres (metres UTM) in blocks of ``block_m`` anchored at ``origin``."""
    return np.column_stack([np.floor((np.asarray(easting) - origin[0]) / block_m),
                            np.floor((np.asarray(northing) - origin[1]) / block_m)]).astype(np.int64)


def _crop_rasters(store: Store, extent: tuple[float, float, float, float], out: Path) -> Path:
    """The store's raster cells over ``extent`` (metres UTM, snapped outward to raster blocks) as a new raster
    directory ``out``: every block copied from the store's layer (overviews rebuilt by the same pooling), so cells
    equal the store's."""
    from indexer.raster import RasterParams, build_rasters, memory_source

    layer = store.rasters
    b = layer.bounds
    ext = (max(extent[0], b[0]), max(extent[1], b[1]), min(extent[2], b[2]), min(extent[3], b[3]))
    params = RasterParams().with_values_of(layer)
    # every block lies in the old grid, so none is computed from points: the source is never read
    dummy = memory_source(np.array([[b[0], b[1], 0.0]]))
    build_rasters([dummy], out, utm_epsg=store.utm_epsg, extent=ext, params=params, old=layer,
                  recompute=lambda bx, by: False)
    return out


def split_store(store_dir: str | os.PathLike[str], out_dir: str | os.PathLike[str], *,
                block_m: float = DEFAULT_BLOCK_M, origin: tuple[float, float] = (0.0, 0.0),
                raster_margin_m: float = RASTER_MARGIN_M, graph: str = "shards") -> Path:
    """Cut the store at ``store_dir`` into shard stores, one per block of ``block_m`` metres (anchored at
    ``origin``, UTM metres) holding tile centres, under ``out_dir/shards/``, and write the catalog over them.

    Each shard keeps the store's descriptors, tile records, model, calibration (``extra``), index kind and ER
    parameters; its graph is built over its own tiles; its rasters are the store's cells over its tiles'
    footprints plus ``raster_margin_m``. Blocks are named ``b<bx>_<by>``. ``graph``: see :func:`build_catalog`.
    Returns ``out_dir``.
    """
    out = Path(out_dir)
    if block_m <= 0:
        raise CatalogError(f"block size must be positive, got {block_m}")
    if (out / SHARDS_DIR).exists() and any((out / SHARDS_DIR).iterdir()):
        raise CatalogError(f"{out / SHARDS_DIR}: not empty")
    with Store.open(store_dir) as st:
        m = st.info
        tiles = st.tiles_by_rows(range(len(st)))
        e = np.array([t.easting for t in tiles])
        n = np.array([t.northing for t in tiles])
        blocks = block_of(e, n, block_m, origin)
        keys = sorted({(int(a), int(b)) for a, b in blocks}, key=lambda k: (k[1], k[0]))
        from indexer.store import ModelInfo

        model = ModelInfo(name=m.model.name, config=dict(m.model.config), sha256=m.model.sha256,
                          dim=m.descriptor_dim, source=m.model.source)
        srcs = {s.path: s.to_json() for s in m.sources}
        paths = []
        for bx, by in keys:
            rows = np.flatnonzero((blocks[:, 0] == bx) & (blocks[:, 1] == by))
            sub = [tiles[int(r)] for r in rows]
            shard = out / SHARDS_DIR / f"b{bx}_{by}"
            used = {f for t in sub for f in t.source_files}
            sources = [s for p, s in srcs.items() if p in used or Path(p).name in used]
            raster_dir = None
            if st.rasters is not None:
                fp = np.array([t.footprint_utm for t in sub])
                ext = (float(fp[:, 0].min() - raster_margin_m), float(fp[:, 1].min() - raster_margin_m),
                       float(fp[:, 2].max() + raster_margin_m), float(fp[:, 3].max() + raster_margin_m))
                raster_dir = _crop_rasters(st, ext, out / f".rasters-b{bx}_{by}")
            try:  # the records as read (build_store derives their rows and WGS84 fields anew)
                build_store(shard, descriptors=np.asarray(st.descriptors[rows]), tiles=sub,
                            occupancy=None if st.occupancy is None else st.occupancy.take(rows),
                            model=model, city=st.city, utm_epsg=st.utm_epsg, tile_size=st.tile_size,
                            stride=st.stride, min_points=m.min_points, sources=sources, index=m.index.type,
                            k_max=m.graph.k_max if m.graph else 64,
                            default_k=m.graph.k_default if m.graph else 30,
                            extra={**m.extra.to_json(), "shard_of": str(st.path), "block": [bx, by],
                                   "block_m": float(block_m)},
                            created_utc=m.created_utc, rasters=raster_dir)
            finally:
                if raster_dir is not None:
                    shutil.rmtree(raster_dir, ignore_errors=True)
            paths.append(shard)
    return build_catalog(out, paths, name=f"{Path(store_dir).resolve().name}-shards", graph=graph)


# --------------------------------------------------------------------------------------------- read


def read_collection(path: str | os.PathLike[str]) -> tuple[dict[str, Any], list[ShardInfo]]:
    """The collection of the catalog at ``path`` and its shards (store paths made absolute), format checked."""
    root = Path(path)
    cp = root / COLLECTION
    if not cp.is_file():
        raise CatalogError(f"{root}: not an agloc catalog (no {COLLECTION})")
    coll = read_json(cp, "collection", CatalogError)
    if coll.get("agloc:format") != CATALOG_FORMAT or coll.get("agloc:format_version") != CATALOG_VERSION:
        raise CatalogError(f"{cp}: not an {CATALOG_FORMAT} v{CATALOG_VERSION} collection")
    shards = []
    for link in coll.get("links") or []:
        if link.get("rel") != "item":
            continue
        ip = (root / str(link["href"])).resolve()
        item = read_json(ip, "shard item", CatalogError)
        p = item["properties"]
        shards.append(ShardInfo(str(item["id"]), (ip.parent / item["assets"]["store"]["href"]).resolve(),
                                int(str(p["proj:code"]).split(":")[1]), str(p["agloc:utm_zone"]), str(p["agloc:city"]),
                                int(p["agloc:tiles"]), tuple(float(v) for v in item["bbox"]),  # type: ignore[arg-type]
                                tuple(float(v) for v in p["proj:bbox"]), str(p["agloc:manifest_sha256"])))  # type: ignore[arg-type]
    if not shards:
        raise CatalogError(f"{cp}: the collection links no shard items")
    return coll, shards


def union_graph(graphs: Sequence[Any], sizes: Sequence[int]) -> Any:
    """The block-diagonal union of the shards' ER graphs (:class:`model.rerank.DatabaseGraph`): row ``r`` of shard
    ``s`` becomes row ``offset_s + r`` and keeps its own shard's neighbours; ``k_max`` is the smallest shard's and
    ``k_default`` at most that. Neighbour lists are held in memory; the ER per-row sums are computed on first use
    (``DatabaseGraph.state``). None when a shard has no graph."""
    from model.rerank import DatabaseGraph

    if not graphs or any(g is None for g in graphs):
        return None
    kk = min(int(g.neighbors.shape[1]) for g in graphs)
    offs = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    nb = np.concatenate([np.asarray(g.neighbors[:, :kk], np.int64) + o for g, o in zip(graphs, offs, strict=True)])
    sims = np.concatenate([np.asarray(g.sims[:, :kk], np.float32) for g in graphs])
    rep = np.concatenate([np.asarray(g.dup_rep, np.int64) + o for g, o in zip(graphs, offs, strict=True)])
    k_def = min(min(int(g.k_default) for g in graphs), kk)
    return DatabaseGraph(nb.astype(np.int32), sims, rep.astype(np.int32), kk, k_def, int(graphs[0].dim))


def frame_epsg(stores: Sequence[Any]) -> int:
    """The UTM zone (EPSG) a catalog answers in: the zone holding most of its tiles (ties: the lowest code)."""
    tiles: dict[int, int] = {}
    for st in stores:
        tiles[int(st.utm_epsg)] = tiles.get(int(st.utm_epsg), 0) + len(st)
    return min(tiles, key=lambda epsg: (-tiles[epsg], epsg))


class ReprojectedLayer:
    """A shard's raster layer (``indexer.raster.RasterLayer``) read in another UTM zone, the catalog's frame: a
    window's cell takes the value of the layer's cell under the cell's centre (nearest; NaN outside the layer).
    The centres are mapped by an affine fit of the zone-to-zone transform over the window, least squares over a
    5 × 5 grid of exact points. At the 11N/12N boundary it is off by at most 0.1 mm over a 200 m window, 2.6 mm
    over 1 km and 41 mm over 4 km, far below a 0.5 m cell (``tests/test_catalog.py``). Heights are unchanged: both
    zones are of one datum."""

    def __init__(self, layer: Any, src_epsg: int, dst_epsg: int) -> None:
        self.layer, self.src_epsg, self.crs_epsg = layer, int(src_epsg), int(dst_epsg)
        self.res = float(layer.res)
        x0, y0, x1, y1 = layer.bounds
        t = np.linspace(0.0, 1.0, 9)
        ex = np.concatenate([x0 + (x1 - x0) * t, np.full(9, x1), x1 - (x1 - x0) * t, np.full(9, x0)])
        ey = np.concatenate([np.full(9, y0), y0 + (y1 - y0) * t, np.full(9, y1), y1 - (y1 - y0) * t])
        bx, by = utm_to_utm(ex, ey, self.src_epsg, self.crs_epsg)
        self.bounds = (float(bx.min()), float(by.min()), float(bx.max()), float(by.max()))

    def window(self, bounds: tuple[float, float, float, float], res: float, band: str = "ndsm") -> Any:
        """``model.registration.MapWindow`` of ``band`` over ``bounds`` (metres, the frame) at ``res`` metres, on
        the frame's grid of multiples of ``res`` (as ``RasterLayer.window``)."""
        from indexer.raster import snap_window
        from model.registration import MapWindow

        r = float(res)
        wx0, wy0, w, h = snap_window(bounds, r)
        box = (wx0 * r, wy0 * r, (wx0 + w) * r, (wy0 + h) * r)
        cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
        fit = self._affine(box, cx, cy)
        gx, gy = np.meshgrid((wx0 + np.arange(w) + 0.5) * r - cx, (wy0 + h - np.arange(h) - 0.5) * r - cy)
        u = fit[0, 0] * gx + fit[0, 1] * gy + fit[0, 2]
        v = fit[1, 0] * gx + fit[1, 1] * gy + fit[1, 2]
        src = self.layer.window((float(u.min()) - r, float(v.min()) - r, float(u.max()) + r, float(v.max()) + r), r,
                                band)
        col = np.floor((u - src.x_min) / src.res).astype(np.int64)
        row = np.floor((src.y_max - v) / src.res).astype(np.int64)
        sh, sw = src.values.shape
        ok = (col >= 0) & (col < sw) & (row >= 0) & (row < sh)
        values = np.full((h, w), np.nan, np.float32)
        values[ok] = src.values[row[ok], col[ok]]
        return MapWindow(values=values, x_min=wx0 * r, y_max=(wy0 + h) * r, res=r)

    def _affine(self, box: tuple[float, float, float, float], cx: float, cy: float) -> np.ndarray:
        """``(2, 3)``: frame (x − cx, y − cy, 1) → the layer's zone, least squares over a 5 × 5 grid of ``box``."""
        gx, gy = np.meshgrid(np.linspace(box[0], box[2], 5), np.linspace(box[1], box[3], 5))
        u, v = utm_to_utm(gx.ravel(), gy.ravel(), self.crs_epsg, self.src_epsg)
        a = np.column_stack([gx.ravel() - cx, gy.ravel() - cy, np.ones(gx.size)])
        return np.linalg.lstsq(a, np.column_stack([u, v]), rcond=None)[0].T

    def close(self) -> None:
        self.layer.close()


class RasterMosaic:
    """The shards' raster layers read as one (the ``indexer.raster.RasterLayer`` reading API): a window is the
    NaN-ignoring max over the layers whose bounds meet it (cells outside every layer NaN)."""

    def __init__(self, layers: Sequence[Any]) -> None:
        self.layers = list(layers)
        self.res = float(self.layers[0].res)
        self.crs_epsg = int(self.layers[0].crs_epsg)
        b = np.array([ly.bounds for ly in self.layers], dtype=np.float64)
        self.bounds = (float(b[:, 0].min()), float(b[:, 1].min()), float(b[:, 2].max()), float(b[:, 3].max()))

    def window(self, bounds: tuple[float, float, float, float], res: float, band: str = "ndsm") -> Any:
        """``model.registration.MapWindow`` of ``band`` over ``bounds`` (metres UTM) at ``res`` metres."""
        x0, y0, x1, y1 = (float(v) for v in bounds)
        hit = [ly for ly in self.layers
               if ly.bounds[0] < x1 and ly.bounds[2] > x0 and ly.bounds[1] < y1 and ly.bounds[3] > y0]
        win = (hit or self.layers[:1])[0].window(bounds, res, band)
        for ly in hit[1:]:
            win = replace(win, values=np.fmax(win.values, ly.window(bounds, res, band).values))
        return win

    def close(self) -> None:
        """Close every layer."""
        for ly in self.layers:
            ly.close()


@dataclass(frozen=True)
class ShardOccupancy:
    """The shards' :class:`model.visibility.PackedOccupancy` read by global row (``split``:
    :meth:`Catalog._split_rows`)."""

    parts: list[PackedOccupancy]
    split: Callable[[np.ndarray], list[tuple[int, np.ndarray, np.ndarray]]]

    def unpacked(self, rows: np.ndarray) -> np.ndarray:
        """``(L, C, rings, sectors)`` bool of the given global rows."""
        rows = np.asarray(rows, np.int64)
        out = np.zeros((len(rows), *self.parts[0].shape), bool)
        for shard, pos, local in self.split(rows):
            out[pos] = self.parts[shard].unpacked(local)
        return out


class Catalog:
    """A catalog opened read-only: its shards as one store (the :class:`indexer.store.Store` API the localizer
    and the service use), rows ``offset[s] .. offset[s] + len(shard s) - 1`` for shard ``s``.

    Thread-safe as its shard stores are. ``shards``: :class:`ShardInfo` per shard; ``stores``: the opened
    :class:`indexer.store.Store` per shard; ``offsets``: ``(S + 1,)`` int64 first global row of each shard (and
    the total). ``descriptors``: ``(M, C)`` float32 in memory (the shards' in order).
    """

    def __init__(self, path: Path, collection: dict[str, Any], shards: list[ShardInfo], stores: list[Store],
                 graph: Any = None) -> None:
        self.path = path
        self.collection = collection
        self.shards = shards
        self.stores = stores
        sizes = [len(s) for s in stores]
        self.offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        first = stores[0]
        self.manifest: dict[str, Any] = first.manifest
        """The first shard's manifest (model, calibration under ``extra``): shards share one model."""
        self.info: StoreManifest = first.info
        """The same, typed (:class:`indexer.manifest.StoreManifest`)."""
        self.utm_epsg: int = frame_epsg(stores)
        """The frame every answer is in (:func:`frame_epsg`); tiles of other zones are converted into it."""
        self.utm_zone: str = utm_zone_label(self.utm_epsg)
        cities = sorted({s.city for s in stores})
        self.city: str = cities[0] if len(cities) == 1 else "+".join(cities)
        self.model_name: str = first.model_name
        self.model_hash: str = first.model_hash
        self.model_config: dict[str, Any] = first.model_config
        self.dim: int = first.dim
        self.tile_size: float = first.tile_size
        self.stride: float = first.stride
        self.descriptors = np.concatenate([np.asarray(s.descriptors, np.float32) for s in stores]) if stores else \
            np.zeros((0, self.dim), np.float32)
        self.graph = graph if graph is not None else union_graph([s.graph for s in stores], sizes)
        self.graph_kind = "global" if graph is not None else "shards"
        self.k_max: int = int(self.graph.k_max) if self.graph is not None else 0
        self.default_k: int = int(self.graph.k_default) if self.graph is not None else first.default_k
        layers = [s.rasters if s.rasters is None or s.utm_epsg == self.utm_epsg else
                  ReprojectedLayer(s.rasters, s.utm_epsg, self.utm_epsg) for s in stores]
        self.rasters = RasterMosaic(layers) if all(ly is not None for ly in layers) else None
        parts = [s.occupancy for s in stores]
        self.occupancy = ShardOccupancy(parts, self._split_rows) if PackedOccupancy.common_grid(parts) else None
        """The shards' tile occupancy by global row (:class:`ShardOccupancy`), None unless every shard has it."""
        self._coverage: dict[str, Any] | None = None

    # -- opening ------------------------------------------------------------------------------------
    @classmethod
    def open(cls, path: str | os.PathLike[str], *, expected_model_hash: str | None = None) -> Catalog:
        """Open the catalog at ``path``: every shard with :meth:`indexer.store.Store.open` after checking its
        manifest's sha256 against the collection's. Refuses (:class:`CatalogError` / ``StoreError``) a missing or
        changed shard and a model other than ``expected_model_hash``."""
        root = Path(path).resolve()
        coll, shards = read_collection(root)
        stores: list[Store] = []
        try:
            for s in shards:
                mp = s.path / MANIFEST
                if not mp.is_file():
                    raise CatalogError(f"{root}: shard {s.shard_id}: no store at {s.path}")
                if sha256_file(mp) != s.manifest_sha256:
                    raise CatalogError(f"{root}: shard {s.shard_id}: {mp} differs from the one the catalog was built"
                                       " over (rebuild it: agloc catalog build)")
                st = Store.open(s.path, expected_model_hash=expected_model_hash)
                if len(st) != s.tiles:
                    st.close()
                    raise CatalogError(f"{root}: shard {s.shard_id} holds {len(st)} tiles, the catalog says {s.tiles}")
                stores.append(st)
        except BaseException:
            for st in stores:
                st.close()
            raise
        try:
            entry = coll.get("agloc:graph")
            graph = _load_global_graph(root, entry, sum(len(s) for s in stores)) if entry else None
        except BaseException:
            for st in stores:
                st.close()
            raise
        return cls(root, coll, shards, stores, graph)

    def close(self) -> None:
        """Close every shard store."""
        for s in self.stores:
            s.close()

    def __enter__(self) -> Catalog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def __repr__(self) -> str:
        return (f"Catalog({str(self.path)!r}, shards={len(self.stores)}, tiles={len(self)}, "
                f"model={self.model_name!r}, zone={self.utm_zone})")

    def shard_status(self) -> list[dict[str, Any]]:
        """One dict per shard (id, store directory name, city, tiles, EPSG, WGS84 bbox) for ``/readyz``."""
        return [{"id": s.shard_id, "store": st.path.name, "city": st.city, "tiles": len(st), "epsg": st.utm_epsg,
                 "bbox": list(s.bbox_wgs84)} for s, st in zip(self.shards, self.stores, strict=True)]

    # -- rows ---------------------------------------------------------------------------------------
    def _split_rows(self, rows: np.ndarray) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """Global rows → ``[(shard, positions in rows, local rows)]`` for the shards holding any."""
        rows = np.asarray(rows, np.int64)
        shard = np.searchsorted(self.offsets, rows, side="right") - 1
        out = []
        for s in np.unique(shard):
            pos = np.flatnonzero(shard == s)
            out.append((int(s), pos, rows[pos] - self.offsets[s]))
        return out

    def _with_rows(self, tiles: Sequence[TileRecord], s: int) -> list[TileRecord]:
        """Shard ``s``'s records with their global rows, their centres and footprints in the catalog's frame (one
        zone conversion for all of them: per record it costs about 100 times as much)."""
        off, src = int(self.offsets[s]), int(self.stores[s].utm_epsg)
        if src == self.utm_epsg or not tiles:
            return [replace(t, row=int(t.row + off)) for t in tiles]
        e, n = utm_to_utm([t.easting for t in tiles], [t.northing for t in tiles], src, self.utm_epsg)
        b = np.array([t.footprint_utm for t in tiles], dtype=np.float64)  # (K, 4): xmin, ymin, xmax, ymax
        cx, cy = utm_to_utm(b[:, [0, 2, 2, 0]], b[:, [1, 1, 3, 3]], src, self.utm_epsg)  # (K, 4) corners
        return [replace(t, row=int(t.row + off), easting=float(e[i]), northing=float(n[i]),
                        footprint_utm=(float(cx[i].min()), float(cy[i].min()), float(cx[i].max()), float(cy[i].max())))
                for i, t in enumerate(tiles)]

    # -- search -------------------------------------------------------------------------------------
    def search(self, query: np.ndarray, n: int, *, rows_allowed: np.ndarray | None = None,
               normalised: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """First-stage retrieval over the shards (:meth:`indexer.store.Store.search` in each, merged by cosine
        distance, ties by global row). ``rows_allowed`` (global rows): only the shards holding them are searched.
        ``normalised``: the (M, C) normalised descriptors by global row, when the caller holds them (each shard
        scores its slice). Returns ``(distances, rows)``, both ``(Q, n)``, padded with +inf / -1."""
        q = np.atleast_2d(np.asarray(query, dtype=np.float32))
        n = max(int(n), 0)
        if rows_allowed is None:
            parts = [(s, None) for s in range(len(self.stores))]
        else:
            allowed = np.unique(np.asarray(rows_allowed, np.int64).ravel())
            allowed = allowed[(allowed >= 0) & (allowed < len(self))]
            parts = [(s, loc) for s, _, loc in self._split_rows(allowed)]
        dists, rows = [], []
        for s, loc in parts:
            o = int(self.offsets[s])
            own = None if normalised is None else normalised[o : o + len(self.stores[s])]
            d, r = self.stores[s].search(q, n, rows_allowed=loc, normalised=own)
            dists.append(d)
            rows.append(np.where(r >= 0, r + self.offsets[s], -1))
        out_d = np.full((len(q), n), np.inf, np.float32)
        out_r = np.full((len(q), n), -1, np.int64)
        if not parts or n == 0:
            return out_d, out_r
        d_all, r_all = np.concatenate(dists, axis=1), np.concatenate(rows, axis=1)
        for i in range(len(q)):
            key_r = np.where(r_all[i] >= 0, r_all[i], np.iinfo(np.int64).max)
            order = np.lexsort((key_r, d_all[i]))[:n]
            out_d[i, :len(order)] = d_all[i, order]
            out_r[i, :len(order)] = r_all[i, order]
        return out_d, out_r

    # -- geography ----------------------------------------------------------------------------------
    def shards_near(self, lon: float, lat: float, radius_m: float) -> list[int]:
        """Indices of the shards whose UTM footprint bbox meets the circle of ``radius_m`` metres around
        (lon, lat) WGS84 degrees (its bounding square)."""
        from indexer.crs import lonlat_to_utm

        r, out = float(radius_m), []
        for i, s in enumerate(self.shards):  # each shard's bbox is in its own zone
            e, n = lonlat_to_utm(np.array([float(lon)]), np.array([float(lat)]), s.epsg)
            e0, n0 = float(np.ravel(e)[0]), float(np.ravel(n)[0])
            if s.bbox_utm[0] <= e0 + r and s.bbox_utm[2] >= e0 - r and s.bbox_utm[1] <= n0 + r and s.bbox_utm[3] >= n0 - r:
                out.append(i)
        return out

    def rows_within(self, lon: float, lat: float, radius_m: float) -> np.ndarray:
        """Global rows (sorted int64) of the tiles whose centre lies within ``radius_m`` metres of (lon, lat),
        asking only the shards the circle meets (:meth:`shards_near`)."""
        parts = [self.stores[s].rows_within(lon, lat, radius_m) + self.offsets[s]
                 for s in self.shards_near(lon, lat, radius_m)]
        return np.sort(np.concatenate(parts)).astype(np.int64) if parts else np.zeros(0, np.int64)

    def tile(self, tile_id: str) -> TileRecord | None:
        """The tile with this id (global row), or None: asked of the shards whose UTM bbox holds the centre the
        id names (``…-<E>-<N>``), else of every shard."""
        m = re.search(r"-(\d{1,2}[NS])-(\d+)-(\d+)$", tile_id)
        order = list(range(len(self.stores)))
        if m:
            zone, e, n = m.group(1), float(m.group(2)), float(m.group(3))
            near = [i for i, s in enumerate(self.shards) if s.utm_zone == zone
                    and s.bbox_utm[0] - 1 <= e <= s.bbox_utm[2] + 1 and s.bbox_utm[1] - 1 <= n <= s.bbox_utm[3] + 1]
            order = near + [i for i in order if i not in near]
        for s in order:
            t = self.stores[s].tile(tile_id)
            if t is not None:
                return self._with_rows([t], s)[0]
        return None

    def tiles_by_rows(self, rows: Iterable[int]) -> list[TileRecord]:
        """Tiles for these global rows, in the given order (``IndexError`` for a row outside the catalog)."""
        rl = np.array([int(r) for r in rows], dtype=np.int64)
        if len(rl) and (rl.min() < 0 or rl.max() >= len(self)):
            raise IndexError(f"row outside the catalog (0..{len(self) - 1})")
        out: list[TileRecord | None] = [None] * len(rl)
        for s, pos, loc in self._split_rows(rl):
            for p, t in zip(pos.tolist(), self._with_rows(self.stores[s].tiles_by_rows(loc.tolist()), s), strict=True):
                out[p] = t
        return out  # type: ignore[return-value]

    def tiles_in_bbox(self, west: float, south: float, east: float, north: float, *, limit: int = 100,
                      offset: int = 0) -> tuple[list[TileRecord], int]:
        """Tiles whose WGS84 footprint meets the box (degrees), ordered by global row; ``(page, total)``."""
        page: list[TileRecord] = []
        total = 0
        skip, want = int(offset), int(limit)
        for s, (info, st) in enumerate(zip(self.shards, self.stores, strict=True)):
            b = info.bbox_wgs84
            if b[0] > east or b[2] < west or b[1] > north or b[3] < south:
                continue
            _, n = st.tiles_in_bbox(west, south, east, north, limit=0)
            total += n
            if want > len(page) and skip < n:
                got, _ = st.tiles_in_bbox(west, south, east, north, limit=want - len(page), offset=skip)
                page += self._with_rows(got, s)
            skip = max(0, skip - n)
        return page, total

    def coverage_geojson(self) -> dict[str, Any]:
        """The union of the shards' coverage (GeoJSON Feature, WGS84 MultiPolygon) with the catalog's bbox, tile
        and shard counts."""
        if self._coverage is not None:
            return self._coverage
        polys: list[Any] = []
        boxes = []
        for st in self.stores:
            f = st.coverage_geojson()
            polys += f["geometry"]["coordinates"]
            if "bbox" in f:
                boxes.append(f["bbox"])
        feat: dict[str, Any] = {
            "type": "Feature", "geometry": {"type": "MultiPolygon", "coordinates": polys},
            "properties": {"city": self.city, "tiles": len(self), "shards": len(self.stores),
                           "utm_zone": self.utm_zone, "tile_size_m": self.tile_size, "stride_m": self.stride},
        }
        if boxes:
            b = np.array(boxes, dtype=np.float64)
            feat["bbox"] = [float(b[:, 0].min()), float(b[:, 1].min()), float(b[:, 2].max()), float(b[:, 3].max())]
        self._coverage = feat
        return feat

    def raster_window(self, bounds: tuple[float, float, float, float], res: float, band: str = "ndsm") -> Any:
        """:meth:`RasterMosaic.window` (``StoreError`` when a shard has no rasters)."""
        if self.rasters is None:
            raise StoreError(f"{self.path}: a shard of this catalog has no raster layer")
        return self.rasters.window(bounds, res, band)


def open_store_or_catalog(path: str | os.PathLike[str], *, expected_model_hash: str | None = None) -> Store | Catalog:
    """:meth:`Catalog.open` for a catalog directory, else :meth:`indexer.store.Store.open`."""
    if is_catalog(path):
        return Catalog.open(path, expected_model_hash=expected_model_hash)
    return Store.open(path, expected_model_hash=expected_model_hash)


def reference_manifest(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The manifest naming the model to load: the store's, or a catalog's first shard's, as the JSON dict
    (:meth:`indexer.manifest.StoreManifest.to_json`; :func:`indexer.store.read_manifest` gives it typed)."""
    if is_catalog(path):
        _, shards = read_collection(path)
        return read_manifest(shards[0].path).to_json()
    return read_manifest(path).to_json()
