"""Benchmark: the figures of the capacity plan (``docs/capacity.md``). Prints figures; no assertions.

    # one store against the same city cut into shards, same scans (retrieval and pose)
    .venv/bin/python bench/bench_scale.py shards --store STORE --catalog CATALOG --city CITY [--limit 100]
    # IVF-PQ (the store's own builder, indexer.store._build_faiss) against exact search on synthetic descriptors
    .venv/bin/python bench/bench_scale.py ivfpq --tiles 1000000 [--queries 200] [--nprobe 16 64 256] [--threads 1 2]
    # bytes per tile of each part of a real store (and of a catalog's shards)
    .venv/bin/python bench/bench_scale.py bytes STORE [CATALOG]
    # ER graph build time (model.rerank.build_database_graph, the store's builder) at a few sizes
    .venv/bin/python bench/bench_scale.py graph --tiles 20000 40000

``shards``: every scan is localized through :class:`indexer.localizer.Localizer` (the service's pipeline) against
the store and against the catalog: retrieval AR@1 / AR@5 in cosine order (``rerank=none``) and after ER
(``verify=false``), then the pose (``verify=true``): AR@1 after registration, median position error, share within
2 m and 3°, verified share; plus the share of scans whose first match is the same tile in both. A match is right
when its tile centre lies within ``model.contract.POSITIVE_RADIUS_M`` of the true position.

``ivfpq``: ``--tiles`` L2-normalised synthetic descriptors (``--dim``, default 256, the shipped model's size):
a mixture of ``tiles / --per-place`` (default 50) random directions with Gaussian spread (``--spread`` 0.75: each
tile's cosine to its place's direction ≈ 0.8), queries are database rows with extra noise (a different epoch of
the same place). With places of 50 the exact top 100 of a query is its place's 50 rows and 50 unrelated ones
(the unstructured tail is IVF's worst case); ``--per-place 200`` puts the whole top 100 in one place (clustered);
``--per-place 1`` is i.i.d. directions (no cluster structure). Built once by the store's own builder (``nprobe``
:func:`indexer.store.ivf_nprobe` of its nlist); ``--nprobe P...`` sweeps the search-time nprobe over that index.
Per nprobe: the share of the exact top 100 lying in the visited lists (IVF recall@100: what nprobe bounds),
recall@100 of the returned PQ-ordered top 100 against exact inner-product search, 1-recall@100 (the exact
nearest in the IVF-PQ top 100), single-query latency p50 / p99 per ``--threads`` value, and (``--refine R``,
default 10) recall@100 and latency when the IVF-PQ top R × 100 is re-ranked by exact inner products. Then the
exact flat index's latency (50 queries), the index's bytes per tile on disk and the RSS it adds once read (RAM
per tile), build time. Not a test: figures depend on the machine and its load.

Index-build throughput per core (local engine and Ray) is measured by ``bench/bench_index.py``.
"""

from __future__ import annotations

import argparse
import math
import os
import resource
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def _rss_mib() -> float:
    """Current resident set size, MiB (Linux /proc)."""
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _rss_added_by_reading(path: str) -> float:
    """MiB of RSS a fresh process adds by reading the FAISS index at ``path`` (as ``Store.open`` does: mmap
    first, else a plain read) and searching it once (so the lists it maps are touched)."""
    import subprocess

    code = ("import faiss, numpy as np, sys\n"
            "def rss():\n    return int(open('/proc/self/statm').read().split()[1]) * 4096 / 2**20\n"
            "r0 = rss()\n"
            "try:\n    ix = faiss.read_index(sys.argv[1], faiss.IO_FLAG_MMAP | faiss.IO_FLAG_READ_ONLY)\n"
            "except RuntimeError:\n    ix = faiss.read_index(sys.argv[1], faiss.IO_FLAG_READ_ONLY)\n"
            "r1 = rss()\n"
            "ix.search(np.ones((1, ix.d), np.float32), 10)\n"
            "print(r1 - r0, rss() - r0)\n")
    out = subprocess.run([sys.executable, "-c", code, path], capture_output=True, text=True, check=True).stdout.split()
    return float(out[0])


def _pct(a: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(a, np.float64), q)) if a else math.nan


# --------------------------------------------------------------------------------------------- shards


def _ranks(matches: list[Any], e: float, n: float, radius: float) -> int:
    """1-based rank of the first right match (0: none)."""
    for i, m in enumerate(matches):
        if math.hypot(m.easting - e, m.northing - n) < radius:
            return i + 1
    return 0


