"""The indexing job behind ``agloc index``: read → tile → ground removal / preprocess → embed → write a store.

Flow. Input paths (files, globs, directories of LAS/LAZ/COPC) are expanded and sorted; each file's header
gives its CRS (or ``--crs``), its bounds and its dates, and its bytes a sha256. The UTM zone is ``--utm-zone``
or the most common zone of the files' centroids (an append keeps the store's zone). The grid extent is the
union of the files' UTM bounds; submaps are streamed by ``indexer.tiling.iter_submaps`` across file borders, in
equal strips of grid columns at most ``strip_width`` m wide (each strip swept row by row, south to north, from
the files that reach it only; files on a strip border are read once per strip), preprocessed by
``model.preprocess.preprocess_submap`` (ground method ``classification`` when the submap has ASPRS class-2
points, else ``csf``, unless ``ground`` says otherwise) as they arrive (only the (4096, 3) result is kept),
embedded in batches and written to checkpoint shards; at the end the shards are read back and
``indexer.store.build_store`` writes the store. With ``workers > 1`` preprocessing runs in a process pool and
overlaps the embedding of the previous batch (same result; on the 2-core development machine ``workers=1`` was
faster).

Bad files. Before anything is written, each new input is decoded in full in a sandboxed child process
(``indexer.sandbox.run_sandboxed``, memory and time limits; :func:`probe_inputs`), so a corrupt file can neither
abort the job with a Rust abort nor hang it mid-way: by default the job stops naming the file and the problem;
with ``skip_bad_files`` the file is left out and listed in the manifest's ``skipped_sources``.

Rasters. After the tiles, one more streaming pass over the same files writes the raster layer (DTM, DSM, nDSM
COGs; ``indexer.raster``) into ``STORE.partial/rasters`` (reused by ``--resume`` once complete), which
``build_store`` links into ``STORE/rasters``. An append recomputes only the raster blocks near the new files and
copies the others from the old store, with the same result as a from-scratch build. ``raster_res`` 0: none.

Memory. While streaming, the job holds no per-tile state (descriptors and records go to the shards) and the
tiler buffers only the points inside the current strip's squares, so the peak RSS is set by the strip width and
the input files' size, not by the city's area. With glibc, the heap is kept from fragmenting with the length of
the job: the tiler's large arrays are mmapped (:func:`_large_blocks_mmapped`), freed memory is handed back to the
OS after each strip and whenever the RSS has grown (:class:`_HeapTrimmer`), and the final build runs in a new
thread, with a malloc arena of its own (:func:`_in_fresh_thread`). Only the final build (FAISS, SQLite, kNN
graph) is O(tiles).

Crash safety. Everything happens in ``STORE.partial/`` beside the target. After each batch a checkpoint shard
``shards/NNNNNN.npz`` (descriptors, FAISS ids) + ``NNNNNN.json`` (tile records, skipped submaps, the number of
tiler submaps consumed so far) is written atomically (tmp + rename). ``job.json`` holds a fingerprint of the
job (inputs with their checksums, parameters, model hash, batch size): ``resume=True`` checks it, skips the
submaps the shards already cover and continues with the same batch boundaries, so the result is the same as an
uninterrupted run (byte for byte, ``created_utc`` aside, for an embedder whose output per submap does not
depend on the batch it is in). On success the store is built in ``STORE.partial/store`` and renamed to
``STORE``; the partial directory is removed.

Append. ``append=True`` adds new files to an existing store: the union extent grows; the grid cells to
(re)compute are those whose footprint touches a new file's bounds, plus the cells of the grown extent that
were not grid candidates before; they are re-tiled from all files (old ones at their recorded paths, checksums
checked first) and embedded; every other tile is kept as is (descriptor and metadata). The graph and the
FAISS index are rebuilt over all rows, so the result equals a from-scratch build over all files. The new store
is built in ``STORE.partial/store``, then swapped in with two renames: ``STORE`` → ``STORE.prev`` (an older
``STORE.prev`` is removed first) and the new one → ``STORE``. A running service keeps its open store until it
explicitly reloads (it opens ``STORE`` afresh); ``STORE.prev`` may be deleted at any time (open memory maps
stay valid on POSIX).

Dates. A tile's acquisition date is the UTC date of the median GPS time of its points from files with adjusted
standard GPS time (``gps_time_type == "adjusted_standard"``; UTC = GPS epoch 1980-01-06 + (t + 1e9) s less the
leap seconds since, :func:`gps_to_utc`), ``date_source = "gps_time"``; a tile without such points gets the most
common header creation date of its source files (ties: the earliest), ``"header_creation_date"``. The manifest's
per-file ``acquisition_date`` is the same rule applied to the file's first chunk.

Test hook: the environment variable ``AGLOC_INDEX_CRASH_AFTER_SHARDS=N`` makes the job ``os._exit(137)`` right
after writing its N-th shard (simulates ``kill -9``; used by the resume test).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import functools
import glob
import json
import math
import os
import resource
import shutil
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol, TypeVar

import numpy as np

from model.contract import GROUND_CLASS, MIN_POINTS, STRIDE_M, TILE_SIZE_M

CRASH_ENV = "AGLOC_INDEX_CRASH_AFTER_SHARDS"
JOB_FORMAT = 2
"""Part of ``job.json``: bumped when the submap stream's order or the shards' content changes, so ``--resume``
refuses a partial directory written by older code (2: equal-width strips, per-tile GPS dates)."""
LAS_SUFFIXES = (".las", ".laz")
GPS_EPOCH = _dt.datetime(1980, 1, 6, tzinfo=_dt.timezone.utc)
GPS_LEAP_DATES = tuple(_dt.datetime(y, m, 1, tzinfo=_dt.timezone.utc) for y, m in (
    (1981, 7), (1982, 7), (1983, 7), (1985, 7), (1988, 1), (1990, 1), (1991, 1), (1992, 7), (1993, 7), (1994, 7),
    (1996, 1), (1997, 7), (1999, 1), (2006, 1), (2009, 1), (2012, 7), (2015, 7), (2017, 1)))
"""UTC instants at which a leap second had just been inserted since the GPS epoch (IERS Bulletin C; GPS − UTC =
18 s since 2017-01-01, none announced since). A later leap second needs a new entry here."""
GROUND_CHOICES = ("auto", "classification", "csf", "fast")
T = TypeVar("T")


class EmbedderLike(Protocol):
    """What the job needs of an embedder (``model.embed.Embedder`` satisfies it)."""

    name: str
    model_hash: str
    config: Any
    dim: int

    def embed(self, points: np.ndarray) -> np.ndarray:
        """(B, N_POINTS, 3) float32 in [-1, 1] → (B, C) float32."""
        ...


class IndexJobError(Exception):
    """A job that cannot run as asked (message for users: existing output, fingerprint mismatch, no inputs)."""


@dataclass
class IndexConfig:
    """Parameters of one indexing job (the ``agloc index`` options). Lengths in metres; ``raster_res`` is the
    cell of the raster layer (``indexer.raster``; 0 = no rasters). Each new input is first decoded in a sandboxed
    child (``indexer.sandbox``) with ``probe_memory_mb`` of address space and ``probe_timeout_s`` s plus 1 s per
    MB of file; a file that fails stops the job (``skip_bad_files`` false) or is skipped and listed in the
    manifest's ``skipped_sources``."""

    inputs: list[str]
    out: Path
    city: str = "city"
    crs: str | None = None
    utm_zone: str | None = None
    tile_size: float = TILE_SIZE_M
    stride: float = STRIDE_M
    min_points: int = MIN_POINTS
    model: str = "small"
    batch_size: int = 32
    workers: int = 1
    resume: bool = False
    append: bool = False
    ground: str = "auto"
    index: str = "auto"
    policy: str = "center"
    progress: bool = True
    chunk_size: int = 1_000_000
    strip_width: float = 1000.0
    raster_res: float = 0.5
    skip_bad_files: bool = False
    probe_memory_mb: int = 4096
    probe_timeout_s: float = 60.0


