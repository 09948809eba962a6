"""Stage 1 of ``agloc index``: the plan — options, inputs, append checks, the cells to compute, the job's fingerprint.

:func:`plan_job` turns an :class:`IndexConfig` into an :class:`IndexPlan` before anything is written: the input
paths (files, globs, directories) expanded and sorted, each new file decoded once in a sandboxed child
(:func:`probe_inputs`; a corrupt file stops the job naming it, or with ``skip_bad_files`` is left out and listed),
each file's header, checksum, CRS, UTM bounds and date (:func:`describe_sources`), the UTM zone (``utm_zone``, the
store's for an append, else the most common zone of the files' centroids), and for an append
(:func:`open_append_base`, :func:`check_append`) the old store checked against the options and its sources against
their checksums, and the grid cells to (re)compute (:func:`cells_to_compute`: those whose footprint touches a new
file, plus the cells of the grown extent that were not grid candidates before). :func:`job_fingerprint` is what
``job.json`` records and ``--resume`` compares. Nothing here imports the store or the model at import time, so the
worker processes of the later stages can import :class:`SourceFile` cheaply.
"""

from __future__ import annotations

import glob
import os
import sys
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from model.contract import DEFAULT_MODEL, MIN_POINTS, STRIDE_M, TILE_SIZE_M

if TYPE_CHECKING:
    from indexer.manifest import SourceRecord

JOB_FORMAT = 2
"""Part of ``job.json``: bumped when the tile stream's order or the shards' content changes, so ``--resume``
refuses a partial directory written by older code (2: equal-width strips, per-tile GPS dates)."""
LAS_SUFFIXES = (".las", ".laz")
GROUND_CHOICES = ("auto", "classification", "csf", "fast")
Bounds = tuple[float, float, float, float]
"""(xmin, ymin, xmax, ymax), metres UTM."""


class IndexJobError(Exception):
    """A job that cannot run as asked (message for users: existing output, fingerprint mismatch, no inputs)."""


class IndexConfig(BaseModel):
    """Parameters of one indexing job (the ``agloc index`` options; ``inputs``: ALS files, globs or directories of
    them). Lengths in metres; ``raster_res`` is the cell of the raster layer (``indexer.raster``; 0 = no rasters).
    Each new input is first decoded in a sandboxed child (``indexer.sandbox``) with ``probe_memory_mb`` of address
    space and ``probe_timeout_s`` s plus 1 s per MB of file; a file that fails stops the job (``skip_bad_files``
    false) or is skipped and listed in the manifest's ``skipped_sources``. ``engine`` ``"ray"`` runs the tiling,
    preprocessing and embedding on a Ray cluster (``address``; None starts a local one) instead of local worker
    processes, with the same store. ``push_to``: an object-store URL (``indexer.remote``): the store is built at
    ``out`` (then a local work directory) and pushed to the URL once complete; an append first pulls it there."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=False)

    inputs: list[str]
    out: Path
    city: str = "city"
    crs: str | None = None
    utm_zone: str | None = None
    tile_size: float = Field(TILE_SIZE_M, gt=0)
    stride: float = Field(STRIDE_M, gt=0)
    min_points: int = Field(MIN_POINTS, ge=1)
    model: str = DEFAULT_MODEL
    batch_size: int = Field(32, ge=1)
    workers: int = Field(1, ge=1)
    resume: bool = False
    append: bool = False
    ground: Literal["auto", "classification", "csf", "fast"] = "auto"
    index: Literal["auto", "flat", "ivfpq"] = "auto"
    policy: Literal["center", "contained", "intersects"] = "center"
    progress: bool = True
    chunk_size: int = Field(1_000_000, ge=1)
    strip_width: float = Field(1000.0, ge=0)
    raster_res: float = Field(0.5, ge=0)
    skip_bad_files: bool = False
    probe_memory_mb: int = Field(4096, ge=64)
    probe_timeout_s: float = Field(60.0, gt=0)
    engine: Literal["local", "ray"] = "local"
    address: str | None = None
    push_to: str | None = None

    @field_validator("inputs", mode="before")
    @classmethod
    def _paths_as_text(cls, v: Any) -> Any:
        """Accept paths as well as strings."""
        return [os.fspath(p) for p in v] if isinstance(v, (list, tuple)) else v


@dataclass
class SourceFile:
    """One input ALS file: absolute path, header summary, UTM bounds (xmin, ymin, xmax, ymax; metres), dates."""

    path: Path
    size_bytes: int
    sha256: str
    crs_name: str
    point_count: int
    utm_bounds: Bounds
    creation_date: str | None
    gps_time_type: str | None
    acquisition_date: str | None
    date_source: str | None

    def record(self) -> dict[str, Any]:
        """The manifest's entry for this file."""
        d = asdict(self)
        d["path"] = str(self.path)
        d["name"] = self.path.name
        d["utm_bounds"] = [float(v) for v in self.utm_bounds]
        return d

    @classmethod
    def from_record(cls, s: SourceRecord) -> SourceFile:
        """Inverse of :meth:`record` (an append reads the old store's sources back); ``IndexJobError`` when the
        record lacks the CRS, point count or bounds (a store not written by ``agloc index``)."""
        if s.crs_name is None or s.point_count is None or s.utm_bounds is None:
            raise IndexJobError(f"--append: the store's record of {s.path} lacks its CRS, point count or bounds")
        return cls(path=Path(s.path), size_bytes=s.size_bytes, sha256=s.sha256, crs_name=s.crs_name,
                   point_count=s.point_count, utm_bounds=tuple(s.utm_bounds),  # type: ignore[arg-type]
                   creation_date=s.creation_date, gps_time_type=s.gps_time_type,
                   acquisition_date=s.acquisition_date, date_source=s.date_source)


