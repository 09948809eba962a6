"""The indexing job behind ``agloc index``, as stages: plan → tiles → preprocessing → shards → merge → build and swap.

1. **Plan** (``indexer.index_plan.plan_job``): inputs expanded and probed, headers, checksums, CRS, the UTM zone,
   append checks, the grid cells to compute. Nothing is written.
2–3. **Tiles and preprocessing** (``indexer.index_stream.TileStream``): strip by strip, each strip in a fresh
   worker process, tiled across file borders, dated and preprocessed; only the (4096, 3) result of each tile
   reaches this process. ``engine="ray"`` runs stages 2–4 on Ray instead (``indexer.ray_engine``).
4. **Shards** (:func:`write_shards`): batches embedded and written to checkpoint shards in ``STORE.partial/``.
5. **Rasters** (:func:`raster_stage`): one more streaming pass over the files in a worker process writes the
   DTM/DSM/nDSM COGs (``indexer.raster``) into ``STORE.partial/rasters`` (reused by ``--resume`` once complete).
6. **Merge** (:func:`merge_tiles`): the shards read back, plus, for an append, the old store's untouched tiles.
7. **Build and swap** (:func:`build_and_swap`): ``indexer.store.build_store`` into ``STORE.partial/store``,
   renamed to ``STORE`` (an append first moves the old store to ``STORE.prev``).

Memory. The reading and tiling of a strip and the raster pass run in worker processes (spawned, with glibc's mmap
threshold at 1 MiB: ``indexer.index_stream.start_worker``) that exit when done, so their memory returns to the OS;
this process holds the model, a few batches and, for the final build, the descriptors and records (O(tiles)). The
peak is set by the strip width and the files' size, not the city's area.

Crash safety. After each batch a shard ``shards/NNNNNN.npz`` (descriptors, FAISS ids) + ``NNNNNN.json`` (tile
records, skipped tiles, the number of tiles the tiler yielded so far) is written atomically (tmp + rename).
``job.json`` holds the job's fingerprint: ``resume=True`` checks it, skips the tiles the shards cover and
continues with the same batch boundaries, so the result is the same as an uninterrupted run (byte for byte,
``created_utc`` aside, for an embedder whose output per tile does not depend on its batch). An append swaps
with two renames; ``--append --resume`` finishes a swap interrupted between them. A running service keeps its
open store until it reloads; ``STORE.prev`` may be deleted at any time.

Dates. A tile's acquisition date is the UTC date of the median GPS time of its points from files with adjusted
standard GPS time (``indexer.io.gps_to_utc``), ``date_source = "gps_time"``; else the most common header creation
date of its source files (ties: the earliest), ``"header_creation_date"``. The manifest's per-file date is the
same rule applied to the file's first chunk (``indexer.io.las_gps_date``).
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from indexer.crs import parse_utm_zone
from indexer.index_plan import (
    GROUND_CHOICES,
    JOB_FORMAT,
    IndexConfig,
    IndexJobError,
    IndexPlan,
    SourceFile,
    check_target,
    describe_sources,
    expand_inputs,
    plan_job,
    probe_file,
    probe_inputs,
    progress_bar,
    touches,
)
from indexer.index_stream import PreparedTile, TileStream, peak_rss_mib, run_in_child
from indexer.io import gps_to_utc
from model.files import atomic_bytes
from model.visibility import PackedOccupancy, scores_partial_views

__all__ = [
    "GROUND_CHOICES", "JOB_FORMAT", "EmbedderLike", "IndexConfig", "IndexJobError", "IndexSummary", "SourceFile",
    "describe_sources", "expand_inputs", "gps_to_utc", "load_embedder", "parse_utm_zone", "probe_file",
    "probe_inputs", "run_index",
]
OnShard = Callable[[int], None]
"""Called with the number of complete shards after each shard is written (tests inject a crash here)."""


class EmbedderLike(Protocol):
    """What the job needs of an embedder (``model.embed.Embedder`` satisfies it)."""

    name: str
    model_hash: str
    config: Any
    dim: int

    def embed(self, points: np.ndarray) -> np.ndarray:
        """(B, N_POINTS, 3) float32 in [-1, 1] → (B, C) float32."""
        ...


@dataclass
class IndexSummary:
    """What a job did: tiles written/kept/embedded, skipped (reason → count), seconds per stage (stages 2–4
    overlap: the workers tile while this process embeds; ``stream_s`` is their wall time), peak RSS (MiB) of this
    process, of it after streaming and after the rasters, and of the largest worker process."""

    store: Path
    tiles: int = 0
    embedded: int = 0
    kept: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)
    total_s: float = 0.0
    peak_rss_mib: float = 0.0
    resumed_tiles: int = 0
    peak_rss_stream_mib: float = 0.0
    peak_rss_raster_mib: float = 0.0
    peak_rss_workers_mib: float = 0.0
    stream_s: float = 0.0
    raster_bytes: int = 0
    skipped_files: list[str] = field(default_factory=list)
    pushed_to: str | None = None
    pushed_bytes: int = 0

    def text(self) -> str:
        """A human-readable summary (the CLI prints it)."""
        lines = [f"store: {self.store}", f"tiles written: {self.tiles} (embedded {self.embedded}, kept {self.kept}"
                 + (f", resumed past {self.resumed_tiles} tiles" if self.resumed_tiles else "") + ")"]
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
                     " after the rasters, before the final build of FAISS, graph and SQLite);"
                     f" largest worker process {self.peak_rss_workers_mib:.0f} MiB")
        if self.raster_bytes:
            lines.append(f"rasters: {self.raster_bytes / 2**20:.1f} MiB")
        if self.pushed_to:
            lines.append(f"pushed to {self.pushed_to}: {self.pushed_bytes / 2**20:.1f} MiB uploaded"
                         f" ({self.seconds.get('push', 0.0):.1f} s)")
        return "\n".join(lines)


def load_embedder(name_or_path: str) -> EmbedderLike:
    """``model.embed.Embedder.load(name_or_path)`` (a shipped model by name, or a path); ``IndexJobError`` when
    the weights or their card are missing or invalid."""
    from model.embed import Embedder

    try:
        return Embedder.load(name_or_path)
    except (FileNotFoundError, ValueError) as exc:
        raise IndexJobError(f"--model {name_or_path}: {exc}") from exc


def model_er_k(embedder: Any) -> int:
    """The ER neighbourhood the model's card chose on its validation set (``card["er_k"]["k"]``), else
    the store default: the service re-ranks with it unless a request asks for another k."""
    from indexer.store import DEFAULT_K

    card = getattr(embedder, "card", None) or {}
    k = (card.get("er_k") or {}).get("k") if isinstance(card, dict) else None
    return int(k) if k else DEFAULT_K


# --------------------------------------------------------------------------------------------- shards


@dataclass
class Shards:
    """The checkpoint shards of a job in ``dir``: ``count`` complete, covering the first ``consumed`` tiles
    the tiler yielded and ``embedded`` tiles; ``on_shard`` is called after each new one."""

    dir: Path
    count: int = 0
    consumed: int = 0
    embedded: int = 0
    on_shard: OnShard | None = None

    @classmethod
    def scan(cls, shard_dir: Path, on_shard: OnShard | None = None) -> Shards:
        """Where an interrupted job stands, over the complete shards (json present, written after the npz); stale
        partial files beyond the last complete shard are removed."""
        s = cls(shard_dir, on_shard=on_shard)
        while (shard_dir / f"{s.count:06d}.json").is_file() and (shard_dir / f"{s.count:06d}.npz").is_file():
            meta = json.loads((shard_dir / f"{s.count:06d}.json").read_text())
            s.consumed = int(meta["consumed"])
            s.embedded += len(meta["records"])
            s.count += 1
        for p in shard_dir.iterdir():
            stem = p.name.split(".")[0]
            if not stem.isdigit() or int(stem) >= s.count:
                p.unlink()
        return s

    def write(self, desc: np.ndarray, recs: list[Any], skipped: list[str], consumed: int,
              occupancy: PackedOccupancy | None = None) -> None:
        """Shard number ``count``: descriptors (B, C) float32, FAISS ids and the tiles' packed occupancy (when
        given), then its records, skips, ``consumed`` and the occupancy's grid (the npz first, so a shard with its
        json is complete)."""
        import io as _io

        buf = _io.BytesIO()
        arrays = {"descriptors": np.asarray(desc, dtype=np.float32),
                  "faiss_ids": np.array([r.faiss_id for r in recs], dtype=np.int64)}
        if occupancy is not None:
            arrays["occupancy"] = np.asarray(occupancy.bits, np.uint8)
        np.savez(buf, **arrays)
        atomic_bytes(self.dir / f"{self.count:06d}.npz", buf.getvalue())
        meta = {"seq": self.count, "consumed": consumed, "records": [r.to_json() for r in recs], "skipped": skipped,
                "occupancy_grid": None if occupancy is None else [occupancy.grid[0], occupancy.grid[1],
                                                                  list(occupancy.grid[2])]}
        atomic_bytes(self.dir / f"{self.count:06d}.json", json.dumps(meta, sort_keys=True).encode())
        self.count += 1
        self.embedded += len(recs)
        self.consumed = consumed
        if self.on_shard is not None:
            self.on_shard(self.count)

    def read(self) -> tuple[np.ndarray, PackedOccupancy | None, list[Any], Counter[str]]:
        """All complete shards: descriptors (M, C) float32 (``(0, 0)`` when none), the tiles' occupancy (None
        unless every shard with tiles has it), tile records (M), skipped tiles (reason → count)."""
        from indexer.store import TileRecord

        descs: list[np.ndarray] = []
        occs: list[PackedOccupancy | None] = []
        recs: list[TileRecord] = []
        skipped: Counter[str] = Counter()
        for seq in range(self.count):
            meta = json.loads((self.dir / f"{seq:06d}.json").read_text())
            grid = meta.get("occupancy_grid")
            with np.load(self.dir / f"{seq:06d}.npz") as z:
                d = z["descriptors"]
                if len(d):
                    occs.append(None if grid is None else
                                PackedOccupancy(z["occupancy"], (int(grid[0]), int(grid[1]), tuple(grid[2]))))
            if len(d):
                descs.append(d)
            recs.extend(TileRecord.from_json(r) for r in meta["records"])
            skipped.update(meta["skipped"])
        desc = np.concatenate(descs) if descs else np.zeros((0, 0), np.float32)
        return desc, PackedOccupancy.joined(occs), recs, skipped


def open_workdir(plan: IndexPlan, on_shard: OnShard | None = None) -> Shards:
    """``STORE.partial/`` with its ``job.json``: kept for ``--resume`` when the fingerprint matches (refused when it
    differs), else started afresh; a half-built ``store/`` inside is removed. Returns its shards."""
    partial, fingerprint = plan.partial, json.loads(json.dumps(plan.fingerprint()))
    if partial.exists():
        if plan.cfg.resume and (partial / "job.json").is_file():
            if json.loads((partial / "job.json").read_text()) != fingerprint:
                raise IndexJobError(f"--resume: {partial} belongs to a different job (inputs, parameters or model "
                                    "differ); delete it or run without --resume")
        else:
            if plan.cfg.resume:
                print(f"agloc index: {partial} has no job file; starting afresh", file=sys.stderr)
            shutil.rmtree(partial)
    if not partial.exists():
        (partial / "shards").mkdir(parents=True)
        atomic_bytes(partial / "job.json", json.dumps(fingerprint, sort_keys=True).encode())
    if (partial / "store").exists():
        shutil.rmtree(partial / "store")
    return Shards.scan(partial / "shards", on_shard)


def tile_record(t: PreparedTile, half: float) -> Any:
    """The store's ``TileRecord`` of a preprocessed tile (``half``: half the tile edge, metres)."""
    from indexer.store import TileRecord

    e, n = t.center
    return TileRecord(tile_id=t.tile_id, faiss_id=t.faiss_id, easting=e, northing=n,
                      footprint_utm=(e - half, n - half, e + half, n + half), n_points=t.n_input,
                      n_nonground=t.n_nonground, source_files=t.source_files, acquisition_date=t.acquisition_date,
                      date_source=t.date_source)


