"""Benchmark the retrieval network configs and the fast octree ops against ocnn's (CPU by default).

Prints, per config: parameter count, embedding latency p50/p95 at batch 1, throughput (submaps/s) at
batch 32, and the time of one training step (8 queries + 8 positives: student forward + teacher
forward + SSL + batch-hard triplet + backward + AdamW + EMA). Then ocnn ops vs ours on one 4096-point
cloud at depth 6, and the hand-crafted baseline's throughput. The machine's load average is printed
because the CPUs may be shared.

    .venv/bin/python bench/bench_model.py                  # small (targets: p50 <= 30 ms, >= 60 submaps/s)
    .venv/bin/python bench/bench_model.py --configs small paper
    .venv/bin/python bench/bench_model.py --configs small polar --no-ops  # the plan-view network beside small
    .venv/bin/python bench/bench_model.py --configs polar --models polar_ensemble --no-ops  # a saved model too
    .venv/bin/python bench/bench_model.py --threads 1 --train-variants   # agloc-train step variants, bf16
    .venv/bin/python bench/bench_model.py --threads 1 --erank small --data data/ds-plan1 --sets 0 1 2
    .venv/bin/python bench/bench_model.py --threads 1 --yaw-tta 1 4 8    # batch-1 query cost of heading TTA
"""

from __future__ import annotations

import argparse
import os

# Under CPU contention libgomp's default spin-waiting makes 2-thread torch ops up to ~10x slower
# (measured: small config batch-1 p50 625 ms ACTIVE vs 49 ms PASSIVE at load average 6 on 2 cores).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.handcrafted import HandcraftedEmbedder  # noqa: E402
from model.network.config import count_parameters, get_config  # noqa: E402
from model.network.losses import batch_hard_triplet, total_loss  # noqa: E402
from model.network.model import RetrievalModel, build_network  # noqa: E402
from model.network.octree_input import OctreeBatch, build_octree, synthetic_submaps  # noqa: E402
from model.network.ops import nempty_neighbours, octree_conv, octree_dwconv, to_padded_index  # noqa: E402
from model.network.ssl import PatchSSLHeads, PatchSSLLoss, Teacher  # noqa: E402

CPU_TIMES: list[float] = []
"""Process CPU seconds of each call of the latest :func:`timeit` (all threads)."""


def timeit(fn: Callable[[], object], reps: int, warmup: int = 2) -> list[float]:
    """Wall-clock seconds of ``reps`` calls after ``warmup`` calls (CPU seconds go to ``CPU_TIMES``)."""
    for _ in range(warmup):
        fn()
    out = []
    CPU_TIMES.clear()
    for _ in range(reps):
        c = time.process_time()
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
        CPU_TIMES.append(time.process_time() - c)
    return out


def cpu_note(per: int = 1) -> str:
    """Median CPU time per call (and per item) of the latest timeit: a contention-robust figure."""
    c = statistics.median(CPU_TIMES)
    return f"[CPU time {c * 1e3:.1f} ms/call" + (f", {c / per * 1e3:.1f} ms/submap]" if per > 1 else "]")


def pct(xs: list[float], q: float) -> float:
    """q-quantile of xs, in milliseconds."""
    return float(np.quantile(np.asarray(xs), q)) * 1e3


def bench_plain_step(name: str, model: torch.nn.Module, reps: int, device: torch.device) -> None:
    """Print the time of one training step without SSL (32 queries + 32 positives, triplet + AdamW)."""
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-4)
    pts = torch.from_numpy(synthetic_submaps(64, 4096, seed=1)).to(device)
    pos = torch.eye(32, dtype=torch.bool, device=device)

    def step() -> None:
        desc = model(pts)
        loss, _ = batch_hard_triplet(desc[:32], desc[32:], pos, margin=0.3)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    tt = timeit(step, reps, warmup=1)
    print(f"[{name}] train step (32 queries + 32 positives, triplet + AdamW, no SSL): "
          f"median {statistics.median(tt) * 1e3:.0f} ms {cpu_note()}")


