"""Benchmark: Expanded Reciprocal entries 1-3, the literal reference and the baselines.

    .venv/bin/python bench/bench_rerank.py            # CS-Urban-Scenes scale: Q=1826, M=35212, k=30, C=256
    .venv/bin/python bench/bench_rerank.py --quick    # small size, a few seconds

Synthetic clustered descriptors with a trajectory-like structure: database submaps on a 19 m grid
whose descriptors vary smoothly with position (random Fourier features) plus noise; queries along
random-walk trajectories through the grid, described by the same smooth field at their position
plus stronger noise (a domain gap). Prints timings (s), ratios to the baselines, agreement between
the entries, retrieval metrics and peak RSS. Not a test: figures depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import importlib.util
import resource
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from model.metrics import mean_average_precision, positives_within, recall_at_n  # noqa: E402
from model.pipeline import InMemoryDatabase, QueryConfig  # noqa: E402
from model.pipeline import rerank as rerank_stage  # noqa: E402
from model.pipeline import search as search_stage  # noqa: E402
from model.rerank import (  # noqa: E402
    DatabaseGraph,
    build_database_graph,
    er_batch,
    er_single,
    expanded_reciprocal,
)
from model.rerank.baselines import alpha_qe, ecn, k_reciprocal, superglobal  # noqa: E402
from model.rerank.knn import l2_normalize  # noqa: E402


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def make_data(q: int, m: int, c: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """-> query (Q, C), database (M, C) float32, query_xy (Q, 2), db_xy (M, 2) metres."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(m)))
    gx, gy = np.meshgrid(np.arange(side), np.arange(side), indexing="ij")
    db_xy = (np.stack([gx.ravel(), gy.ravel()], 1)[:m] * 19.0).astype(np.float64)
    n_feat = 96
    w = rng.normal(scale=1.0 / 120.0, size=(2, n_feat))  # spatial frequencies: ~120 m correlation
    phi = rng.uniform(0, 2 * np.pi, n_feat)
    proj = rng.normal(size=(n_feat, c)) / np.sqrt(n_feat)

    def field(xy: np.ndarray) -> np.ndarray:
        return np.cos(xy @ w + phi) @ proj

    db = field(db_xy) + 0.35 * rng.normal(size=(m, c))
    # queries: random walks with 2 m steps inside the grid
    walks, per = max(q // 300, 1), int(np.ceil(q / max(q // 300, 1)))
    pts = []
    extent = (side - 1) * 19.0
    for _ in range(walks):
        p = rng.uniform(0.2 * extent, 0.8 * extent, 2)
        ang = rng.uniform(0, 2 * np.pi)
        for _ in range(per):
            ang += rng.normal(scale=0.05)
            p = np.clip(p + 2.0 * np.array([np.cos(ang), np.sin(ang)]), 0, extent)
            pts.append(p.copy())
    q_xy = np.array(pts[:q])
    qd = 0.6 * field(q_xy) + 1.0 * rng.normal(size=(q, c)) + 0.4 * field(q_xy + 150.0)
    return qd.astype(np.float32), db.astype(np.float32), q_xy, db_xy


def timed(fn, *a, **kw):
    t = time.perf_counter()
    out = fn(*a, **kw)
    return out, time.perf_counter() - t


def load_torchreid():
    p = REPO / ".cache" / "third_party" / "torchreid_rerank.py"
    if not p.is_file():
        return None
    spec = importlib.util.spec_from_file_location("_torchreid_rerank", p)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.re_ranking


def metrics_line(name: str, dist: np.ndarray, pos: list[np.ndarray]) -> str:
    rec, r1p = recall_at_n(dist, pos, n_max=25)
    return (f"  {name:<22} AR@1 {100 * rec[0]:5.1f}  AR@5 {100 * rec[4]:5.1f}  AR@1% {100 * r1p:5.1f}  "
            f"mAP {100 * mean_average_precision(dist, pos):5.1f}")


class Baseline(NamedTuple):
    """A re-ranking baseline run at full size: its summary row, metrics row, call and printed line."""

    row_name: str  # in the summary table
    metrics_name: str  # in the retrieval table
    fn: Callable[..., np.ndarray]  # (query (Q, C), database (M, C), *args) -> distances (Q, M)
    args: tuple[float, ...]
    line: str  # printed with the seconds as {seconds}


BASELINES: tuple[Baseline, ...] = (
    Baseline("k-reciprocal (ours, sparse)", "k-reciprocal", k_reciprocal, (20, 6, 0.3),
             "baseline k_reciprocal (ours, k1=20,k2=6)  : {seconds:8.2f} s   full size"),
    Baseline("alpha-QE", "alpha-QE", alpha_qe, (2, 3.0),
             "baseline alpha_qe (k=2, alpha=3)          : {seconds:8.2f} s"),
    Baseline("SuperGlobal", "SuperGlobal", superglobal, (400, 9, 0.15),
             "baseline superglobal (M=400,K=9,b=0.15)   : {seconds:8.2f} s"),
    Baseline("ECN", "ECN", ecn, (3, 8),
             "baseline ecn (t=3, q=8)                   : {seconds:8.2f} s"),
)


def parse_args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small size (Q=200, M=3000)")
    ap.add_argument("-q", type=int, default=None)
    ap.add_argument("-m", type=int, default=None)
    ap.add_argument("-k", type=int, default=30)
    ap.add_argument("--dim", type=int, default=256)
    ap.add_argument("--single-queries", type=int, default=200, help="queries timed for entry 3")
    ap.add_argument("--kr-size", type=int, default=None, help="|S| for the torchreid k-reciprocal run")
    ap.add_argument("--skip-baselines", action="store_true")
    return ap.parse_args()


def blas_pools() -> str:
    """The BLAS / OpenMP thread pools loaded in this process, as ``api:threads, ...``."""
    try:
        from threadpoolctl import threadpool_info

        return ", ".join(f"{i['internal_api']}:{i['num_threads']}" for i in threadpool_info())
    except ImportError:  # pragma: no cover
        return "threadpoolctl not installed"


def latency_percentiles(seconds: list[float]) -> str:
    """p50 and p95 of per-query latencies given in seconds, printed in ms."""
    v = np.array(seconds) * 1e3
    return f"p50 {np.percentile(v, 50):6.2f} ms  p95 {np.percentile(v, 95):6.2f} ms"


def bench_entries_1_2(query: np.ndarray, db: np.ndarray, k: int
                      ) -> tuple[np.ndarray, float, float, DatabaseGraph, np.ndarray]:
    """Entry 1 from scratch, the offline graph, entry 2 on it.

    -> (entry 1 distances (Q, M), entry 1 s, entry 2 s, graph, normalised database (M, C))."""
    d1, t1 = timed(expanded_reciprocal, query, db, k)
    print(f"entry 1  expanded_reciprocal from scratch : {t1:8.2f} s   (target <= 8 s)   peak RSS {peak_rss_mib():.0f} MiB")

    graph, tg = timed(build_database_graph, db, 64, k)  # the indexer's offline step
    print(f"offline  build_database_graph k_max=64     : {tg:8.2f} s")

    fd = l2_normalize(db)
    graph.state(k, fd)
    d2, t2 = timed(er_batch, graph, db, query, k)
    print(f"entry 2  er_batch on the graph             : {t2:8.2f} s   (target <= 1.5 s) "
          f"max |entry2 - entry1| = {np.abs(d2 - d1).max():.2e}")
    return d1, t1, t2, graph, fd


def bench_entry_3(graph: DatabaseGraph, fd: np.ndarray, db: np.ndarray, query: np.ndarray, k: int, nsq: int
                  ) -> float:
    """Entry 3 per query over the first ``nsq`` queries, the first search (flat inner product over the
    normalised database ``fd``) timed apart; checks the first 3 against entry 2. -> median latency (s)."""
    from threadpoolctl import threadpool_limits

    lat, lat_full, lat_fs = [], [], []
    err = 0.0
    fqn = l2_normalize(query)
    for i in range(nsq):
        with threadpool_limits(1):
            t = time.perf_counter()
            s = fd @ fqn[i]
            lat_fs.append(time.perf_counter() - t)
        t = time.perf_counter()
        out = er_single(graph, db, query[i], k, n_short=QueryConfig.shortlist, fd=fd, sims=s)
        lat.append(time.perf_counter() - t)
        t = time.perf_counter()
        out2 = er_single(graph, db, query[i], k, n_short=QueryConfig.shortlist, fd=fd)
        lat_full.append(time.perf_counter() - t)
        if i < 3:  # exact against entry 2 with S = {q} ∪ D (entry 2 == entry 1, checked before)
            ref = er_batch(graph, db, query[i:i + 1], k)[0]
            short = np.lexsort((np.arange(len(db)), -s.astype(np.float64)))[:100]
            err = max(err, float(np.abs(out - ref[short]).max()), float(np.abs(out2 - ref[short]).max()))

    print(f"entry 3  er_single, L={QueryConfig.shortlist}, per query       : {latency_percentiles(lat)}  on top of "
          f"the first search (target <= 5 ms), over {nsq} queries; max err vs entry 2 (Q=1) = {err:.2e}")
    print(f"         first search (M,) GEMV alone      : {latency_percentiles(lat_fs)};  "
          f"er_single computing it itself: {latency_percentiles(lat_full)}")
    return float(np.median(lat))


def bench_pipeline_stages(graph: DatabaseGraph, fd: np.ndarray, query: np.ndarray, k: int, nsq: int) -> None:
    """Entry 3 through the query pipeline's search + rerank stages (what /localize and agloc eval run), the
    dense first search single-threaded like the GEMV of entry 3."""
    from threadpoolctl import threadpool_limits

    fqn = l2_normalize(query)
    mem = InMemoryDatabase(fd, graph=graph, default_k=k)
    lat_pipe = []
    for i in range(nsq):
        t = time.perf_counter()
        with threadpool_limits(1):
            [cand] = search_stage(mem, fqn[i:i + 1], QueryConfig.shortlist)
        rerank_stage(mem, cand, fqn[i], "er", k)
        lat_pipe.append(time.perf_counter() - t)
    print(f"         pipeline search + rerank stages   : {latency_percentiles(lat_pipe)}  "
          f"(InMemoryDatabase, L={QueryConfig.shortlist})")


def bench_literal_reference(query: np.ndarray, db: np.ndarray, k: int) -> None:
    """The literal transcription of the paper (tests/er_reference.py) against entry 1 on a small size."""
    sys.path.insert(0, str(REPO / "tests"))
    from er_reference import expanded_reciprocal_reference

    sq, sm = 10, 150
    _, tref = timed(expanded_reciprocal_reference, query[:sq], db[:sm], min(k, 10))
    _, tfast = timed(expanded_reciprocal, query[:sq], db[:sm], min(k, 10))
    print(f"reference literal transcription Q={sq} M={sm}: {tref:8.2f} s  (entry 1 same size {tfast * 1e3:.1f} ms, "
          f"x{tref / max(tfast, 1e-9):.0f})")


def bench_baselines(query: np.ndarray, db: np.ndarray, rows: list[tuple[str, float]]) -> dict[str, np.ndarray]:
    """Each of ``BASELINES`` at full size, its time appended to ``rows``. -> metrics name: distances (Q, M)."""
    dists = {}
    for b in BASELINES:
        dists[b.metrics_name], seconds = timed(b.fn, query, db, *b.args)
        rows.append((b.row_name, seconds))
        print(b.line.format(seconds=seconds))
    print(f"peak RSS after our baselines: {peak_rss_mib():.0f} MiB")
    return dists


def print_retrieval(query: np.ndarray, fd: np.ndarray, d_er: np.ndarray, k: int,
                    baseline_dists: dict[str, np.ndarray], pos: list[np.ndarray]) -> None:
    """Retrieval metrics of the initial cosine ranking, ER entry 1 (``d_er``) and the baselines."""
    print("retrieval on the synthetic data (positives within 100 m):")
    print(metrics_line("initial (cosine)", 1.0 - l2_normalize(query) @ fd.T, pos))
    print(metrics_line(f"ER k={k}", d_er, pos))
    for name, dist in baseline_dists.items():
        print(metrics_line(name, dist, pos))


def bench_torchreid(query: np.ndarray, db: np.ndarray, fd: np.ndarray, k: int, kr_size: int) -> float | None:
    """torchreid's dense k-reciprocal re_ranking on a subset of |S| = ``kr_size`` descriptors, against ours and
    ER entry 1 on the same subset. -> torchreid's seconds (None: its file is not fetched)."""
    re_ranking = load_torchreid()
    if re_ranking is None:
        print("torchreid re_ranking: .cache/third_party/torchreid_rerank.py missing (run tools/fetch_test_data.py)")
        return None
    # torchreid builds several dense |S| x |S| float32 matrices (~6 of them): keep under ~6 GiB
    qn, mn = len(query), len(db)
    kq = max(1, round(kr_size * qn / (qn + mn)))
    km = kr_size - kq
    f = np.concatenate([l2_normalize(query[:kq]), fd[:km]], 0).astype(np.float64)
    dist = np.maximum(1.0 - f @ f.T, 0.0).astype(np.float32)
    np.fill_diagonal(dist, 0.0)
    est = 6 * kr_size**2 * 4 / 2**30
    _, ttr = timed(re_ranking, dist[:kq, kq:], dist[:kq, :kq], dist[kq:, kq:], 20, 6, 0.3)
    del dist, f
    _, tours = timed(k_reciprocal, query[:kq], db[:km], 20, 6, 0.3)
    _, ter = timed(expanded_reciprocal, query[:kq], db[:km], k)
    print(f"torchreid re_ranking |S|={kr_size} (Q={kq}, M={km}, ~{est:.1f} GiB dense): {ttr:8.2f} s;  "
          f"ours k_reciprocal same size {tours:.2f} s;  ER entry 1 same size {ter:.2f} s")
    print(f"peak RSS after torchreid: {peak_rss_mib():.0f} MiB (process peak so far)")
    return ttr


def print_summary(rows: list[tuple[str, float]], t1: float, t2: float, t_e3: float) -> None:
    """Each timed row (s) and its ratios to ER entry 2 (``t2``) and entry 1 (``t1``); entry 3's median."""
    print("\nsummary (seconds; ratio = baseline / ER entry 2, and / ER entry 1):")
    for name, t in rows:
        print(f"  {name:<38} {t:9.3f}   x{t / t2:7.1f}   x{t / t1:6.2f}")
    print(f"  {'ER entry 3 per query (median)':<38} {t_e3:9.4f}")
    print("  paper (CS-Urban-Scenes, their machine): ER 12.33 s, k-reciprocal 26.42 s, ECN 21.57 s, "
          "alpha-QE 17.17 s, SuperGlobal 2.60 s")


def main() -> None:
    a = parse_args()
    qn = a.q or (200 if a.quick else 1826)
    mn = a.m or (3000 if a.quick else 35212)
    k = a.k
    kr_size = a.kr_size or (1200 if a.quick else 8000)
    print(f"agloc ER benchmark  Q={qn} M={mn} k={k} C={a.dim}  torch threads={torch.get_num_threads()}  "
          f"BLAS pools: {blas_pools()}")
    print("(shared machine: other processes may be running, figures are noisy)")

    query, db, q_xy, db_xy = make_data(qn, mn, a.dim)
    pos = positives_within(q_xy, db_xy, 100.0)
    print(f"data: {sum(len(p) > 0 for p in pos)} queries with positives, "
          f"mean {np.mean([len(p) for p in pos]):.1f} positives each; peak RSS {peak_rss_mib():.0f} MiB")

    d1, t1, t2, graph, fd = bench_entries_1_2(query, db, k)
    rows = [("ER entry 1 (from scratch)", t1), ("ER entry 2 (graph, batch)", t2)]
    nsq = min(a.single_queries, qn)
    t_e3 = bench_entry_3(graph, fd, db, query, k, nsq)
    bench_pipeline_stages(graph, fd, query, k, nsq)
    bench_literal_reference(query, db, k)
    print(f"peak RSS after ER: {peak_rss_mib():.0f} MiB")

    if not a.skip_baselines:
        baseline_dists = bench_baselines(query, db, rows)
        print_retrieval(query, fd, d1, k, baseline_dists, pos)
        del baseline_dists
        t_torchreid = bench_torchreid(query, db, fd, k, kr_size)
        if t_torchreid is not None:
            rows.append((f"torchreid k-reciprocal at |S|={kr_size}", t_torchreid))

    print_summary(rows, t1, t2, t_e3)


if __name__ == "__main__":
    main()
