"""The store manifest (``STORE/manifest.json``) as a typed, versioned model: :class:`StoreManifest`.

The writer is :func:`indexer.store.build_store`, the reader :func:`indexer.store.read_manifest` (which checks
``format`` and ``format_version`` first, so an old store gets the message that says how to rebuild it). The JSON is
:meth:`StoreManifest.dumps`: ``json.dumps(indent=2, sort_keys=True)`` of the fields as given, so the manifests
written before this model are read and written back byte for byte.

Fields (lengths in metres, the store's UTM zone): see :class:`StoreManifest` and its sections. Unknown and missing
fields: :data:`FORMAT_VERSION` fixes the fields, so a manifest with a missing field, or with a field that this
version does not know, is refused (:class:`indexer.store.StoreError` naming the field) rather than half read. Open
by design, and kept as given: the ``extra`` section (the known keys typed, any other kept), ``model.config`` (the
network's own configuration) and ``rasters.params`` (the raster builder's parameters). Optional fields of a
section (the IVF-PQ parameters of ``index``, the optional keys of a source record) are written only when given.
"""

from __future__ import annotations

import json
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

FORMAT_NAME = "agloc-store"
FORMAT_VERSION = 2
"""Bumped on any incompatible change of the layout; :meth:`indexer.store.Store.open` refuses other versions
(2: rasters/)."""


class _Section(BaseModel):
    """A manifest section: frozen, unknown keys refused."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    def to_json(self) -> dict[str, Any]:
        """The section as written: the fields given (unset optional fields left out), as JSON-ready values."""
        return self.model_dump(exclude_unset=True)


class ModelSection(_Section):
    """The model that produced the descriptors (:class:`indexer.store.ModelInfo`)."""

    name: str = Field(description="the model's name (e.g. 'small')")
    config: dict[str, Any] = Field(description="the network's configuration, JSON as the embedder gives it")
    sha256: str = Field(description="sha256 of the weights (what Store.open(expected_model_hash=...) compares)")
    descriptor_dim: int = Field(ge=0, description="descriptor size C")
    source: str | None = Field(description="what --model was given (shipped name or weights path); None: unknown")


class Counts(_Section):
    """Row counts that ``agloc verify`` cross-checks."""

    tiles: int = Field(ge=0)
    descriptors: int = Field(ge=0)
    faiss_ntotal: int = Field(ge=0)
    graph_rows: int = Field(ge=0, description="rows of the kNN graph (0 without one)")
    sources: int = Field(ge=0, description="source files listed")


class IndexSection(_Section):
    """The FAISS first-stage index: ``flat`` (exact) or ``ivfpq`` (with its parameters)."""

    type: Literal["flat", "ivfpq"]
    metric: Literal["inner_product"]
    nlist: int | None = Field(None, ge=1, description="IVF lists (ivfpq only)")
    m: int | None = Field(None, ge=1, description="PQ sub-quantisers (ivfpq only)")
    nbits: int | None = Field(None, ge=1, description="bits per PQ code (ivfpq only)")
    nprobe: int | None = Field(None, ge=1, description="IVF lists visited per search (ivfpq only)")


class GraphSection(_Section):
    """The database kNN graph (``graph/``) for ER re-ranking."""

    dir: str = Field(description="directory, relative to the store")
    k_max: int = Field(ge=1, description="neighbours stored per row")
    k_default: int = Field(ge=1, description="the ER neighbourhood by default")
    rows: int = Field(ge=0, description="database rows covered")


class RerankSection(_Section):
    """ER parameters the service uses by default (``k_max`` 0: no graph)."""

    default_k: int = Field(ge=0)
    k_max: int = Field(ge=0)


class RasterBand(_Section):
    """One band of the raster layer (``indexer.raster``)."""

    path: str = Field(description="the COG, relative to the store")
    resampling: str = Field(description="resampling of its overviews")
    units: str


class RasterSection(_Section):
    """The DTM/DSM/nDSM layer (``indexer.raster.RasterLayer.section``): a north-up grid of ``res`` m cells."""

    dir: str = Field(description="directory, relative to the store")
    res: float = Field(gt=0, description="cell size, m")
    epsg: int = Field(description="the rasters' CRS (the store's UTM zone)")
    bands: dict[str, RasterBand]
    bounds: list[float] = Field(min_length=4, max_length=4, description="xmin, ymin, xmax, ymax, m")
    width: int = Field(ge=0, description="cells")
    height: int = Field(ge=0, description="cells")
    transform: list[float] = Field(min_length=6, max_length=6, description="GDAL geotransform")
    block: int = Field(ge=1, description="COG tile edge, cells")
    overviews: list[int]
    params: dict[str, Any] = Field(description="the raster builder's parameters, as recorded in the COGs")


class OccupancySection(_Section):
    """``occupancy.npy``: each tile's polar occupancy on the grid of the network that embedded it (the partial-view
    stage, ``model.visibility``), bit-packed (``model.visibility.pack``) in row order."""

    file: str = Field(description="file, relative to the store")
    rings: int = Field(ge=1)
    sectors: int = Field(ge=1)
    heights_m: list[float] = Field(min_length=1, description="channel thresholds above the tile's ground, m")
    bytes_per_tile: int = Field(ge=1)

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(C, rings, sectors)`` of one tile's occupancy."""
        return len(self.heights_m), self.rings, self.sectors