def embed_batch(batch: list[PreparedTile], embedder: EmbedderLike, half: float, dim: int
                ) -> tuple[np.ndarray, PackedOccupancy | None, list[Any], list[str]]:
    """One batch → (descriptors (B', C) float32 of its tiles with points, their packed polar occupancy when the
    embedder can score partial views (``model.visibility.scores_partial_views``; else None), their records, the skip
    reasons); tiles that come with their descriptor (and occupancy: embedded by the engine) are not embedded again."""
    ok = [t for t in batch if t.points is not None or t.descriptor is not None]
    grid = embedder.grid if scores_partial_views(embedder) else None  # type: ignore[attr-defined]
    occ = None
    if ok and all(t.descriptor is not None for t in ok):
        d = np.stack([t.descriptor for t in ok]).astype(np.float32)  # type: ignore[misc]
        if grid is not None and all(t.occupancy is not None for t in ok):
            occ = PackedOccupancy(np.stack([t.occupancy for t in ok]).astype(np.uint8), grid)  # type: ignore[misc]
    elif ok:
        pts = np.stack([t.points for t in ok]).astype(np.float32)
        d = np.asarray(embedder.embed(pts), dtype=np.float32)
        occ = None if grid is None else PackedOccupancy.of(embedder, pts)
    else:
        d = np.zeros((0, dim or 1), dtype=np.float32)
    return d, occ, [tile_record(t, half) for t in ok], [t.skip for t in batch if t.skip is not None]


