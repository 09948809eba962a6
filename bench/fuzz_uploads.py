"""Mutation fuzzing of ``POST /localize`` against a live server on loopback (prints figures).

    .venv/bin/python bench/fuzz_uploads.py [--count 10000] [--seconds S] [--seed 0] [--save-failures DIR]

Seeds: the real ALS files (LAS, LAZ, LAS 1.4 with EVLRs, COPC; ``../shared/data`` or the fetched test
data) and a synthetic ground scan written as PLY ascii/binary and PCD ascii/binary/binary_compressed.
Each upload is a seed with one to three mutations (seeded): header fields set to extreme values
(LAS public header, VLR lengths, the LAZ chunk table; the numbers of PLY/PCD header lines), truncations,
byte flips, concatenations (incl. first half + whole file), wrong magic, huge counts, inserted or
deleted blocks. The server is a separate process (uvicorn, 127.0.0.1, a free port) over the small test
store of ``tests/service_fixtures`` with the parse sandbox on (``AGLOC_PARSE_*`` from the environment).

Prints: uploads, answers by status, 5xx, dropped connections (no HTTP answer), max and p99 latency,
uploads over 5 s, peak RSS of the server process and of the server with its child processes, and the
``/healthz`` checks (one every ``--health-every`` uploads) that did not answer 200. The exit status is
1 when any upload got a 5xx, was dropped or ``/healthz`` failed. ``run_fuzz`` is the reusable part
(``tests/test_untrusted.py`` runs a slice against an in-process server).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
for _p in (REPO, REPO / "tests", REPO / "bench"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

Seed = tuple[str, bytes]  # (file name, bytes)
EXTREMES = (0, 1, 0x7F, 0xFF, 0x7FFF, 0xFFFF, 0x7FFFFFFF, 0xFFFFFFFF, 0x80000000, (1 << 63) - 1, (1 << 64) - 1)
SLOW_S = 5.0

# LAS public header fields: (offset, struct format)
LAS_FIELDS: tuple[tuple[int, str], ...] = (
    (24, "<B"), (25, "<B"), (94, "<H"), (96, "<I"), (100, "<I"), (104, "<B"), (105, "<H"), (107, "<I"),
    (111, "<I"), (131, "<d"), (155, "<d"), (179, "<d"), (235, "<Q"), (243, "<I"), (247, "<Q"),
)


# ----------------------------------------------------------------------------------------------------
# seeds


def _als_dir() -> Path | None:
    import importlib.util

    spec = importlib.util.spec_from_file_location("_agloc_fetch", REPO / "tools" / "fetch_test_data.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod.als_data_dir()


def scan_seeds(n_points: int = 3000, seed: int = 0) -> list[Seed]:
    """A synthetic ground scan as PLY ascii/binary and PCD ascii/binary/binary_compressed."""
    import pypcd4
    from service_fixtures import ground_scan, make_world, tile_centers

    from indexer.io import write_pcd, write_ply

    world = make_world(200.0, n_buildings=35, seed=3)
    e, n = tile_centers(world)[seed % len(tile_centers(world))]
    xyz = ground_scan(world, e, n, max_points=n_points, seed=seed)
    out: list[Seed] = []
    with tempfile.TemporaryDirectory() as d:
        for name, write in (
            ("scan_ascii.ply", lambda p: write_ply(p, xyz, binary=False)),
            ("scan_binary.ply", lambda p: write_ply(p, xyz, binary=True)),
            ("scan_ascii.pcd", lambda p: write_pcd(p, xyz, binary=False)),
            ("scan_binary.pcd", lambda p: write_pcd(p, xyz, binary=True)),
        ):
            write(Path(d) / name)
            out.append((name, (Path(d) / name).read_bytes()))
        pc = pypcd4.PointCloud.from_xyz_points(xyz.astype(np.float32))
        pc.save(Path(d) / "c.pcd", encoding=pypcd4.Encoding.BINARY_COMPRESSED)
        out.append(("scan_compressed.pcd", (Path(d) / "c.pcd").read_bytes()))
    return out


def all_seeds(als_dir: Path | None = None) -> list[Seed]:
    """Real ALS files (when found) and the synthetic scan in every PLY/PCD encoding."""
    seeds = scan_seeds()
    als_dir = als_dir or _als_dir()
    if als_dir is not None:
        for name in ("simple.las", "simple.laz", "autzen_trim.laz", "1_4_w_evlr.laz", "simple.copc.laz",
                     "extrabytes.las", "append-bug.laz"):
            if (als_dir / name).is_file():
                seeds.append((name, (als_dir / name).read_bytes()))
    return seeds


# ----------------------------------------------------------------------------------------------------
# mutations: each takes (rng, data, seeds) and returns new bytes


def _extreme(rng: np.random.Generator, nbytes: int, old: int | None = None) -> int:
    top = (1 << (8 * nbytes)) - 1
    choices = [v & top for v in EXTREMES]
    if old is not None:
        choices += [(old + 1) & top, max(old - 1, 0), (old * 2) & top, (old * 1000) & top]
    choices.append(int(rng.integers(0, top, endpoint=True, dtype=np.uint64)) if nbytes <= 8 else 0)
    return int(choices[int(rng.integers(len(choices)))])


def _las_field_offsets(data: bytes) -> list[tuple[int, str]]:
    """Public-header fields plus each VLR's length and the LAZ chunk-table offset/count positions."""
    fields = list(LAS_FIELDS)
    if len(data) < 227:
        return [f for f in fields if f[0] + struct.calcsize(f[1]) <= len(data)]
    header_size, data_offset, n_vlrs = struct.unpack_from("<HII", data, 94)
    pos = header_size
    for _ in range(min(n_vlrs, 64)):
        if pos + 54 > len(data):
            break
        fields.append((pos + 20, "<H"))
        pos += 54 + struct.unpack_from("<H", data, pos + 20)[0]
    if data[104] & 0x80 and data_offset + 8 <= len(data):
        fields.append((data_offset, "<q"))
        table = struct.unpack_from("<q", data, data_offset)[0]
        if 0 < table <= len(data) - 8:
            fields += [(table, "<I"), (table + 4, "<I")]
    return [f for f in fields if f[0] + struct.calcsize(f[1]) <= len(data)]


