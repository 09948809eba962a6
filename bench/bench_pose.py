"""Benchmark of the metric pose over HTTP (prints figures; no assertions): ``/localize`` with and without
the registration stage, prior mode, and a batch, on a synthetic city's real scans.

    .venv/bin/python bench/bench_pose.py [--store STORE --city CITY] [--n 30] [--batch 100]

Without ``--store`` it makes (once, cached under ``bench/out/pose/``) a 500 m city with the hard
difficulty options and 300,000-point ground scans (``agloc synth --max-scan-points 300000``) and
indexes it with the shipped model (``agloc index``); this takes several minutes the first time. The
server runs in a separate process (``bench/bench_service.py``'s ``agloc serve`` path, 127.0.0.1).

Prints, for ``verify=false`` (retrieval only, the baseline, in the same run) and ``verify=true``
(``verify_top=20``): p50 / p99 end to end and the server's per-stage medians, and the pose error of the
answers; then prior mode (a ``--prior-radius`` circle, default 500 m, around a point within it of the
truth) and ``/localize/batch`` of ``--batch`` scans (ms per scan).
"""

from __future__ import annotations

import argparse
import csv
import math
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from bench_service import _percentiles, start_server, stop_server, wait_ready  # noqa: E402

from indexer.store import indexed_with  # noqa: E402
from model.contract import DEFAULT_MODEL  # noqa: E402
from model.registration import compass_heading_deg  # noqa: E402

AGLOC = [sys.executable, "-m", "service.cli"]
STAGES = ("parse", "preprocess", "embed", "search", "rerank", "estimate", "verify", "total")


def _default_store() -> tuple[Path, Path]:
    """The cached benchmark city and its store (made on first use)."""
    root = REPO / "bench" / "out" / "pose"
    city, store = root / "city", root / "store"
    if not (city / "ground" / "poses.csv").exists():
        subprocess.run([*AGLOC, "synth", str(city), "--seed", "31", "--size", "500", "--trajectory-km", "0.4",
                        "--difficulty", "hard", "--max-scan-points", "300000", "--no-progress"], check=True, cwd=REPO)
    if (store / "manifest.json").exists() and not indexed_with(store, DEFAULT_MODEL):
        shutil.rmtree(store)  # made with older weights: the service would refuse it
    if not (store / "manifest.json").exists():
        subprocess.run([*AGLOC, "index", str(city / "als"), "--out", str(store), "--city", "bench",
                        "--no-progress"], check=True, cwd=REPO)
    return city, store


def _stage_medians(timings: list[dict[str, float]]) -> str:
    return "   ".join(f"{k} {np.median([t.get(k, 0.0) for t in timings]):.1f}" for k in STAGES if k in timings[0])


def _pose_error(res: dict[str, Any], row: dict[str, str]) -> tuple[float, float]:
    """(position error m, heading error degrees) of an answer's pose (inf, 180 without one)."""
    p = res.get("pose")
    if p is None:
        return math.inf, 180.0
    true_heading = compass_heading_deg(float(row["yaw_rad"]))
    return (math.hypot(p["easting"] - float(row["easting"]), p["northing"] - float(row["northing"])),
            abs((p["heading_deg"] - true_heading + 180.0) % 360.0 - 180.0))


def _run_sequential(client: Any, url: str, scans: list[tuple[bytes, dict[str, str]]], params: dict[str, Any],
                    label: str) -> None:
    lat, timings, errs = [], [], []
    for data, row in scans:
        t0 = time.perf_counter()
        r = client.post(f"{url}/localize", files={"file": ("s.ply", data)}, params=params)
        lat.append((time.perf_counter() - t0) * 1000)
        r.raise_for_status()
        timings.append(r.json()["timing_ms"])
        errs.append(_pose_error(r.json(), row))
    e = np.array([x[0] for x in errs])
    h = np.array([x[1] for x in errs])
    print(f"{label:<28} {_percentiles(lat)}")
    print(f"  server stages (median ms): {_stage_medians(timings)}")
    if np.isfinite(e).any():
        print(f"  pose: median {np.median(e):.2f} m, within 2 m and 3° {np.mean((e <= 2) & (h <= 3)):.0%}")


def _prior_params(row: dict[str, str], radius: float, rng: np.random.Generator) -> dict[str, float]:
    from indexer.crs import utm_to_lonlat

    r, a = radius * math.sqrt(rng.uniform()), rng.uniform(0, 2 * math.pi)
    lon, lat = utm_to_lonlat(float(row["easting"]) + r * math.cos(a), float(row["northing"]) + r * math.sin(a), 32611)
    return {"prior_lat": float(lat), "prior_lon": float(lon), "prior_radius_m": radius}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", type=Path)
    ap.add_argument("--city", type=Path, help="the synthetic city the store indexes (its ground scans are sent)")
    ap.add_argument("--n", type=int, default=30, help="scans per sequential series")
    ap.add_argument("--batch", type=int, default=100, help="scans in one /localize/batch (0 = skip)")
    ap.add_argument("--prior-radius", type=float, default=500.0)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    import httpx

    city, store = (args.city, args.store) if args.store else _default_store()
    rows = list(csv.DictReader((city / "ground" / "poses.csv").open()))
    rng = np.random.default_rng(0)
    pick = [rows[i] for i in np.sort(rng.choice(len(rows), min(args.n, len(rows)), replace=False))]
    scans = [((city / r["file"]).read_bytes(), r) for r in pick]
    print(f"city {city}: {len(rows)} scans; sending {len(scans)}, median {int(np.median([int(r['n_points']) for r in pick]))}"
          f" points, {np.median([len(d) for d, _ in scans]) / 1e6:.1f} MB binary PLY; server workers={args.workers}")
    proc, url = start_server(store, args.workers)
    try:
        if not wait_ready(url, proc, timeout_s=180, poll_s=0.3):
            raise SystemExit("server exited" if proc.poll() is not None else "server did not become ready")
        with httpx.Client(timeout=600) as c:
            for data, _ in scans[:2]:  # warm-up (model, FAISS, raster handles, edge cache)
                c.post(f"{url}/localize", files={"file": ("s.ply", data)}).raise_for_status()
            _run_sequential(c, url, scans, {"verify": "false"}, "/localize verify=false")
            _run_sequential(c, url, scans, {"verify": "true", "verify_top": 20}, "/localize verify_top=20")
            lat, errs = [], []
            for data, row in scans:
                params = _prior_params(row, args.prior_radius, rng)
                t0 = time.perf_counter()
                r = c.post(f"{url}/localize", files={"file": ("s.ply", data)}, params=params)
                lat.append((time.perf_counter() - t0) * 1000)
                r.raise_for_status()
                errs.append(_pose_error(r.json(), row)[0])
            print(f"{'prior ' + str(int(args.prior_radius)) + ' m':<28} {_percentiles(lat)}; median error "
                  f"{np.median(errs):.2f} m")
            if args.batch:
                batch = [scans[i % len(scans)][0] for i in range(args.batch)]
                files = [("files", (f"s{i}.ply", s)) for i, s in enumerate(batch)]
                t0 = time.perf_counter()
                r = c.post(f"{url}/localize/batch", files=files)
                wall = time.perf_counter() - t0
                r.raise_for_status()
                print(f"/localize/batch {args.batch} scans: {wall:.1f} s, {wall / args.batch * 1000:.0f} ms/scan")
    finally:
        stop_server(proc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