class SourceRecord(_Section):
    """One source ALS file (``indexer.index_plan.SourceFile.record``); path, size and sha256 are required (``agloc
    verify --sources`` checks them), the rest is written when given."""

    path: str
    size_bytes: int = Field(ge=0)
    sha256: str
    name: str | None = None
    crs_name: str | None = None
    point_count: int | None = Field(None, ge=0)
    utm_bounds: list[float] | None = Field(None, min_length=4, max_length=4, description="xmin, ymin, xmax, ymax, m")
    creation_date: str | None = None
    gps_time_type: str | None = None
    acquisition_date: str | None = None
    date_source: str | None = None


class SkippedSource(_Section):
    """An input left out as unreadable (``agloc index --skip-bad-files``)."""

    path: str
    name: str
    reason: str


class FileEntry(_Section):
    """Size and sha256 of one store file."""

    size: int = Field(ge=0, description="bytes")
    sha256: str


class ManifestExtra(BaseModel):
    """The open ``extra`` section: the keys this agloc writes or reads, typed (each written only when given), and
    any other key kept as given. ``ground``/``edge_policy``/``crs``/``batch_size``: the ``agloc index`` options an
    append must share; ``shard_of``/``block``/``block_m``: a shard's origin (``agloc catalog split``);
    ``calibration``: estimate calibration (``model.estimate.Calibration``)."""

    model_config = ConfigDict(extra="allow", frozen=True)

    ground: str | None = None
    edge_policy: str | None = None
    crs: str | None = None
    batch_size: int | None = None
    shard_of: str | None = Field(None, description="the store this shard was cut from")
    block: list[int] | None = Field(None, min_length=2, max_length=2, description="block indices (bx, by)")
    block_m: float | None = Field(None, gt=0, description="block edge, m")
    calibration: dict[str, Any] | None = None

    def given(self, key: str) -> bool:
        """Whether the manifest records ``key`` (as opposed to the field's default)."""
        return key in self.model_fields_set or key in (self.model_extra or {})

    def to_json(self) -> dict[str, Any]:
        """The section as written: the keys given, as JSON-ready values."""
        return self.model_dump(exclude_unset=True)


class StoreManifest(_Section):
    """``manifest.json`` of a store of format :data:`FORMAT_NAME` version :data:`FORMAT_VERSION` (the module
    docstring says what is refused). ``graph``/``rasters`` are None for a store without them; ``occupancy`` is
    written only for a store that has it (indexed by a network that reads the polar occupancy)."""

    format: Literal["agloc-store"]
    format_version: Literal[2]
    created_utc: str = Field(description="ISO 8601 UTC, second resolution")
    model: ModelSection
    descriptor_dim: int = Field(ge=0, description="descriptor size C")
    city: str
    utm_epsg: int
    utm_zone: str = Field(description="e.g. '11N'")
    tile_size_m: float = Field(gt=0, description="tile edge, m")
    stride_m: float = Field(gt=0, description="grid stride, m")
    min_points: int = Field(ge=0, description="minimum non-ground points per tile")
    counts: Counts
    index: IndexSection
    graph: GraphSection | None
    rasters: RasterSection | None
    occupancy: OccupancySection | None = None
    rerank: RerankSection
    sources: list[SourceRecord]
    skipped_sources: list[SkippedSource]
    extra: ManifestExtra
    files: dict[str, FileEntry] = Field(description="every other file of the store, by relative path")

    def dumps(self) -> str:
        """The text of ``manifest.json``."""
        return json.dumps(self.to_json(), indent=2, sort_keys=True) + "\n"


def validation_problems(exc: Any) -> str:
    """A pydantic ``ValidationError`` in one line: ``field.path: message`` per problem."""
    return "; ".join(f"{'.'.join(str(x) for x in e['loc']) or 'manifest'}: {e['msg']}" for e in exc.errors())
