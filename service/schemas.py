"""Pydantic models of the service's JSON answers (they define the OpenAPI schema)."""

from __future__ import annotations

from enum import Enum
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

MAX_SCAN_POINTS = 2000
"""Most points ``/localize?scan_points=`` returns in ``pose_points``."""


class RerankMethod(str, Enum):
    """Re-ranking method: ``er`` (Expanded Reciprocal, default), ``none`` (cosine order), shortlist baselines."""

    er = "er"
    none = "none"
    alpha_qe = "alpha_qe"
    superglobal = "superglobal"


class ErrorResponse(BaseModel):
    """Every error: a message for a person."""

    detail: str = Field(..., examples=["scan.ply: 12 non-ground points; at least 1000 needed"])


class RegistrationOut(BaseModel):
    """The best coarse fit of the scan within a matched tile: the sensor at the tile centre + (dx, dy)."""

    dx: float = Field(..., description="sensor easting minus tile centre easting, metres")
    dy: float = Field(..., description="sensor northing minus tile centre northing, metres")
    yaw_deg: float = Field(..., description="scan x axis, degrees counter-clockwise from east")
    score: float = Field(..., ge=-1, le=1, description="coarse ZNCC of scan structure and ALS edges; the matches"
                         " are re-ranked by it")


class MatchOut(BaseModel):
    """A retrieved tile, best first. distance: d_final for ER, the re-ranker's distance for a baseline,
    the cosine distance 1 - cos for ``none`` (smaller is better)."""

    rank: int = Field(..., ge=1)
    tile_id: str
    distance: float
    initial_rank: int = Field(..., ge=1, description="rank in the first (cosine) search")
    easting: float = Field(..., description="tile centre, metres, UTM")
    northing: float = Field(..., description="tile centre, metres, UTM")
    epsg: int
    utm_zone: str
    lat: float
    lon: float
    registration: RegistrationOut | None = Field(
        None, description="the scan registered against this tile's ALS rasters (only the first verify_top matches)")


class PoseOut(BaseModel):
    """The sensor's metric pose from registering the full-resolution scan to the ALS rasters.

    score: ZNCC in [-1, 1] of the scan's structure cells with the ALS outline band at the pose (0 = no
    better than a random placement); peak_ratio: the best place's coarse ZNCC over that of the best
    other place at least 10 m away, and no more than the same ratio on the 1 m grid when the places were
    compared again there (1 = ambiguous; below 1 when that comparison chose another place). verified: both above thresholds calibrated on a
    held-out synthetic city (model card ``calibration.pose``) so that wrong and out-of-area answers are
    rarely verified, and the scan showed enough structure (``structure_cells``, at least the card's
    ``min_cells``). radius_m / heading_sigma_deg: 90 % of verified held-out answers lie within them;
    for an unverified pose they are the retrieval's radius and 180.
    """

    easting: float = Field(..., description="metres, UTM")
    northing: float = Field(..., description="metres, UTM")
    epsg: int
    lat: float
    lon: float
    heading_deg: float = Field(..., ge=0, lt=360, description="compass heading of the scan's +x axis, degrees"
                               " clockwise from north")
    radius_m: float
    heading_sigma_deg: float
    score: float
    peak_ratio: float
    verified: bool
    mode: str = Field(..., description="'candidates' (registered over the re-ranked matches and the whole map),"
                      " 'shortlist' (a map too large to search whole: registered around the matches only, never"
                      " verified) or 'prior' (over the prior circle)")
    structure_cells: int = Field(..., ge=0, description="the scan's structure cells (0.5 m, 1.5–40 m above its"
                                 " ground) that were registered")


class EstimateOut(BaseModel):
    """Position fused from the top matches: the rank-1 centre refined by the spatially consistent top
    candidates. radius_m: the truth lies within it for 90 % of held-out queries (calibrated by eval).
    confidence in [0, 1]: agreement of the top matches x distance margin, capped at 0.15 when the
    out-of-area test (the scan's distance to its nearest tiles over those tiles' own neighbour distances,
    threshold calibrated by eval) says the scan probably lies outside the indexed area or matches
    nothing; below 0.3 the note says so. On a held-out synthetic city with half of it indexed it flags
    72 % of the scans from outside and 22 % of the correct answers; scans against a wrong city's
    database are flagged far less reliably (README)."""

    easting: float
    northing: float
    epsg: int
    lat: float
    lon: float
    radius_m: float
    confidence: float = Field(..., ge=0, le=1)
    note: str = Field(..., description="the confidence in words")


