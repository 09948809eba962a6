"""HTTP routes: thin handlers that validate parameters, run the work in the bounded pool and shape JSON.

Conventions: an uploaded scan is in the sensor's local frame — metres, z up, origin at the sensor —
and needs no CRS. Errors are ``{"detail": "..."}`` (mapping in :mod:`service.errors`). No route reads
a filesystem path taken from a request.
"""

from __future__ import annotations

import time
from typing import Any, BinaryIO

from fastapi import APIRouter, Depends, File, HTTPException, Path, Query, Request, Security, UploadFile
from fastapi.responses import JSONResponse, Response
from fastapi.security import APIKeyHeader, HTTPBearer

from indexer.localizer import GeoPrior, LocalizationResult, LocalizeParameterError
from model.contract import MAX_YAW_TTA
from model.errors import InvalidPointCloud
from service.errors import NotReady, UnsupportedMediaType
from service.metrics import CONTENT_TYPE as METRICS_CONTENT_TYPE
from service.pool import WorkPool
from service.schemas import (
    MAX_SCAN_POINTS,
    BatchResponse,
    CoverageResponse,
    ErrorResponse,
    HealthResponse,
    LocalizeResponse,
    ReadyResponse,
    RerankMethod,
    StacItem,
    TileCollection,
)
from service.stac import GEOJSON, tile_item

router = APIRouter()


class GeoJSONResponse(JSONResponse):
    """JSON served as ``application/geo+json``."""

    media_type = GEOJSON


# Documentation of the two ways to present a key; enforcement is in service.auth (before the body is read).
_api_key_header = APIKeyHeader(name="X-API-Key", auto_error=False, description="one of AGLOC_API_KEYS")
_bearer = HTTPBearer(auto_error=False, description="Authorization: Bearer <one of AGLOC_API_KEYS>")
SECURED = [Security(_api_key_header), Security(_bearer)]


def _err(description: str) -> dict[str, Any]:
    return {"model": ErrorResponse, "description": description}


COMMON_ERRORS: dict[int | str, dict[str, Any]] = {
    401: _err("missing or invalid API key (only when AGLOC_API_KEYS is set)"),
    413: _err("request body larger than AGLOC_MAX_UPLOAD_MB"),
    422: _err("invalid parameters"),
    429: _err("over the per-key rate limit (Retry-After; only when AGLOC_RATE_LIMIT_PER_MIN is set)"),
    503: _err("not ready (store/model not loaded) or busy (Retry-After)"),
}
UPLOAD_ERRORS: dict[int | str, dict[str, Any]] = {
    **COMMON_ERRORS,
    413: _err("request body larger than AGLOC_MAX_UPLOAD_MB, or a scan that needs more memory to decode than"
              " AGLOC_PARSE_MEMORY_MB"),
    415: _err("not multipart/form-data, or a file that is not PLY/PCD/LAS/LAZ"),
    422: _err("invalid parameters, or a corrupt, empty, non-finite or too sparse scan, or one whose decoding"
              " overran AGLOC_PARSE_TIMEOUT_S or crashed the decoder"),
}


# -- dependencies -----------------------------------------------------------------------------------
def get_resources(request: Request) -> Any:
    """The loaded store/embedder/localizer; NotReady (503) otherwise — the service never half-serves."""
    res = request.app.state.resources
    if res is None:
        raise NotReady(request.app.state.not_ready)
    return res


def get_pool(request: Request) -> WorkPool:
    """The bounded CPU pool."""
    pool = request.app.state.pool
    if pool is None:
        raise NotReady("worker pool not started")
    return pool


def require_multipart(request: Request) -> None:
    """415 unless the body is ``multipart/form-data``."""
    ctype = request.headers.get("content-type", "")
    if not ctype.lower().startswith("multipart/form-data"):
        raise UnsupportedMediaType(f"expected a multipart/form-data upload, got {ctype or 'no content type'!r}")


def _prior(lat: float | None, lon: float | None, radius_m: float | None) -> GeoPrior | None:
    given = [v is not None for v in (lat, lon, radius_m)]
    if not any(given):
        return None
    if not all(given):
        raise LocalizeParameterError("a prior needs all of prior_lat, prior_lon and prior_radius_m")
    return GeoPrior(lat=float(lat), lon=float(lon), radius_m=float(radius_m))  # type: ignore[arg-type]