def write_shards(tiles: Iterable[PreparedTile], consumed: Callable[[], int], embedder: EmbedderLike, plan: IndexPlan,
                 shards: Shards, secs: dict[str, float]) -> None:
    """Stage 4: embed the tiles in batches of ``batch_size`` (skipped ones count) and write one shard per batch,
    recording the tiles the tiler yielded up to its last one (``consumed()`` after the stream for the last)."""
    batch: list[PreparedTile] = []
    bar = progress_bar(None, "embedding", plan.cfg.progress, "tile")
    bar.update(shards.embedded)

    def flush(upto: int) -> None:
        t = time.perf_counter()
        d, occ, recs, skipped = embed_batch(batch, embedder, plan.half, plan.model.dim)
        t1 = time.perf_counter()
        shards.write(d, recs, skipped, upto, occ)
        secs["embed"] += t1 - t
        secs["write"] += time.perf_counter() - t1
        bar.update(len(recs))
        batch.clear()

    try:
        for t in tiles:
            batch.append(t)
            if len(batch) >= plan.cfg.batch_size:
                flush(t.idx)
        if batch:
            flush(consumed())
    finally:
        bar.close()


def stream_local(plan: IndexPlan, embedder: EmbedderLike, shards: Shards, secs: dict[str, float]
                 ) -> tuple[Counter[str], float]:
    """Stages 2–4 on the local engine; returns the sparse cells the tiler skipped and the workers' peak RSS."""
    from indexer.index_stream import grid_candidates

    bar = progress_bar(len(grid_candidates(plan)), "tiling", plan.cfg.progress, "tile")
    stream = TileStream(plan, done_through=shards.consumed, depth=2 * plan.cfg.batch_size, progress=bar.update)
    try:
        write_shards(stream, lambda: stream.consumed, embedder, plan, shards, secs)
    finally:
        bar.close()
    for k, v in stream.seconds.items():
        secs[k] += v
    return stream.sparse, stream.peak_rss_worker_mib


