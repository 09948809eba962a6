"""Load soak of the service on loopback (prints figures).

    .venv/bin/python bench/soak.py [--minutes 10] [--clients 64] [--tiles 10000] [--seed 0]

The store: ``--tiles`` tiles (default 10,000, a square grid on the 19 m stride in UTM 11N) with random
unit descriptors of the hand-crafted embedder's size, written by the real store writer
(``indexer.store.build_store``: FAISS, SQLite R*Trees, kNN graph; no rasters, so answers carry no pose).
The server is a separate process (``bench/fuzz_uploads.py``'s server: uvicorn on 127.0.0.1, a free port,
the hand-crafted embedder), with ``AGLOC_MAX_UPLOAD_MB=2`` and every other ``AGLOC_*`` setting from the
environment (defaults: 2 workers, a queue of 8, the parse sandbox on).

``--clients`` threads, each with its own HTTP connection, send back to back for ``--minutes``, each request
drawn (seeded) from: a valid scan to ``/localize`` (PLY/PCD of a synthetic ground scan), a batch of 3 to
``/localize/batch``, ``/tiles/{id}`` (1 in 10 unknown → 404), ``/tiles?bbox=…`` (a random box in the store),
a bad upload (a fuzz mutation of a real ALS file or a scan, ``fuzz_uploads.mutate``) and an oversize upload
(3 MB → 413).

Prints: requests/s; per endpoint the count, statuses, p50/p99 latency; 5xx (a 503 with ``Retry-After`` is
counted apart as shed load, any other 5xx is a failure); dropped connections (no HTTP answer); the server's
RSS and open file descriptors (``/proc/PID/fd``) over time (sampled every 5 s), and the RSS growth over the last
half of the run (a least-squares line through the last half's samples; a leak shows as a steady rise; the run
fails at ≥ 5 %). The exit status is 1 on any 5xx, drop or leak. The server inherits the environment, so
``MALLOC_ARENA_MAX=2 .venv/bin/python bench/soak.py`` measures it with two glibc malloc arenas (telling heap
fragmentation over many threads' arenas from a leak).
``run_soak`` is the reusable part (``tests/test_faults.py`` runs a slice).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter, defaultdict
from collections.abc import Callable
from pathlib import Path

import numpy as np

BENCH = Path(__file__).resolve().parent
if str(BENCH) not in sys.path:
    sys.path.insert(0, str(BENCH))

import fuzz_uploads as fz  # noqa: E402  (puts the repo root and tests/ on sys.path)
from bench_service import stop_server, wait_ready  # noqa: E402

OVERSIZE_BYTES = 3_000_000
MAX_UPLOAD_MB = 2.0
LEAK_LIMIT = 0.05
ENDPOINTS = ("localize", "localize_batch", "tiles_id", "tiles_bbox", "bad_upload", "oversize")
WEIGHTS = (0.30, 0.08, 0.20, 0.20, 0.17, 0.05)


# ----------------------------------------------------------------------------------------------------
# the store


@dataclasses.dataclass
class SoakStore:
    """A built store: its path, its tile ids and its WGS84 extent (west, south, east, north) in degrees."""

    path: Path
    tile_ids: list[str]
    extent: tuple[float, float, float, float]


def build_soak_store(out: Path, n_tiles: int = 10_000, seed: int = 0) -> SoakStore:
    """A square grid of about ``n_tiles`` tiles (at least that many) with random unit descriptors."""
    from service_fixtures import CITY, EPSG, ORIGIN_E, ORIGIN_N

    from indexer.crs import utm_to_lonlat, utm_zone_label
    from indexer.store import ModelInfo, TileRecord, build_store
    from indexer.tiling import faiss_id, grid_index, tile_id
    from model.contract import STRIDE_M, TILE_SIZE_M
    from model.handcrafted import HandcraftedEmbedder

    emb = HandcraftedEmbedder()
    side = int(np.ceil(np.sqrt(n_tiles)))
    zone = utm_zone_label(EPSG)
    h = TILE_SIZE_M / 2
    records = []
    for j in range(side):
        for i in range(side):
            e, n = ORIGIN_E + h + i * STRIDE_M, ORIGIN_N + h + j * STRIDE_M
            gi, gj = grid_index((e, n))
            records.append(TileRecord(
                tile_id=tile_id(CITY, zone, e, n), faiss_id=faiss_id(gi, gj, EPSG), easting=e, northing=n,
                footprint_utm=(e - h, n - h, e + h, n + h), n_points=20_000, n_nonground=8000,
                source_files=["soak.laz"], acquisition_date="2024-05-01", date_source="header_creation_date"))
    desc = np.random.default_rng(seed).standard_normal((len(records), emb.dim)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    build_store(out, descriptors=desc, tiles=records, model=ModelInfo.from_embedder(emb), city=CITY, utm_epsg=EPSG,
                tile_size=TILE_SIZE_M, stride=STRIDE_M, min_points=1000, k_max=16, default_k=8,
                created_utc="2026-01-01T00:00:00Z")
    es = np.array([r.easting for r in records])
    ns = np.array([r.northing for r in records])
    lon, lat = utm_to_lonlat(es, ns, EPSG)
    return SoakStore(out, [r.tile_id for r in records],
                     (float(lon.min()), float(lat.min()), float(lon.max()), float(lat.max())))


# ----------------------------------------------------------------------------------------------------
# the server process


def start_server(store: Path, env_extra: dict[str, str] | None = None, wait_s: float = 120.0
                 ) -> tuple[subprocess.Popen, str]:
    """``fuzz_uploads``' server process over ``store`` on a free loopback port; returns once /readyz is 200."""
    port = fz._free_port()
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(fz.REPO), str(fz.REPO / "tests")]),
           "AGLOC_MAX_UPLOAD_MB": str(MAX_UPLOAD_MB), **(env_extra or {})}
    proc = subprocess.Popen([sys.executable, str(BENCH / "fuzz_uploads.py"), "--_serve", str(store), str(port)],
                            env=env, cwd=fz.REPO)
    url = f"http://127.0.0.1:{port}"
    if wait_ready(url, proc, timeout_s=wait_s):
        return proc, url
    stop_server(proc)
    raise RuntimeError(f"soak server did not become ready (exit status {proc.poll()})")