@dataclass
class IndexPlan:
    """Everything the later stages need, decided before anything is written.

    ``sources``: every file of the result (old and new), sorted by path; ``extent``: their union (UTM metres);
    ``tile_extent``: the part to re-tile; ``restrict``: the grid cells ``(i, j)`` to compute (None: all, a fresh
    build); ``old``: the open store being appended to (None for a fresh build); ``bad_files``: the new inputs
    skipped as unreadable; ``skipped_sources``: what the manifest lists as skipped; ``seconds``: time spent
    planning (``probe``, ``read+tile``)."""

    cfg: IndexConfig
    out: Path
    partial: Path
    prev: Path
    model: Any
    er_k: int
    utm_epsg: int
    zone: str
    sources: list[SourceFile]
    new_sources: list[SourceFile]
    extent: Bounds
    tile_extent: Bounds
    restrict: frozenset[tuple[int, int]] | None
    old: Any
    bad_files: list[dict[str, str]]
    skipped_sources: list[dict[str, str]]
    seconds: dict[str, float]

    @property
    def half(self) -> float:
        """Half the tile edge, metres."""
        return self.cfg.tile_size / 2.0

    def fingerprint(self) -> dict[str, Any]:
        """What ``job.json`` records and ``--resume`` compares: inputs with their checksums, parameters, model."""
        return job_fingerprint(self)


# --------------------------------------------------------------------------------------------- inputs


def _las_files_under(d: Path) -> set[Path]:
    return {q.resolve() for q in d.rglob("*") if q.is_file() and q.suffix.lower() in LAS_SUFFIXES}


def expand_inputs(inputs: Sequence[str]) -> list[Path]:
    """Files, globs and directories (searched recursively for .las/.laz/.copc.laz) → sorted unique absolute
    paths. Raises :class:`IndexJobError` when nothing matches."""
    out: set[Path] = set()
    for spec in inputs:
        p = Path(spec)
        if p.is_dir():
            out.update(_las_files_under(p))
        elif p.is_file():
            out.add(p.resolve())
        else:
            hits = [Path(h) for h in glob.glob(spec, recursive=True)]
            if not hits:
                raise IndexJobError(f"{spec}: no such file, directory or matching glob")
            for h in hits:
                if h.is_dir():
                    out.update(_las_files_under(h))
                elif h.is_file():
                    out.add(h.resolve())
    if not out:
        raise IndexJobError("no ALS files (LAS/LAZ/COPC) in the inputs")
    return sorted(out)