def run_shards(args: argparse.Namespace) -> None:
    """Store vs catalog on the same scans."""
    from indexer.io import read_point_cloud
    from indexer.pose_eval import load_cases
    from model.contract import POSITIVE_RADIUS_M
    from model.metrics import heading_error_deg
    from model.registration import compass_heading_deg
    from service.app import load_resources
    from service.settings import ServiceSettings

    dbs = {"store": load_resources(ServiceSettings(store=args.store)),
           "catalog": load_resources(ServiceSettings(store=args.catalog))}
    for name, res in dbs.items():
        print(f"{name}: {res.store!r}, ER k_max {res.store.k_max}, default k {res.store.default_k}")
    cases = load_cases(args.city, args.limit, args.seed)
    rows: dict[str, list[dict[str, Any]]] = {k: [] for k in dbs}
    for c in cases:
        cloud = read_point_cloud(c.path)
        for name, res in dbs.items():
            loc = res.localizer
            r: dict[str, Any] = {}
            for mode, kw in (("cos", {"rerank": "none", "verify": False}), ("er", {"rerank": "er", "verify": False}),
                             ("pose", {"verify": True})):
                t0 = time.perf_counter()
                out = loc.localize(cloud, top_k=5, name=c.scan_id, **kw)
                r[f"{mode}_ms"] = (time.perf_counter() - t0) * 1000
                r[f"{mode}_rank"] = _ranks(out.matches, c.easting, c.northing, POSITIVE_RADIUS_M)
                r[f"{mode}_top"] = out.matches[0].tile_id if out.matches else None
                if mode == "pose":
                    p = out.pose
                    r["err_m"] = math.inf if p is None else math.hypot(p.easting - c.easting, p.northing - c.northing)
                    r["head_deg"] = 180.0 if p is None else float(heading_error_deg(p.heading_deg,
                                                                                    compass_heading_deg(c.yaw_rad)))
                    r["verified"] = bool(p is not None and p.verified)
            rows[name].append(r)
    n = len(cases)
    print(f"\n{n} scans of {args.city} (seed {args.seed}); right = within {POSITIVE_RADIUS_M:.0f} m")
    hdr = ("db", "cos AR@1", "cos AR@5", "ER AR@1", "ER AR@5", "pose AR@1", "median m", "2m&3deg", "verified",
           "ER ms p50", "ER ms p99", "pose ms p50", "pose ms p99")
    print(" ".join(f"{h:>11}" for h in hdr))
    for name, rs in rows.items():
        def ar(mode: str, k: int, rs: list[dict[str, Any]] = rs) -> float:
            return float(np.mean([0 < x[f"{mode}_rank"] <= k for x in rs]))
        err = np.array([x["err_m"] for x in rs])
        ok = np.mean([(x["err_m"] <= 2.0) and (x["head_deg"] <= 3.0) for x in rs])
        vals = (name, f"{ar('cos', 1):.1%}", f"{ar('cos', 5):.1%}", f"{ar('er', 1):.1%}", f"{ar('er', 5):.1%}",
                f"{ar('pose', 1):.1%}", f"{np.median(err):.2f}", f"{ok:.1%}",
                f"{np.mean([x['verified'] for x in rs]):.1%}", f"{_pct([x['er_ms'] for x in rs], 50):.0f}",
                f"{_pct([x['er_ms'] for x in rs], 99):.0f}", f"{_pct([x['pose_ms'] for x in rs], 50):.0f}",
                f"{_pct([x['pose_ms'] for x in rs], 99):.0f}")
        print(" ".join(f"{v:>11}" for v in vals))
    a, b = rows["store"], rows["catalog"]
    for mode in ("cos", "er", "pose"):
        same = np.mean([x[f"{mode}_top"] == y[f"{mode}_top"] for x, y in zip(a, b, strict=True)])
        print(f"same first tile, {mode:>4}: {same:.1%}")
    for res in dbs.values():
        res.close()


# --------------------------------------------------------------------------------------------- ivfpq


