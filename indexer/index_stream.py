"""Stages 2–3 of ``agloc index``: the tile stream and the preprocessing stream, strip by strip in worker processes.

The grid cells of the plan are cut into equal strips of grid columns at most ``strip_width`` m wide
(:func:`plan_strips`; 0 = one strip). Each strip is tiled by ``indexer.tiling.iter_tiles`` from the files that
reach it only (files on a strip border are read once per strip), swept row by row, south to north; each tile is
dated (:func:`tile_dates`) and preprocessed by ``model.preprocess.preprocess_submap`` as it arrives (ground method
``classification`` when the tile has ASPRS class-2 points, else ``csf``, unless ``ground`` says otherwise),
keeping only the (4096, 3) result: :func:`prepare_strip`, inline or, with ``workers > 1``, on a pool of that many
processes in the tiler's order (:func:`ordered_map`). :class:`TileStream` runs each strip in a fresh worker
process (:func:`stream_from_child`) and hands its :class:`PreparedTile` s to the embedding stage in the tiler's
order, numbered across strips; when a strip's process exits, the memory of its reading and tiling returns to the
OS, so the job's memory is bounded by one strip, whatever the city's area, and the tiling of a strip overlaps
the embedding of the tiles before it.
"""

from __future__ import annotations

import contextlib
import math
import os
import queue
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from indexer.index_plan import Bounds, IndexJobError, IndexPlan, SourceFile, touches
from model.contract import GROUND_CLASS

T = TypeVar("T")
M = TypeVar("M")


@dataclass(frozen=True)
class Strip:
    """One strip of grid columns: its tiling extent (xmin, ymin, xmax, ymax; metres UTM) and the files reaching it."""

    extent: Bounds
    files: tuple[str, ...]


@dataclass(frozen=True)
class StripJob:
    """What a strip worker needs of the plan (picklable): grid, thresholds, ids, sources, the cells to compute."""

    utm_epsg: int
    crs: str | None
    stride: float
    tile_size: float
    min_points: int
    policy: str
    chunk_size: int
    ground: str
    city: str
    zone: str
    workers: int
    sources: tuple[SourceFile, ...]
    restrict: frozenset[tuple[int, int]] | None

    @classmethod
    def from_plan(cls, plan: IndexPlan) -> StripJob:
        """The job of a plan."""
        c = plan.cfg
        return cls(utm_epsg=plan.utm_epsg, crs=c.crs, stride=c.stride, tile_size=c.tile_size, min_points=c.min_points,
                   policy=c.policy, chunk_size=c.chunk_size, ground=c.ground, city=c.city, zone=plan.zone,
                   workers=c.workers, sources=tuple(plan.sources), restrict=plan.restrict)


@dataclass
class PreparedTile:
    """One tile after preprocessing: ``idx`` its 1-based place in the tiler's stream (across strips), id, FAISS
    id, centre (metres UTM), source file names, date; ``points`` (N_POINTS, 3) float32 in [-1, 1] with
    ``n_input`` / ``n_nonground`` counts, or ``skip`` the reason it was dropped (too few non-ground points);
    ``descriptor`` (C,) float32 when an engine embedded it already (``indexer.ray_engine``), with ``occupancy``
    (K,) uint8 its packed polar occupancy when the embedder reads one (``model.visibility.PackedOccupancy``)."""

    idx: int
    tile_id: str
    faiss_id: int
    center: tuple[float, float]
    source_files: list[str]
    acquisition_date: str | None
    date_source: str | None
    points: np.ndarray | None = None
    n_input: int = 0
    n_nonground: int = 0
    skip: str | None = None
    descriptor: np.ndarray | None = None
    occupancy: np.ndarray | None = None


@dataclass
class StripReport:
    """The end of a strip: tiles the tiler yielded, sparse cells it skipped (within the cells to compute),
    seconds (``read+tile``, ``ground+preprocess``) and the worker's peak RSS (MiB)."""

    tiles: int
    sparse: int
    seconds: dict[str, float]
    peak_rss_mib: float


# ------------------------------------------------------------------------------------------------ strips


def grid_candidates(plan: IndexPlan) -> np.ndarray:
    """(K, 2) grid centres (metres UTM) of the plan's tiling extent."""
    from indexer.tiling import tile_centers

    c = plan.cfg
    return tile_centers(*plan.tile_extent, stride=c.stride, tile_size=c.tile_size, policy=c.policy)


