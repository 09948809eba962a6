"""Benchmark of the HTTP service against a live server on loopback (prints figures; no assertions).

    .venv/bin/python bench/bench_service.py [--n 50] [--concurrency 8] [--batch 100] [--store STORE]

Without ``--store`` it builds a synthetic world and a real store over it (``tests/service_fixtures``,
embedded with the hand-crafted Scan-Context descriptor, so ``embed`` is not the network's time) in a
temporary directory; with ``--store`` (which needs no ``--world`` scans of its own: the scans still
come from the synthetic world, so the matches are meaningless but the timings are real) it serves
that store with the model its manifest names. Both use the ``agloc serve`` loading path. The server runs in a separate process (uvicorn, 127.0.0.1, a free port).

Measures: ``/localize`` with a 100,000-point binary PLY — p50/p99 end to end (sequential), the
per-stage split from ``timing_ms``, throughput and latency with ``--concurrency`` clients; and
``/localize/batch`` with ``--batch`` scans versus as many single calls.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

N_POINTS_SCAN = 100_000


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _world() -> Any:
    from service_fixtures import make_world

    return make_world(400.0, density=9.0, n_buildings=220, seed=11)


def serve(store: Path, port: int, workers: int) -> None:
    """Server process: the store with the model its manifest names (the ``agloc serve`` path)."""
    import uvicorn

    from service.app import create_app, load_resources
    from service.settings import ServiceSettings

    settings = ServiceSettings(store=store, workers=workers, queue=64, max_batch_files=200, max_upload_mb=1024)
    app = create_app(settings, resources=load_resources(settings))
    uvicorn.run(app, host="127.0.0.1", port=port, log_level="warning")


def stop_server(proc: subprocess.Popen) -> None:
    """Terminate a server process started by a bench: SIGTERM, then SIGKILL after 10 s."""
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)


def wait_ready(url: str, proc: subprocess.Popen, timeout_s: float = 120.0, poll_s: float = 0.2) -> bool:
    """Poll ``{url}/readyz`` every ``poll_s`` seconds: True once it answers 200, False when the server process
    ``proc`` exits or ``timeout_s`` seconds pass first."""
    import httpx

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                return True
        except httpx.HTTPError:
            pass
        time.sleep(poll_s)
    return False


def start_server(store: Path, workers: int) -> tuple[subprocess.Popen, str]:
    """This script's server process (``serve``) over ``store`` on a free loopback port; returns at once with
    (process, url): wait for it with ``wait_ready``."""
    port = _free_port()
    cmd = [sys.executable, str(Path(__file__).resolve()), "--_serve", str(store), str(port),
           "--workers", str(workers)]
    proc = subprocess.Popen(cmd, env={**os.environ, "PYTHONPATH": str(REPO)}, cwd=REPO)
    return proc, f"http://127.0.0.1:{port}"


def _percentiles(ms: list[float]) -> str:
    a = np.asarray(ms)
    return f"p50 {np.percentile(a, 50):7.1f} ms   p90 {np.percentile(a, 90):7.1f} ms   p99 {np.percentile(a, 99):7.1f} ms   (n={len(a)})"


def _stage_split(timings: list[dict[str, float]]) -> str:
    keys = [k for k in ("parse", "preprocess", "embed", "search", "rerank", "estimate", "total") if k in timings[0]]
    return "   ".join(f"{k} {np.median([t[k] for t in timings]):.1f}" for k in keys)


def parse_args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=50, help="sequential /localize calls")
    ap.add_argument("--concurrency", type=int, default=8)
    ap.add_argument("--per-client", type=int, default=10, help="calls per concurrent client")
    ap.add_argument("--batch", type=int, default=100, help="scans in the /localize/batch comparison (0 = skip)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--store", type=Path, help="serve this store with its model instead of the synthetic one")
    ap.add_argument("--rerank", default="er")
    ap.add_argument("--json-out", type=Path)
    ap.add_argument("--_serve", nargs=2, metavar=("STORE", "PORT"), help=argparse.SUPPRESS)
    return ap.parse_args()


def build_synthetic_store(world: Any, out: Path) -> Path:
    """A store at ``out`` over a sparser copy of ``world`` (ALS is sparser than a ground scan)."""
    from service_fixtures import World, build_test_store, tile_centers

    t0 = time.perf_counter()
    keep = np.random.default_rng(1).random(len(world.xyz)) < 0.2
    als = World(xyz=world.xyz[keep], classification=world.classification[keep], size_m=world.size_m)
    store = build_test_store(out, als)
    print(f"built synthetic store: {len(tile_centers(world))} tiles in {time.perf_counter() - t0:.1f} s")
    return store


def scan_maker(world: Any) -> Callable[[int], bytes]:
    """-> scan(i): a binary PLY of ``N_POINTS_SCAN`` ground points near tile centre i (mod the tile count),
    jittered by up to 5 m from one seeded generator, so a run's sequence of calls is reproducible."""
    from service_fixtures import ground_scan, ply_bytes, tile_centers

    centers = tile_centers(world)
    rng = np.random.default_rng(0)

    def scan(i: int) -> bytes:
        e, n = centers[i % len(centers)]
        e, n = e + rng.uniform(-5, 5), n + rng.uniform(-5, 5)
        xyz = ground_scan(world, e, n, max_points=N_POINTS_SCAN, seed=i)
        assert len(xyz) == N_POINTS_SCAN, len(xyz)
        return ply_bytes(xyz)

    return scan