class Synthetic:
    """Deterministic synthetic descriptors: ``place(i)`` directions (seeded) and rows made in chunks, so the
    database never has to be held twice."""

    def __init__(self, n: int, dim: int, seed: int = 0, per_place: int = 50, spread: float = 0.75) -> None:
        self.n, self.dim, self.seed = int(n), int(dim), int(seed)
        rng = np.random.default_rng(seed)
        self.places = _normed(rng.standard_normal((max(1, n // per_place), dim)).astype(np.float32))
        self.spread = float(spread)

    def chunk(self, start: int, stop: int) -> np.ndarray:
        """Rows ``start..stop-1``: ``(stop - start, dim)`` float32, L2-normalised."""
        rng = np.random.default_rng([self.seed, start])
        place = rng.integers(0, len(self.places), stop - start)
        x = self.places[place] + self.spread * rng.standard_normal((stop - start, self.dim)).astype(np.float32) \
            / np.sqrt(self.dim)
        return _normed(x)


def _normed(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12), dtype=np.float32)


_CHUNK_ROWS = 200_000  # database rows generated, or scanned by the exact search, at a time


@dataclass(frozen=True)
class _Truth:
    """Exact inner-product search of the Q queries: the ground truth every IVF-PQ figure is measured against."""

    top100: np.ndarray  # (Q, 100) int64 row ids of each query's exact top 100, unordered
    top100_sets: list[set[int]]  # the same rows as one set per query, for recall
    nearest: np.ndarray  # (Q,) int64 row id of each query's exact nearest row


def _p50_p99(lat_ms: list[float]) -> str:
    """``"p50/p99"`` of latencies in ms, two decimals."""
    return f"{_pct(lat_ms, 50):.2f}/{_pct(lat_ms, 99):.2f}"


def _recall_at_100(found: np.ndarray, truth: _Truth) -> float:
    """Mean share of each query's exact top 100 among its ``found`` rows (``(Q, 100)`` row ids)."""
    return float(np.mean([len(truth.top100_sets[i] & set(f)) / 100 for i, f in enumerate(found)]))


def _make_descriptors(args: argparse.Namespace) -> tuple[np.ndarray, np.ndarray]:
    """The database ``(tiles, dim)`` and the queries ``(queries, dim)``, float32, L2-normalised: each query is a
    database row with extra noise (another epoch of the same place). Prints what was made."""
    import faiss

    n, dim = int(args.tiles), int(args.dim)
    syn = Synthetic(n, dim, seed=args.seed, per_place=args.per_place, spread=args.spread)
    t0 = time.perf_counter()
    db = np.empty((n, dim), np.float32)
    for s in range(0, n, _CHUNK_ROWS):
        db[s:s + _CHUNK_ROWS] = syn.chunk(s, min(n, s + _CHUNK_ROWS))
    t_gen = time.perf_counter() - t0
    rng = np.random.default_rng(args.seed + 1)
    rows = rng.choice(n, int(args.queries), replace=False)
    queries = _normed(db[rows] + 0.5 * rng.standard_normal((len(rows), dim)).astype(np.float32) / np.sqrt(dim))
    print(f"{n:,} synthetic descriptors ({dim} dims; {len(syn.places):,} places of ~{args.per_place} rows, spread"
          f" {args.spread}) made in {t_gen:.1f} s; {len(rows)} queries; faiss {faiss.__version__}")
    return db, queries


def _exact_truth(db: np.ndarray, queries: np.ndarray) -> _Truth:
    """Exact top 100 of each query over ``db`` by a chunked product (the same as ``IndexFlatIP``), keeping the
    running best 100 scores per query across chunks. Prints the time."""
    t0 = time.perf_counter()
    nq = len(queries)
    top = np.zeros((nq, 100), np.int64)
    scores = np.full((nq, 100), -np.inf, np.float32)
    for s in range(0, len(db), _CHUNK_ROWS):
        sims = queries @ db[s:s + _CHUNK_ROWS].T
        cat_scores = np.concatenate([scores, sims], axis=1)
        cat_rows = np.concatenate([top, np.arange(s, s + sims.shape[1])[None].repeat(nq, 0)], axis=1)
        best = np.argpartition(-cat_scores, 99, axis=1)[:, :100]
        scores, top = np.take_along_axis(cat_scores, best, 1), np.take_along_axis(cat_rows, best, 1)
    print(f"exact top-100 in {time.perf_counter() - t0:.1f} s")
    nearest = np.array([top[i][np.argmax(scores[i])] for i in range(nq)])
    return _Truth(top100=top, top100_sets=[set(t) for t in top], nearest=nearest)


def _build_ivfpq(db: np.ndarray) -> Any:
    """The store's IVF-PQ index over ``db`` (ids = row numbers), trained and filled on all cores. Prints the
    time and the builder's info."""
    import faiss

    from indexer.store import _build_faiss

    ids = np.arange(len(db), dtype=np.int64)
    faiss.omp_set_num_threads(os.cpu_count() or 1)
    t0 = time.perf_counter()
    index, info = _build_faiss(db, ids, "ivfpq")
    t_build = time.perf_counter() - t0
    print(f"IVF-PQ build (train + add, {os.cpu_count()} threads): {t_build:.1f} s; {info}")
    return index


def _flat_latencies_ms(db: np.ndarray, queries: np.ndarray, threads: int) -> list[float]:
    """Single-query latency, ms, of exact top-100 search (an ``IndexFlatIP`` over a copy of ``db``) per query."""
    import faiss

    faiss.omp_set_num_threads(threads)
    flat = faiss.IndexFlatIP(db.shape[1])
    flat.add(db)
    lat = []
    for q in queries:
        t0 = time.perf_counter()
        flat.search(q[None], 100)
        lat.append((time.perf_counter() - t0) * 1000)
    return lat


def _visited_share(ivf: Any, queries: np.ndarray, truth_lists: np.ndarray) -> float:
    """IVF recall@100: mean share of each query's exact top 100 whose list (``truth_lists``, ``(Q, 100)``) is
    among the ``ivf.nprobe`` lists the query visits."""
    import faiss

    faiss.omp_set_num_threads(os.cpu_count() or 1)
    probed = ivf.quantizer.search(queries, ivf.nprobe)[1]
    return float(np.mean([np.isin(truth_lists[i], probed[i]).mean() for i in range(len(queries))]))


def _timed_top100(index: Any, queries: np.ndarray, threads: list[int]) -> tuple[np.ndarray, list[list[float]]]:
    """IVF-PQ top 100 of each query, searched one query at a time, once per thread count in ``threads``:
    the rows found ``(Q, 100)`` (of the last pass) and the latencies, ms, of each pass."""
    import faiss

    found = np.zeros((len(queries), 100), np.int64)
    lat_per_pass = []
    for t in threads:
        faiss.omp_set_num_threads(t)
        index.search(queries[:5], 100)  # warm
        lat = []
        for i, q in enumerate(queries):
            t0 = time.perf_counter()
            _, got = index.search(q[None], 100)
            lat.append((time.perf_counter() - t0) * 1000)
            found[i] = got[0]
        lat_per_pass.append(lat)
    return found, lat_per_pass


def _refined_top100(index: Any, db: np.ndarray, queries: np.ndarray, refine: int, threads: int
                    ) -> tuple[np.ndarray, list[float]]:
    """The IVF-PQ top ``refine`` × 100 of each query re-ranked by exact inner products from the raw rows of
    ``db``, one query at a time: the best 100 rows ``(Q, 100)`` and the latency, ms, of search + re-rank."""
    import faiss

    from indexer.store import exact_rerank

    faiss.omp_set_num_threads(threads)
    found = np.zeros((len(queries), 100), np.int64)
    lat = []
    for i, q in enumerate(queries):
        t0 = time.perf_counter()
        _, got = index.search(q[None], refine * 100)
        found[i] = exact_rerank(db, q[None], got, 100)[1][0]
        lat.append((time.perf_counter() - t0) * 1000)
    return found, lat


def _print_nprobe_sweep(index: Any, db: np.ndarray, queries: np.ndarray, truth: _Truth, nprobes: list[int],
                        threads: list[int], refine: int) -> None:
    """Prints one row per search-time nprobe (capped at nlist): share of lists visited, IVF recall@100,
    recall@100 and 1-recall@100 of the PQ-ordered top 100, its p50/p99 latency per thread count and, when
    ``refine`` > 0, recall@100 and latency with exact re-ranking. Leaves the index's nprobe as it was."""
    import faiss

    ivf = faiss.extract_index_ivf(index)
    built_nprobe = ivf.nprobe
    # the list each exact neighbour was added to (add assigns a vector to its nearest centroid)
    faiss.omp_set_num_threads(os.cpu_count() or 1)
    truth_lists = ivf.quantizer.search(np.ascontiguousarray(db[truth.top100.ravel()]), 1)[1]
    truth_lists = truth_lists.reshape(truth.top100.shape)
    hdr = (["nprobe", "lists %", "IVF recall@100", "recall@100", "1-recall@100"]
           + [f"p50/p99 ms {t}t" for t in threads]
           + ([f"recall@100 exact top-{refine * 100}", f"p50/p99 ms +exact {threads[0]}t"] if refine else []))
    print(" ".join(f"{h:>16}" for h in hdr))
    for p in nprobes:
        ivf.nprobe = min(p, ivf.nlist)
        vals = [str(ivf.nprobe), f"{100 * ivf.nprobe / ivf.nlist:.2f}",
                f"{_visited_share(ivf, queries, truth_lists):.3f}"]
        found, lat_per_pass = _timed_top100(index, queries, threads)
        nearest_found = float(np.mean([truth.nearest[i] in set(f) for i, f in enumerate(found)]))
        vals += [f"{_recall_at_100(found, truth):.3f}", f"{nearest_found:.3f}"]
        vals += [_p50_p99(lat) for lat in lat_per_pass]
        if refine:
            refined, lat = _refined_top100(index, db, queries, refine, threads[0])
            vals += [f"{_recall_at_100(refined, truth):.3f}", _p50_p99(lat)]
        print(" ".join(f"{v:>16}" for v in vals))
    ivf.nprobe = built_nprobe


def _print_footprint(index_path: str, tiles: int, raw_bytes: int) -> None:
    """Prints the index file's bytes per tile, the RSS a fresh process adds by reading it (MiB and bytes per
    tile) and this process's peak RSS, which includes the ``raw_bytes`` of descriptors held by the benchmark."""
    size = os.path.getsize(index_path)
    added = _rss_added_by_reading(index_path)
    print(f"descriptors.faiss: {size:,} bytes = {size / tiles:.1f} B/tile; RSS a fresh process adds by reading it:"
          f" {added:.0f} MiB ="
          f" {added * 2**20 / tiles:.1f} B/tile; peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB"
          f" (incl. the {raw_bytes / 2**20:.0f} MiB of raw descriptors of the benchmark)")


def run_ivfpq(args: argparse.Namespace) -> None:
    """Recall@100 and latency of the store's IVF-PQ builder against exact search; with ``--nprobe`` a sweep of the
    search-time ``nprobe`` over the same built index (one build)."""
    import faiss

    from indexer.store import ivf_nprobe

    threads = [int(t) for t in args.threads]
    faiss.omp_set_num_threads(threads[0])
    db, queries = _make_descriptors(args)
    truth = _exact_truth(db, queries)
    index = _build_ivfpq(db)
    flat_lat = [] if args.no_flat else _flat_latencies_ms(db, queries[:50], threads[0])
    ivf = faiss.extract_index_ivf(index)
    built_nprobe = int(ivf.nprobe)
    print(f"nlist {ivf.nlist}, nprobe as built (indexer.store.ivf_nprobe) {built_nprobe}"
          f" (= ivf_nprobe({ivf.nlist}) {ivf_nprobe(ivf.nlist)})")
    nprobes = [int(p) for p in args.nprobe] if args.nprobe else [built_nprobe]
    _print_nprobe_sweep(index, db, queries, truth, nprobes, threads, int(args.refine))
    print(f"exact flat p50 / p99, one query at a time ({threads[0]} thread(s), 50 queries):"
          f" {_pct(flat_lat, 50):.2f} / {_pct(flat_lat, 99):.2f} ms")
    with tempfile.TemporaryDirectory() as tmp:
        path = str(Path(tmp) / "ivfpq.faiss")
        faiss.write_index(index, path)  # with nprobe as built
        del index, ivf  # the reading process is measured with this one's copy freed
        _print_footprint(path, len(db), db.nbytes)


def run_graph(args: argparse.Namespace) -> None:
    """Seconds to build the ER database graph (k_max 64, k_default 10: the shipped store's) per size."""
    import torch

    from model.rerank import build_database_graph

    torch.set_num_threads(os.cpu_count() or 1)
    for n in args.tiles:
        db = Synthetic(n, args.dim, seed=args.seed).chunk(0, n)
        t0 = time.perf_counter()
        build_database_graph(db, k_max=64, k_default=10)
        dt = time.perf_counter() - t0
        print(f"graph of {n:,} tiles ({args.dim} dims, {torch.get_num_threads()} threads): {dt:.1f} s ="
              f" {dt / (n / 1e3) ** 2 * 1e3:.2f} ms per (thousand tiles)²")


# --------------------------------------------------------------------------------------------- bytes


def _parts(root: Path) -> dict[str, int]:
    """Bytes of each part of a store directory."""
    sizes = {"descriptors.npy": 0, "faiss_ids.npy": 0, "descriptors.faiss": 0, "tiles.sqlite": 0, "graph/": 0,
             "rasters/": 0, "manifest.json": 0}
    for p in root.rglob("*"):
        if not p.is_file():
            continue
        rel = p.relative_to(root).as_posix()
        key = rel if rel in sizes else rel.split("/")[0] + "/"
        sizes[key] = sizes.get(key, 0) + p.stat().st_size
    return sizes


def run_bytes(args: argparse.Namespace) -> None:
    """Bytes per tile of each store part (and per km² of raster)."""
    import json

    from indexer.catalog import is_catalog, read_collection

    for path in args.paths:
        roots = [s.path for s in read_collection(path)[1]] if is_catalog(path) else [Path(path)]
        total: dict[str, int] = {}
        tiles = 0
        raster_km2 = 0.0
        graph_files: dict[str, int] = {}
        for r in roots:
            m = json.loads((r / "manifest.json").read_text())
            tiles += int(m["counts"]["tiles"])
            for k, v in _parts(r).items():
                total[k] = total.get(k, 0) + v
            for g in (r / "graph").glob("*"):
                graph_files[g.name] = graph_files.get(g.name, 0) + g.stat().st_size
            ras = m.get("rasters")
            if ras:
                raster_km2 += ras["width"] * ras["height"] * ras["res"] ** 2 / 1e6
        print(f"{path}: {len(roots)} store(s), {tiles} tiles, rasters over {raster_km2:.3f} km²")
        for k, v in total.items():
            print(f"  {k:<20} {v:>12,} B  {v / tiles:>9.1f} B/tile")
        print(f"  {'total':<20} {sum(total.values()):>12,} B  {sum(total.values()) / tiles:>9.1f} B/tile")
        print("  graph/: " + ", ".join(f"{k} {v / tiles:.1f}" for k, v in sorted(graph_files.items())) + " B/tile")
        if raster_km2:
            print(f"  rasters/: {total['rasters/'] / raster_km2 / 2**20:.2f} MiB per km² of raster grid")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="what", required=True)
    p = sub.add_parser("shards", help="one store vs the same city as shards")
    p.add_argument("--store", type=Path, required=True)
    p.add_argument("--catalog", type=Path, required=True)
    p.add_argument("--city", type=Path, required=True)
    p.add_argument("--limit", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p = sub.add_parser("ivfpq", help="IVF-PQ recall and latency at scale")
    p.add_argument("--tiles", type=int, default=1_000_000)
    p.add_argument("--dim", type=int, default=256)
    p.add_argument("--queries", type=int, default=200)
    p.add_argument("--threads", type=int, nargs="+", default=[1],
                   help="faiss threads for the searches, one pass each (default 1)")
    p.add_argument("--nprobe", type=int, nargs="+", default=None,
                   help="search-time nprobe values swept over the same built index (default: the store's, as built)")
    p.add_argument("--refine", type=int, default=10, help="also re-rank the IVF-PQ top REFINE x 100 by exact inner"
                   " products (0: not)")
    p.add_argument("--per-place", type=int, default=50, help="rows per synthetic place (cluster size; default 50)")
    p.add_argument("--spread", type=float, default=0.75, help="Gaussian spread around a place's direction")
    p.add_argument("--no-flat", action="store_true", help="skip the exact flat index's latency (it needs a second"
                   " copy of the descriptors in memory)")
    p.add_argument("--seed", type=int, default=0)
    p = sub.add_parser("graph", help="ER graph build time")
    p.add_argument("--tiles", type=int, nargs="+", default=[20_000, 40_000])
    p.add_argument("--dim", type=int, default=256)
    p.add_argument("--seed", type=int, default=0)
    p = sub.add_parser("bytes", help="bytes per tile of each store part")
    p.add_argument("paths", type=Path, nargs="+", metavar="STORE|CATALOG")
    args = parser.parse_args()
    {"shards": run_shards, "ivfpq": run_ivfpq, "graph": run_graph, "bytes": run_bytes}[args.what](args)


if __name__ == "__main__":
    main()