def localize_params(
    request: Request,
    top_k: int = Query(10, ge=1, le=100, description="matches returned"),
    rerank: RerankMethod | None = Query(None, description="re-ranking method (default: the one the model card was"
                                        " calibrated with, /readyz default_rerank; er when the card names none)"),
    k: int | None = Query(None, ge=1, le=10000, description="ER's k, the Expanded Reciprocal neighbourhood size (er_k;"
                          " not top_k; default: the store's, and for /localize/batch the calibration's joint_er_k"
                          " when it has one; at most its graph's K_max)"),
    prior_lat: float | None = Query(None, ge=-90, le=90, description="prior latitude, WGS84 degrees"),
    prior_lon: float | None = Query(None, ge=-180, le=180, description="prior longitude, WGS84 degrees"),
    prior_radius_m: float | None = Query(None, gt=0, le=1e6, description="prior radius, metres; up to"
                                         " max_prior_radius_m (500) the pose is registered over the whole circle"),
    verify: bool = Query(True, description="register the scan against the ALS rasters and answer with a metric"
                         " pose; false: retrieval only (the matches in ER order, no pose)"),
    verify_top: int = Query(20, ge=1, le=50, description="matches registered and re-ranked by their fit"),
    yaw_tta: int | None = Query(None, ge=1, le=MAX_YAW_TTA, description="heading test-time augmentation: the scan"
                                " embedded under this many rotations about z (360°/R apart), each tile scored by the"
                                " rotation closest to it; 1 = off (default: AGLOC_YAW_TTA); a model that is not"
                                " heading invariant always gets at least its own (16 for polar_ensemble_oriented,"
                                " which turns by shifting its sectors: one pass); other models embed R copies"),
    res: Any = Depends(get_resources),
) -> dict[str, Any]:
    """The query parameters /localize and /localize/batch share, checked against the loaded store."""
    prior = _prior(prior_lat, prior_lon, prior_radius_m)
    method = None if rerank is None else rerank.value
    res.localizer.check_params(top_k, method, k)  # the HTTP name k is ER's k, er_k in Python
    tta = int(request.app.state.settings.yaw_tta if yaw_tta is None else yaw_tta)
    return {"top_k": top_k, "rerank": method, "er_k": k, "prior": prior, "verify": verify,
            "verify_top": verify_top, "yaw_tta": tta}


SCAN_POINTS_QUERY = Query(0, ge=0, le=MAX_SCAN_POINTS, description="with a pose: also answer up to this many of the"
                          " scan's structure points placed at the pose (pose_points, [lon, lat]); 0 = none")


# -- work run in the pool ----------------------------------------------------------------------------
def _read_upload(fileobj: BinaryIO, name: str) -> tuple[Any, float]:
    """Parse an uploaded file (bytes → PointCloud) in the parse sandbox; returns (cloud, parse ms)."""
    from service.uploads import parse_upload

    t0 = time.perf_counter()
    fileobj.seek(0)
    data = fileobj.read()
    if not data:
        raise InvalidPointCloud(f"{name}: empty upload (0 bytes)")
    cloud = parse_upload(data, name)
    return cloud, (time.perf_counter() - t0) * 1000.0


def _with_parse(result: LocalizationResult, parse_ms: float) -> dict[str, Any]:
    out = result.to_dict()
    timing = {"parse": parse_ms, **result.timing_ms}
    timing["total"] = timing.get("total", 0.0) + parse_ms
    out["timing_ms"] = {k: round(v, 3) for k, v in timing.items()}
    return out


def _add_pose_points(out: dict[str, Any], cloud: Any, scan_points: int) -> dict[str, Any]:
    """``out["pose_points"]``: the scan drawn at its pose (:func:`service.maps.pose_points`), when asked and posed."""
    if scan_points > 0 and out.get("pose") is not None:
        from service.maps import pose_points

        out["pose_points"] = pose_points(cloud.xyz, out["pose"], scan_points)
    return out


def _localize_one(localizer: Any, fileobj: BinaryIO, name: str, params: dict[str, Any],
                  scan_points: int = 0) -> dict[str, Any]:
    cloud, parse_ms = _read_upload(fileobj, name)
    return _add_pose_points(_with_parse(localizer.localize(cloud, name=name, **params), parse_ms), cloud, scan_points)