@dataclass
class IndexSummary:
    """What a job did: tiles written/kept/embedded, skipped (reason → count), seconds per stage, peak RSS (MiB)."""

    store: Path
    tiles: int = 0
    embedded: int = 0
    kept: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)
    total_s: float = 0.0
    peak_rss_mib: float = 0.0
    resumed_submaps: int = 0
    peak_rss_stream_mib: float = 0.0
    peak_rss_raster_mib: float = 0.0
    raster_bytes: int = 0
    skipped_files: list[str] = field(default_factory=list)

    def text(self) -> str:
        """A human-readable summary (the CLI prints it)."""
        lines = [f"store: {self.store}", f"tiles written: {self.tiles} (embedded {self.embedded}, kept {self.kept}"
                 + (f", resumed past {self.resumed_submaps} submaps" if self.resumed_submaps else "") + ")"]
        if self.skipped:
            lines.append("skipped: " + ", ".join(f"{n} {why}" for why, n in sorted(self.skipped.items())))
        else:
            lines.append("skipped: none")
        if self.skipped_files:
            lines.append("skipped files (unreadable): " + "; ".join(self.skipped_files))
        lines.append("time: " + ", ".join(f"{k} {v:.1f} s" for k, v in self.seconds.items()) + f"; total {self.total_s:.1f} s")
        rate = self.embedded / self.total_s if self.total_s > 0 else 0.0
        lines.append(f"throughput: {rate:.1f} tiles/s; peak RSS {self.peak_rss_mib:.0f} MiB"
                     f" ({self.peak_rss_stream_mib:.0f} MiB while streaming tiles, {self.peak_rss_raster_mib:.0f} MiB"
                     " after the rasters, before the final build of FAISS, graph and SQLite)")
        if self.raster_bytes:
            lines.append(f"rasters: {self.raster_bytes / 2**20:.1f} MiB")
        return "\n".join(lines)


# --------------------------------------------------------------------------------------------- inputs


def expand_inputs(inputs: Sequence[str]) -> list[Path]:
    """Files, globs and directories (searched recursively for .las/.laz/.copc.laz) → sorted unique absolute
    paths. Raises :class:`IndexJobError` when nothing matches."""
    out: set[Path] = set()
    for spec in inputs:
        p = Path(spec)
        if p.is_dir():
            out.update(q.resolve() for q in p.rglob("*") if q.is_file() and q.suffix.lower() in LAS_SUFFIXES)
        elif p.is_file():
            out.add(p.resolve())
        else:
            hits = [Path(h) for h in glob.glob(spec, recursive=True)]
            if not hits:
                raise IndexJobError(f"{spec}: no such file, directory or matching glob")
            for h in hits:
                if h.is_dir():
                    out.update(q.resolve() for q in h.rglob("*") if q.is_file() and q.suffix.lower() in LAS_SUFFIXES)
                elif h.is_file():
                    out.add(h.resolve())
    if not out:
        raise IndexJobError("no LAS/LAZ/COPC files in the inputs")
    return sorted(out)


def parse_utm_zone(zone: str | int | None) -> int | None:
    """``"11N"``, ``"31s"``, ``"EPSG:32611"`` or ``32611`` → the WGS 84 / UTM EPSG code; None passes through."""
    if zone is None:
        return None
    s = str(zone).strip().upper()
    if s.startswith("EPSG:"):
        s = s[5:]
    if s.isdigit() and len(s) == 5:
        return int(s)
    hemi = s[-1:]
    num = s[:-1] if hemi in ("N", "S") else s
    if not num.isdigit() or not 1 <= int(num) <= 60:
        raise IndexJobError(f"--utm-zone {zone!r}: expected e.g. 11N, 31N, 55S or EPSG:32611")
    return (32700 if hemi == "S" else 32600) + int(num)


@dataclass
class SourceFile:
    """One input file: absolute path, header summary, UTM bounds (xmin, ymin, xmax, ymax; metres), dates."""

    path: Path
    size_bytes: int
    sha256: str
    crs_name: str
    point_count: int
    utm_bounds: tuple[float, float, float, float]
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