def bench_inference(name: str, model: torch.nn.Module, reps1: int, reps32: int, device: torch.device) -> torch.Tensor:
    """Print the batch-1 latency and the batch-32 throughput of ``model`` (eval mode); returns the 32 submaps."""
    print(f"[{name}] parameters: {count_parameters(model):,}")
    pts = torch.from_numpy(synthetic_submaps(32, 4096, seed=0)).to(device)
    with torch.inference_mode():
        i = iter(range(10**9))
        t1 = timeit(lambda: model(pts[next(i) % 32 :][:1]), reps1)
        print(f"[{name}] batch 1: p50 {pct(t1, 0.5):.1f} ms, p95 {pct(t1, 0.95):.1f} ms ({reps1} runs) {cpu_note()}")
        t32 = timeit(lambda: model(pts), reps32, warmup=1)
        print(f"[{name}] batch 32: {32 / statistics.median(t32):.1f} submaps/s (median of {reps32}) {cpu_note(32)}")
    return pts


def bench_saved_model(name: str, reps1: int, device: torch.device) -> None:
    """Print :func:`bench_inference`'s figures for a saved model (a shipped name or a weights path)."""
    from model.embed import Embedder

    bench_inference(name, Embedder.load(name, device=device).model, reps1, 3, device)


def bench_config(name: str, reps1: int, reps32: int, reps_train: int, device: torch.device) -> None:
    """Print the figures for one config."""
    torch.manual_seed(0)
    cfg = get_config(name)
    model = build_network(cfg).to(device).eval()
    pts = bench_inference(name, model, reps1, reps32, device)
    with torch.inference_mode():
        if cfg.polar is None:
            ob = OctreeBatch.from_points(pts, cfg.octree_depth, cfg.full_depth)
            print(f"[{name}] non-empty nodes per submap by depth: "
                  + ", ".join(f"{d}:{ob.num_nodes(d) / 32:.0f}" for d in range(2, cfg.octree_depth + 1)))
    if cfg.polar is not None:
        bench_plain_step(name, model, reps_train, device)
        return

    model.train()
    heads = PatchSSLHeads(cfg, {d: model.backbone.channels(d) for d in cfg.feature_depths}).to(device)
    teacher = Teacher(model, heads)
    ssl = PatchSSLLoss(cfg).to(device).train()
    opt = torch.optim.AdamW([*model.parameters(), *heads.parameters()], lr=cfg.lr, weight_decay=1e-4)
    train_pts = torch.from_numpy(synthetic_submaps(16, 4096, seed=1)).to(device)
    pos = torch.eye(8, dtype=torch.bool, device=device)

    def step() -> None:
        out = model(train_pts, return_patches=True)
        with torch.no_grad():
            t_out = teacher.parts[0].forward_batch(out.batch)
        l_ssl, _ = ssl(out.batch, out.patches, t_out.patches, heads, teacher.parts[1])
        l_glob, _ = batch_hard_triplet(out.descriptor[:8], out.descriptor[8:], pos, margin=cfg.triplet_margin)
        opt.zero_grad(set_to_none=True)
        total_loss(l_glob, l_ssl, cfg.ssl_weight).backward()
        opt.step()
        teacher.update(model, heads, momentum=cfg.ema_momentum)

    tt = timeit(step, reps_train, warmup=1)
    print(f"[{name}] train step (8 queries + 8 positives, SSL + triplet + AdamW + EMA): "
          f"{statistics.median(tt):.2f} s (median of {reps_train}) {cpu_note()}")