def plan_strips(plan: IndexPlan) -> list[Strip]:
    """The strips of the plan (west to east), each with the files whose bounds reach its squares."""
    from indexer.tiling import edge_margin

    c, h, te = plan.cfg, plan.half, plan.tile_extent
    cands = grid_candidates(plan)
    if len(cands) == 0:
        return []
    cols = np.unique(np.round(cands[:, 0] / c.stride).astype(np.int64))
    per = len(cols) if c.strip_width <= 0 else max(1, int(c.strip_width // c.stride))
    margin = edge_margin(c.policy, c.tile_size)
    out = []
    for strip in np.array_split(cols, math.ceil(len(cols) / per)):
        a, b = int(strip[0]), int(strip[-1])
        files = tuple(str(s.path) for s in plan.sources
                      if s.utm_bounds[0] - 1 <= b * c.stride + h and s.utm_bounds[2] + 1 >= a * c.stride - h)
        if files:
            out.append(Strip((a * c.stride + margin, te[1], b * c.stride - margin, te[3]), files))
    return out


def tile_dates(gps_time: np.ndarray | None, srcs: Sequence[SourceFile]) -> tuple[str | None, str | None]:
    """A tile's ``(acquisition_date, date_source)``: the UTC date (ISO) of the median adjusted standard GPS time of
    its points (``gps_time`` (N,) seconds, NaN for points without one) → ``"gps_time"``; else the most common
    header creation date of its source files (ties: the earliest) → ``"header_creation_date"``; else None."""
    from indexer.io import gps_to_utc

    if gps_time is not None:
        t = gps_time[~np.isnan(gps_time)]
        if len(t):
            return gps_to_utc(float(np.median(t))).date().isoformat(), "gps_time"
    dates = Counter(s.creation_date for s in srcs if s.creation_date)
    if not dates:
        return None, None
    best = max(dates.values())
    return min(d for d, c in dates.items() if c == best), "header_creation_date"


def preprocess_one(args: tuple[Any, ...]) -> tuple[str, Any]:
    """``(center, points, classification, tile_id, ground, min_points, half)`` → ("ok", ``model.preprocess.Submap``)
    | ("skip", reason). Ground ``auto``: ASPRS class 2 when the tile has such points, else CSF."""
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


def ordered_map(fn: Callable[[Any], T], items: Iterable[tuple[M, Any]], workers: int, window: int = 4
                ) -> Iterator[tuple[M, T]]:
    """``(meta, fn(arg))`` for each ``(meta, arg)``, in order: inline (``workers`` ≤ 1) or on a pool of ``workers``
    processes with at most ``window × workers`` arguments in flight (flat memory). ``fn`` module-level."""
    if workers <= 1:
        for meta, arg in items:
            yield meta, fn(arg)
        return
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=workers) as pool:
        inflight: deque[tuple[M, Any]] = deque()
        for meta, arg in items:
            inflight.append((meta, pool.submit(fn, arg)))
            if len(inflight) >= window * workers:
                m, fut = inflight.popleft()
                yield m, fut.result()
        while inflight:
            m, fut = inflight.popleft()
            yield m, fut.result()


def _tiled(job: StripJob, strip: Strip, report: Any, secs: dict[str, float]) -> Iterator[Any]:
    """The strip's tiles (``indexer.tiling.TilePoints``), the time spent reading and tiling added to
    ``secs["read+tile"]``."""
    from indexer.tiling import iter_tiles

    it = iter_tiles(list(strip.files), utm_epsg=job.utm_epsg, crs=job.crs, stride=job.stride,
                      tile_size=job.tile_size, min_points=job.min_points, policy=job.policy, extent=strip.extent,
                      chunk_size=job.chunk_size, report=report, adjusted_gps_time=True)
    while True:
        t = time.perf_counter()
        sub = next(it, None)
        secs["read+tile"] += time.perf_counter() - t
        if sub is None:
            return
        yield sub


def _accepted(job: StripJob, subs: Iterable[Any], first_idx: int, done_through: int
              ) -> Iterator[tuple[PreparedTile, tuple[Any, ...]]]:
    """The tiles to preprocess — numbered from ``first_idx + 1``, past ``done_through`` (covered by shards of an
    interrupted run) and in the cells to compute — as (their :class:`PreparedTile` less the points, the
    :func:`preprocess_one` arguments)."""
    from indexer.tiling import faiss_id, grid_index, tile_id

    h = job.tile_size / 2.0
    idx = first_idx
    for sub in subs:
        idx += 1
        if idx <= done_through:
            continue
        g = grid_index(sub.center, job.stride)
        if job.restrict is not None and g not in job.restrict:
            continue
        e, n = float(sub.center[0]), float(sub.center[1])
        srcs = [s for s in job.sources if touches((e - h, n - h, e + h, n + h), s.utm_bounds)]
        acq, dsrc = tile_dates(sub.gps_time, srcs)
        tid = tile_id(job.city, job.zone, e, n)
        meta = PreparedTile(idx=idx, tile_id=tid, faiss_id=faiss_id(g[0], g[1], job.utm_epsg), center=(e, n),
                            source_files=[s.path.name for s in srcs], acquisition_date=acq, date_source=dsrc)
        yield meta, (sub.center, sub.points, sub.classification, tid, job.ground, job.min_points, h)


def prepare_strip(job: StripJob, strip: Strip, first_idx: int, done_through: int
                  ) -> Iterator[PreparedTile | StripReport]:
    """Stages 2–3 for one strip: tile, date and preprocess its tiles (see :func:`_accepted`), yielding each
    :class:`PreparedTile` in the tiler's order, then one :class:`StripReport`."""
    from indexer.tiling import TilingReport, grid_index

    rep = TilingReport()
    secs = {"read+tile": 0.0, "ground+preprocess": 0.0}
    t = time.perf_counter()
    for meta, (status, val) in ordered_map(preprocess_one, _accepted(job, _tiled(job, strip, rep, secs), first_idx,
                                                                      done_through), job.workers):
        if status == "skip":
            meta.skip = val
        else:
            meta.points, meta.n_input, meta.n_nonground = val.points, int(val.n_input), int(val.n_nonground)
        secs["ground+preprocess"] += time.perf_counter() - t
        yield meta
        t = time.perf_counter()
    secs["ground+preprocess"] += time.perf_counter() - t - secs["read+tile"]
    sparse = sum(1 for sk in rep.skipped if job.restrict is None or grid_index(sk.center, job.stride) in job.restrict)
    yield StripReport(tiles=rep.n_yielded, sparse=sparse, seconds=secs, peak_rss_mib=peak_rss_mib())


# ------------------------------------------------------------------------------------------------ processes


def peak_rss_mib() -> float:
    """This process's peak RSS (MiB): ``VmHWM`` from ``/proc/self/status`` where it exists (``ru_maxrss`` keeps the
    parent's high-water mark across ``exec``, so a job started by a large process would report that), else
    ``ru_maxrss``."""
    import resource
    import sys

    try:
        with open("/proc/self/status", encoding="ascii", errors="replace") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kb / 1024.0 if sys.platform != "darwin" else kb / 1024.0 / 1024.0


def _exit_with_parent(ppid: int, every_s: float = 0.5) -> None:
    """Child thread: end this process once its parent (the job) is gone, so a worker of a killed job never
    writes on."""
    while True:
        time.sleep(every_s)
        if os.getppid() != ppid:
            os._exit(1)


def _stream_main(conn: Any, fn: Callable[..., Iterable[Any]], args: tuple[Any, ...]) -> None:
    """Child: send ``("item", x)`` for each item of ``fn(*args)``, then ``("end", None)``, or ``("error", exc)``."""
    threading.Thread(target=_exit_with_parent, args=(os.getppid(),), daemon=True).start()
    try:
        for item in fn(*args):
            conn.send(("item", item))
        conn.send(("end", None))
    except BaseException as exc:  # noqa: BLE001 - every failure is reported to the parent
        conn.send(("error", _portable(exc)))
    finally:
        conn.close()


def _portable(exc: BaseException) -> BaseException:
    """``exc`` when it survives pickling, else its text as an ``OSError`` (for I/O errors, e.g. rasterio's) or a
    ``RuntimeError``."""
    import pickle

    try:
        pickle.loads(pickle.dumps(exc))
    except Exception:  # noqa: BLE001 - whatever fails to pickle or unpickle travels as text
        return (OSError if isinstance(exc, OSError) else RuntimeError)(f"{type(exc).__name__}: {exc}")
    return exc


def _drain(conn: Any, q: queue.Queue[tuple[str, Any]], stop: threading.Event) -> None:
    """Parent thread: move the child's messages into ``q`` (bounded: the child runs at most that far ahead)."""
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            msg = ("died", None)
        except Exception as exc:  # noqa: BLE001 - a message that does not unpickle ends the stream as an error
            msg = ("error", RuntimeError(f"a worker's message could not be read: {exc}"))
        while not stop.is_set():
            try:
                q.put(msg, timeout=0.2)
                break
            except queue.Full:
                continue
        if msg[0] != "item" or stop.is_set():
            return


WORKER_MMAP_THRESHOLD = 1 << 20
"""glibc serves a worker's allocations of this many bytes or more by ``mmap`` (given to the OS on free), set
through ``GLIBC_TUNABLES`` at its start: the tiler's large arrays (LAZ chunks, the band buffer) then do not
fragment the heap (peak RSS of tiling the 1 km² benchmark city: 980 MiB without, 712 MiB with). Ignored where the C
library is not glibc."""


def start_worker(fn: Callable[..., Iterable[Any]], args: tuple[Any, ...]) -> tuple[Any, Any]:
    """Start a fresh interpreter (``sys.executable``, this process's import path, nothing else inherited: no
    re-run of the caller's ``__main__``, whatever its threads) that streams the items of ``fn(*args)`` back
    (:func:`_stream_main`); its environment adds :data:`WORKER_MMAP_THRESHOLD` to ``GLIBC_TUNABLES``. Returns the
    ``subprocess.Popen`` and this end of its ``multiprocessing`` connection."""
    import socket
    import subprocess
    import sys
    from multiprocessing.connection import Connection

    mine, theirs = socket.socketpair()
    tunable = f"glibc.malloc.mmap_threshold={WORKER_MMAP_THRESHOLD}"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    env["GLIBC_TUNABLES"] = f"{env['GLIBC_TUNABLES']}:{tunable}" if env.get("GLIBC_TUNABLES") else tunable
    fd = theirs.fileno()
    proc = subprocess.Popen([sys.executable, "-c", f"from indexer.index_stream import worker_main; worker_main({fd})"],
                            env=env, pass_fds=(fd,))
    theirs.close()
    conn = Connection(mine.detach())
    conn.send((fn, args))
    return proc, conn


def worker_main(fd: int) -> None:
    """Entry of a worker interpreter (:func:`start_worker`): receive ``(fn, args)`` on ``fd``, stream the items."""
    from multiprocessing.connection import Connection

    conn = Connection(fd)
    fn, args = conn.recv()
    _stream_main(conn, fn, args)


def stream_from_child(fn: Callable[..., Iterable[T]], *args: Any, depth: int = 64) -> Iterator[T]:
    """The items of ``fn(*args)`` (a module-level generator function, picklable arguments), computed in a fresh
    worker process (:func:`start_worker`) at most ``depth`` items ahead of the caller. Its exceptions are raised
    here; a worker that dies raises :class:`IndexJobError`. The process is ended when the caller stops."""
    import subprocess

    proc, conn = start_worker(fn, args)
    q: queue.Queue[tuple[str, Any]] = queue.Queue(maxsize=max(1, depth))
    stop = threading.Event()
    reader = threading.Thread(target=_drain, args=(conn, q, stop), daemon=True)
    reader.start()
    try:
        while True:
            kind, val = q.get()
            if kind == "item":
                yield val
            elif kind == "error":
                raise val
            elif kind == "end":
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(10)
                return
            else:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(5)
                raise IndexJobError(f"a worker process of the job died (exit code {proc.returncode}); see its "
                                    "messages above, fix the cause and run again with --resume")
    finally:
        stop.set()
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        reader.join()
        conn.close()


def run_in_child(fn: Callable[..., T], *args: Any) -> T:
    """``fn(*args)`` (module-level, picklable arguments and result) computed in a fresh worker process."""
    out: list[T] = list(stream_from_child(_as_stream, fn, args, depth=1))
    return out[0]


def _as_stream(fn: Callable[..., T], args: tuple[Any, ...]) -> Iterator[T]:
    yield fn(*args)


@dataclass
class TileStream:
    """The plan's :class:`PreparedTile` s in the tiler's order, strip by strip, each strip in a fresh worker
    process (:func:`prepare_strip` through :func:`stream_from_child`, at most ``depth`` tiles ahead). Tiles
    numbered up to ``done_through`` (covered by the shards of an interrupted run) are counted, not prepared. After
    the iteration: ``consumed`` (the tiles the tiler yielded, in all), ``sparse`` (reason → cells skipped by the
    tiler), ``seconds`` and ``peak_rss_worker_mib`` (the largest worker's peak)."""

    plan: IndexPlan
    done_through: int = 0
    depth: int = 64
    progress: Callable[[int], Any] | None = None
    consumed: int = 0
    sparse: Counter[str] = field(default_factory=Counter)
    seconds: dict[str, float] = field(default_factory=lambda: {"read+tile": 0.0, "ground+preprocess": 0.0})
    peak_rss_worker_mib: float = 0.0

    def __iter__(self) -> Iterator[PreparedTile]:
        job = StripJob.from_plan(self.plan)
        for strip in plan_strips(self.plan):
            seen = self.consumed
            for item in stream_from_child(prepare_strip, job, strip, self.consumed, self.done_through,
                                          depth=self.depth):
                if isinstance(item, StripReport):
                    self._strip_done(item)
                else:
                    self._tick(item.idx - seen)
                    seen = item.idx
                    yield item
            self._tick(self.consumed - seen)

    def _strip_done(self, rep: StripReport) -> None:
        self.consumed += rep.tiles
        if rep.sparse:
            self.sparse[f"fewer than --min-points {self.plan.cfg.min_points} points in the square"] += rep.sparse
        for k, v in rep.seconds.items():
            self.seconds[k] += v
        self.peak_rss_worker_mib = max(self.peak_rss_worker_mib, rep.peak_rss_mib)

    def _tick(self, n: int) -> None:
        if self.progress is not None and n > 0:
            self.progress(n)
