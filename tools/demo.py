"""``make demo``: synthetic city → index with the shipped model → service on 127.0.0.1 → localize.

Every step is the real command a user would run (``agloc synth``, ``agloc index``, ``agloc serve``)
and every scan goes through HTTP. The demo city's seed differs from the training cities' (11, 12)
and the evaluation city's (99), so what it prints is held-out performance. Steps whose output
already exists are reused (delete the work directory to start over).
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx

from indexer.store import indexed_with
from model.contract import DEFAULT_MODEL, POSITIVE_RADIUS_M
from model.registration import compass_heading_deg

AGLOC = [sys.executable, "-m", "service.cli"]
SERVE_URL = "http://127.0.0.1:8000/"
"""The map page of ``make serve`` (the Makefile serves the demo store on 127.0.0.1:8000)."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _run(cmd: list[str]) -> None:
    print("$ agloc " + " ".join(cmd[len(AGLOC):]), flush=True)
    subprocess.run(cmd, check=True)


def _wait_ready(url: str, proc: subprocess.Popen, timeout_s: float = 180.0) -> None:
    deadline = time.monotonic() + timeout_s
    last = ""
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"demo: the service exited with code {proc.returncode}")
        try:
            r = httpx.get(f"{url}/readyz", timeout=2.0)
            if r.status_code == 200:
                return
            last = r.text
        except httpx.HTTPError as exc:
            last = str(exc)
        time.sleep(0.5)
    raise SystemExit(f"demo: service not ready after {timeout_s:.0f} s ({last})")


@dataclass
class _Tally:
    """Per-scan outcomes: pose error (m, ``inf`` without a pose), heading error (deg), verified flag, and
    the rank of the first true match (None when none in the top k or the request failed)."""

    errors: list[float] = field(default_factory=list)
    head_errors: list[float] = field(default_factory=list)
    verified: list[bool] = field(default_factory=list)
    ranks: list[int | None] = field(default_factory=list)


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The demo's command line (``argv``; None = ``sys.argv``)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", type=Path, default=Path(".demo"))
    ap.add_argument("--seed", type=int, default=2024, help="demo city seed (not a training/eval seed)")
    ap.add_argument("--size", type=float, default=500.0, help="city edge, m")
    ap.add_argument("--scans", type=int, default=20, help="ground scans to localize")
    ap.add_argument("--model", default=DEFAULT_MODEL, help=f"shipped model name or weights path (default {DEFAULT_MODEL})")
    ap.add_argument("--top-k", type=int, default=25)
    return ap.parse_args(argv)


def _prepare(args: argparse.Namespace) -> tuple[Path, Path]:
    """Synthesise the city and index it unless already done; returns (city dir, store dir)."""
    work: Path = args.workdir
    city, store = work / "city", work / "store"
    work.mkdir(parents=True, exist_ok=True)
    if not (city / "ground" / "poses.csv").exists():
        _run([*AGLOC, "synth", str(city), "--seed", str(args.seed), "--size", str(args.size),
              "--trajectory-km", "1.0"])
    if (store / "manifest.json").exists() and not indexed_with(store, args.model):
        print(f"demo: {store} was indexed with other weights (an older model); indexing again", flush=True)
        shutil.rmtree(store)
    if not (store / "manifest.json").exists():
        _run([*AGLOC, "index", str(city / "als"), "--out", str(store), "--city", "demo",
              "--model", args.model])
    return city, store