def status_mb(pid: int, key: str) -> float:
    """A memory line of /proc/PID/status (``RssAnon``, ``RssFile``, ...) in MB (0 when gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def open_fds(pid: int) -> int:
    """Open file descriptors of ``pid`` (entries of /proc/PID/fd; 0 when gone)."""
    try:
        return len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return 0


class ProcSampler(fz.RssSampler):
    """Samples (seconds since start, VmRSS MB, RSS MB with descendants, open fds, RssAnon MB) of ``pid`` every
    ``every_s`` (RssAnon: the heap; the rest of VmRSS is mostly the store's memory-mapped files)."""

    def __init__(self, pid: int, every_s: float = 5.0) -> None:
        super().__init__(pid, every_s)
        self.samples: list[tuple[float, float, float, int, float]] = []
        self._t0 = time.monotonic()

    def _sample(self, own_mb: float, tree_mb: float) -> None:
        super()._sample(own_mb, tree_mb)
        assert self.pid is not None
        self.samples.append((time.monotonic() - self._t0, own_mb, tree_mb, open_fds(self.pid),
                             status_mb(self.pid, "RssAnon")))


# ----------------------------------------------------------------------------------------------------
# the clients


@dataclasses.dataclass
class Payloads:
    """What the clients send: valid scans and fuzz seeds as (name, bytes), tile ids, the WGS84 extent."""

    scans: list[fz.Seed]
    fuzz_seeds: list[fz.Seed]
    tile_ids: list[str]
    extent: tuple[float, float, float, float]


def make_payloads(store: SoakStore, als_dir: Path | None = None) -> Payloads:
    """Valid scans in every PLY/PCD encoding, the fuzz seeds (real ALS files when found), the store's ids."""
    scans = fz.scan_seeds(n_points=3000, seed=0) + fz.scan_seeds(n_points=3000, seed=7)
    return Payloads(scans, fz.all_seeds(als_dir), store.tile_ids, store.extent)


@dataclasses.dataclass
class SoakReport:
    """Per endpoint: statuses and latencies (s); shed 503s, 5xx failures, dropped connections, samples."""

    statuses: dict[str, Counter] = dataclasses.field(default_factory=lambda: defaultdict(Counter))
    latencies_s: dict[str, list[float]] = dataclasses.field(default_factory=lambda: defaultdict(list))
    shed: int = 0
    server_errors: int = 0
    dropped: int = 0
    wall_s: float = 0.0
    samples: list[tuple[float, float, float, int, float]] = dataclasses.field(default_factory=list)
    failures: list[str] = dataclasses.field(default_factory=list)

    @property
    def requests(self) -> int:
        return sum(sum(c.values()) for c in self.statuses.values())

    def rss_growth_last_half(self, column: int = 1) -> float:
        """Relative growth of the server's RSS (``column`` 1; 4: RssAnon) over the last half of the run: a
        least-squares line through the samples of the last half, its rise over that half divided by its value at
        the middle (robust to the short spikes of large requests; a leak shows as a steady rise)."""
        t = np.array([s[0] for s in self.samples])
        rss = np.array([s[column] for s in self.samples])
        half = t >= t[-1] / 2 if len(t) else t.astype(bool)
        if half.sum() < 3:
            return 0.0
        slope, icpt = np.polyfit(t[half], rss[half], 1)
        mid = slope * t[-1] / 2 + icpt
        return float(slope * t[-1] / 2 / max(mid, 1e-9))

    def per_minute(self) -> list[tuple[int, float, float, float, int]]:
        """(minute, min / median / max RSS MB, max open fds) per minute of samples."""
        by: dict[int, list[tuple[float, int]]] = defaultdict(list)
        for t, r, _, fd, _anon in self.samples:
            by[int(t // 60)].append((r, fd))
        return [(m, min(r for r, _ in v), float(np.median([r for r, _ in v])), max(r for r, _ in v),
                 max(f for _, f in v)) for m, v in sorted(by.items())]

    @property
    def ok(self) -> bool:
        return self.server_errors == 0 and self.dropped == 0 and self.rss_growth_last_half() < LEAK_LIMIT

    def summary(self) -> str:
        n = self.requests
        lines = [f"requests {n} in {self.wall_s:.1f} s: {n / max(self.wall_s, 1e-9):.1f} requests/s",
                 f"  5xx {self.server_errors}   shed (503 + Retry-After) {self.shed}   dropped connections {self.dropped}",
                 f"  {'endpoint':<16}{'count':>8}{'p50 ms':>10}{'p99 ms':>10}  statuses"]
        for ep in ENDPOINTS:
            lat = self.latencies_s.get(ep) or [0.0]
            codes = ", ".join(f"{k}: {v}" for k, v in sorted(self.statuses[ep].items()))
            lines.append(f"  {ep:<16}{len(self.latencies_s.get(ep, [])):>8}{np.percentile(lat, 50) * 1000:>10.0f}"
                         f"{np.percentile(lat, 99) * 1000:>10.0f}  {{{codes}}}")
        if self.samples:
            lines.append("  server over time (s: RSS MB / with sandbox children MB / open fds / RssAnon MB):")
            step = max(1, len(self.samples) // 12)
            picks = self.samples[::step] + ([self.samples[-1]] if (len(self.samples) - 1) % step else [])
            lines.append("    " + "  ".join(f"{t:.0f}: {r:.0f}/{tr:.0f}/{fd}/{a:.0f}" for t, r, tr, fd, a in picks))
            lines.append("  per minute (RSS MB min/median/max, max fds): "
                         + "  ".join(f"{m}: {lo:.0f}/{md:.0f}/{hi:.0f} {f}" for m, lo, md, hi, f in self.per_minute()))
            rss = [s[1] for s in self.samples]
            fds = [s[3] for s in self.samples]
            lines.append(f"  RSS min {min(rss):.0f} MB max {max(rss):.0f} MB; growth over the last half "
                         f"{self.rss_growth_last_half() * 100:+.1f} % (limit {LEAK_LIMIT * 100:.0f} %), of RssAnon "
                         f"{self.rss_growth_last_half(4) * 100:+.1f} %; open fds min {min(fds)} max {max(fds)} "
                         f"end {fds[-1]}")
        return "\n".join(lines)


def _request(client: object, url: str, ep: str, rng: np.random.Generator, pay: Payloads) -> object:
    """Send one request of kind ``ep``; returns the httpx response."""
    c = client
    if ep == "localize":
        name, data = pay.scans[int(rng.integers(len(pay.scans)))]
        return c.post(f"{url}/localize", files={"file": (name, data)}, params={"top_k": 5})  # type: ignore[attr-defined]
    if ep == "localize_batch":
        picks = [pay.scans[int(k)] for k in rng.integers(len(pay.scans), size=3)]
        return c.post(f"{url}/localize/batch", files=[("files", p) for p in picks])  # type: ignore[attr-defined]
    if ep == "tiles_id":
        tid = pay.tile_ids[int(rng.integers(len(pay.tile_ids)))] if rng.random() < 0.9 else "nowhere-11N-1-2"
        return c.get(f"{url}/tiles/{tid}")  # type: ignore[attr-defined]
    if ep == "tiles_bbox":
        w, s, e, n = pay.extent
        lo, la = rng.uniform(w, e), rng.uniform(s, n)
        d = float(rng.uniform(0.0005, 0.01))
        box = f"{lo:.6f},{la:.6f},{min(lo + d, 180):.6f},{min(la + d, 90):.6f}"
        return c.get(f"{url}/tiles", params={"bbox": box, "limit": int(rng.integers(1, 200))})  # type: ignore[attr-defined]
    if ep == "bad_upload":
        name, data, _ = fz.mutate(rng, pay.fuzz_seeds)
        return c.post(f"{url}/localize", files={"file": (name, data)}, params={"top_k": 3})  # type: ignore[attr-defined]
    blob = rng.integers(0, 256, OVERSIZE_BYTES, dtype=np.uint8).tobytes()
    return c.post(f"{url}/localize", files={"file": ("huge.ply", b"ply\n" + blob)})  # type: ignore[attr-defined]


def _client(url: str, pay: Payloads, seed: int, until: float, report: SoakReport, lock: threading.Lock) -> None:
    """One client: requests back to back on its own connection until the monotonic time ``until``."""
    import httpx

    rng = np.random.default_rng(seed)
    with httpx.Client(timeout=120) as client:
        while time.monotonic() < until:
            ep = ENDPOINTS[int(rng.choice(len(ENDPOINTS), p=WEIGHTS))]
            t = time.monotonic()
            try:
                r = _request(client, url, ep, rng, pay)
                status, retry = r.status_code, "retry-after" in r.headers  # type: ignore[attr-defined]
                text = r.text[:200] if status >= 500 else ""  # type: ignore[attr-defined]
            except httpx.HTTPError as exc:
                status, retry, text = 0, False, f"{type(exc).__name__}: {exc}"
            lat = time.monotonic() - t
            with lock:
                report.statuses[ep][status] += 1
                report.latencies_s[ep].append(lat)
                if status == 0:
                    report.dropped += 1
                    report.failures.append(f"{ep}: dropped ({text})")
                elif status == 503 and retry:
                    report.shed += 1
                elif status >= 500:
                    report.server_errors += 1
                    report.failures.append(f"{ep}: {status} {text}")
            if status == 503 and retry:
                time.sleep(float(rng.uniform(0.05, 0.2)))  # a polite client backs off a little


def run_soak(url: str, pay: Payloads, *, clients: int = 64, seconds: float = 600.0, seed: int = 0,
             server_pid: int | None = None, sample_every_s: float = 5.0,
             progress: Callable[[SoakReport], None] | None = None) -> SoakReport:
    """``clients`` threads against ``url`` for ``seconds``; samples the server process when ``server_pid``."""
    report = SoakReport()
    lock = threading.Lock()
    until = time.monotonic() + seconds
    threads = [threading.Thread(target=_client, args=(url, pay, seed * 1000 + k, until, report, lock), daemon=True)
               for k in range(clients)]
    sampler = ProcSampler(server_pid, sample_every_s) if server_pid is not None else None
    t0 = time.monotonic()
    if sampler is not None:
        sampler.__enter__()
    try:
        for th in threads:
            th.start()
        deadline = until + 180  # a request in flight at the end may take its time, but not for ever
        while any(th.is_alive() for th in threads) and time.monotonic() < deadline:
            time.sleep(min(5.0, max(0.1, until - time.monotonic())))
            if progress is not None:
                with lock:
                    progress(report)
    finally:
        if sampler is not None:
            sampler.__exit__()
            report.samples = list(sampler.samples)
    report.wall_s = time.monotonic() - t0
    return report


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--clients", type=int, default=64)
    ap.add_argument("--tiles", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--samples", type=Path, help="write the server samples (s, RSS MB, tree MB, fds) here as CSV")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="agloc-soak-") as tmp:
        t = time.perf_counter()
        store = build_soak_store(Path(tmp) / "store", args.tiles, seed=args.seed)
        print(f"store: {len(store.tile_ids)} tiles, built in {time.perf_counter() - t:.1f} s", flush=True)
        pay = make_payloads(store)
        print(f"payloads: {len(pay.scans)} valid scans, fuzz seeds {', '.join(n for n, _ in pay.fuzz_seeds)}")
        proc, url = start_server(store.path)
        print(f"server pid {proc.pid} at {url}; {args.clients} clients for {args.minutes:g} min", flush=True)
        last = [time.monotonic()]

        def progress(r: SoakReport) -> None:
            if time.monotonic() - last[0] >= 60:
                last[0] = time.monotonic()
                print(f"  ... {r.requests} requests, 5xx {r.server_errors}, shed {r.shed}, dropped {r.dropped}, "
                      f"RSS {fz._rss_kb(proc.pid) / 1024:.0f} MB, fds {open_fds(proc.pid)}", flush=True)

        try:
            report = run_soak(url, pay, clients=args.clients, seconds=args.minutes * 60, seed=args.seed,
                              server_pid=proc.pid, progress=progress)
            alive = proc.poll() is None
        finally:
            stop_server(proc)
    if args.samples is not None:
        args.samples.write_text("t_s,rss_mb,rss_tree_mb,fds,rss_anon_mb\n" + "".join(
            f"{t:.1f},{r:.1f},{tr:.1f},{fd},{a:.1f}\n" for t, r, tr, fd, a in report.samples))
    print(report.summary())
    print(f"  server process alive at the end: {alive}")
    for f in report.failures[:20]:
        print(f"  failure: {f}")
    return 0 if report.ok and alive else 1


if __name__ == "__main__":
    sys.exit(main())