# --------------------------------------------------------------------------------------------- rasters


def _build_raster_layer(files: list[str], out: str, kw: dict[str, Any], old_store: str | None,
                        new_bounds: list[tuple[float, float, float, float]], progress: bool) -> None:
    """Worker: ``indexer.raster.build_rasters`` over ``files`` into ``out``; blocks whose halo touches no new file
    are copied from ``old_store``'s layer. ``RasterError`` becomes :class:`IndexJobError`."""
    from indexer.raster import RasterError, RasterLayer, build_rasters, las_sources

    params = kw["params"]
    bm, hm = params.block_m, params.halo * params.res + 1.0

    def recompute(bx: int, by: int) -> bool:
        box = (bx * bm - hm, by * bm - hm, (bx + 1) * bm + hm, (by + 1) * bm + hm)
        return any(touches(box, b) for b in new_bounds)

    bar = progress_bar(None, "rasters", progress, "block")
    try:
        old = RasterLayer.open(old_store) if old_store is not None else None
        build_rasters(las_sources(files, utm_epsg=kw["utm_epsg"], crs=kw["crs"], chunk_size=kw["chunk_size"]), out,
                      utm_epsg=kw["utm_epsg"], extent=kw["extent"], params=params, old=old, recompute=recompute,
                      progress=bar.update)
    except RasterError as exc:
        raise IndexJobError(f"rasters: {exc}") from exc
    finally:
        bar.close()


