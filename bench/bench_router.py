"""Benchmark of ``agloc route`` (prints figures; no assertions): what the router adds to a ``/localize``.

    .venv/bin/python bench/bench_router.py [--n 40] [--workers 1]

Builds the synthetic world and store of ``bench/bench_service.py`` (hand-crafted descriptor), cuts it into a west
and an east shard store (``indexer.catalog.split_store``), and starts three server processes on loopback: the
whole store, and one node per shard; then a router process over the two nodes. Each server has ``--workers``
threads; on a 2-core machine all processes share the cores, so the fan-out figure is a floor on the cost of two
nodes answering on one machine, not of two machines.

Measured, interleaved call by call on the same scans (binary PLY, 100,000 points, ``verify=false``):

* ``whole``: the whole store, directly;
* ``node``: the eastern node directly, with a prior inside it;
* ``router+prior``: the same request through the router (forwarded to that node only): minus ``node`` is the
  router's own cost;
* ``router``: without a prior (both nodes asked, answers merged).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO / "bench"))

from bench_service import (  # noqa: E402
    _free_port,
    _percentiles,
    _world,
    build_synthetic_store,
    scan_maker,
    start_server,
    stop_server,
    wait_ready,
)


def start_router(nodes: list[str]) -> tuple[subprocess.Popen, str]:
    """``agloc route`` over ``nodes`` on a free loopback port (wait for it with ``wait_ready``)."""
    port = _free_port()
    proc = subprocess.Popen([str(Path(sys.executable).with_name("agloc")), "route", *nodes, "--port", str(port),
                             "--log-level", "warning"], cwd=REPO)
    return proc, f"http://127.0.0.1:{port}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=40, help="calls per arm")
    ap.add_argument("--workers", type=int, default=1, help="threads of each server")
    args = ap.parse_args()

    import httpx
    from service_fixtures import tile_centers

    from indexer.catalog import read_collection, split_store
    from indexer.crs import utm_to_lonlat

    world = _world()
    tmp = Path(tempfile.mkdtemp(prefix="agloc-bench-router-"))
    store = build_synthetic_store(world, tmp / "store")
    c = tile_centers(world)
    mid = float(np.median(np.unique(c[:, 0]))) + 1.0
    cat = split_store(store, tmp / "cat", block_m=10_000.0, origin=(mid - 10_000.0, float(c[:, 1].min()) - 5_000.0))
    shards = [s.path for s in read_collection(cat)[1]]
    procs = []
    try:
        whole = start_server(store, args.workers)
        nodes = [start_server(p, args.workers) for p in shards]
        procs += [whole[0], *(p for p, _ in nodes)]
        for proc, url in [whole, *nodes]:
            if not wait_ready(url, proc):
                raise SystemExit(f"server {url} did not start")
        router = start_router([u for _, u in nodes])
        procs.append(router[0])
        if not wait_ready(router[1], router[0]):
            raise SystemExit("the router did not start")
        scan = scan_maker(world)
        east = [i for i, (e, _) in enumerate(c) if e > mid + 80.0]  # a 60 m prior there meets no western centre
        arms: dict[str, list[float]] = {"whole": [], "node": [], "router+prior": [], "router": []}
        with httpx.Client(timeout=120) as cl:
            for k in range(args.n + 3):
                i = east[k % len(east)]
                lon, lat = utm_to_lonlat(np.array([c[i, 0]]), np.array([c[i, 1]]), 32611)
                prior = {"prior_lat": float(lat[0]), "prior_lon": float(lon[0]), "prior_radius_m": 60}
                body = scan(i)
                for arm, url, params in (("whole", whole[1], {}), ("node", nodes[1][1], prior),
                                         ("router+prior", router[1], prior), ("router", router[1], {})):
                    t0 = time.perf_counter()
                    r = cl.post(f"{url}/localize", params={"verify": "false", **params}, files={"file": ("s.ply", body)})
                    ms = (time.perf_counter() - t0) * 1000
                    r.raise_for_status()
                    if arm == "router+prior" and len(r.headers["X-Agloc-Nodes"].split(",")) != 1:
                        raise SystemExit("the prior was sent to both nodes: widen the world or move the scans east")
                    if k >= 3:  # warm-up
                        arms[arm].append(ms)
        tiles = [n["tiles"] for n in httpx.get(f"{router[1]}/readyz", timeout=30).json()["nodes"]]
        print(f"{len(c)} tiles; nodes of {' and '.join(map(str, tiles))}; {args.n} calls per arm, interleaved")
        for arm, ms in arms.items():
            print(f"{arm:<13} {_percentiles(ms)}")
        diff = np.asarray(arms["router+prior"]) - np.asarray(arms["node"])
        print(f"router's own cost (router+prior − node, per call): median {np.median(diff):.1f} ms")
    finally:
        for proc in procs:
            stop_server(proc)


if __name__ == "__main__":
    main()
