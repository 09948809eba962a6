"""Pydantic models of the service's JSON answers (they define the OpenAPI schema)."""

from __future__ import annotations

from enum import Enum
from typing import Any

from pydantic import BaseModel, ConfigDict, Field


class RerankMethod(str, Enum):
    """Re-ranking method: ``er`` (Expanded Reciprocal, default), ``none`` (cosine order), shortlist baselines."""

    er = "er"
    none = "none"
    alpha_qe = "alpha_qe"
    superglobal = "superglobal"


class ErrorResponse(BaseModel):
    """Every error: a message for a person."""

    detail: str = Field(..., examples=["scan.ply: 12 non-ground points; at least 1000 needed"])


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
    query: QueryOut
    timing_ms: dict[str, float] = Field(
        ...,
        description="per stage (ms): parse, preprocess, embed, search, rerank, estimate, total (= parse + the"
        " localisation stages; the upload's transfer is not included). In a batch, shared stages are split evenly"
        " and batch_total is the whole batch's time",
    )
    rerank: str
    k: int | None = Field(None, description="ER neighbourhood used")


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


class ReadyResponse(BaseModel):
    """Store and model are loaded."""

    status: str = "ready"
    store: str
    city: str
    tiles: int
    model: str
    model_hash: str
    rerankers: list[str]