def _file_utm_bounds(info: Any, crs: Any, utm_epsg: int) -> tuple[float, float, float, float]:
    """UTM bounds (metres) of a file's header bounds: 3×3 sampled points of its rectangle reprojected."""
    from indexer.crs import to_utm

    xmin, ymin, _, xmax, ymax, _ = info.bounds
    xs = np.linspace(xmin, xmax, 3)
    ys = np.linspace(ymin, ymax, 3)
    g = np.array([[x, y, 0.0] for x in xs for y in ys])
    u = to_utm(g, crs, utm_epsg)
    return (float(u[:, 0].min()), float(u[:, 1].min()), float(u[:, 0].max()), float(u[:, 1].max()))


def gps_to_utc(adjusted_standard_s: float) -> _dt.datetime:
    """UTC instant of an adjusted standard GPS time (GPS seconds − 1e9): GPS epoch 1980-01-06 + (t + 1e9) s, less
    the leap seconds inserted since then (:data:`GPS_LEAP_DATES`, 18 s from 2017-01-01 on)."""
    gps = GPS_EPOCH + _dt.timedelta(seconds=float(adjusted_standard_s) + 1e9)
    # At the UTC instant d_k (the k-th leap, k = 1, 2, ...) GPS − UTC becomes k s, so GPS clocks read d_k + k s.
    leap = sum(1 for k, d in enumerate(GPS_LEAP_DATES, start=1) if gps >= d + _dt.timedelta(seconds=k))
    return gps - _dt.timedelta(seconds=leap)


def _gps_date(path: Path) -> str | None:
    """Acquisition date (ISO, UTC) from the median adjusted-standard GPS time of the file's first chunk."""
    from indexer.io import iter_las_chunks

    for pc in iter_las_chunks(path, chunk_size=200_000, drop_classes=()):
        if pc.gps_time is None or len(pc.gps_time) == 0:
            return None
        return gps_to_utc(float(np.median(pc.gps_time))).date().isoformat()
    return None


def describe_sources(paths: Sequence[Path], crs: str | None, utm_epsg: int | None, *, progress: bool = False
                     ) -> tuple[list[SourceFile], int]:
    """Header, checksum, CRS, UTM bounds and dates of each file; the UTM zone (given, or the most common zone of
    the files' centroids)."""
    from indexer.crs import resolve_crs, utm_epsg_for_crs_bounds
    from indexer.io import las_info
    from indexer.store import sha256_file

    infos = []
    for p in paths:
        info = las_info(p)
        infos.append((info, resolve_crs(info.crs, crs, str(p))))
    if utm_epsg is None:  # the zone most files' centroids fall in (ties: the first file's in path order)
        zones = [utm_epsg_for_crs_bounds(c, i.bounds[0], i.bounds[1], i.bounds[3], i.bounds[4]) for i, c in infos]
        cnt = Counter(zones)
        utm_epsg = next(z for z in zones if cnt[z] == max(cnt.values()))
    out = []
    bar = _bar(len(paths), "reading", progress, "file")
    for (info, c), p in zip(infos, paths, strict=True):
        bar.update(1)
        acq, src = None, None
        if info.gps_time_type == "adjusted_standard":
            acq = _gps_date(p)
            src = "gps_time" if acq else None
        if acq is None and info.creation_date is not None:
            acq, src = info.creation_date.isoformat(), "header_creation_date"
        out.append(SourceFile(
            path=p, size_bytes=int(info.size_bytes), sha256=sha256_file(p), crs_name=str(c.name),
            point_count=int(info.point_count), utm_bounds=_file_utm_bounds(info, c, utm_epsg),
            creation_date=info.creation_date.isoformat() if info.creation_date else None,
            gps_time_type=info.gps_time_type, acquisition_date=acq, date_source=src))
    bar.close()
    return out, int(utm_epsg)


def _union(bounds: Sequence[tuple[float, float, float, float]]) -> tuple[float, float, float, float]:
    b = np.array(bounds, dtype=np.float64).reshape(-1, 4)
    return (float(b[:, 0].min()), float(b[:, 1].min()), float(b[:, 2].max()), float(b[:, 3].max()))


def _touches(fp: tuple[float, float, float, float], b: tuple[float, float, float, float], pad: float = 1.0) -> bool:
    """Whether a footprint and a file's UTM bounds intersect (bounds padded by ``pad`` m for reprojection
    curvature between the sampled edge points)."""
    return fp[0] <= b[2] + pad and fp[2] >= b[0] - pad and fp[1] <= b[3] + pad and fp[3] >= b[1] - pad


def _tile_dates(gps_time: np.ndarray | None, srcs: Sequence[SourceFile]) -> tuple[str | None, str | None]:
    """A tile's ``(acquisition_date, date_source)``: the UTC date (ISO) of the median adjusted standard GPS time of
    its points (``gps_time`` (N,) seconds, NaN for points without one) → ``"gps_time"``; else the most common
    header creation date of its source files (ties: the earliest) → ``"header_creation_date"``; else None."""
    if gps_time is not None:
        t = gps_time[~np.isnan(gps_time)]
        if len(t):
            return gps_to_utc(float(np.median(t))).date().isoformat(), "gps_time"
    dates = Counter(s.creation_date for s in srcs if s.creation_date)
    if not dates:
        return None, None
    best = max(dates.values())
    return min(d for d, c in dates.items() if c == best), "header_creation_date"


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


def probe_inputs(paths: Sequence[Path], cfg: IndexConfig) -> tuple[list[Path], list[dict[str, str]]]:
    """Probe each file in a child process with memory and time limits (:func:`probe_file`), so that a corrupt
    file can neither abort (a Rust abort in lazrs) nor hang the job mid-way. Returns ``(good paths, skipped
    [{"path", "name", "reason"}])``; without ``skip_bad_files`` the first bad file raises
    :class:`IndexJobError` naming it and its problem, before anything is written."""
    from indexer.sandbox import SandboxLimit, run_sandboxed
    from model.errors import InvalidPointCloud

    good: list[Path] = []
    bad: list[dict[str, str]] = []
    bar = _bar(len(paths), "checking", cfg.progress, "file")
    for p in paths:
        bar.update(1)
        timeout = float(cfg.probe_timeout_s) + p.stat().st_size / 1e6
        try:
            run_sandboxed(probe_file, str(p), memory_mb=int(cfg.probe_memory_mb), timeout_s=timeout)
        except SandboxLimit as exc:
            why = f"decoding hit the {exc.kind} limit ({exc})"
        except InvalidPointCloud as exc:
            why = str(exc).removeprefix(f"{p}: ")
        except (OSError, RuntimeError) as exc:
            why = f"unreadable ({exc})"
        else:
            good.append(p)
            continue
        if not cfg.skip_bad_files:
            bar.close()
            raise IndexJobError(f"{p}: {why}; fix or remove the file, or pass --skip-bad-files to index the others")
        print(f"agloc index: skipping {p}: {why}", file=sys.stderr)
        bad.append({"path": str(p), "name": p.name, "reason": why})
    bar.close()
    return good, bad