def parse_zone_option(zone: str | None) -> int | None:
    """``--utm-zone`` → EPSG code (``indexer.crs.parse_utm_zone``), as an :class:`IndexJobError` when invalid."""
    from indexer.crs import parse_utm_zone

    try:
        return parse_utm_zone(zone)
    except ValueError as exc:
        raise IndexJobError(f"--utm-zone {zone!r}: expected e.g. 11N, 31N, 55S or EPSG:32611") from exc


def touches(fp: Bounds, b: Bounds, pad: float = 1.0) -> bool:
    """Whether a footprint and a file's UTM bounds intersect (bounds padded by ``pad`` m for reprojection
    curvature between the sampled edge points)."""
    return fp[0] <= b[2] + pad and fp[2] >= b[0] - pad and fp[1] <= b[3] + pad and fp[3] >= b[1] - pad


def union(bounds: Sequence[Bounds]) -> Bounds:
    """The bounding box of boxes (metres)."""
    b = np.array(bounds, dtype=np.float64).reshape(-1, 4)
    return (float(b[:, 0].min()), float(b[:, 1].min()), float(b[:, 2].max()), float(b[:, 3].max()))


def _file_utm_bounds(info: Any, crs: Any, utm_epsg: int) -> Bounds:
    """UTM bounds (metres) of a file's header bounds: 3×3 sampled points of its rectangle reprojected."""
    from indexer.crs import to_utm

    xmin, ymin, _, xmax, ymax, _ = info.bounds
    g = np.array([[x, y, 0.0] for x in np.linspace(xmin, xmax, 3) for y in np.linspace(ymin, ymax, 3)])
    u = to_utm(g, crs, utm_epsg)
    return (float(u[:, 0].min()), float(u[:, 1].min()), float(u[:, 0].max()), float(u[:, 1].max()))


def _file_date(info: Any, path: Path) -> tuple[str | None, str | None]:
    """A file's ``(acquisition_date, date_source)``: from its GPS time when adjusted standard, else its header's
    creation date."""
    from indexer.io import las_gps_date

    if info.gps_time_type == "adjusted_standard":
        acq = las_gps_date(path)
        if acq:
            return acq, "gps_time"
    if info.creation_date is not None:
        return info.creation_date.isoformat(), "header_creation_date"
    return None, None


def describe_sources(paths: Sequence[Path], crs: str | None, utm_epsg: int | None, *, progress: bool = False
                     ) -> tuple[list[SourceFile], int]:
    """Header, checksum, CRS, UTM bounds and dates of each file; the UTM zone (given, or the most common zone of
    the files' centroids)."""
    from indexer.crs import resolve_crs, utm_epsg_for_crs_bounds
    from indexer.io import las_info
    from model.files import sha256_file

    infos = []
    for p in paths:
        info = las_info(p)
        infos.append((info, resolve_crs(info.crs, crs, str(p))))
    if utm_epsg is None:  # the zone most files' centroids fall in (ties: the first file's in path order)
        zones = [utm_epsg_for_crs_bounds(c, i.bounds[0], i.bounds[1], i.bounds[3], i.bounds[4]) for i, c in infos]
        cnt = Counter(zones)
        utm_epsg = next(z for z in zones if cnt[z] == max(cnt.values()))
    out = []
    bar = progress_bar(len(paths), "reading", progress, "file")
    for (info, c), p in zip(infos, paths, strict=True):
        bar.update(1)
        acq, src = _file_date(info, p)
        out.append(SourceFile(
            path=p, size_bytes=int(info.size_bytes), sha256=sha256_file(p), crs_name=str(c.name),
            point_count=int(info.point_count), utm_bounds=_file_utm_bounds(info, c, utm_epsg),
            creation_date=info.creation_date.isoformat() if info.creation_date else None,
            gps_time_type=info.gps_time_type, acquisition_date=acq, date_source=src))
    bar.close()
    return out, int(utm_epsg)