def raster_stage(plan: IndexPlan) -> Path | None:
    """Stage 5: the raster layer (``indexer.raster``) into ``partial/rasters`` in a worker process (None with
    ``raster_res`` 0). For an append, only the blocks whose halo touches a new file (or that lie outside the old
    grid) are computed; the others are copied from the old store. A finished layer (``done`` marker) is reused."""
    from indexer.raster import RasterError, RasterParams

    cfg = plan.cfg
    if cfg.raster_res <= 0:
        return None
    out = plan.partial / "rasters"
    if (out / "done").is_file():
        return out
    if out.exists():
        shutil.rmtree(out)
    try:
        params = RasterParams(res=float(cfg.raster_res), **({"strip_width_m": 1e9} if cfg.strip_width <= 0 else {}))
    except RasterError as exc:
        raise IndexJobError(f"--raster-res: {exc}") from exc
    old_layer = plan.old.rasters if plan.old is not None else None
    if old_layer is not None:
        if abs(old_layer.res - params.res) > 1e-9:
            raise IndexJobError(f"--append: --raster-res {params.res} differs from the store's {old_layer.res}")
        try:
            params = params.with_values_of(old_layer)  # e.g. a store rounded to another quantum keeps it
        except RasterError as exc:
            raise IndexJobError(f"--append: the store's raster parameters: {exc}") from exc
    kw = {"utm_epsg": plan.utm_epsg, "crs": cfg.crs, "chunk_size": cfg.chunk_size, "extent": plan.extent,
          "params": params}
    run_in_child(_build_raster_layer, [str(s.path) for s in plan.sources], str(out), kw,
                 str(plan.out) if old_layer is not None else None, [s.utm_bounds for s in plan.new_sources],
                 cfg.progress)
    atomic_bytes(out / "done", b"ok\n")
    return out


# --------------------------------------------------------------------------------------------- merge, build