# --------------------------------------------------------------------------------------------- embedder


def load_embedder(name_or_path: str) -> EmbedderLike:
    """``model.embed.Embedder.load(name_or_path)`` (a shipped model by name, or a path); ``IndexJobError`` when
    the weights or their card are missing or invalid."""
    from model.embed import Embedder

    try:
        return Embedder.load(name_or_path)
    except (FileNotFoundError, ValueError) as exc:
        raise IndexJobError(f"--model {name_or_path}: {exc}") from exc


# --------------------------------------------------------------------------------------------- work


def _preprocess_one(args: tuple[Any, ...]) -> tuple[str, Any]:
    """Worker: ``(center, points, classification, tile_id, ground, min_points, half)`` → ("ok", Submap) |
    ("skip", reason)."""
    from model.errors import TooSparse
    from model.preprocess import preprocess_submap

    center, pts, cls, tid, ground, min_points, half = args
    method = ground
    if ground == "auto":
        method = "classification" if cls is not None and bool(np.any(cls == GROUND_CLASS)) else "csf"
    try:
        sm = preprocess_submap(pts, center, ground=method, classification=cls, submap_id=tid,
                               half_size=half, min_points=min_points)
    except TooSparse:
        return "skip", f"too few non-ground points after ground removal ({method})"
    return "ok", sm


def _atomic_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _write_shard(shard_dir: Path, seq: int, desc: np.ndarray, recs: list[Any], skipped: list[str],
                 consumed: int) -> None:
    import io as _io

    buf = _io.BytesIO()
    np.savez(buf, descriptors=np.asarray(desc, dtype=np.float32),
             faiss_ids=np.array([r.faiss_id for r in recs], dtype=np.int64))
    _atomic_bytes(shard_dir / f"{seq:06d}.npz", buf.getvalue())
    meta = {"seq": seq, "consumed": consumed, "records": [r.to_json() for r in recs], "skipped": skipped}
    _atomic_bytes(shard_dir / f"{seq:06d}.json", json.dumps(meta, sort_keys=True).encode())


def _complete_shards(shard_dir: Path) -> tuple[int, int, int]:
    """Where an interrupted job stands: ``(shards, submaps consumed, tiles embedded)`` over the complete shards
    (json present, written after the npz). Stale partial files beyond the last complete shard are removed."""
    consumed, seq, tiles = 0, 0, 0
    while (shard_dir / f"{seq:06d}.json").is_file() and (shard_dir / f"{seq:06d}.npz").is_file():
        meta = json.loads((shard_dir / f"{seq:06d}.json").read_text())
        consumed = int(meta["consumed"])
        tiles += len(meta["records"])
        seq += 1
    for p in shard_dir.iterdir():
        stem = p.name.split(".")[0]
        if not stem.isdigit() or int(stem) >= seq:
            p.unlink()
    return seq, consumed, tiles


def _read_shards(shard_dir: Path, count: int) -> tuple[np.ndarray, list[Any], Counter[str]]:
    """The first ``count`` shards: descriptors (M, C) float32 (``(0, 0)`` when none), tile records (M), skipped
    submaps (reason → count)."""
    from indexer.store import TileRecord

    descs: list[np.ndarray] = []
    recs: list[TileRecord] = []
    skipped: Counter[str] = Counter()
    for seq in range(count):
        meta = json.loads((shard_dir / f"{seq:06d}.json").read_text())
        with np.load(shard_dir / f"{seq:06d}.npz") as z:
            d = z["descriptors"]
        if len(d):
            descs.append(d)
        recs.extend(TileRecord.from_json(r) for r in meta["records"])
        skipped.update(meta["skipped"])
    return (np.concatenate(descs) if descs else np.zeros((0, 0), np.float32)), recs, skipped


@functools.cache
def _glibc() -> Any:
    """The C library when it is glibc (``malloc_trim`` and ``mallopt`` available), else None."""
    import ctypes

    try:
        libc = ctypes.CDLL(None)
        libc.gnu_get_libc_version  # noqa: B018 - raises AttributeError where the C library is not glibc
        libc.malloc_trim, libc.mallopt  # noqa: B018
    except (OSError, AttributeError):
        return None
    return libc


def _rss_mib() -> float | None:
    """The current resident set size (MiB), from ``/proc/self/statm``; None where that cannot be read."""
    try:
        with open("/proc/self/statm", "rb") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return None


class _HeapTrimmer:
    """Hands freed heap memory back to the OS with glibc's ``malloc_trim`` (a no-op elsewhere).

    While streaming, the heap fragments: its free bytes grew from 140 to 395 MiB over the 86 batches of the 1 km²
    benchmark city, in use steady at ~160 MiB (``mallinfo2``), and the RSS grew with them (+400 MiB per strip of
    the 4 km² city). Trimming after every batch costs the embedder ~18 % of its speed (its activations, ~160 MiB
    of the free heap, are faulted in afresh), so :meth:`maybe` trims only once the RSS is ``margin_mib`` above
    what the last trim left; :meth:`now` trims unconditionally (after each strip).
    """

    def __init__(self, margin_mib: float = 192.0) -> None:
        self.margin_mib = margin_mib
        self.after_mib = _rss_mib() or 0.0

    def now(self) -> None:
        """Trim, and remember the RSS it leaves."""
        libc = _glibc()
        if libc is not None:
            libc.malloc_trim(0)
        self.after_mib = _rss_mib() or 0.0

    def maybe(self) -> None:
        """Trim when the RSS is more than ``margin_mib`` above what the last trim left."""
        rss = _rss_mib()
        if rss is not None and rss > self.after_mib + self.margin_mib:
            self.now()