def _localize_many(localizer: Any, uploads: list[tuple[BinaryIO, str]], params: dict[str, Any],
                   scan_points: int = 0) -> dict[str, Any]:
    t0 = time.perf_counter()
    names = [f"files[{i}] ({n})" for i, (_, n) in enumerate(uploads)]
    clouds, parse = [], []
    for (fileobj, _), label in zip(uploads, names, strict=True):
        cloud, ms = _read_upload(fileobj, label)
        clouds.append(cloud)
        parse.append(ms)
    results = localizer.localize_batch(clouds, names=names, **params)
    out = [_add_pose_points(_with_parse(r, ms), c, scan_points) for r, ms, c in zip(results, parse, clouds, strict=True)]
    total = (time.perf_counter() - t0) * 1000.0
    return {"results": out, "timing_ms": {"parse": round(sum(parse), 3), "total": round(total, 3), "per_scan": round(total / max(1, len(out)), 3)}}


# -- localisation --------------------------------------------------------------------------------------
@router.post(
    "/localize",
    response_model=LocalizeResponse,
    responses=UPLOAD_ERRORS,
    dependencies=[*SECURED, Depends(require_multipart)],
    summary="Localise one ground scan",
    tags=["localize"],
)
async def localize(
    request: Request,
    file: UploadFile = File(
        ..., description="ground scan: PLY (ASCII/binary), PCD or LAS/LAZ in the sensor's local frame (m, z up, origin at the sensor)"
    ),
    params: dict[str, Any] = Depends(localize_params),
    scan_points: int = SCAN_POINTS_QUERY,
    res: Any = Depends(get_resources),
    pool: WorkPool = Depends(get_pool),
) -> dict[str, Any]:
    """Embed an uploaded scan, search the store (optionally inside a prior circle), re-rank, register the
    full-resolution scan against the store's ALS rasters around the best matches (``verify``) and answer
    with the metric ``pose`` (easting, northing, heading, calibrated radius, verified) and the matches
    re-ranked by their fit. ``distance``: d_final for ER, the re-ranker's own distance for a baseline,
    the cosine distance for ``none``."""
    out = await pool.run(_localize_one, res.localizer, file.file, file.filename or "upload", params, scan_points)
    request.app.state.metrics.observe_stages("/localize", out["timing_ms"])
    return out


@router.post(
    "/localize/batch",
    response_model=BatchResponse,
    responses=UPLOAD_ERRORS,
    dependencies=[*SECURED, Depends(require_multipart)],
    summary="Localise several scans, re-ranked jointly",
    tags=["localize"],
)
async def localize_batch(
    request: Request,
    files: list[UploadFile] = File(..., description="ground scans (same formats and frame as /localize)"),
    params: dict[str, Any] = Depends(localize_params),
    scan_points: int = SCAN_POINTS_QUERY,
    res: Any = Depends(get_resources),
    pool: WorkPool = Depends(get_pool),
) -> dict[str, Any]:
    """ER re-ranks the batch jointly (S = all queries ∪ database); ``results`` in upload order, each shaped
    like a ``/localize`` answer (shared stages split evenly). At most AGLOC_MAX_BATCH_FILES files."""
    limit = request.app.state.settings.max_batch_files
    if len(files) > limit:
        raise LocalizeParameterError(f"{len(files)} files; at most {limit} per batch (AGLOC_MAX_BATCH_FILES)")
    uploads = [(f.file, f.filename or "upload") for f in files]
    out = await pool.run(_localize_many, res.localizer, uploads, params, scan_points)
    for r in out["results"]:
        request.app.state.metrics.observe_stages("/localize/batch", r["timing_ms"])
    return out


# -- tiles and coverage -----------------------------------------------------------------------------
@router.get(
    "/tiles/{tile_id}",
    response_model=StacItem,
    response_class=GeoJSONResponse,
    responses={**COMMON_ERRORS, 404: _err("unknown tile id")},
    dependencies=SECURED,
    summary="A tile as a STAC Item",
    tags=["tiles"],
)
def get_tile(
    request: Request,
    tile_id: str = Path(..., min_length=1, max_length=200, description="e.g. calgary-11N-702150-5662311"),
    res: Any = Depends(get_resources),
) -> GeoJSONResponse:
    """The tile's WGS84 footprint, UTM bbox (``proj:code``, ``proj:bbox``), centre, counts, sources and date."""
    tile = res.store.tile(tile_id)
    if tile is None:
        raise HTTPException(404, f"no tile {tile_id!r} in this store")
    st = res.store
    return GeoJSONResponse(tile_item(tile, epsg=st.utm_epsg, utm_zone=st.utm_zone, city=st.city, base_url=str(request.base_url)))