def bench_ops() -> None:
    """ocnn 2.2.1 ops vs ours, one 4096-point cloud at depth 6, 64 channels."""
    import ocnn

    pts = torch.from_numpy(synthetic_submaps(1, 4096, seed=0))
    t_build = timeit(lambda: build_octree(pts, 6, 2), 10)
    octree = build_octree(pts, 6, 2)
    print(f"[ops] octree build (depth 6): {pct(t_build, 0.5):.1f} ms; nodes at depth 6: {int(octree.nnum_nempty[6])}")

    def ocnn_neigh() -> None:
        o = build_octree(pts, 6, 2)
        o.construct_all_neigh()

    t_ref = timeit(ocnn_neigh, 5)
    t_ours = timeit(lambda: [nempty_neighbours(octree, d) for d in range(1, 7)], 5)
    t6 = timeit(lambda: nempty_neighbours(octree, 6), 5)
    print(f"[ops] neighbours all depths: ocnn construct_all_neigh (+build) {pct(t_ref, 0.5) - pct(t_build, 0.5):.1f} ms, "
          f"ours {pct(t_ours, 0.5):.1f} ms (depth 6 only: {pct(t6, 0.5):.1f} ms)")
    octree.construct_all_neigh()
    n, c = int(octree.nnum_nempty[6]), 64
    x = torch.randn(n, c)
    neigh = to_padded_index(nempty_neighbours(octree, 6), n)
    dw = ocnn.nn.OctreeDWConv(c, [3], nempty=True)
    w = dw.weights.detach().squeeze(1).contiguous()
    with torch.no_grad():
        a = timeit(lambda: dw(x, octree, 6), 5)
        b = timeit(lambda: octree_dwconv(x, neigh, w), 5)
        conv = ocnn.nn.OctreeConv(c, c, [3], nempty=True)
        cc = timeit(lambda: conv(x, octree, 6), 5)
        d = timeit(lambda: octree_conv(x, neigh, conv.weights), 5)
    print(f"[ops] depthwise conv 3x3x3 @64ch: ocnn {pct(a, 0.5):.1f} ms, ours {pct(b, 0.5):.1f} ms")
    print(f"[ops] conv 3x3x3 64->64: ocnn {pct(cc, 0.5):.1f} ms, ours {pct(d, 0.5):.1f} ms")
    xg = x.clone().requires_grad_(True)
    wg = w.clone().requires_grad_(True)
    xo = x.clone().requires_grad_(True)
    fb_ours = timeit(lambda: octree_dwconv(xg, neigh, wg).sum().backward(), 5)
    fb_ocnn = timeit(lambda: dw(xo, octree, 6).sum().backward(), 3)
    print(f"[ops] depthwise conv forward+backward: ocnn {pct(fb_ocnn, 0.5):.1f} ms, ours {pct(fb_ours, 0.5):.1f} ms")


def bench_handcrafted() -> None:
    """Throughput of the Scan-Context-style baseline."""
    emb = HandcraftedEmbedder()
    pts = synthetic_submaps(32, 4096, seed=0)
    t = timeit(lambda: emb.embed(pts), 5)
    t1 = timeit(lambda: emb.embed(pts[:1]), 20)
    print(f"[scancontext] batch 1 p50 {pct(t1, 0.5):.1f} ms; batch 32 {32 / statistics.median(t):.0f} submaps/s")