def m_header_field(rng: np.random.Generator, data: bytes, _: list[Seed]) -> bytes:
    """A LAS header/VLR/chunk-table field, or a number in a PLY/PCD header, set to an extreme value."""
    if data.startswith(b"LASF"):
        fields = _las_field_offsets(data)
        if not fields:
            return data
        off, fmt = fields[int(rng.integers(len(fields)))]
        out = bytearray(data)
        if fmt == "<d":
            struct.pack_into(fmt, out, off, float(rng.choice([0.0, -1.0, 1e300, float("nan"), float("inf"), 1e-300])))
        else:
            size = struct.calcsize(fmt)
            (old,) = struct.unpack_from(fmt.replace("q", "Q"), data, off)
            struct.pack_into(fmt.replace("q", "Q"), out, off, _extreme(rng, size, int(old)))
        return bytes(out)
    return _text_number(rng, data)


def _text_number(rng: np.random.Generator, data: bytes) -> bytes:
    end = min(len(data), 2048)
    nums = list(re.finditer(rb"-?\d+(\.\d+)?", data[:end]))
    if not nums:
        return data
    m = nums[int(rng.integers(len(nums)))]
    new = rng.choice([b"0", b"-1", b"4294967295", b"18446744073709551616", b"99999999999999999999", b"1e308",
                      b"nan", b"3", b"8", str(int(rng.integers(0, 1 << 31))).encode()])
    return data[: m.start()] + bytes(new) + data[m.end():]


def m_huge_count(rng: np.random.Generator, data: bytes, seeds: list[Seed]) -> bytes:
    """The point count (LAS legacy/1.4, PLY element, PCD POINTS/WIDTH) set to a huge value."""
    if data.startswith(b"LASF") and len(data) >= 255:
        out = bytearray(data)
        struct.pack_into("<I", out, 107, _extreme(rng, 4))
        if data[25] >= 4:
            struct.pack_into("<Q", out, 247, _extreme(rng, 8))
        return bytes(out)
    huge = rng.choice([b"4294967295", b"1000000000000", b"2147483648", b"99999999"])
    out = re.sub(rb"(element vertex |POINTS |WIDTH )\d+", rb"\g<1>" + bytes(huge), data[:4096], count=2)
    return out + data[4096:]