def probe_file(path: str) -> int:
    """Decode every point of a LAS/LAZ/COPC file (run in a sandboxed child by :func:`probe_inputs`); returns the
    number of points. Raises ``InvalidPointCloud`` for an unreadable file or a point count that differs from the
    header's."""
    from indexer.io import iter_las_chunks, las_info
    from model.errors import InvalidPointCloud

    info = las_info(path)
    n = 0
    for pc in iter_las_chunks(path, chunk_size=1_000_000, drop_classes=()):
        n += len(pc)
    if n != info.point_count:
        raise InvalidPointCloud(f"{path}: the header says {info.point_count} points, {n} could be decoded")
    return n


def _probe_problem(p: Path, cfg: IndexConfig) -> str | None:
    """Why ``p`` cannot be decoded in the sandbox (None when it can)."""
    import indexer.sandbox as sandbox
    from model.errors import InvalidPointCloud

    timeout = float(cfg.probe_timeout_s) + p.stat().st_size / 1e6
    try:
        sandbox.run_sandboxed(probe_file, str(p), memory_mb=int(cfg.probe_memory_mb), timeout_s=timeout)
    except sandbox.SandboxLimit as exc:
        return f"decoding hit the {exc.kind} limit ({exc})"
    except InvalidPointCloud as exc:
        return str(exc).removeprefix(f"{p}: ")
    except (OSError, RuntimeError) as exc:
        return f"unreadable ({exc})"
    return None


def probe_inputs(paths: Sequence[Path], cfg: IndexConfig) -> tuple[list[Path], list[dict[str, str]]]:
    """Probe each file in a child process with memory and time limits (:func:`probe_file`), so that a corrupt
    file can neither abort (a Rust abort in lazrs) nor hang the job mid-way. Returns ``(good paths, skipped
    [{"path", "name", "reason"}])``; without ``skip_bad_files`` the first bad file raises
    :class:`IndexJobError` naming it and its problem, before anything is written."""
    good: list[Path] = []
    bad: list[dict[str, str]] = []
    bar = progress_bar(len(paths), "checking", cfg.progress, "file")
    for p in paths:
        bar.update(1)
        why = _probe_problem(p, cfg)
        if why is None:
            good.append(p)
            continue
        if not cfg.skip_bad_files:
            bar.close()
            raise IndexJobError(f"{p}: {why}; fix or remove the file, or pass --skip-bad-files to index the others")
        print(f"agloc index: skipping {p}: {why}", file=sys.stderr)
        bad.append({"path": str(p), "name": p.name, "reason": why})
    bar.close()
    return good, bad


# --------------------------------------------------------------------------------------------- append


def check_target(cfg: IndexConfig) -> tuple[Path, Path, Path]:
    """``(STORE, STORE.partial, STORE.prev)`` as absolute paths; raises when the options do not fit what exists."""
    out = Path(cfg.out).resolve()
    if out.exists() and not cfg.append and not cfg.resume:
        raise IndexJobError(f"{out} exists; pass --append to add ALS files to it, or choose another --out")
    if out.exists() and cfg.resume and not cfg.append:
        raise IndexJobError(f"{out} exists and is complete; nothing to resume (use --append to add ALS files)")
    return out, out.with_name(out.name + ".partial"), out.with_name(out.name + ".prev")