def merge_tiles(plan: IndexPlan, shards: Shards
                ) -> tuple[np.ndarray, PackedOccupancy | None, list[Any], Counter[str], int]:
    """Stage 6: the shards' descriptors, occupancy and records, then (append) the old store's tiles outside the
    cells computed; returns (descriptors (M, C) float32, occupancy (None unless every tile has it), records (M),
    skipped tiles, kept tiles)."""
    from indexer.store import TileRecord
    from indexer.tiling import faiss_id_to_grid

    shard_desc, shard_occ, recs, skipped = shards.read()
    all_desc = [shard_desc] if len(shard_desc) else []
    occs = [shard_occ] if len(shard_desc) else []
    kept = 0
    if plan.old is not None:
        old, restrict = plan.old, plan.restrict or frozenset()
        keep = [r for r, fid in enumerate(np.asarray(old.faiss_ids)) if faiss_id_to_grid(int(fid))[1:] not in restrict]
        if keep:
            all_desc.append(np.asarray(old.descriptors[keep], dtype=np.float32))
            occs.append(None if old.occupancy is None else old.occupancy.take(np.asarray(keep, np.int64)))
            recs.extend(TileRecord(tile_id=t.tile_id, faiss_id=t.faiss_id, easting=t.easting, northing=t.northing,
                                   footprint_utm=t.footprint_utm, n_points=t.n_points, n_nonground=t.n_nonground,
                                   source_files=t.source_files, acquisition_date=t.acquisition_date,
                                   date_source=t.date_source) for t in old.tiles_by_rows(keep))
        kept = len(keep)
    dim = plan.model.dim or (all_desc[0].shape[1] if all_desc else 1)
    desc = np.concatenate(all_desc) if all_desc else np.zeros((0, dim), dtype=np.float32)
    occupancy = PackedOccupancy.joined(occs)
    if occupancy is None and any(o is not None for o in occs):
        print(f"agloc index: {plan.out} holds no tile occupancy (indexed before stores kept it), so the grown store has"
              " none either and scans that saw part of the circle keep their cosine order; index it again from"
              " scratch to keep it", file=sys.stderr)
    return desc, occupancy, recs, skipped, kept


def build_and_swap(plan: IndexPlan, desc: np.ndarray, occupancy: PackedOccupancy | None, recs: list[Any],
                   raster_dir: Path | None, secs: dict[str, float]) -> None:
    """Stage 7: ``build_store`` (with the tiles' ``occupancy`` when every tile has it) into ``partial/store``, then the swap (an append moves ``STORE`` to ``STORE.prev``
    first) and the partial directory removed."""
    from indexer.manifest import ManifestExtra
    from indexer.store import build_store

    cfg = plan.cfg
    timings: dict[str, float] = {}
    t = time.perf_counter()
    build_store(plan.partial / "store", descriptors=desc, tiles=recs, model=plan.model, city=cfg.city,
                utm_epsg=plan.utm_epsg, tile_size=cfg.tile_size, stride=cfg.stride, min_points=cfg.min_points,
                sources=[s.record() for s in plan.sources], index=cfg.index, default_k=plan.er_k,
                extra=ManifestExtra(ground=cfg.ground, edge_policy=cfg.policy, crs=cfg.crs, batch_size=cfg.batch_size),
                timings=timings, rasters=raster_dir, skipped_sources=plan.skipped_sources, occupancy=occupancy)
    secs["graph"] += timings.get("graph", 0.0)
    secs["write"] += time.perf_counter() - t - timings.get("graph", 0.0)
    if plan.old is not None:
        plan.old.close()
        if plan.prev.exists():
            shutil.rmtree(plan.prev)
        os.rename(plan.out, plan.prev)
    os.rename(plan.partial / "store", plan.out)
    shutil.rmtree(plan.partial)


def finish_interrupted_swap(cfg: IndexConfig, out: Path, partial: Path, prev: Path) -> int | None:
    """``--append --resume`` after a crash between the two renames of the swap (the new store complete in
    ``partial/store``, ``STORE.prev`` present, ``STORE`` absent): finish it and return the store's tile count;
    None when there is no such swap to finish."""
    if not (cfg.append and cfg.resume and not out.exists() and prev.is_dir()
            and (partial / "store" / "manifest.json").is_file()):
        return None
    os.rename(partial / "store", out)
    shutil.rmtree(partial)
    print(f"agloc index: finished the interrupted swap of {out}", file=sys.stderr)
    return int(json.loads((out / "manifest.json").read_text())["counts"]["tiles"])


