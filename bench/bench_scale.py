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
            for mode, kw in (("cos", {"rerank": "none", "verify": False}), ("er", {"verify": False}),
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


def run_ivfpq(args: argparse.Namespace) -> None:
    """Recall@100 and latency of the store's IVF-PQ builder against exact search; with ``--nprobe`` a sweep of the
    search-time ``nprobe`` over the same built index (one build)."""
    import faiss

    from indexer.store import _build_faiss, exact_rerank, ivf_nprobe

    threads = [int(t) for t in args.threads]
    faiss.omp_set_num_threads(threads[0])
    n, dim, chunk = int(args.tiles), int(args.dim), 200_000
    syn = Synthetic(n, dim, seed=args.seed, per_place=args.per_place, spread=args.spread)
    t0 = time.perf_counter()
    db = np.empty((n, dim), np.float32)
    for s in range(0, n, chunk):
        db[s:s + chunk] = syn.chunk(s, min(n, s + chunk))
    t_gen = time.perf_counter() - t0
    rng = np.random.default_rng(args.seed + 1)
    qi = rng.choice(n, int(args.queries), replace=False)
    queries = _normed(db[qi] + 0.5 * rng.standard_normal((len(qi), dim)).astype(np.float32) / np.sqrt(dim))
    print(f"{n:,} synthetic descriptors ({dim} dims; {len(syn.places):,} places of ~{args.per_place} rows, spread"
          f" {args.spread}) made in {t_gen:.1f} s; {len(qi)} queries; faiss {faiss.__version__}")
    # exact ground truth (a chunked product: the same as IndexFlatIP)
    t0 = time.perf_counter()
    gt = np.zeros((len(qi), 100), np.int64)
    best = np.full((len(qi), 100), -np.inf, np.float32)
    for s in range(0, n, chunk):
        sims = queries @ db[s:s + chunk].T
        cat_s = np.concatenate([best, sims], axis=1)
        cat_i = np.concatenate([gt, np.arange(s, s + sims.shape[1])[None].repeat(len(qi), 0)], axis=1)
        top = np.argpartition(-cat_s, 99, axis=1)[:, :100]
        best, gt = np.take_along_axis(cat_s, top, 1), np.take_along_axis(cat_i, top, 1)
    print(f"exact top-100 in {time.perf_counter() - t0:.1f} s")
    nn1 = np.array([gt[i][np.argmax(best[i])] for i in range(len(qi))])
    gt_sets = [set(g) for g in gt]
    ids = np.arange(n, dtype=np.int64)
    faiss.omp_set_num_threads(os.cpu_count() or 1)
    t0 = time.perf_counter()
    index, info = _build_faiss(db, ids, "ivfpq")
    t_build = time.perf_counter() - t0
    print(f"IVF-PQ build (train + add, {os.cpu_count()} threads): {t_build:.1f} s; {info}")
    flat_lat: list[float] = []
    if not args.no_flat:
        faiss.omp_set_num_threads(threads[0])
        flat = faiss.IndexFlatIP(dim)
        flat.add(db)
        for q in queries[:50]:
            t0 = time.perf_counter()
            flat.search(q[None], 100)
            flat_lat.append((time.perf_counter() - t0) * 1000)
        del flat
    ivf = faiss.extract_index_ivf(index)
    built_nprobe = int(ivf.nprobe)
    sweep = [int(p) for p in args.nprobe] if args.nprobe else [built_nprobe]
    print(f"nlist {ivf.nlist}, nprobe as built (indexer.store.ivf_nprobe) {built_nprobe}"
          f" (= ivf_nprobe({ivf.nlist}) {ivf_nprobe(ivf.nlist)})")
    # the list each exact neighbour was added to (add assigns a vector to its nearest centroid)
    faiss.omp_set_num_threads(os.cpu_count() or 1)
    gt_list = ivf.quantizer.search(np.ascontiguousarray(db[gt.ravel()]), 1)[1].reshape(gt.shape)
    refine = int(args.refine)
    hdr = (["nprobe", "lists %", "IVF recall@100", "recall@100", "1-recall@100"]
           + [f"p50/p99 ms {t}t" for t in threads]
           + ([f"recall@100 exact top-{refine * 100}", f"p50/p99 ms +exact {threads[0]}t"] if refine else []))
    print(" ".join(f"{h:>16}" for h in hdr))
    for p in sweep:
        ivf.nprobe = min(p, ivf.nlist)
        faiss.omp_set_num_threads(os.cpu_count() or 1)
        probed = ivf.quantizer.search(queries, ivf.nprobe)[1]
        ivf_recall = float(np.mean([np.isin(gt_list[i], probed[i]).mean() for i in range(len(qi))]))
        found = np.zeros((len(qi), 100), np.int64)
        lats = []
        for t in threads:
            faiss.omp_set_num_threads(t)
            index.search(queries[:5], 100)  # warm
            lat = []
            for i, q in enumerate(queries):
                t0 = time.perf_counter()
                _, got = index.search(q[None], 100)
                lat.append((time.perf_counter() - t0) * 1000)
                found[i] = got[0]
            lats.append(f"{_pct(lat, 50):.2f}/{_pct(lat, 99):.2f}")
        recall = float(np.mean([len(gt_sets[i] & set(found[i])) / 100 for i in range(len(qi))]))
        r1 = float(np.mean([nn1[i] in set(found[i]) for i in range(len(qi))]))
        vals = [str(ivf.nprobe), f"{100 * ivf.nprobe / ivf.nlist:.2f}", f"{ivf_recall:.3f}", f"{recall:.3f}",
                f"{r1:.3f}"] + lats
        if refine:  # the IVF-PQ top refine × 100 re-ranked by exact inner products from the raw rows
            faiss.omp_set_num_threads(threads[0])
            lat, rec = [], []
            for i, q in enumerate(queries):
                t0 = time.perf_counter()
                _, got = index.search(q[None], refine * 100)
                top = exact_rerank(db, q[None], got, 100)[1][0]
                lat.append((time.perf_counter() - t0) * 1000)
                rec.append(len(gt_sets[i] & set(top)) / 100)
            vals += [f"{np.mean(rec):.3f}", f"{_pct(lat, 50):.2f}/{_pct(lat, 99):.2f}"]
        print(" ".join(f"{v:>16}" for v in vals))
    ivf.nprobe = built_nprobe
    print(f"exact flat p50 / p99, one query at a time ({threads[0]} thread(s), 50 queries):"
          f" {_pct(flat_lat, 50):.2f} / {_pct(flat_lat, 99):.2f} ms")
    with tempfile.TemporaryDirectory() as tmp:
        path = str(Path(tmp) / "ivfpq.faiss")
        faiss.write_index(index, path)
        size = os.path.getsize(path)
        del index, ivf
        added = _rss_added_by_reading(path)
    print(f"descriptors.faiss: {size:,} bytes = {size / n:.1f} B/tile; RSS a fresh process adds by reading it:"
          f" {added:.0f} MiB ="
          f" {added * 2**20 / n:.1f} B/tile; peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB"
          f" (incl. the {db.nbytes / 2**20:.0f} MiB of raw descriptors of the benchmark)")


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