def m_truncate(rng: np.random.Generator, data: bytes, _: list[Seed]) -> bytes:
    """Cut the file: inside the header (biased) or anywhere."""
    if len(data) < 2:
        return data
    cut = int(rng.integers(1, min(len(data), 4096))) if rng.random() < 0.5 else int(rng.integers(1, len(data)))
    return data[:cut]


def m_flip(rng: np.random.Generator, data: bytes, _: list[Seed]) -> bytes:
    """XOR 1..64 random bytes (mostly in the first 4 KB)."""
    out = bytearray(data)
    for _ in range(int(rng.integers(1, 65))):
        hi = min(len(out), 4096) if rng.random() < 0.7 else len(out)
        i = int(rng.integers(0, max(hi, 1)))
        if i < len(out):
            out[i] ^= int(rng.integers(1, 256))
    return bytes(out)


def m_concat(rng: np.random.Generator, data: bytes, seeds: list[Seed]) -> bytes:
    """First half + whole file, the file twice, or the file + another seed."""
    kind = int(rng.integers(3))
    if kind == 0:
        return data[: len(data) // 2] + data
    if kind == 1:
        return data + data
    return data + seeds[int(rng.integers(len(seeds)))][1]


def m_magic(rng: np.random.Generator, data: bytes, _: list[Seed]) -> bytes:
    """Another format's magic on these bytes, or a broken magic."""
    magic = rng.choice([b"LASF", b"ply\n", b"# .PCD v0.7\n", b"VERSION 0.7\n", b"LASX", b"\x00\x00\x00\x00", b"PK\x03\x04"])
    return bytes(magic) + data[int(rng.integers(0, 5)):]


def m_block(rng: np.random.Generator, data: bytes, _: list[Seed]) -> bytes:
    """Insert or delete a block of 1..4096 bytes."""
    i = int(rng.integers(0, max(len(data), 1)))
    n = int(rng.integers(1, 4097))
    if rng.random() < 0.5:
        return data[:i] + bytes(rng.integers(0, 256, n, dtype=np.uint8)) + data[i:]
    return data[:i] + data[i + n:]


MUTATIONS: dict[str, Callable[[np.random.Generator, bytes, list[Seed]], bytes]] = {
    "header_field": m_header_field, "huge_count": m_huge_count, "truncate": m_truncate, "flip": m_flip,
    "concat": m_concat, "magic": m_magic, "block": m_block,
}


def mutate(rng: np.random.Generator, seeds: list[Seed]) -> tuple[str, bytes, str]:
    """(seed name, mutated bytes, mutation names) — one to three mutations of a random seed."""
    name, data = seeds[int(rng.integers(len(seeds)))]
    names = list(MUTATIONS)
    applied = [names[int(rng.integers(len(names)))] for _ in range(int(rng.integers(1, 4)))]
    for m in applied:
        data = MUTATIONS[m](rng, data, seeds)
    if not data:
        data = b"\x00"
    return name, data, "+".join(applied)


# ----------------------------------------------------------------------------------------------------
# running


def _rss_kb(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def _descendants(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        kids = []
        try:
            for task in Path(f"/proc/{p}/task").iterdir():  # children are listed per creating thread
                kids += (task / "children").read_text().split()
        except OSError:
            pass
        out += [int(k) for k in kids]
        todo += [int(k) for k in kids]
    return out


class RssSampler:
    """Samples VmRSS of ``pid`` (and of it with its descendants) every ``every_s`` seconds; peaks in MB."""

    def __init__(self, pid: int | None, every_s: float = 0.2) -> None:
        self.pid, self.every_s = pid, every_s
        self.peak_mb = self.peak_tree_mb = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while self.pid is not None and not self._stop.is_set():
            own = _rss_kb(self.pid)
            self._sample(own / 1024, (own + sum(_rss_kb(k) for k in _descendants(self.pid))) / 1024)
            self._stop.wait(self.every_s)

    def _sample(self, own_mb: float, tree_mb: float) -> None:
        """One sample: VmRSS of the process and of it with its descendants, MB (subclasses record more)."""
        self.peak_mb = max(self.peak_mb, own_mb)
        self.peak_tree_mb = max(self.peak_tree_mb, tree_mb)

    def __enter__(self) -> RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


@dataclasses.dataclass
class FuzzReport:
    """What a fuzz run saw; ``ok`` when no 5xx, no dropped connection and every /healthz was 200."""

    uploads: int = 0
    statuses: Counter = dataclasses.field(default_factory=Counter)
    server_errors: int = 0
    dropped: int = 0
    slow: int = 0
    max_latency_s: float = 0.0
    latencies_s: list[float] = dataclasses.field(default_factory=list)
    health_checks: int = 0
    health_failures: int = 0
    peak_rss_mb: float = 0.0
    peak_rss_tree_mb: float = 0.0
    wall_s: float = 0.0
    failures: list[tuple[str, str, str]] = dataclasses.field(default_factory=list)  # (seed, mutations, what)
    slowest: list[tuple[float, int, str, str, int]] = dataclasses.field(default_factory=list)  # (s, i, seed, muts, status)

    @property
    def ok(self) -> bool:
        return self.server_errors == 0 and self.dropped == 0 and self.health_failures == 0

    def summary(self) -> str:
        p99 = float(np.percentile(self.latencies_s, 99)) if self.latencies_s else 0.0
        codes = ", ".join(f"{k}: {v}" for k, v in sorted(self.statuses.items()))
        return (
            f"uploads {self.uploads} in {self.wall_s:.1f} s ({self.uploads / max(self.wall_s, 1e-9):.1f}/s)\n"
            f"  statuses {{{codes}}}\n"
            f"  5xx {self.server_errors}   dropped connections {self.dropped}   over {SLOW_S:g} s {self.slow}\n"
            f"  latency max {self.max_latency_s * 1000:.0f} ms   p99 {p99 * 1000:.0f} ms\n"
            f"  peak RSS server {self.peak_rss_mb:.0f} MB   server + child processes {self.peak_rss_tree_mb:.0f} MB\n"
            f"  /healthz {self.health_checks} checks, {self.health_failures} not 200"
        )


def _save(save_dir: Path | None, i: int, seed: str, mutations: str, data: bytes) -> None:
    if save_dir is not None:
        save_dir.mkdir(parents=True, exist_ok=True)
        (save_dir / f"fuzz_{i:06d}_{seed}_{mutations}.bin").write_bytes(data)


def _health(client: object, url: str, report: FuzzReport) -> None:
    import httpx

    report.health_checks += 1
    try:
        ok = client.get(f"{url}/healthz", timeout=10).status_code == 200  # type: ignore[attr-defined]
    except httpx.HTTPError:
        ok = False
    report.health_failures += 0 if ok else 1


def run_fuzz(
    url: str,
    seeds: list[Seed],
    *,
    count: int | None = None,
    seconds: float | None = None,
    seed: int = 0,
    health_every: int = 25,
    server_pid: int | None = None,
    save_dir: Path | None = None,
    progress: Callable[[FuzzReport], None] | None = None,
) -> FuzzReport:
    """Upload mutated seeds to ``url``/localize until ``count`` uploads or ``seconds`` elapsed."""
    import httpx

    if count is None and seconds is None:
        raise ValueError("give count, seconds or both")
    rng = np.random.default_rng(seed)
    report = FuzzReport()
    t0 = time.monotonic()
    with RssSampler(server_pid) as rss, httpx.Client(timeout=60) as client:
        while (count is None or report.uploads < count) and (seconds is None or time.monotonic() - t0 < seconds):
            name, data, muts = mutate(rng, seeds)
            i = report.uploads
            report.uploads += 1
            start = time.monotonic()
            try:
                r = client.post(f"{url}/localize", files={"file": (name, data)}, params={"top_k": 3})
                status = r.status_code
            except httpx.HTTPError as exc:
                status = 0
                report.dropped += 1
                report.failures.append((name, muts, f"dropped: {type(exc).__name__}"))
                _save(save_dir, i, name, muts, data)
            lat = time.monotonic() - start
            report.latencies_s.append(lat)
            report.max_latency_s = max(report.max_latency_s, lat)
            report.slow += lat > SLOW_S
            report.statuses[status] += 1
            report.slowest = sorted([*report.slowest, (lat, i, name, muts, status)], reverse=True)[:5]
            if status >= 500:
                report.server_errors += 1
                report.failures.append((name, muts, f"{status}: {r.text[:200]}"))
                _save(save_dir, i, name, muts, data)
            elif lat > SLOW_S:
                report.failures.append((name, muts, f"slow: {lat:.1f} s"))
                _save(save_dir, i, name, muts, data)
            if report.uploads % health_every == 0:
                _health(client, url, report)
                if progress is not None:
                    progress(report)
        _health(client, url, report)
    report.wall_s = time.monotonic() - t0
    report.peak_rss_mb, report.peak_rss_tree_mb = rss.peak_mb, rss.peak_tree_mb
    return report


# ----------------------------------------------------------------------------------------------------
# the server process


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def serve(store: Path, port: int) -> None:
    """Server process: the small test store with the hand-crafted embedder (as the tests serve it)."""
    import uvicorn

    from indexer.localizer import Localizer
    from indexer.store import Store
    from model.handcrafted import HandcraftedEmbedder
    from service.app import Resources, create_app
    from service.settings import ServiceSettings

    st = Store.open(store)
    emb = HandcraftedEmbedder()
    app = create_app(ServiceSettings(), resources=Resources(st, emb, Localizer(st, emb)))
    uvicorn.run(app, host="127.0.0.1", port=port, log_level="error")


def _start_server(tmp: Path) -> tuple[subprocess.Popen, str]:
    from bench_service import wait_ready
    from service_fixtures import build_test_store, make_world

    store = build_test_store(tmp / "store", make_world(200.0, n_buildings=35, seed=3))
    port = _free_port()
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), str(REPO / "tests")])}
    proc = subprocess.Popen([sys.executable, __file__, "--_serve", str(store), str(port)], env=env, cwd=REPO)
    url = f"http://127.0.0.1:{port}"
    if wait_ready(url, proc):
        return proc, url
    proc.kill()
    raise RuntimeError("fuzz server did not become ready")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--count", type=int, help="uploads (default 10000 unless --seconds is given)")
    ap.add_argument("--seconds", type=float, help="stop after this many seconds")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--health-every", type=int, default=25)
    ap.add_argument("--save-failures", type=Path, help="write inputs that got a 5xx/drop/slow answer here")
    ap.add_argument("--_serve", nargs=2, metavar=("STORE", "PORT"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._serve:
        serve(Path(args._serve[0]), int(args._serve[1]))
        return 0
    count = args.count if args.count is not None or args.seconds is not None else 10_000
    seeds = all_seeds()
    print(f"seeds: {', '.join(n for n, _ in seeds)}")
    with tempfile.TemporaryDirectory(prefix="agloc-fuzz-") as tmp:
        proc, url = _start_server(Path(tmp))
        try:
            def progress(r: FuzzReport) -> None:
                if r.uploads % 1000 == 0:
                    print(f"  ... {r.uploads} uploads, 5xx {r.server_errors}, dropped {r.dropped}, "
                          f"max {r.max_latency_s * 1000:.0f} ms", flush=True)

            report = run_fuzz(url, seeds, count=count, seconds=args.seconds, seed=args.seed,
                              health_every=args.health_every, server_pid=proc.pid, save_dir=args.save_failures,
                              progress=progress)
            alive = proc.poll() is None
        finally:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
    print(report.summary())
    print(f"  server process alive at the end: {alive}")
    for lat, i, seed_name, muts, status in report.slowest:
        print(f"  slowest: #{i} {seed_name} [{muts}] {lat * 1000:.0f} ms -> {status}")
    for seed_name, muts, what in report.failures[:20]:
        print(f"  failure: {seed_name} [{muts}] {what}")
    return 0 if report.ok and alive else 1


if __name__ == "__main__":
    sys.exit(main())