class QueryOut(BaseModel):
    """Point counts of the uploaded scan."""

    points_read: int
    points_after_ground_removal: int
    points_used: int = Field(..., description="distinct points fed to the network (at most 4096)")


class LocalizeResponse(BaseModel):
    """Answer for one scan. estimate is null only when no tile lies inside the prior circle."""

    matches: list[MatchOut]
    estimate: EstimateOut | None
    pose: PoseOut | None = Field(None, description="metric pose; null with verify=false, without rasters in the"
                                 " store, or when the scan holds too little structure to register")
    query: QueryOut
    timing_ms: dict[str, float] = Field(
        ...,
        description="per stage (ms): parse, preprocess, embed, search, visibility (under rerank=none: a scan that saw"
        " only part of the circle), rerank, estimate, verify, total (= parse + the localisation"
        " stages; the upload's transfer is not included). In a batch, shared stages are split evenly and"
        " batch_total is the whole batch's time",
    )
    rerank: str
    k: int | None = Field(None, description="ER's k used, the Expanded Reciprocal neighbourhood size (er_k)")
    pose_points: list[list[float]] | None = Field(
        None, description="only with scan_points > 0 and a pose: up to scan_points of the scan's structure points"
        " (the cells the registration aligns: 1.5-40 m above the scan's ground, within 60 m) placed at the pose,"
        " as [lon, lat] WGS84 degrees, for drawing the scan over a map")


class BatchResponse(BaseModel):
    """Answers in upload order; ``timing_ms`` of the whole batch."""

    results: list[LocalizeResponse]
    timing_ms: dict[str, float]


class GeoJSONGeometry(BaseModel):
    """A GeoJSON geometry (WGS84 lon/lat)."""

    model_config = ConfigDict(extra="allow")
    type: str
    coordinates: list[Any]


class Link(BaseModel):
    """A STAC / OGC link."""

    rel: str
    href: str
    type: str | None = None


class StacItem(BaseModel):
    """A tile as a STAC Item (GeoJSON Feature), projection extension v2."""

    model_config = ConfigDict(extra="allow")
    type: str = "Feature"
    stac_version: str
    stac_extensions: list[str]
    id: str
    geometry: GeoJSONGeometry
    bbox: list[float]
    properties: dict[str, Any]
    links: list[Link]
    assets: dict[str, Any]


class TileCollection(BaseModel):
    """A page of tiles (GeoJSON FeatureCollection of STAC Items)."""

    type: str = "FeatureCollection"
    features: list[StacItem]
    numberMatched: int
    numberReturned: int
    links: list[Link]


class CoverageResponse(BaseModel):
    """The indexed area (GeoJSON Feature, WGS84) and what the store holds."""

    model_config = ConfigDict(extra="allow")
    type: str = "Feature"
    geometry: GeoJSONGeometry
    bbox: list[float] | None = None
    properties: dict[str, Any]


class HealthResponse(BaseModel):
    """The process is up."""

    status: str = "ok"


class ShardStatus(BaseModel):
    """One shard store of a served catalog."""

    id: str
    store: str
    city: str
    tiles: int
    epsg: int
    bbox: list[float] = Field(..., description="west, south, east, north of its tiles, WGS84 degrees")


class ReadyResponse(BaseModel):
    """Store and model are loaded."""

    status: str = "ready"
    store: str
    city: str
    tiles: int
    model: str
    model_hash: str
    rerankers: list[str]
    default_rerank: str = Field(..., description="the re-ranker of a request that names none: the model card's "
                                "calibration.rerank, else er (when the store has its graph), else none")
    shards: list[ShardStatus] | None = Field(None, description="the shard stores when serving a catalog (null: one store)")