def run_index(cfg: IndexConfig, embedder: EmbedderLike | None = None, *, on_shard: OnShard | None = None
              ) -> IndexSummary:
    """Run one indexing job (see the module docstring); returns its summary. ``embedder`` overrides ``cfg.model``
    (tests pass a stand-in); ``on_shard`` is called with the shard count after each shard (tests inject crashes).
    With ``cfg.push_to`` the store is built at ``cfg.out`` and then pushed (:func:`indexer.remote.push`)."""
    if cfg.push_to is None:
        return build_index(cfg, embedder, on_shard=on_shard)
    from indexer.remote import RemoteError, prepare_push_target, push

    prepare_push_target(cfg)
    summary = build_index(cfg, embedder, on_shard=on_shard)
    t = time.perf_counter()
    try:
        summary.pushed_bytes = push(summary.store, cfg.push_to, progress=cfg.progress)
    except RemoteError as exc:
        raise RemoteError(f"{exc}; the store is complete at {summary.store}: once the cause is fixed, push it with"
                          f" agloc push {summary.store} {cfg.push_to}") from exc
    summary.pushed_to = cfg.push_to
    summary.seconds["push"] = round(time.perf_counter() - t, 3)
    summary.total_s += summary.seconds["push"]
    return summary


def build_index(cfg: IndexConfig, embedder: EmbedderLike | None = None, *, on_shard: OnShard | None = None
                ) -> IndexSummary:
    """Build the store at ``cfg.out`` (stages 1–6 of the module docstring), ``cfg.push_to`` aside."""
    from indexer.store import ModelInfo

    t_start = time.perf_counter()
    out, partial, prev = check_target(cfg)
    swapped = finish_interrupted_swap(cfg, out, partial, prev)
    if swapped is not None:
        return IndexSummary(store=out, tiles=swapped, total_s=time.perf_counter() - t_start, peak_rss_mib=peak_rss_mib())
    if cfg.append and not out.exists():
        raise IndexJobError(f"--append: {out} does not exist; build it first")
    source = None
    if embedder is None:  # first, so that a bad --model fails before any file is read
        embedder = load_embedder(cfg.model)
        # what `agloc serve` loads: a shipped model's name as given, a weights path made absolute
        source = str(Path(cfg.model).resolve()) if Path(cfg.model).suffix == ".safetensors" else cfg.model
    plan = plan_job(cfg, (out, partial, prev), ModelInfo.from_embedder(embedder, source=source), model_er_k(embedder))
    secs = {"probe": 0.0, "read+tile": 0.0, "ground+preprocess": 0.0, "embed": 0.0, "raster": 0.0, "graph": 0.0,
            "write": 0.0} | plan.seconds
    shards = open_workdir(plan, on_shard)
    resumed, t_stream = shards.consumed, time.perf_counter()
    if cfg.engine == "ray":
        from indexer.ray_engine import stream_ray

        sparse, rss_workers = stream_ray(plan, embedder, shards, secs)
    else:
        sparse, rss_workers = stream_local(plan, embedder, shards, secs)
    rss_stream, stream_s = peak_rss_mib(), time.perf_counter() - t_stream
    t = time.perf_counter()
    raster_dir = raster_stage(plan)
    secs["raster"] += time.perf_counter() - t
    rss_raster = peak_rss_mib()
    t = time.perf_counter()
    desc, occupancy, recs, skipped, kept = merge_tiles(plan, shards)
    secs["write"] += time.perf_counter() - t
    skipped.update(sparse)
    if not recs:
        why = ", ".join(f"{n} {r}" for r, n in sorted(skipped.items())) or "no grid centre in the data"
        raise IndexJobError(f"no tiles to write (skipped: {why}); a sparse ALS file needs a lower --min-points")
    build_and_swap(plan, desc, occupancy, recs, raster_dir, secs)
    return IndexSummary(store=out, tiles=len(recs), embedded=shards.embedded, kept=kept, skipped=dict(skipped),
                        seconds={k: round(v, 3) for k, v in secs.items()}, total_s=time.perf_counter() - t_start,
                        peak_rss_mib=peak_rss_mib(), resumed_tiles=resumed, peak_rss_stream_mib=rss_stream,
                        peak_rss_raster_mib=rss_raster, peak_rss_workers_mib=rss_workers, stream_s=stream_s,
                        raster_bytes=sum(f.stat().st_size for f in (out / "rasters").glob("*.tif")),
                        skipped_files=[f"{b['name']}: {b['reason']}" for b in plan.bad_files])
