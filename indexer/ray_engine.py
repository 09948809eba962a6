"""Stages 2–4 of ``agloc index`` on Ray (``--engine ray [--address ADDR]``): a Ray Data pipeline over the strips.

Pipeline: one row per strip of the plan (``indexer.index_stream.plan_strips``) → ``flat_map`` of
:func:`strip_rows` (a CPU task per strip: read, tile, date, remove ground and preprocess, exactly the local
engine's ``prepare_strip``) → ``map_batches`` of :class:`EmbedActor` (an actor pool holding the embedder; one GPU
per actor when the cluster has GPUs) → the rows back in this process in the tiler's order (``preserve_order``),
numbered across strips and written to the job's checkpoint shards by the local engine's
``indexer.index_pipeline.write_shards`` — same batches, same shard files, same resume semantics, same store. The
rasters and the final build stay with the job's process (``indexer.index_pipeline``).

Resume. A strip's tiles are numbered from the tiles of the strips before it, known only once those strips are
tiled: the counts are kept in ``STORE.partial/strips.json`` as strips finish, so a resumed job tells each strip
task where its numbering starts and the tasks skip the tiles the shards already hold. Strips whose start is not
known (a job begun by the local engine) are prepared in full and the covered tiles dropped here.

Equality with the local engine: the same code prepares each tile, so ids, records and SQLite rows are equal; the
descriptors are equal byte for byte for an embedder whose output per tile does not depend on its batch (the
test's stand-in); ``model.embed.Embedder`` on CPU may differ in the last float bits with another batch split.

``ray`` is imported here only (``pip install 'agloc[ray]'``). ``address`` None starts a local cluster (its CPUs:
``workers`` + 1) for the job and stops it after; a given address (``auto``, ``ray://host:10001``) joins a running
cluster, whose workers must have agloc installed and reach the ALS files at the same paths.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections import Counter
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from indexer.index_plan import IndexJobError, IndexPlan
from indexer.index_stream import PreparedTile, Strip, StripJob, StripReport, plan_strips, prepare_strip
from model.visibility import PackedOccupancy, packed_bytes, scores_partial_views

TILE, SKIP, REPORT = 0, 1, 2
"""Row kinds of the pipeline."""


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as exc:
        raise IndexJobError("--engine ray needs Ray: pip install 'agloc[ray]'") from exc
    return ray


def strip_rows(row: dict[str, Any], job: StripJob, strips: list[Strip], starts: list[int | None], done_through: int,
               n_points: int) -> Iterator[dict[str, Any]]:
    """Ray task: the rows of one strip (``row["strip"]``) — one per prepared tile (``points`` (n_points, 3)
    float32; zeros for a skipped one) and a last one with its :class:`StripReport` — numbered ``local`` from 1
    within the strip. With its start known, the strip skips the tiles numbered up to ``done_through``."""
    k = int(row["strip"])
    first = starts[k] if starts[k] is not None else 0
    skip_to = done_through if starts[k] is not None else 0
    empty = np.zeros((n_points, 3), np.float32)
    for item in prepare_strip(job, strips[k], first, skip_to):
        if isinstance(item, StripReport):
            meta = {"tiles": item.tiles, "sparse": item.sparse, "seconds": item.seconds,
                    "peak_rss_mib": item.peak_rss_mib}
            yield {"strip": k, "kind": REPORT, "local": 0, "meta": json.dumps(meta), "points": empty}
            continue
        meta = {"tile_id": item.tile_id, "faiss_id": item.faiss_id, "center": item.center,
                "source_files": item.source_files, "acquisition_date": item.acquisition_date,
                "date_source": item.date_source, "n_input": item.n_input, "n_nonground": item.n_nonground,
                "skip": item.skip}
        pts = item.points if item.points is not None else empty
        yield {"strip": k, "kind": TILE if item.points is not None else SKIP, "local": item.idx - first,
               "meta": json.dumps(meta), "points": np.asarray(pts, np.float32)}


class EmbedActor:
    """Ray actor: holds the embedder (moved to the actor's GPU with ``gpu``, for a ``model.embed.Embedder``); a
    batch's tile rows get their descriptor (C,) float32, the others zeros."""

    def __init__(self, embedder: Any, dim: int, gpu: bool = False) -> None:
        if gpu and hasattr(embedder, "model") and hasattr(embedder, "device"):
            import torch

            embedder.device = torch.device("cuda")
            embedder.model.to(embedder.device)
        self.embedder = embedder
        self.dim = dim

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """(B,) rows with ``points`` (B, N, 3) → the same rows with ``descriptor`` (B, C) and without ``points``; with
        ``occupancy`` (B, K) uint8 too when the embedder can score partial views (zeros for rows that are not
        tiles)."""
        tiles = np.flatnonzero(batch["kind"] == TILE)
        desc = np.zeros((len(batch["kind"]), self.dim), np.float32)
        grid = self.embedder.grid if scores_partial_views(self.embedder) else None
        occ = None if grid is None else np.zeros((len(batch["kind"]), packed_bytes(grid)), np.uint8)
        if len(tiles):
            pts = np.asarray(batch["points"][tiles], np.float32)
            d = np.asarray(self.embedder.embed(pts), np.float32)
            desc = np.zeros((len(batch["kind"]), d.shape[1]), np.float32)
            desc[tiles] = d
            if occ is not None:
                occ[tiles] = PackedOccupancy.of(self.embedder, pts).bits
        out = {k: v for k, v in batch.items() if k != "points"}
        out["descriptor"] = desc
        if occ is not None:
            out["occupancy"] = occ
        return out


class _Strips:
    """This process's view of the strips as their rows arrive in order: where each starts (``strips.json``),
    the tiles consumed, the sparse cells, the largest task's peak RSS."""

    def __init__(self, partial: Path, n: int, min_points: int) -> None:
        self.path = partial / "strips.json"
        counts: list[int] = json.loads(self.path.read_text())["counts"] if self.path.is_file() else []
        self.counts = counts[:n]
        self.starts: list[int | None] = [None] * n
        total = 0
        for k, c in enumerate([*self.counts, None][:n]):
            self.starts[k] = total
            if c is None:
                break
            total += c
        self.consumed = 0
        self.sparse: Counter[str] = Counter()
        self.min_points = min_points
        self.peak_rss_mib = 0.0
        self.seconds = {"read+tile": 0.0, "ground+preprocess": 0.0}

    def report(self, k: int, meta: dict[str, Any]) -> None:
        """Strip ``k`` done: its count recorded (atomically) for a later resume."""
        from model.files import atomic_bytes

        self.consumed += int(meta["tiles"])
        if k >= len(self.counts):
            self.counts.append(int(meta["tiles"]))
            atomic_bytes(self.path, json.dumps({"counts": self.counts}).encode())
        if meta["sparse"]:
            self.sparse[f"fewer than --min-points {self.min_points} points in the square"] += int(meta["sparse"])
        for key, v in meta["seconds"].items():
            self.seconds[key] += float(v)
        self.peak_rss_mib = max(self.peak_rss_mib, float(meta["peak_rss_mib"]))


def ordered_tiles(rows: Iterable[dict[str, Any]], strips: _Strips, done_through: int) -> Iterator[PreparedTile]:
    """The pipeline's rows (in order) → :class:`PreparedTile` s numbered across strips (descriptor attached),
    past ``done_through``; strip reports update ``strips``."""
    for r in rows:
        k, meta = int(r["strip"]), json.loads(str(r["meta"]))
        if int(r["kind"]) == REPORT:
            strips.report(k, meta)
            continue
        idx = strips.consumed + int(r["local"])
        if idx <= done_through:
            continue
        ok = int(r["kind"]) == TILE
        yield PreparedTile(idx=idx, tile_id=meta["tile_id"], faiss_id=int(meta["faiss_id"]),
                           center=(float(meta["center"][0]), float(meta["center"][1])),
                           source_files=list(meta["source_files"]), acquisition_date=meta["acquisition_date"],
                           date_source=meta["date_source"], n_input=int(meta["n_input"]),
                           n_nonground=int(meta["n_nonground"]), skip=meta["skip"],
                           descriptor=np.asarray(r["descriptor"], np.float32) if ok else None,
                           occupancy=np.asarray(r["occupancy"], np.uint8) if ok and "occupancy" in r else None)


def _init(ray: Any, address: str | None, workers: int) -> bool:
    """Connect to ``address`` or start a local cluster (``workers + 1`` CPUs, this process's import path);
    returns whether this job connected (and so disconnects, which stops a cluster it started)."""
    if ray.is_initialized():
        return False
    if address is not None:
        ray.init(address=address, log_to_driver=False)
        return True
    path = os.pathsep.join(p for p in sys.path if p)
    ray.init(num_cpus=workers + 1, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": path}})
    return True


def stream_ray(plan: IndexPlan, embedder: Any, shards: Any, secs: dict[str, float]) -> tuple[Counter[str], float]:
    """Stages 2–4 on Ray (see the module docstring); returns the sparse cells the tiler skipped and the largest
    task's peak RSS (MiB). The shards are written here, as by the local engine; ``secs["ray start"]`` gets the
    seconds spent starting or joining the cluster."""
    from indexer.index_pipeline import write_shards
    from model.contract import N_POINTS

    ray = _import_ray()
    t = time.perf_counter()
    started = _init(ray, plan.cfg.address, plan.cfg.workers)
    secs["ray start"] = time.perf_counter() - t
    try:
        ctx = ray.data.DataContext.get_current()
        ctx.execution_options.preserve_order = True
        ctx.enable_progress_bars = bool(plan.cfg.progress)
        strips = plan_strips(plan)
        state = _Strips(plan.partial, len(strips), plan.cfg.min_points)
        gpus = int(ray.cluster_resources().get("GPU", 0))
        actors = gpus or max(1, int(ray.cluster_resources().get("CPU", 1)) // 4)
        ds = ray.data.from_items([{"strip": k} for k in range(max(1, len(strips)))], override_num_blocks=max(1, len(strips)))
        ds = ds.flat_map(strip_rows, fn_kwargs={"job": StripJob.from_plan(plan), "strips": strips,
                                                "starts": state.starts, "done_through": shards.consumed,
                                                "n_points": N_POINTS}, num_cpus=1)
        ds = ds.map_batches(EmbedActor, fn_constructor_args=(embedder, int(plan.model.dim or 1), gpus > 0),
                            batch_size=plan.cfg.batch_size, batch_format="numpy", concurrency=actors,
                            num_cpus=0 if gpus else 1, num_gpus=1 if gpus else 0)
        tiles = ordered_tiles(ds.iter_rows(), state, shards.consumed) if strips else iter(())
        write_shards(tiles, lambda: state.consumed, embedder, plan, shards, secs)
    finally:
        if started:
            ray.shutdown()
    for k, v in state.seconds.items():
        secs[k] += v
    return state.sparse, state.peak_rss_mib