def bench_train_variants(name: str, reps: int, device: torch.device) -> None:
    """``agloc train``'s step (:func:`model.train.objective_step` + AdamW) with SSL on / off, triplet +
    InfoNCE vs multi-similarity, 0 / 8 extra hard negatives; then bf16 autocast: forward time of the
    16-cloud training batch (fp32 vs bf16) and descriptor agreement, and whether a bf16 step runs."""
    from model.network.objective import TrainingObjective
    from model.train import GlobalLoss, objective_step

    cfg = get_config(name)
    q = torch.from_numpy(synthetic_submaps(8, 4096, seed=1)).to(device)
    d_all = torch.from_numpy(synthetic_submaps(16, 4096, seed=2)).to(device)
    pos_all = torch.zeros(8, 16, dtype=torch.bool, device=device)
    pos_all[:, :8] = torch.eye(8, dtype=torch.bool, device=device)

    def step_fn(ssl: bool, kind: str, n_hard: int, bf16: bool) -> Callable[[], float]:
        torch.manual_seed(0)
        model = RetrievalModel(cfg).to(device).train()
        obj = TrainingObjective(model, cfg).to(device).train() if ssl else None
        opt = torch.optim.AdamW(list(obj.parameters() if obj is not None else model.parameters()), lr=cfg.lr)
        d, pos = d_all[: 8 + n_hard], pos_all[:, : 8 + n_hard]

        def step() -> float:
            loss, _, _ = objective_step(obj, model, q, d, pos, ~pos, margin=cfg.triplet_margin,
                                        ssl_weight=cfg.ssl_weight, nce_weight=1.0 if kind == "triplet" else 0.0,
                                        nce_temperature=0.1, global_loss=GlobalLoss(kind=kind), bf16=bf16)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if obj is not None:
                obj.update_teacher(5)
            return float(loss.detach())
        return step

    for ssl, kind, n_hard in ((True, "triplet", 0), (False, "triplet", 0), (False, "ms", 0), (False, "ms", 8)):
        tt = timeit(step_fn(ssl, kind, n_hard, False), reps, warmup=1)
        print(f"[{name}] agloc-train step, {'SSL + ' if ssl else ''}{kind}{' + InfoNCE' if kind == 'triplet' else ''}, "
              f"8 + 8{f' + {n_hard} hard' if n_hard else ''} clouds, fp32: {statistics.median(tt):.2f} s "
              f"(median of {reps}) {cpu_note()}")
    torch.manual_seed(0)
    model = RetrievalModel(cfg).to(device).train()
    batch = torch.cat([q, d_all[:8]])
    with torch.no_grad():
        for bf16 in (False, True):
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
                tt = timeit(lambda: model(batch), reps, warmup=1)
            print(f"[{name}] training-mode forward of 16 clouds, {'bf16 autocast' if bf16 else 'fp32'}: "
                  f"{statistics.median(tt):.2f} s (median of {reps}) {cpu_note()}")
        a = model(batch).float()
        with torch.autocast(device.type, dtype=torch.bfloat16):
            b = model(batch).float()
    cos = (torch.nn.functional.normalize(a, dim=1) * torch.nn.functional.normalize(b, dim=1)).sum(1)
    print(f"[{name}] bf16 vs fp32 descriptors, same weights: cosine min {float(cos.min()):.4f}, "
          f"mean {float(cos.mean()):.4f}")
    try:
        step_fn(False, "ms", 0, True)()
        print(f"[{name}] bf16 training step: runs")
    except RuntimeError as e:
        print(f"[{name}] bf16 training step fails: {str(e).splitlines()[0]}")


def bench_erank(models: list[str], data: str, sets: list[int]) -> None:
    """Effective rank (``exp`` of the entropy of the normalised singular values) of each model's
    database and query descriptors (queries rotated by the eval's seeded yaws) on the given sets."""
    from model.campus3d import Campus3D
    from model.embed import Embedder
    from model.network.losses import effective_rank
    from model.train import rotate_batch

    ds = Campus3D(data)
    for name in models:
        emb = Embedder.load(name, device="cpu")
        for k in sets:
            es = ds.eval_sets[k]
            db = np.stack([Campus3D.load(r) for r in es.database])
            qs, _ = rotate_batch(np.stack([Campus3D.load(r) for r in es.queries]), 0)
            fd, fq = emb.embed(db), emb.embed(qs)
            sv = np.linalg.svd(fd - fd.mean(0), compute_uv=False)
            print(f"[erank] {name} set {k}: database {effective_rank(torch.from_numpy(fd)):.2f} ({len(fd)}), "
                  f"queries {effective_rank(torch.from_numpy(fq)):.2f} ({len(fq)}); top singular direction holds "
                  f"{100 * sv[0] ** 2 / (sv ** 2).sum():.1f} % of the database variance", flush=True)