def _in_fresh_thread(fn: Callable[[], T]) -> T:
    """``fn()`` run in a new thread (its exceptions re-raised here). glibc gives a new thread its own malloc arena, so
    the final build's allocations do not land in the holes of the streaming phase's heap (measured on the 4 km²
    benchmark city: the kNN graph build took 283 MiB above its start in the main thread, 118 MiB in a new one,
    123 MiB in a fresh process)."""
    with ThreadPoolExecutor(max_workers=1) as ex:
        return ex.submit(fn).result()


_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc mallopt parameters (malloc.h)


@contextlib.contextmanager
def _large_blocks_mmapped(threshold_bytes: int = 1 << 20) -> Iterator[None]:
    """Within the block, glibc serves allocations of ``threshold_bytes`` or more by ``mmap`` (returned to the OS on
    free) instead of the heap. Used for reading and tiling: their large arrays (LAZ chunks, the band buffer),
    interleaved with the embedder's, otherwise fragment the heap (streaming peak on the 4 km² benchmark city:
    691 MiB with, 785 MiB without). Not used while embedding, where fresh pages cost the small model 30-45 % of
    its speed. On exit the thresholds are 32 MiB (mmap) and 64 MiB (trim), glibc's own values once its dynamic
    threshold has grown. A no-op where the C library is not glibc; the setting is process-wide while it lasts."""
    libc = _glibc()
    if libc is None:
        yield
        return
    libc.mallopt(_M_MMAP_THRESHOLD, int(threshold_bytes))
    try:
        yield
    finally:
        libc.mallopt(_M_MMAP_THRESHOLD, 32 << 20)
        libc.mallopt(_M_TRIM_THRESHOLD, 64 << 20)


def _peak_rss_mib() -> float:
    """This process's peak RSS (MiB): ``VmHWM`` from ``/proc/self/status`` where it exists (``ru_maxrss`` keeps the
    parent's high-water mark across ``exec``, so a job started by a large process would report that), else
    ``ru_maxrss``."""
    try:
        with open("/proc/self/status", encoding="ascii", errors="replace") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kb / 1024.0 if sys.platform != "darwin" else kb / 1024.0 / 1024.0


def _bar(total: int | None, desc: str, enabled: bool, unit: str) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, disable=not enabled, leave=False, dynamic_ncols=True)


def _model_er_k(embedder: Any) -> int:
    """The ER neighbourhood the model's card chose on its validation set (``card["er_k"]["k"]``), else
    the store default: the service re-ranks with it unless a request asks for another k."""
    from indexer.store import DEFAULT_K

    card = getattr(embedder, "card", None) or {}
    k = (card.get("er_k") or {}).get("k") if isinstance(card, dict) else None
    return int(k) if k else DEFAULT_K


def _raster_pass(cfg: IndexConfig, partial: Path, sources: Sequence[SourceFile], new_sources: Sequence[SourceFile],
                 old: Any, extent: tuple[float, float, float, float], utm_epsg: int) -> Path | None:
    """The raster layer (``indexer.raster``) of the job into ``partial/rasters`` (None with ``raster_res`` 0): one
    streaming pass over the sources. For an append, only the blocks whose halo touches a new file (or that lie
    outside the old grid) are computed; the others are copied from the old store. A finished layer (``done``
    marker) is reused by ``--resume``."""
    from indexer.raster import RasterError, RasterParams, build_rasters, las_sources

    if cfg.raster_res <= 0:
        return None
    out = partial / "rasters"
    if (out / "done").is_file():
        return out
    if out.exists():
        shutil.rmtree(out)
    try:
        params = RasterParams(res=float(cfg.raster_res))
        if cfg.strip_width <= 0:  # one strip, as for the tiles
            params = RasterParams(res=float(cfg.raster_res), strip_width_m=1e9)
    except RasterError as exc:
        raise IndexJobError(f"--raster-res: {exc}") from exc
    old_layer = old.rasters if old is not None else None
    if old_layer is not None and abs(old_layer.res - params.res) > 1e-9:
        raise IndexJobError(f"--append: --raster-res {params.res} differs from the store's {old_layer.res}")
    bm, hm = params.block_m, params.halo * params.res + 1.0

    def recompute(bx: int, by: int) -> bool:
        box = (bx * bm - hm, by * bm - hm, (bx + 1) * bm + hm, (by + 1) * bm + hm)
        return any(_touches(box, s.utm_bounds) for s in new_sources)

    bar = _bar(None, "rasters", cfg.progress, "block")
    try:
        with _large_blocks_mmapped():
            build_rasters(las_sources([s.path for s in sources], utm_epsg=utm_epsg, crs=cfg.crs,
                                      chunk_size=cfg.chunk_size),
                          out, utm_epsg=utm_epsg, extent=extent, params=params, old=old_layer, recompute=recompute,
                          progress=bar.update)
    except RasterError as exc:
        raise IndexJobError(f"rasters: {exc}") from exc
    finally:
        bar.close()
    _atomic_bytes(out / "done", b"ok\n")
    return out