def _localize_scan(client: httpx.Client, url: str, city: Path, pose: dict[str, str], top_k: int,
                   tally: _Tally) -> None:
    """POST one ground scan to ``/localize``, print its row and record its outcome in ``tally``."""
    path = city / pose["file"]
    with open(path, "rb") as fh:
        r = client.post(f"{url}/localize", params={"top_k": top_k},
                        files={"file": (path.name, fh, "application/octet-stream")})
    if r.status_code != 200:
        print(f"{pose['scan_id']:<16} HTTP {r.status_code}: {r.json().get('detail')}")
        tally.ranks.append(None)
        return
    res = r.json()
    te, tn = float(pose["easting"]), float(pose["northing"])
    est, answer = res["estimate"], res.get("pose")
    retrieval_err = math.hypot(est["easting"] - te, est["northing"] - tn)
    rank = next((m["rank"] for m in res["matches"]
                 if math.hypot(m["easting"] - te, m["northing"] - tn) < POSITIVE_RADIUS_M), None)
    tally.ranks.append(rank)
    if answer is None:
        tally.errors.append(math.inf)
        tally.head_errors.append(180.0)
        tally.verified.append(False)
        print(f"{pose['scan_id']:<16} {te:11.1f} {tn:12.1f} {'no pose':>24}")
        return
    err = math.hypot(answer["easting"] - te, answer["northing"] - tn)
    true_heading = compass_heading_deg(float(pose["yaw_rad"]))
    head = abs((answer["heading_deg"] - true_heading + 180.0) % 360.0 - 180.0)
    tally.errors.append(err)
    tally.head_errors.append(head)
    tally.verified.append(bool(answer["verified"]))
    print(f"{pose['scan_id']:<16} {te:11.1f} {tn:12.1f} {answer['easting']:11.1f} {answer['northing']:12.1f} "
          f"{err:8.2f} {head:8.2f} {'yes' if answer['verified'] else 'no':>8} "
          f"{rank if rank is not None else '>' + str(top_k):>5} {retrieval_err:8.1f}")


def _print_summary(tally: _Tally, city: Path, store: Path) -> None:
    """Print the pose and retrieval figures over all scans and how to serve the store."""
    ranks, errors, head_errors, verified = tally.ranks, tally.errors, tally.head_errors, tally.verified
    n = len(ranks)
    ar1 = sum(1 for r in ranks if r == 1) / n if n else 0.0
    ar5 = sum(1 for r in ranks if r is not None and r <= 5) / n if n else 0.0
    med = statistics.median(errors) if errors else float("nan")
    within = sum(1 for e, h in zip(errors, head_errors, strict=True) if e <= 2.0 and h <= 3.0) / n if n else 0.0
    wrong = sum(1 for e, v in zip(errors, verified, strict=True) if v and e > 10.0)
    print(f"\nsummary: {n} scans; pose: median error {med:.2f} m, {100 * within:.0f} % within 2 m and 3°, "
          f"{sum(verified)} verified ({wrong} of them wrong by > 10 m); matches after verification: AR@1 "
          f"{100 * ar1:.1f} %, AR@5 {100 * ar5:.1f} % (true match = tile centre within {POSITIVE_RADIUS_M:.0f} m); "
          f"retr. m = error of the retrieval-only estimate")
    print(f"serve this store until stopped with: make serve   (or: agloc serve {store})")
    print(f"then open its map page at {SERVE_URL} and drop scans from {city / 'ground'} on it")


def _localize_all(url: str, city: Path, store: Path, args: argparse.Namespace) -> None:
    """Localize ``args.scans`` evenly spaced ground scans through the running service and print the table."""
    with open(city / "ground" / "poses.csv", newline="") as fh:
        poses = list(csv.DictReader(fh))
    step = max(len(poses) // args.scans, 1)
    chosen = poses[::step][: args.scans]
    print(f"\nlocalizing {len(chosen)} held-out ground scans through POST {url}/localize\n")
    header = (f"{'scan':<16} {'true E':>11} {'true N':>12} {'pose E':>11} {'pose N':>12} {'error m':>8} "
              f"{'head err':>8} {'verified':>8} {'rank':>5} {'retr. m':>8}")
    print(header)
    print("-" * len(header))
    tally = _Tally()
    with httpx.Client(timeout=120.0) as client:
        for pose in chosen:
            _localize_scan(client, url, city, pose, args.top_k, tally)
    _print_summary(tally, city, store)


def main(argv: list[str] | None = None) -> int:
    args = _parse_args(argv)
    city, store = _prepare(args)
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    print(f"$ agloc serve {store} --host 127.0.0.1 --port {port}", flush=True)
    server = subprocess.Popen([*AGLOC, "serve", str(store), "--host", "127.0.0.1", "--port", str(port),
                               "--log-level", "warning"])
    try:
        _wait_ready(url, server)
        _localize_all(url, city, store, args)
    finally:
        server.send_signal(signal.SIGINT)
        try:
            server.wait(timeout=15)
        except subprocess.TimeoutExpired:
            server.kill()
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    sys.exit(main())