def bench_yaw_tta(model: str, rs: list[int], reps: int, data: str, eval_set: int, rows: int) -> None:
    """Batch-1 cost of heading test-time augmentation (:func:`model.pipeline.embed_query`: R rotations embedded,
    then :func:`model.pipeline.search` for a shortlist of 100 scoring each row by its closest rotation): ``reps``
    real held-out queries of ``data``'s ``eval_set`` (seeded yaws) against ``rows`` random unit descriptors (a
    flat search of that size); the R values are
    interleaved per query so that load drift hits them alike. Prints wall p50/p95, CPU median, the ratio to
    the first R and the embed-only share. A model that needs rotations (``query_rotations``) gets at least
    those whatever R says."""
    from model.campus3d import Campus3D
    from model.embed import Embedder
    from model.pipeline import InMemoryDatabase, embed, embed_query, embed_rotations, query_rotations, search
    from model.train import rotate_batch

    emb = Embedder.load(model, device="cpu")
    es = Campus3D(data).eval_sets[eval_set]
    qs, _ = rotate_batch(np.stack([Campus3D.load(r) for r in es.queries[:reps]]), 0)
    fd = np.random.default_rng(0).normal(size=(rows, emb.descriptor_dim)).astype(np.float32)
    db = InMemoryDatabase(fd / np.linalg.norm(fd, axis=1, keepdims=True))
    wall: dict[int, list[float]] = {r: [] for r in rs}
    cpu: dict[int, list[float]] = {r: [] for r in rs}
    emb_only: dict[int, list[float]] = {r: [] for r in rs}
    for r in rs:  # warm-up
        search(db, embed_query(emb, qs[:1], r), 100)
    for q in qs:
        for r in rs:
            c, t = time.process_time(), time.perf_counter()
            search(db, embed_query(emb, q[None], r), 100)
            wall[r].append(time.perf_counter() - t)
            cpu[r].append(time.process_time() - c)
            n_rot = query_rotations(emb, r)
            t = time.perf_counter()
            embed_rotations(emb, q[None], n_rot) if n_rot > 1 else embed(emb, q[None])
            emb_only[r].append(time.perf_counter() - t)
    base = statistics.median(wall[rs[0]])
    for r in rs:
        print(f"[yaw_tta {model}] R={r:>2}: batch-1 query p50 {pct(wall[r], 0.5):.1f} ms, p95 {pct(wall[r], 0.95):.1f} ms, "
              f"CPU median {statistics.median(cpu[r]) * 1e3:.1f} ms; x{statistics.median(wall[r]) / base:.2f} of R={rs[0]}; "
              f"embedding alone p50 {pct(emb_only[r], 0.5):.1f} ms ({len(qs)} queries, {rows} rows)", flush=True)


def main() -> None:
    """CLI."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", nargs="+", default=["small"])
    ap.add_argument("--models", nargs="+", default=(), metavar="MODEL",
                    help="also the batch-1 and batch-32 figures of these saved models (shipped names or paths)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=40, help="batch-1 runs (paper: a quarter)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--no-ops", action="store_true")
    ap.add_argument("--erank", nargs="+", default=None, metavar="MODEL",
                    help="only the descriptors' effective rank of these models on --data's --sets")
    ap.add_argument("--data", default="data/ds-plan1", help="data set of --erank")
    ap.add_argument("--sets", nargs="+", type=int, default=[0], help="evaluation sets of --erank")
    ap.add_argument("--yaw-tta", nargs="+", type=int, default=None, metavar="R",
                    help="only the batch-1 query cost of heading TTA for these R (model --tta-model, queries of "
                    "--data's first --sets set)")
    ap.add_argument("--tta-model", default="small", help="model of --yaw-tta")
    ap.add_argument("--tta-rows", type=int, default=20000, help="database rows searched by --yaw-tta")
    ap.add_argument("--train-variants", action="store_true",
                    help="only the agloc-train step variants (fp32/bf16, triplet/MS, hard negatives) and bf16 parity")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, device {device}, "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}, "
          f"load average before: {os.getloadavg()[0]:.2f} (CPUs: {os.cpu_count()})")
    if args.erank:
        bench_erank(args.erank, args.data, args.sets)
        return
    if args.yaw_tta:
        bench_yaw_tta(args.tta_model, args.yaw_tta, args.reps, args.data, args.sets[0], args.tta_rows)
        print(f"load average after: {os.getloadavg()[0]:.2f}")
        return
    if args.train_variants:
        for name in args.configs:
            bench_train_variants(name, 3, device)
        print(f"load average after: {os.getloadavg()[0]:.2f}")
        return
    for name in args.configs:
        big = name == "paper"
        bench_config(name, max(3, args.reps // 4) if big else args.reps, 1 if big else 3, 1 if big else 3, device)
    for name in args.models:
        bench_saved_model(name, args.reps, device)
    if not args.no_ops:
        bench_ops()
        bench_handcrafted()
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
