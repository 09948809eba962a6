"""Benchmark of ``agloc index``: synthetic cities of 1, 4 and 9 km², time split and peak RSS.

    .venv/bin/python bench/bench_index.py                       # 1, 4, 9 km², the small model
    .venv/bin/python bench/bench_index.py --sizes 1 --synth boxes
    .venv/bin/python bench/bench_index.py --sizes 0.25 --engines local,ray --strip-width 250 --compare-sizes ""

Each city is generated once under ``--workdir`` (kept for reruns), then indexed in a fresh subprocess (so
the peak RSS, ``ru_maxrss``, is that of one indexing run). Printed per city: tiles, seconds per stage
(probe, read+tile, ground+preprocess, embed, raster, graph, write), total, tiles/s, peak RSS (MiB) over the
whole run, while streaming tiles and after the raster pass (both before the final build of FAISS, SQLite and the
kNN graph; they should stay flat as the city grows), and the store's size with its rasters' share.

Rasters (``--raster-res``, default 0.5 m; 0 = none): the cities listed in ``--compare-sizes`` (default 1) are
indexed a second time without rasters, and the cost of the raster layer is printed (time and store size, with
vs without). ``--rasters-only`` runs only the raster pass (``indexer.raster.build_rasters`` over the city's
files, in a fresh subprocess each) and prints its time, size and peak RSS per city.

Engines (``--engines local,ray``): each city is indexed by each engine — ``ray`` on a local Ray cluster of
``--workers`` + 1 CPUs started by the run — and the throughput of stages 2–4 (tiling, preprocessing, embedding,
shards: ``IndexSummary.stream_s``) per core is printed for each, with the Ray / local ratio. The local engine uses
the same number of cores: this process embeds while ``--workers`` processes tile and preprocess.

Data (``--synth``): ``city`` = ``synth.city.generate_city`` (ray-cast ALS, slow to generate for 9 km²);
``boxes`` = LAZ tiles of 500 m with a rolling ground (class 2), random box buildings (class 6) and trees
(class 5) written here (fast); ``auto`` = ``city`` for sizes up to 1 km², ``boxes`` above.
Model (``--model``): ``model.embed.Embedder.load(name)``; when that fails (no weights yet), the
hand-crafted ``model.handcrafted.HandcraftedEmbedder``; else a histogram + random projection stand-in defined
here. The line "embedder:" says which one ran.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

ORIGIN = (700000.0, 5660000.0)  # UTM 11N, metres


class HistogramEmbedder:
    """Stand-in embedder: 8×8×4 occupancy histogram → seeded random projection to 256 dims, L2-normalised."""

    name = "bench-histogram"
    model_hash = "b" * 64
    config = {"bins": [8, 8, 4], "dim": 256}
    dim = 256

    def __init__(self) -> None:
        self.proj = np.random.default_rng(0).standard_normal((256, 256)).astype(np.float32)

    def embed(self, points: np.ndarray) -> np.ndarray:
        """(B, 4096, 3) float32 in [-1, 1] → (B, 256) float32."""
        q = np.clip(((points + 1.0) * np.array([4.0, 4.0, 2.0], dtype=np.float32)).astype(np.int64), 0,
                    [7, 7, 3])
        code = q[..., 0] * 32 + q[..., 1] * 4 + q[..., 2]
        h = np.stack([np.bincount(c, minlength=256) for c in code]).astype(np.float32)
        v = h @ self.proj
        return v / np.linalg.norm(v, axis=1, keepdims=True)


def make_embedder(model: str) -> tuple[object, str]:
    """The embedder to benchmark and a line saying which it is."""
    try:
        from model.embed import Embedder

        emb = Embedder.load(model)
        return emb, f"model.embed.Embedder {model!r}"
    except (ImportError, FileNotFoundError, ValueError) as exc:
        why = f"model {model!r} not loadable: {exc}"
    else:
        why = ""
    try:
        from model.handcrafted import HandcraftedEmbedder  # type: ignore[import-not-found]

        return HandcraftedEmbedder(), f"model.handcrafted.HandcraftedEmbedder ({why})"
    except ImportError:
        return HistogramEmbedder(), f"bench HistogramEmbedder stand-in ({why}; model.handcrafted not importable)"


def synth_boxes(out: Path, size_m: float, density: float, seed: int) -> list[Path]:
    """Write a ``size_m`` square city as 500 m LAZ tiles (EPSG:32611); ``density`` points per m²."""
    from indexer.io import write_las

    (out / "als").mkdir(parents=True, exist_ok=True)
    n_t = max(1, math.ceil(size_m / 500.0))
    tile = size_m / n_t
    paths = []
    for ty in range(n_t):
        for tx in range(n_t):
            p = out / "als" / f"tile_{tx}_{ty}.laz"
            paths.append(p)
            if p.exists():
                continue
            rng = np.random.default_rng([seed, tx, ty])
            x0, y0 = ORIGIN[0] + tx * tile, ORIGIN[1] + ty * tile
            n = int(density * tile * tile)
            xy = rng.uniform((x0, y0), (x0 + tile, y0 + tile), (n, 2))
            ground_z = 1000.0 + 3 * np.sin(xy[:, 0] / 170.0) + 2 * np.cos(xy[:, 1] / 230.0)
            cls = np.full(n, 2, np.uint8)
            z = ground_z.copy()
            # Buildings (one per 50 m × 50 m on average) rasterised on a 1 m grid: height per cell, 0 = none.
            side = int(math.ceil(tile))
            raster = np.zeros((side, side), np.float32)
            n_b = int(tile * tile / 2500)
            bc = rng.uniform(0, tile, (n_b, 2))
            bs = rng.uniform(8, 30, (n_b, 2))
            bh = rng.uniform(4, 40, n_b).astype(np.float32)
            for b in range(n_b):
                (cx, cy), (sx, sy) = bc[b], bs[b]
                raster[max(0, int(cy - sy / 2)):int(cy + sy / 2), max(0, int(cx - sx / 2)):int(cx + sx / 2)] = bh[b]
            ij = np.minimum(np.floor(xy - (x0, y0)).astype(np.int64), side - 1)
            hb = raster[ij[:, 1], ij[:, 0]]
            bld = hb > 0
            z[bld] = ground_z[bld] + hb[bld]
            cls[bld] = 6
            cell = np.floor((xy - (x0, y0)) / 50.0).astype(np.int64)
            trees = (cls == 2) & (rng.random(n) < 0.12) & ((cell[:, 0] + cell[:, 1]) % 3 == 0)
            z[trees] = ground_z[trees] + rng.uniform(2, 15, int(trees.sum()))
            cls[trees] = 5
            gps = 3.5e8 + rng.uniform(0, 3600, n)
            write_las(p, np.column_stack([xy, z]), crs="EPSG:32611", classification=cls, gps_time=gps)
    return paths


def prepare(workdir: Path, km2: float, synth: str, density: float, seed: int) -> tuple[Path, str, float]:
    """Generate (or reuse) the city of ``km2`` km²; returns (ALS directory, generator name, seconds)."""
    size_m = 1000.0 * math.sqrt(km2)
    kind = synth if synth != "auto" else ("city" if km2 <= 1 else "boxes")
    d = workdir / f"{kind}-{km2:g}km2"
    t = time.perf_counter()
    done = d / ".done"
    if not done.exists():
        if kind == "city":
            from synth.city import generate_city

            generate_city(d, seed=seed, size_m=size_m, als_density=density, trajectory_km=0.5)
        else:
            synth_boxes(d, size_m, density, seed)
        done.write_text("ok\n")
    return d / "als", kind, time.perf_counter() - t


def _tree_pss_kib(root_pid: int) -> int:
    """Proportional set size (KiB) of a process and all its descendants, from ``/proc/PID/smaps_rollup`` (shared
    pages split between the processes that map them, so a forked or spawned worker is not counted twice); 0 where
    ``/proc`` cannot be read."""
    children: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat", "rb") as fh:
                ppid = int(fh.read().rsplit(b")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        children.setdefault(ppid, []).append(int(d))
    total, todo = 0, [root_pid]
    while todo:
        pid = todo.pop()
        todo.extend(children.get(pid, []))
        try:
            with open(f"/proc/{pid}/smaps_rollup", encoding="ascii", errors="replace") as fh:
                total += sum(int(ln.split()[1]) for ln in fh if ln.startswith("Pss:"))
        except (OSError, ValueError, IndexError):
            pass
    return total


def run_sampled(cmd: list[str], every_s: float = 0.1) -> tuple[subprocess.CompletedProcess, float]:
    """Run ``cmd`` (output captured) while sampling its process tree's PSS every ``every_s`` s; returns the
    completed process and the peak tree PSS (MiB) — the memory of the indexing run, its worker processes included.
    OpenMP threads wait passively, as under the ``agloc`` CLI (spinning torch threads would take the CPU from the
    tiling workers)."""
    env = {**os.environ, "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY", "PASSIVE")}  # as `agloc` sets it
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=str(REPO), env=env)
    peak = [0]
    done = threading.Event()

    def sample() -> None:
        while not done.wait(every_s):
            peak[0] = max(peak[0], _tree_pss_kib(proc.pid))

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    out, err = proc.communicate()
    done.set()
    th.join()
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err), peak[0] / 1024.0


def _dir_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def run_one(als: str, out: str, model: str, batch_size: int, workers: int, min_points: int,
            raster_res: float, engine: str = "local", strip_width: float = 1000.0) -> dict:
    """Index ``als`` into ``out`` in this process (``engine`` ``ray``: on a local Ray cluster of ``workers + 1``
    CPUs); returns the summary as a dict (for the parent)."""
    import shutil

    from indexer.index_pipeline import IndexConfig, run_index

    for p in (Path(out), Path(out + ".partial")):
        if p.exists():
            shutil.rmtree(p)
    emb, which = make_embedder(model)
    cfg = IndexConfig(inputs=[als], out=Path(out), city="bench", batch_size=batch_size, workers=workers,
                      min_points=min_points, model=model, progress=False, raster_res=raster_res, engine=engine,
                      strip_width=strip_width)
    s = run_index(cfg, embedder=emb)  # type: ignore[arg-type]
    return {"embedder": which, "tiles": s.tiles, "skipped": s.skipped, "seconds": s.seconds, "total_s": s.total_s,
            "peak_rss_mib": s.peak_rss_mib, "peak_rss_stream_mib": s.peak_rss_stream_mib,
            "peak_rss_raster_mib": s.peak_rss_raster_mib, "store_bytes": _dir_bytes(Path(out)),
            "raster_bytes": s.raster_bytes, "raster_res": raster_res, "summary": s.text(), "engine": engine,
            "embedded": s.embedded, "stream_s": s.stream_s - s.seconds.get("ray start", 0.0), "cores": workers + 1}


def run_rasters(als: str, out: str, raster_res: float) -> dict:
    """The raster pass alone over ``als`` into ``out``, in this process: seconds, bytes, peak RSS (MiB, VmHWM)."""
    import shutil

    from indexer.index_stream import peak_rss_mib
    from indexer.raster import RasterParams, build_rasters, las_sources

    if Path(out).exists():
        shutil.rmtree(out)
    files = sorted(Path(als).glob("*.la[sz]"))
    rss0 = peak_rss_mib()
    t = time.perf_counter()
    sec = build_rasters(las_sources(files, utm_epsg=32611), out, utm_epsg=32611, params=RasterParams(res=raster_res))
    return {"seconds": time.perf_counter() - t, "bytes": _dir_bytes(Path(out)), "width": sec["width"],
            "height": sec["height"], "rss_before_mib": rss0, "peak_rss_mib": peak_rss_mib()}


def rasters_only(work: Path, sizes: list[float], a: argparse.Namespace) -> int:
    """``--rasters-only``: the raster pass per city, each in a fresh subprocess."""
    print("| km² | raster m | cells | seconds | rasters MiB | RSS before MiB | peak RSS MiB |")
    print("|---|---|---|---|---|---|---|")
    for km2 in sizes:
        als, _, _ = prepare(work, km2, a.synth, a.density, a.seed)
        out = work / f"rasters-{km2:g}km2"
        proc = subprocess.run([sys.executable, __file__, "--_run-rasters", str(als), str(out), "--raster-res",
                               str(a.raster_res)], capture_output=True, text=True, cwd=str(REPO))
        line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("BENCH_JSON ")), None)
        if proc.returncode != 0 or line is None:
            print(proc.stdout[-2000:], proc.stderr[-4000:], file=sys.stderr)
            return 1
        r = json.loads(line[len("BENCH_JSON "):])
        print(f"| {km2:g} | {a.raster_res:g} | {r['width']} × {r['height']} | {r['seconds']:.1f}"
              f" | {r['bytes'] / 2**20:.1f} | {r['rss_before_mib']:.0f} | {r['peak_rss_mib']:.0f} |", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="1,4,9", help="city areas in km², comma-separated (default 1,4,9)")
    ap.add_argument("--synth", default="auto", choices=("auto", "city", "boxes"))
    ap.add_argument("--density", type=float, default=14.0, help="ALS density, points per m² (default 14)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--model", default="small")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--min-points", type=int, default=1000)
    ap.add_argument("--raster-res", type=float, default=0.5, help="raster cell, m (0 = no rasters; default 0.5)")
    ap.add_argument("--compare-sizes", default="1",
                    help="city areas (km²) also indexed without rasters, to price the raster layer (default 1)")
    ap.add_argument("--workdir", default=str(REPO / "bench" / "out" / "index"))
    ap.add_argument("--rasters-only", action="store_true", help="only the raster pass, per city (time, size, RSS)")
    ap.add_argument("--engines", default="local",
                    help="indexing engines to run per city, comma-separated: local, ray (a local Ray cluster of"
                         " --workers + 1 CPUs); with both, the throughput per core of each and their ratio")
    ap.add_argument("--strip-width", type=float, default=1000.0, help="strip width, m (default 1000)")
    ap.add_argument("--_run-one", nargs=2, metavar=("ALS", "OUT"), help=argparse.SUPPRESS)
    ap.add_argument("--_run-rasters", nargs=2, metavar=("ALS", "OUT"), help=argparse.SUPPRESS)
    ap.add_argument("--_engine", default="local", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a._run_rasters:
        print("BENCH_JSON " + json.dumps(run_rasters(a._run_rasters[0], a._run_rasters[1], a.raster_res)))
        return 0
    if a._run_one:
        res = run_one(a._run_one[0], a._run_one[1], a.model, a.batch_size, a.workers, a.min_points, a.raster_res,
                      a._engine, a.strip_width)
        print("BENCH_JSON " + json.dumps(res))
        return 0
    work = Path(a.workdir)
    work.mkdir(parents=True, exist_ok=True)
    if a.rasters_only:
        return rasters_only(work, [float(s) for s in a.sizes.split(",") if s.strip()], a)
    rows: list[tuple[float, dict]] = []
    for km2 in [float(s) for s in a.sizes.split(",") if s.strip()]:
        if not _run_city(a, work, km2, rows):
            return 1
    _print_table(rows)
    _print_raster_cost(rows)
    _print_engines(rows)
    return 0


def _run_city(a: argparse.Namespace, work: Path, km2: float, rows: list[tuple[float, dict]]) -> bool:
    """Index the city of ``km2`` km² with each engine (and without rasters when asked), each run in a fresh
    subprocess; appends the results to ``rows``; False when a run fails."""
    compare = {float(s) for s in a.compare_sizes.split(",") if s.strip()} if a.raster_res > 0 else set()
    als, kind, gen_s = prepare(work, km2, a.synth, a.density, a.seed)
    print(f"[{km2:g} km²] data: {kind} ({gen_s:.0f} s to generate/reuse) in {als}", flush=True)
    for engine in [e.strip() for e in a.engines.split(",") if e.strip()]:
        for rr in ([a.raster_res, 0.0] if km2 in compare else [a.raster_res]):
            out = work / f"store-{kind}-{km2:g}km2-r{rr:g}" if engine == "local" else \
                work / f"store-{kind}-{km2:g}km2-r{rr:g}-{engine}"
            cmd = [sys.executable, __file__, "--_run-one", str(als), str(out), "--model", a.model,
                   "--batch-size", str(a.batch_size), "--workers", str(a.workers), "--min-points", str(a.min_points),
                   "--raster-res", str(rr), "--_engine", engine, "--strip-width", str(a.strip_width)]
            proc, tree_mib = run_sampled(cmd)
            line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("BENCH_JSON ")), None)
            if proc.returncode != 0 or line is None:
                print(proc.stdout[-2000:], proc.stderr[-4000:], file=sys.stderr)
                return False
            res = json.loads(line[len("BENCH_JSON "):])
            res["tree_pss_mib"] = tree_mib
            print(f"engine: {engine}; embedder: {res['embedder']}\n{res['summary']}\npeak PSS of the run with its"
                  f" workers: {tree_mib:.0f} MiB\n", flush=True)
            rows.append((km2, res))
    return True


def _print_engines(rows: list[tuple[float, dict]]) -> None:
    """Throughput of stages 2–4 (tiling, preprocessing, embedding, shards; the start of the Ray cluster left out)
    per core, per engine and city, and the Ray / local ratio where both ran (cores: ``--workers`` + 1 for either
    engine)."""
    by: dict[float, dict[str, dict]] = {}
    for km2, r in rows:  # the first run of each engine (with rasters when both were run)
        by.setdefault(km2, {}).setdefault(r["engine"], r)
    for km2, per in sorted(by.items()):
        rate = {e: r["embedded"] / max(r["stream_s"], 1e-9) / r["cores"] for e, r in per.items()}
        line = ", ".join(f"{e} {per[e]['embedded']} tiles in {per[e]['stream_s']:.1f} s on {per[e]['cores']} cores ="
                         f" {v:.2f} tiles/s/core" for e, v in rate.items())
        if "local" in rate and "ray" in rate:
            line += f"; ray / local = {rate['ray'] / max(rate['local'], 1e-12):.2f}"
        print(f"stages 2–4 at {km2:g} km²: {line}")


def _print_table(rows: list[tuple[float, dict]]) -> None:
    stages = ["probe", "read+tile", "ground+preprocess", "embed", "raster", "graph", "write"]
    print("| km² | raster m | tiles | " + " | ".join(f"{s} s" for s in stages) + " | total s | tiles/s"
          " | peak RSS MiB | streaming peak RSS MiB | after rasters RSS MiB | peak tree PSS MiB | store MiB"
          " | rasters MiB |")
    print("|---" * (len(stages) + 11) + "|")
    for km2, r in rows:
        sec = r["seconds"]
        print(f"| {km2:g} | {r['raster_res']:g} | {r['tiles']} | " + " | ".join(f"{sec.get(s, 0.0):.1f}" for s in stages)
              + f" | {r['total_s']:.1f} | {r['tiles'] / max(r['total_s'], 1e-9):.1f} | {r['peak_rss_mib']:.0f}"
              + f" | {r['peak_rss_stream_mib']:.0f} | {r['peak_rss_raster_mib']:.0f} | {r['tree_pss_mib']:.0f}"
              + f" | {r['store_bytes'] / 2**20:.1f} | {r['raster_bytes'] / 2**20:.1f} |")


def _print_raster_cost(rows: list[tuple[float, dict]]) -> None:
    """Indexing time and store size with vs without rasters, for the cities indexed both ways."""
    by: dict[float, dict[bool, dict]] = {}
    for km2, r in rows:
        by.setdefault(km2, {})[r["raster_res"] > 0] = r
    for km2, pair in sorted(by.items()):
        if True in pair and False in pair:
            w, wo = pair[True], pair[False]
            dt = 100.0 * (w["total_s"] / max(wo["total_s"], 1e-9) - 1.0)
            ds = 100.0 * (w["store_bytes"] / max(wo["store_bytes"], 1) - 1.0)
            print(f"raster layer at {km2:g} km² ({w['raster_res']:g} m): indexing {wo['total_s']:.1f} s → "
                  f"{w['total_s']:.1f} s ({dt:+.1f} %; raster pass {w['seconds'].get('raster', 0.0):.1f} s), store "
                  f"{wo['store_bytes'] / 2**20:.1f} → {w['store_bytes'] / 2**20:.1f} MiB ({ds:+.1f} %)")


if __name__ == "__main__":
    sys.exit(main())