def open_append_base(out: Path) -> Any:
    """The store an append adds to (``indexer.store.Store``), its sources checked at their recorded paths against
    their sizes and checksums (tiles touched by new files are re-tiled from all files)."""
    from indexer.store import Store, StoreError
    from model.files import sha256_file

    try:
        old = Store.open(out)
    except StoreError as exc:
        raise IndexJobError(f"--append: {exc}") from exc
    for s in old.info.sources:
        p = Path(s.path)
        if not p.is_file():
            raise IndexJobError(f"--append: ALS file {p} of {out} is missing (tiles touched by new files are "
                                "re-tiled from all files)")
        if p.stat().st_size != s.size_bytes or sha256_file(p) != s.sha256:
            raise IndexJobError(f"--append: ALS file {p} changed since {out} was built (checksum differs)")
    return old


def check_append(cfg: IndexConfig, old: Any) -> int:
    """The options an append must share with its store (zone, grid, thresholds, city, ground, edge policy, CRS);
    returns the store's UTM EPSG code."""
    given = parse_zone_option(cfg.utm_zone)
    if given is not None and given != old.utm_epsg:
        raise IndexJobError(f"--append: the store is in EPSG:{old.utm_epsg}, not EPSG:{given}")
    for name, mine, theirs in (("--tile-size", cfg.tile_size, old.tile_size), ("--stride", cfg.stride, old.stride)):
        if float(mine) != float(theirs):
            raise IndexJobError(f"--append: {name} {mine} differs from the store's {theirs}")
    if old.info.min_points != cfg.min_points:
        raise IndexJobError(f"--append: --min-points {cfg.min_points} differs from the store's {old.info.min_points}")
    if cfg.city != old.city:
        raise IndexJobError(f"--append: --city {cfg.city!r} differs from the store's {old.city!r}")
    extra = old.info.extra
    for name, mine, key in (("--ground", cfg.ground, "ground"), ("--edge-policy", cfg.policy, "edge_policy"),
                            ("--crs", cfg.crs, "crs")):
        if extra.given(key) and getattr(extra, key) != mine:
            raise IndexJobError(f"--append: {name} {mine!r} differs from the store's {getattr(extra, key)!r}")
    return int(old.utm_epsg)


def select_inputs(cfg: IndexConfig, old: Any) -> tuple[list[Path], list[dict[str, str]], list[dict[str, str]]]:
    """The new input files that decode (:func:`probe_inputs`), those skipped as unreadable, and the manifest's
    ``skipped_sources`` (an append keeps the old store's, less the files now given again)."""
    new_paths = expand_inputs(cfg.inputs)
    if old is not None:
        known = {str(Path(s.path).resolve()) for s in old.info.sources}
        new_paths = [p for p in new_paths if str(p) not in known]
        if not new_paths:
            raise IndexJobError("--append: all given ALS files are already in the store")
    new_paths, bad_files = probe_inputs(new_paths, cfg)
    if not new_paths:
        raise IndexJobError("no readable ALS files (skipped: " + ", ".join(b["name"] for b in bad_files) + ")")
    prior = [b.to_json() for b in old.info.skipped_sources if Path(b.path) not in new_paths] if old is not None else []
    skipped = sorted({b["path"]: b for b in prior + bad_files}.values(), key=lambda b: b["path"])
    return new_paths, bad_files, skipped


def cells_to_compute(cfg: IndexConfig, old_bounds: Sequence[Bounds], new_sources: Sequence[SourceFile]
                     ) -> tuple[Bounds, Bounds, frozenset[tuple[int, int]] | None]:
    """``(extent, tile_extent, restrict)``: the union extent of old and new files; for an append (``old_bounds``
    not empty) the grid cells to (re)compute — those whose footprint touches a new file's bounds, plus the cells of
    the grown extent that were not grid candidates before — and the extent of their centres; for a fresh build
    the whole extent and None."""
    from indexer.tiling import grid_index, tile_centers

    extent = union([*old_bounds, *(s.utm_bounds for s in new_sources)])
    if not old_bounds:
        return extent, extent, None
    h = cfg.tile_size / 2.0
    grid = {"stride": cfg.stride, "tile_size": cfg.tile_size, "policy": cfg.policy}
    cand_old = {grid_index(c, cfg.stride) for c in tile_centers(*union(old_bounds), **grid)}
    restrict = set()
    for c in tile_centers(*extent, **grid):
        g = grid_index(c, cfg.stride)
        fp = (c[0] - h, c[1] - h, c[0] + h, c[1] + h)
        if g not in cand_old or any(touches(fp, s.utm_bounds) for s in new_sources):
            restrict.add(g)
    tile_extent = extent
    if restrict:
        cs = np.array([(i * cfg.stride, j * cfg.stride) for i, j in restrict])
        tile_extent = (float(cs[:, 0].min()), float(cs[:, 1].min()), float(cs[:, 0].max()), float(cs[:, 1].max()))
    return extent, tile_extent, frozenset(restrict)