def _parse_bbox(bbox: str | None) -> tuple[float, float, float, float]:
    if bbox is None:
        return (-180.0, -90.0, 180.0, 90.0)
    try:
        w, s, e, n = (float(v) for v in bbox.split(","))
    except ValueError:
        raise LocalizeParameterError(f"bbox must be four numbers west,south,east,north; got {bbox!r}") from None
    if not (-180 <= w <= e <= 180 and -90 <= s <= n <= 90):
        raise LocalizeParameterError(f"bbox {bbox!r} is not west<=east in [-180,180], south<=north in [-90,90]")
    return w, s, e, n


@router.get(
    "/tiles",
    response_model=TileCollection,
    response_class=GeoJSONResponse,
    responses=COMMON_ERRORS,
    dependencies=SECURED,
    summary="Tiles intersecting a WGS84 bbox (paged)",
    tags=["tiles"],
)
def list_tiles(
    request: Request,
    bbox: str | None = Query(None, description="west,south,east,north in WGS84 degrees; default: everything"),
    limit: int = Query(100, ge=1, le=1000),
    offset: int = Query(0, ge=0, le=10_000_000),
    res: Any = Depends(get_resources),
) -> GeoJSONResponse:
    """A FeatureCollection of STAC Items with ``numberMatched``/``numberReturned`` and a ``next`` link."""
    w, s, e, n = _parse_bbox(bbox)
    st = res.store
    tiles, total = st.tiles_in_bbox(w, s, e, n, limit=limit, offset=offset)
    base = str(request.base_url)
    feats = [tile_item(t, epsg=st.utm_epsg, utm_zone=st.utm_zone, city=st.city, base_url=base) for t in tiles]
    box = f"{w},{s},{e},{n}"
    links = [{"rel": "self", "href": f"{base.rstrip('/')}/tiles?bbox={box}&limit={limit}&offset={offset}", "type": GEOJSON}]
    if offset + len(feats) < total:
        links.append({"rel": "next", "href": f"{base.rstrip('/')}/tiles?bbox={box}&limit={limit}&offset={offset + limit}", "type": GEOJSON})
    return GeoJSONResponse({"type": "FeatureCollection", "features": feats, "numberMatched": total, "numberReturned": len(feats), "links": links})


@router.get(
    "/coverage",
    response_model=CoverageResponse,
    response_class=GeoJSONResponse,
    responses=COMMON_ERRORS,
    dependencies=SECURED,
    summary="The indexed area (GeoJSON, WGS84)",
    tags=["tiles"],
)
def coverage(res: Any = Depends(get_resources)) -> GeoJSONResponse:
    """The union of the tile footprints, with the store's city, model, tile count, tile size, stride and UTM zone."""
    st = res.store
    feat = dict(st.coverage_geojson())
    props = dict(feat.get("properties") or {})
    props.update(
        city=st.city, model=st.model_name, model_hash=st.model_hash, tile_count=len(st),
        tile_size_m=st.tile_size, stride_m=st.stride, utm_zone=st.utm_zone, epsg=st.utm_epsg,
    )
    feat["properties"] = props
    return GeoJSONResponse(feat)


# -- operations -----------------------------------------------------------------------------------------
@router.get("/healthz", response_model=HealthResponse, summary="The process is up", tags=["ops"])
async def healthz() -> dict[str, str]:
    """Always 200 while the process answers (no auth)."""
    return {"status": "ok"}


@router.get(
    "/readyz",
    response_model=ReadyResponse,
    responses={503: _err("store or model not loaded, with the reason")},
    summary="Store and model loaded",
    tags=["ops"],
)
async def readyz(request: Request) -> dict[str, Any]:
    """200 when the store (or every shard of a catalog) and the model are loaded; 503 with the reason otherwise
    (no auth)."""
    res = get_resources(request)
    return {
        "status": "ready",
        "store": res.store.path.name,
        "city": res.store.city,
        "tiles": len(res.store),
        "model": res.store.model_name,
        "model_hash": res.store.model_hash,
        "rerankers": res.localizer.available_rerankers(),
        "default_rerank": res.localizer.default_rerank(),
        "shards": res.store.shard_status() if hasattr(res.store, "shard_status") else None,
    }


@router.get(
    "/metrics",
    response_class=Response,
    responses={200: {"content": {METRICS_CONTENT_TYPE: {"schema": {"type": "string"}}}, "description": "Prometheus text format"}, 401: COMMON_ERRORS[401]},
    dependencies=SECURED,
    summary="Prometheus metrics",
    tags=["ops"],
)
async def metrics(request: Request) -> Response:
    """Request counts and latencies per endpoint and status; localisation stage times."""
    return Response(request.app.state.metrics.render(), media_type=METRICS_CONTENT_TYPE)