def run_index(cfg: IndexConfig, embedder: EmbedderLike | None = None) -> IndexSummary:
    """Run one indexing job (see the module docstring); returns its summary. ``embedder`` overrides
    ``cfg.model`` (tests pass a stand-in)."""
    from indexer.store import ModelInfo, Store, StoreError, TileRecord, build_store, sha256_file
    from indexer.tiling import TilingReport, faiss_id, grid_index, iter_submaps, submap_centers, tile_id

    t_start = time.perf_counter()
    secs = {"probe": 0.0, "read+tile": 0.0, "ground+preprocess": 0.0, "embed": 0.0, "raster": 0.0, "graph": 0.0, "write": 0.0}
    out = Path(cfg.out).resolve()
    if cfg.ground not in GROUND_CHOICES:
        raise IndexJobError(f"--ground {cfg.ground!r}: expected one of {', '.join(GROUND_CHOICES)}")
    if out.exists() and not cfg.append and not cfg.resume:
        raise IndexJobError(f"{out} exists; pass --append to add files to it, or choose another --out")
    if out.exists() and cfg.resume and not cfg.append:
        raise IndexJobError(f"{out} exists and is complete; nothing to resume (use --append to add files)")
    partial = out.with_name(out.name + ".partial")
    prev = out.with_name(out.name + ".prev")
    if (cfg.append and cfg.resume and not out.exists() and prev.is_dir()
            and (partial / "store" / "manifest.json").is_file()):
        # Interrupted between the two renames of the swap: the new store is complete, finish the swap.
        os.rename(partial / "store", out)
        shutil.rmtree(partial)
        print(f"agloc index: finished the interrupted swap of {out}", file=sys.stderr)
        n = int(json.loads((out / "manifest.json").read_text())["counts"]["tiles"])
        return IndexSummary(store=out, tiles=n, total_s=time.perf_counter() - t_start, peak_rss_mib=_peak_rss_mib())
    if cfg.append and not out.exists():
        raise IndexJobError(f"--append: {out} does not exist; build it first")

    source = None
    if embedder is None:  # first, so that a bad --model fails before any file is read
        embedder = load_embedder(cfg.model)
        # what `agloc serve` loads: a shipped model's name as given, a weights path made absolute
        source = str(Path(cfg.model).resolve()) if Path(cfg.model).suffix == ".safetensors" else cfg.model
    model = ModelInfo.from_embedder(embedder, source=source)

    # -- the existing store (append) ---------------------------------------------------------------
    old: Store | None = None
    old_sources: list[dict[str, Any]] = []
    if cfg.append:
        try:
            old = Store.open(out)
        except StoreError as exc:
            raise IndexJobError(f"--append: {exc}") from exc
        old_sources = list(old.manifest.get("sources") or [])
        for s in old_sources:
            p = Path(s["path"])
            if not p.is_file():
                raise IndexJobError(f"--append: source file {p} of {out} is missing (tiles touched by new files are "
                                  "re-tiled from all files)")
            if p.stat().st_size != int(s["size_bytes"]) or sha256_file(p) != s["sha256"]:
                raise IndexJobError(f"--append: source file {p} changed since {out} was built (checksum differs)")

    t0 = time.perf_counter()
    new_paths = expand_inputs(cfg.inputs)
    if old is not None:
        known = {str(Path(s["path"]).resolve()) for s in old_sources}
        new_paths = [p for p in new_paths if str(p) not in known]
        if not new_paths:
            raise IndexJobError("--append: all given files are already in the store")
    t_probe = time.perf_counter()
    new_paths, bad_files = probe_inputs(new_paths, cfg)
    secs["probe"] += time.perf_counter() - t_probe
    if not new_paths:
        raise IndexJobError("no readable input files (skipped: " + ", ".join(b["name"] for b in bad_files) + ")")
    prior = [b for b in (old.manifest.get("skipped_sources") or []) if Path(b["path"]) not in new_paths] \
        if old is not None else []
    skipped_sources = sorted({b["path"]: b for b in prior + bad_files}.values(), key=lambda b: b["path"])
    if old is not None:
        utm_epsg: int | None = old.utm_epsg
        given = parse_utm_zone(cfg.utm_zone)
        if given is not None and given != utm_epsg:
            raise IndexJobError(f"--append: the store is in EPSG:{utm_epsg}, not EPSG:{given}")
        for name, mine, theirs in (("--tile-size", cfg.tile_size, old.tile_size), ("--stride", cfg.stride, old.stride)):
            if float(mine) != float(theirs):
                raise IndexJobError(f"--append: {name} {mine} differs from the store's {theirs}")
        if int(old.manifest["min_points"]) != int(cfg.min_points):
            raise IndexJobError(f"--append: --min-points {cfg.min_points} differs from the store's {old.manifest['min_points']}")
        if cfg.city != old.city:
            raise IndexJobError(f"--append: --city {cfg.city!r} differs from the store's {old.city!r}")
        extra = old.manifest.get("extra") or {}
        for name, mine, key in (("--ground", cfg.ground, "ground"), ("--edge-policy", cfg.policy, "edge_policy"),
                                ("--crs", cfg.crs, "crs")):
            if key in extra and extra[key] != mine:
                raise IndexJobError(f"--append: {name} {mine!r} differs from the store's {extra[key]!r}")
    else:
        utm_epsg = parse_utm_zone(cfg.utm_zone)
    new_sources, utm_epsg = describe_sources(new_paths, cfg.crs, utm_epsg, progress=cfg.progress)
    secs["read+tile"] += time.perf_counter() - t0 - secs["probe"]

    from indexer.crs import utm_zone_label

    zone = utm_zone_label(utm_epsg)
    if old is not None and old.model_hash != model.sha256:
        raise IndexJobError(f"--append: {out} was indexed with model {old.model_name!r} (sha256 {old.model_hash[:12]}…);"
                          f" the loaded model {model.name!r} differs")

    # -- which cells to compute ----------------------------------------------------------------------
    all_bounds = [tuple(s["utm_bounds"]) for s in old_sources] + [s.utm_bounds for s in new_sources]
    extent = _union(all_bounds)  # type: ignore[arg-type]
    h = cfg.tile_size / 2.0
    restrict: set[tuple[int, int]] | None = None
    tile_extent = extent
    if old is not None:
        old_extent = _union([tuple(s["utm_bounds"]) for s in old_sources])  # type: ignore[arg-type]
        cand_all = submap_centers(*extent, stride=cfg.stride, tile_size=cfg.tile_size, policy=cfg.policy)
        cand_old = {grid_index(c, cfg.stride) for c in submap_centers(*old_extent, stride=cfg.stride,
                                                                        tile_size=cfg.tile_size, policy=cfg.policy)}
        restrict = set()
        for c in cand_all:
            g = grid_index(c, cfg.stride)
            fp = (c[0] - h, c[1] - h, c[0] + h, c[1] + h)
            if g not in cand_old or any(_touches(fp, s.utm_bounds) for s in new_sources):
                restrict.add(g)
        if restrict:
            cs = np.array([(i * cfg.stride, j * cfg.stride) for i, j in restrict])
            tile_extent = (float(cs[:, 0].min()), float(cs[:, 1].min()), float(cs[:, 0].max()), float(cs[:, 1].max()))

    all_source_objs: list[SourceFile] = [
        SourceFile(path=Path(s["path"]), size_bytes=int(s["size_bytes"]), sha256=s["sha256"], crs_name=s["crs_name"],
                   point_count=int(s["point_count"]), utm_bounds=tuple(s["utm_bounds"]),  # type: ignore[arg-type]
                   creation_date=s.get("creation_date"), gps_time_type=s.get("gps_time_type"),
                   acquisition_date=s.get("acquisition_date"), date_source=s.get("date_source"))
        for s in old_sources] + new_sources
    all_source_objs.sort(key=lambda s: str(s.path))

    # -- the work directory, the fingerprint, resume -------------------------------------------------
    fingerprint = {
        "inputs": [[str(s.path), s.size_bytes, s.sha256] for s in all_source_objs],
        "new_inputs": [str(s.path) for s in new_sources],
        "append_base": old.manifest["files"] if old is not None else None,
        "utm_epsg": utm_epsg, "city": cfg.city, "tile_size": cfg.tile_size, "stride": cfg.stride,
        "min_points": cfg.min_points, "ground": cfg.ground, "policy": cfg.policy, "batch_size": cfg.batch_size,
        "strip_width": cfg.strip_width, "raster_res": cfg.raster_res,
        "index": cfg.index, "model": model.sha256, "crs": cfg.crs, "job_format": JOB_FORMAT,
    }
    shard_dir = partial / "shards"
    if partial.exists():
        if cfg.resume and (partial / "job.json").is_file():
            job_prev = json.loads((partial / "job.json").read_text())
            if job_prev != json.loads(json.dumps(fingerprint)):
                raise IndexJobError(f"--resume: {partial} belongs to a different job (inputs, parameters or model "
                                  "differ); delete it or run without --resume")
        else:
            if cfg.resume:
                print(f"agloc index: {partial} has no job file; starting afresh", file=sys.stderr)
            shutil.rmtree(partial)
    if not partial.exists():
        shard_dir.mkdir(parents=True)
        _atomic_bytes(partial / "job.json", json.dumps(fingerprint, sort_keys=True).encode())
    if (partial / "store").exists():
        shutil.rmtree(partial / "store")
    seq, consumed, n_embedded = _complete_shards(shard_dir)
    resumed = consumed
    skipped: Counter[str] = Counter()  # submaps the tiler skipped (fewer than --min-points points)

    # -- stream, preprocess, embed -------------------------------------------------------------------
    cands = submap_centers(*tile_extent, stride=cfg.stride, tile_size=cfg.tile_size, policy=cfg.policy)
    n_est = len(cands)
    margin = {"center": 0.0, "contained": -h, "intersects": h}[cfg.policy]

    def strips() -> Iterator[Any]:
        """The sweep, strip by strip of grid columns (equal strips at most ``strip_width`` m wide, 0 = one strip):
        each strip is tiled from the files that reach it only, and the tiler buffers only the points inside the
        strip's squares, so its memory is bounded by the strip, not the city. Freed memory is handed back to the
        OS after each strip (:class:`_HeapTrimmer`)."""
        if len(cands) == 0:
            return
        cols = np.unique(np.round(cands[:, 0] / cfg.stride).astype(np.int64))
        per = len(cols) if cfg.strip_width <= 0 else max(1, int(cfg.strip_width // cfg.stride))
        for strip in np.array_split(cols, math.ceil(len(cols) / per)):
            a, b = int(strip[0]), int(strip[-1])
            ex = (a * cfg.stride + margin, tile_extent[1], b * cfg.stride - margin, tile_extent[3])
            files = [s.path for s in all_source_objs
                     if s.utm_bounds[0] - 1 <= b * cfg.stride + h and s.utm_bounds[2] + 1 >= a * cfg.stride - h]
            if not files:
                continue
            rep = TilingReport()
            yield from iter_submaps(files, utm_epsg=utm_epsg, crs=cfg.crs, stride=cfg.stride,
                                    tile_size=cfg.tile_size, min_points=cfg.min_points, policy=cfg.policy,
                                    extent=ex, chunk_size=cfg.chunk_size, report=rep, adjusted_gps_time=True)
            n_sparse = sum(1 for sk in rep.skipped if restrict is None or grid_index(sk.center, cfg.stride) in restrict)
            if n_sparse:
                skipped[f"fewer than --min-points {cfg.min_points} points in the square"] += n_sparse
            trimmer.now()

    stream = strips()
    trimmer = _HeapTrimmer()
    pool = ProcessPoolExecutor(max_workers=cfg.workers) if cfg.workers > 1 else None
    crash_after = int(os.environ.get(CRASH_ENV, "0") or 0)
    bar_tile = _bar(n_est, "tiling", cfg.progress, "submap")
    bar_emb = _bar(None, "embedding", cfg.progress, "tile")
    bar_emb.update(n_embedded)

    def timed(it: Iterator[Any]) -> Iterator[Any]:
        """The submap stream, timed as read+tile; its large arrays are mmapped (:func:`_large_blocks_mmapped`)."""
        while True:
            t = time.perf_counter()
            try:
                with _large_blocks_mmapped():
                    x = next(it)
            except StopIteration:
                secs["read+tile"] += time.perf_counter() - t
                return
            secs["read+tile"] += time.perf_counter() - t
            yield x

    batch: list[tuple[Any, ...]] = []
    idx = 0
    pending: tuple[list[tuple[Any, ...]], int] | None = None

    def start(sub: Any, tid: str, fid: int, srcs: list[SourceFile]) -> tuple[Any, ...]:
        """Date one submap (median GPS time of its points) and preprocess it as it arrives: inline, or in the pool
        (overlapping the embedding of the previous batch). Only the (N_POINTS, 3) result is kept, not the
        submap's raw points."""
        dates = _tile_dates(sub.gps_time, srcs)
        job = (sub.center, sub.points, sub.classification, tid, cfg.ground, cfg.min_points, h)
        if pool is not None:
            return (sub.center, tid, fid, srcs, dates, pool.submit(_preprocess_one, job))
        t = time.perf_counter()
        res = _preprocess_one(job)
        secs["ground+preprocess"] += time.perf_counter() - t
        return (sub.center, tid, fid, srcs, dates, res)

    def finish(job: tuple[list[tuple[Any, ...]], int]) -> None:
        """Collect a preprocessed batch, embed it, write its shard (then the crash test hook). The descriptors and
        records live in the shard only (read back for the final build), so streaming holds no per-tile state."""
        nonlocal seq, n_embedded
        items, upto = job
        t = time.perf_counter()
        results = [b[5].result() if pool is not None else b[5] for b in items]
        secs["ground+preprocess"] += time.perf_counter() - t
        ok_pts, ok_recs, bskip = [], [], []
        for b, (status, val) in zip(items, results, strict=True):
            center, tid, fid, srcs, (acq, dsrc) = b[0], b[1], b[2], b[3], b[4]
            if status == "skip":
                bskip.append(val)
                continue
            ok_pts.append(val.points)
            ok_recs.append(TileRecord(tile_id=tid, faiss_id=fid, easting=float(center[0]), northing=float(center[1]),
                                      footprint_utm=(float(center[0] - h), float(center[1] - h),
                                                     float(center[0] + h), float(center[1] + h)),
                                      n_points=int(val.n_input), n_nonground=int(val.n_nonground),
                                      source_files=[s.path.name for s in srcs], acquisition_date=acq, date_source=dsrc))
        t = time.perf_counter()
        if ok_pts:
            d = np.asarray(embedder.embed(np.stack(ok_pts).astype(np.float32)), dtype=np.float32)
        else:
            d = np.zeros((0, model.dim or 1), dtype=np.float32)
        secs["embed"] += time.perf_counter() - t
        t = time.perf_counter()
        _write_shard(shard_dir, seq, d, ok_recs, bskip, upto)
        secs["write"] += time.perf_counter() - t
        n_embedded += len(ok_recs)
        bar_emb.update(len(ok_recs))
        trimmer.maybe()
        seq += 1
        if crash_after and seq >= crash_after:
            os._exit(137)

    try:
        for sub in timed(stream):
            idx += 1
            bar_tile.update(1)
            if idx <= consumed:
                continue  # covered by a shard of the interrupted run
            g = grid_index(sub.center, cfg.stride)
            if restrict is not None and g not in restrict:
                continue
            e, n = float(sub.center[0]), float(sub.center[1])
            fp = (e - h, n - h, e + h, n + h)
            srcs = [s for s in all_source_objs if _touches(fp, s.utm_bounds)]
            batch.append(start(sub, tile_id(cfg.city, zone, e, n), faiss_id(g[0], g[1], utm_epsg), srcs))
            del sub
            if len(batch) >= cfg.batch_size:
                if pending is not None:
                    finish(pending)
                pending, batch = (batch, idx), []
        if pending is not None:
            finish(pending)
        if batch:
            finish((batch, idx))
    finally:
        bar_tile.close()
        bar_emb.close()
        if pool is not None:
            pool.shutdown(cancel_futures=True)

    # -- merge with the kept tiles, build, swap --------------------------------------------------------
    rss_stream = _peak_rss_mib()
    trimmer.now()
    t = time.perf_counter()
    raster_dir = _raster_pass(cfg, partial, all_source_objs, new_sources, old, extent, utm_epsg)
    secs["raster"] += time.perf_counter() - t
    trimmer.now()
    rss_raster = _peak_rss_mib()
    t = time.perf_counter()
    shard_desc, recs, shard_skipped = _read_shards(shard_dir, seq)
    secs["write"] += time.perf_counter() - t
    skipped.update(shard_skipped)
    kept = 0
    all_desc = [shard_desc] if len(shard_desc) else []
    all_recs = recs
    if old is not None:
        from indexer.tiling import faiss_id_to_grid

        keep_rows = [r for r, fid in enumerate(np.asarray(old.faiss_ids))
                     if faiss_id_to_grid(int(fid))[1:] not in restrict]  # type: ignore[operator]
        if keep_rows:
            all_desc.append(np.asarray(old.descriptors[keep_rows], dtype=np.float32))
            for t in old.tiles_by_rows(keep_rows):
                all_recs.append(TileRecord(tile_id=t.tile_id, faiss_id=t.faiss_id, easting=t.easting,
                                           northing=t.northing, footprint_utm=t.footprint_utm, n_points=t.n_points,
                                           n_nonground=t.n_nonground, source_files=t.source_files,
                                           acquisition_date=t.acquisition_date, date_source=t.date_source))
        kept = len(keep_rows)
    if not all_recs:
        why = ", ".join(f"{n} {r}" for r, n in sorted(skipped.items())) or "no grid centre in the data"
        raise IndexJobError(f"no tiles to write (skipped: {why}); a sparse file needs a lower --min-points")
    dim = model.dim or (all_desc[0].shape[1] if all_desc else 1)
    desc = np.concatenate(all_desc) if all_desc else np.zeros((0, dim), dtype=np.float32)
    timings: dict[str, float] = {}
    t = time.perf_counter()
    _in_fresh_thread(lambda: build_store(
        partial / "store", descriptors=desc, tiles=all_recs, model=model, city=cfg.city, utm_epsg=utm_epsg,
        tile_size=cfg.tile_size, stride=cfg.stride, min_points=cfg.min_points,
        sources=[s.record() for s in all_source_objs], index=cfg.index, default_k=_model_er_k(embedder),
        extra={"ground": cfg.ground, "edge_policy": cfg.policy, "crs": cfg.crs, "batch_size": cfg.batch_size},
        timings=timings, rasters=raster_dir, skipped_sources=skipped_sources))
    build_s = time.perf_counter() - t
    secs["graph"] += timings.get("graph", 0.0)
    secs["write"] += build_s - timings.get("graph", 0.0)
    if old is not None:
        old.close()
        if prev.exists():
            shutil.rmtree(prev)
        os.rename(out, prev)
    os.rename(partial / "store", out)
    shutil.rmtree(partial)

    summary = IndexSummary(store=out, tiles=len(all_recs), embedded=n_embedded, kept=kept,
                           skipped=dict(skipped), seconds={k: round(v, 3) for k, v in secs.items()},
                           total_s=time.perf_counter() - t_start, peak_rss_mib=_peak_rss_mib(),
                           resumed_submaps=resumed, peak_rss_stream_mib=rss_stream, peak_rss_raster_mib=rss_raster,
                           raster_bytes=sum(f.stat().st_size for f in (out / "rasters").glob("*.tif")),
                           skipped_files=[f"{b['name']}: {b['reason']}" for b in bad_files])
    return summary