def job_fingerprint(plan: IndexPlan) -> dict[str, Any]:
    """``job.json``: the inputs with their checksums, the parameters, the model hash and :data:`JOB_FORMAT`."""
    cfg = plan.cfg
    return {
        "inputs": [[str(s.path), s.size_bytes, s.sha256] for s in plan.sources],
        "new_inputs": [str(s.path) for s in plan.new_sources],
        "append_base": {k: v.to_json() for k, v in plan.old.info.files.items()} if plan.old is not None else None,
        "utm_epsg": plan.utm_epsg, "city": cfg.city, "tile_size": cfg.tile_size, "stride": cfg.stride,
        "min_points": cfg.min_points, "ground": cfg.ground, "policy": cfg.policy, "batch_size": cfg.batch_size,
        "strip_width": cfg.strip_width, "raster_res": cfg.raster_res,
        "index": cfg.index, "model": plan.model.sha256, "crs": cfg.crs, "job_format": JOB_FORMAT,
    }


def plan_job(cfg: IndexConfig, paths: tuple[Path, Path, Path], model: Any, er_k: int) -> IndexPlan:
    """The whole plan stage (see the module docstring); ``paths`` are :func:`check_target`'s, ``model`` is the
    ``indexer.store.ModelInfo`` of the embedder, ``er_k`` the ER neighbourhood the store will default to."""
    from indexer.crs import utm_zone_label

    out, partial, prev = paths
    old = open_append_base(out) if cfg.append else None
    t0 = time.perf_counter()
    new_paths, bad_files, skipped_sources = select_inputs(cfg, old)
    t_probe = time.perf_counter() - t0
    utm_epsg = check_append(cfg, old) if old is not None else parse_zone_option(cfg.utm_zone)
    new_sources, utm_epsg = describe_sources(new_paths, cfg.crs, utm_epsg, progress=cfg.progress)
    if old is not None and old.model_hash != model.sha256:
        raise IndexJobError(f"--append: {out} was indexed with model {old.model_name!r} (sha256 {old.model_hash[:12]}…);"
                            f" the loaded model {model.name!r} differs")
    old_sources = [SourceFile.from_record(s) for s in old.info.sources] if old is not None else []
    extent, tile_extent, restrict = cells_to_compute(cfg, [s.utm_bounds for s in old_sources], new_sources)
    return IndexPlan(cfg=cfg, out=out, partial=partial, prev=prev, model=model, er_k=er_k, utm_epsg=utm_epsg,
                     zone=utm_zone_label(utm_epsg), sources=sorted(old_sources + new_sources, key=lambda s: str(s.path)),
                     new_sources=new_sources, extent=extent, tile_extent=tile_extent, restrict=restrict, old=old,
                     bad_files=bad_files, skipped_sources=skipped_sources,
                     seconds={"probe": t_probe, "read+tile": time.perf_counter() - t0 - t_probe})


def progress_bar(total: int | None, desc: str, enabled: bool, unit: str) -> Any:
    """A tqdm bar on stderr (disabled: a no-op with the same methods)."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, disable=not enabled, leave=False, dynamic_ncols=True)