def bench_sequential(url: str, scan: bytes, params: dict[str, Any], n: int) -> dict[str, Any]:
    """``n`` sequential ``/localize`` calls with ``scan`` after 3 warm-up calls: end-to-end latency (ms) and the
    server's median per-stage split (ms)."""
    import httpx

    with httpx.Client(timeout=120) as c:
        for _ in range(3):  # warm-up
            c.post(f"{url}/localize", files={"file": ("s.ply", scan)}, params=params).raise_for_status()
        lat, timings = [], []
        for _ in range(n):
            t0 = time.perf_counter()
            r = c.post(f"{url}/localize", files={"file": ("s.ply", scan)}, params=params)
            lat.append((time.perf_counter() - t0) * 1000)
            r.raise_for_status()
            timings.append(r.json()["timing_ms"])
    print(f"/localize sequential      {_percentiles(lat)}")
    print(f"  server stages (median ms): {_stage_split(timings)}")
    return {"sequential_ms": lat,
            "stages_median_ms": {k: float(np.median([t[k] for t in timings])) for k in timings[0]}}


def bench_concurrent(url: str, scan: bytes, params: dict[str, Any], clients: int, per_client: int
                     ) -> dict[str, Any]:
    """``clients`` threads each making ``per_client`` ``/localize`` calls with ``scan``: latency (ms), throughput
    (req/s) and the status codes."""
    import httpx

    conc_lat: list[float] = []
    codes: list[int] = []
    lock = threading.Lock()

    def client() -> None:
        with httpx.Client(timeout=120) as c:
            for _ in range(per_client):
                t0 = time.perf_counter()
                r = c.post(f"{url}/localize", files={"file": ("s.ply", scan)}, params=params)
                with lock:
                    conc_lat.append((time.perf_counter() - t0) * 1000)
                    codes.append(r.status_code)

    threads = [threading.Thread(target=client) for _ in range(clients)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    ok = codes.count(200)
    print(f"/localize {clients} clients       {_percentiles(conc_lat)}")
    print(f"  throughput {ok / wall:.1f} req/s ({ok} ok, {len(codes) - ok} other: {sorted(set(codes))}) in {wall:.1f} s")
    return {"clients": clients, "latency_ms": conc_lat, "throughput_rps": ok / wall, "codes": codes}


def bench_batch(url: str, scans: list[bytes], params: dict[str, Any]) -> dict[str, Any]:
    """One ``/localize/batch`` call with ``scans`` against as many single ``/localize`` calls (s)."""
    import httpx

    with httpx.Client(timeout=600) as c:
        t0 = time.perf_counter()
        for s in scans:
            c.post(f"{url}/localize", files={"file": ("s.ply", s)}, params=params).raise_for_status()
        singles = time.perf_counter() - t0
        files = [("files", (f"s{i}.ply", s)) for i, s in enumerate(scans)]
        t0 = time.perf_counter()
        r = c.post(f"{url}/localize/batch", files=files, params=params)
        batch = time.perf_counter() - t0
        r.raise_for_status()
    n = len(scans)
    print(f"/localize/batch {n} scans: {batch:.2f} s total, {batch / n * 1000:.1f} ms/scan"
          f"  vs {n} single calls: {singles:.2f} s, {singles / n * 1000:.1f} ms/scan")
    print(f"  batch server timing_ms: {r.json()['timing_ms']}")
    return {"n": n, "batch_s": batch, "singles_s": singles, "server": r.json()["timing_ms"]}


def main() -> int:
    args = parse_args()
    if args._serve:
        serve(Path(args._serve[0]), int(args._serve[1]), args.workers)
        return 0

    world = _world()
    tmp = tempfile.TemporaryDirectory(prefix="agloc-bench-")
    store = args.store if args.store is not None else build_synthetic_store(world, Path(tmp.name) / "store")
    proc, url = start_server(store, args.workers)
    out: dict[str, Any] = {}
    try:
        if not wait_ready(url, proc):
            print("server did not become ready", file=sys.stderr)
            return 1
        scan = scan_maker(world)
        one = scan(0)
        print(f"scan: {N_POINTS_SCAN} points, binary PLY {len(one) / 1e6:.2f} MB; server workers={args.workers}")
        params = {"rerank": args.rerank, "top_k": 10}
        out.update(bench_sequential(url, one, params, args.n))
        out["concurrent"] = bench_concurrent(url, one, params, args.concurrency, args.per_client)
        if args.batch:
            out["batch"] = bench_batch(url, [scan(i) for i in range(args.batch)], params)
    finally:
        stop_server(proc)
        tmp.cleanup()
    if args.json_out:
        args.json_out.parent.mkdir(parents=True, exist_ok=True)
        args.json_out.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
