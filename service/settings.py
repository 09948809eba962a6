"""Service settings (pydantic-settings), read from ``AGLOC_*`` environment variables or passed in.

| setting | env | default |
|---|---|---|
| store | ``AGLOC_STORE`` | none (``/readyz`` fails until given); a store or a catalog directory (``collection.json``), or the URL of one in object storage (``s3://...``, pulled into ``cache_dir`` at start) |
| cache_dir | ``AGLOC_CACHE_DIR`` | none = ``$XDG_CACHE_HOME/agloc``, else ``~/.cache/agloc`` (local copies of stores served from a URL) |
| host / port | ``AGLOC_HOST`` / ``AGLOC_PORT`` | ``127.0.0.1`` / ``8000`` |
| max_upload_mb | ``AGLOC_MAX_UPLOAD_MB`` | 200 (MB = 10^6 bytes, on the bytes received) |
| max_batch_files | ``AGLOC_MAX_BATCH_FILES`` | 100 |
| api_keys | ``AGLOC_API_KEYS`` | empty = no auth; comma-separated |
| workers / queue | ``AGLOC_WORKERS`` / ``AGLOC_QUEUE`` | 2 / 8 (CPU jobs running / waiting; more → 503) |
| retry_after_s | ``AGLOC_RETRY_AFTER_S`` | 1 (``Retry-After`` of a 503) |
| model | ``AGLOC_MODEL`` | none = the model the store manifest names |
| shortlist | ``AGLOC_SHORTLIST`` | 100 (rows re-ranked per query) |
| yaw_tta | ``AGLOC_YAW_TTA`` | 1 = off (default ``yaw_tta`` of ``/localize``: rotations of the scan embedded, 1..16) |
| visibility_coverage | ``AGLOC_VISIBILITY_COVERAGE`` | 0.4 (a scan filling fewer of the polar sectors is a partial view, its first matches scored on what it saw; 0 = off) |
| linger_s | ``AGLOC_LINGER_S`` | 5 (seconds spent discarding the rest of an oversized upload) |
| parse_memory_mb | ``AGLOC_PARSE_MEMORY_MB`` | 2048 (address-space cap of an upload-decoding process, MiB) |
| parse_timeout_s | ``AGLOC_PARSE_TIMEOUT_S`` | 20 (wall-clock budget to decode one upload) |
| parse_sandbox | ``AGLOC_PARSE_SANDBOX`` | true (decode uploads in sandbox processes; false = in the server) |
| parse_workers | ``AGLOC_PARSE_WORKERS`` | none = ``workers`` (pre-started decoding processes) |
| rate_limit_per_min | ``AGLOC_RATE_LIMIT_PER_MIN`` | 0 = off (requests per minute per API key, or per client address) |
| rate_limit_burst | ``AGLOC_RATE_LIMIT_BURST`` | 10 (requests allowed at once above the steady rate) |
| cors_origins | ``AGLOC_CORS_ORIGINS`` | empty = no CORS headers; comma-separated origins, ``*`` for any |

The ``agloc localize`` client reads its own two, through :class:`ClientSettings` when it runs:

| setting | env | default |
|---|---|---|
| url | ``AGLOC_URL`` | none = ``service.commands.DEFAULT_URL`` (``http://127.0.0.1:8000``) |
| api_key | ``AGLOC_API_KEY`` | none (no ``X-API-Key`` header) |
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from model.contract import MAX_YAW_TTA
from model.pipeline import QueryConfig


class ServiceSettings(BaseSettings):
    """Settings of the HTTP service; every field can come from ``AGLOC_<NAME>``."""

    model_config = SettingsConfigDict(env_prefix="AGLOC_", extra="ignore")

    store: Path | str | None = Field(None, description="store directory written by `agloc index`, or a catalog of"
                                     " shard stores (`agloc catalog build`/`split`), or the object-store URL of either"
                                     " (`agloc push`; pulled into cache_dir when the service starts)")
    cache_dir: Path | None = Field(None, description="local copies of stores served from a URL (default:"
                                   " indexer.remote.default_cache_dir())")
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    max_upload_mb: float = Field(200.0, gt=0, description="upload size limit in MB (10^6 bytes)")
    max_batch_files: int = Field(100, ge=1)
    api_keys: Annotated[list[str], NoDecode] = Field(default_factory=list)
    workers: int = Field(2, ge=1, description="threads running CPU-bound work")
    queue: int = Field(8, ge=0, description="jobs allowed to wait for a worker before 503")
    retry_after_s: int = Field(1, ge=1)
    model: str | None = Field(None, description="model name or path; default: the store manifest's")
    shortlist: int = Field(100, ge=1, le=10000)
    yaw_tta: int = Field(1, ge=1, le=MAX_YAW_TTA, description="default heading test-time augmentation of /localize: rotations"
                         " of the scan embedded, each tile scored by the best (1 = off; at most"
                         " model.pipeline.MAX_YAW_TTA; a model that needs more gets its own)")
    visibility_coverage: float = Field(QueryConfig.visibility_coverage, ge=0, le=1,
                                       description="scans filling fewer of the polar sectors are partial views, their"
                                       " first matches scored on the sectors they saw (model.visibility; 0 = off)")
    linger_s: float = Field(5.0, ge=0, description="max seconds discarding an oversized upload after 413")
    parse_memory_mb: int = Field(2048, ge=256, description="address-space cap of an upload-decoding process, MiB")
    parse_timeout_s: float = Field(20.0, gt=0, le=3600, description="wall-clock seconds to decode one upload")
    parse_sandbox: bool = Field(True, description="decode uploads in sandbox processes (false: in the server)")
    parse_workers: int | None = Field(None, ge=1, le=64, description="decoding processes; default: workers")
    rate_limit_per_min: float = Field(0.0, ge=0, description="requests per minute per key/client; 0 = off")
    rate_limit_burst: int = Field(10, ge=1, description="requests allowed at once above the steady rate")
    cors_origins: Annotated[list[str], NoDecode] = Field(default_factory=list)

    @field_validator("api_keys", "cors_origins", mode="before")
    @classmethod
    def _split_keys(cls, value: object) -> object:
        """Accept ``"a,b"`` (env form) as well as a list; blanks are dropped."""
        if value is None:
            return []
        if isinstance(value, str):
            return [k.strip() for k in value.split(",") if k.strip()]
        return value

    @property
    def max_upload_bytes(self) -> int:
        """The upload limit in bytes."""
        return int(self.max_upload_mb * 1_000_000)


class ClientSettings(BaseSettings):
    """Settings of the ``agloc localize`` client; ``AGLOC_URL`` and ``AGLOC_API_KEY``, read when it runs."""

    model_config = SettingsConfigDict(env_prefix="AGLOC_", extra="ignore")

    url: str | None = Field(None, description="service URL; none = the client's default")
    api_key: str | None = Field(None, description="sent as X-API-Key")
