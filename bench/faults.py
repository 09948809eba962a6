"""Fault injection with figures: kill -9 of the indexer and of the server, corrupt store files, a full disk.

    .venv/bin/python bench/faults.py [--kills 20] [--server-kills 5] [--seed 0] [--only index,server,corrupt,disk]

Input: a synthetic city (``agloc synth --size 200``, one LAZ) and a second city tile beside it (for
``--append``), indexed by the real ``agloc index`` (the shipped model ``small``, ``--batch-size 4``).

1. index: an uninterrupted reference build, then ``--kills`` runs killed with SIGKILL at seeded random
   times spread over the reference run (stratified: one per equal slice of it), each followed by
   ``--resume``; each result is compared file by file (sha256; the manifest without ``created_utc``) with
   the reference and checked by ``agloc verify``. Prints where each kill landed (before the job file, after
   N of M shards, in the raster pass, in the final build, after the rename).
2. server: ``agloc serve`` over the reference store under load (``bench/soak.py``'s clients), SIGKILLed
   mid-way, restarted: ``/readyz`` and a valid ``/localize`` must answer 200 again and every store file be
   byte-identical; also counts decoder processes left behind by the killed server.
3. corrupt: a flipped bit in ``descriptors.npy``, ``tiles.sqlite`` truncated to half, a graph file and a
   raster file deleted: ``agloc verify`` must fail naming the file, and ``agloc serve``'s ``/readyz`` must
   answer 503 with a reason naming it.
4. disk: ``agloc index --append`` of the second tile with ``RLIMIT_FSIZE`` (a full disk for every file
   larger than the limit) at several limits: exit status, the message, whether it is a traceback, and the
   previous store's files unchanged; then the same ``--append --resume`` without the limit.

The exit status is 1 when any check fails. The functions are reusable (``tests/test_faults.py`` runs slices).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import re
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

BENCH = Path(__file__).resolve().parent
if str(BENCH) not in sys.path:
    sys.path.insert(0, str(BENCH))

import soak  # noqa: E402  (puts the repo root and tests/ on sys.path)

REPO = soak.fz.REPO
ArgvFor = Callable[[Path, bool], list[str]]  # (out, resume) -> the indexing command line


def agloc_argv(*args: str) -> list[str]:
    """The ``agloc`` command line run by this interpreter."""
    return [sys.executable, "-m", "service.cli", *args]


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), str(REPO / "tests")])}


# ----------------------------------------------------------------------------------------------------
# store digests


def store_digest(root: Path) -> dict[str, str]:
    """sha256 of every file under ``root`` by relative path; the manifest's is of its JSON without
    ``created_utc`` (the one field a rebuild may change)."""
    out: dict[str, str] = {}
    for p in sorted(root.rglob("*")):
        if not p.is_file():
            continue
        rel = p.relative_to(root).as_posix()
        if rel == "manifest.json":
            m = json.loads(p.read_text())
            m.pop("created_utc", None)
            out[rel] = hashlib.sha256(json.dumps(m, sort_keys=True).encode()).hexdigest()
        else:
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def raw_digest(root: Path) -> dict[str, str]:
    """sha256 of every file under ``root``, the manifest included byte for byte."""
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def digest_diff(a: dict[str, str], b: dict[str, str]) -> list[str]:
    """The files that differ, are missing from ``b`` or are extra in ``b``."""
    return ([f"{k}: differs" for k in sorted(a) if k in b and a[k] != b[k]]
            + [f"{k}: missing" for k in sorted(set(a) - set(b))] + [f"{k}: extra" for k in sorted(set(b) - set(a))])


def verify_ok(store: Path) -> tuple[bool, str]:
    """``agloc verify STORE``: (exit status 0, its output)."""
    p = subprocess.run(agloc_argv("verify", str(store), "-q"), cwd=REPO, env=_env(), capture_output=True, text=True,
                       timeout=300)
    return p.returncode == 0, p.stdout + p.stderr


# ----------------------------------------------------------------------------------------------------
# 1. kill -9 of the indexer


def cli_index_argv(inputs: Sequence[Path], *extra: str) -> ArgvFor:
    """``agloc index INPUTS --out OUT --city fault --batch-size 4 --no-progress EXTRA [--resume]``."""
    def argv(out: Path, resume: bool) -> list[str]:
        return agloc_argv("index", *map(str, inputs), "--out", str(out), "--city", "fault", "--batch-size", "4",
                          "--no-progress", *extra, *(["--resume"] if resume else []))
    return argv


def index_phase(out: Path) -> str:
    """Where an interrupted job stood, from what it left on disk."""
    partial = out.with_name(out.name + ".partial")
    if out.is_dir():
        return "after the rename" + (" (partial dir left)" if partial.exists() else "")
    if not (partial / "job.json").is_file():
        return "before the job file"
    if (partial / "store").exists():
        return "final build"
    if (partial / "rasters").exists():
        return "raster pass"
    return f"{len(list((partial / 'shards').glob('*.json')))} shards"


def _kill_session(proc: subprocess.Popen) -> None:
    """SIGKILL ``proc`` (the kill under test), then, by pid, its child processes (e.g. its sandbox decoders)."""
    kids = soak.fz._descendants(proc.pid)
    try:
        proc.send_signal(signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait(30)
    for pid in alive_pids(kids):
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def reference_run(argv_for: ArgvFor, out: Path, timeout_s: float = 900) -> tuple[float, float]:
    """An uninterrupted build; returns (seconds until ``job.json`` appeared, seconds until the process ended)."""
    job = out.with_name(out.name + ".partial") / "job.json"
    t0 = time.monotonic()
    with tempfile.TemporaryFile(mode="w+") as err:
        proc = subprocess.Popen(argv_for(out, False), cwd=REPO, env=_env(), stdout=subprocess.DEVNULL, stderr=err)
        t_job = None
        while proc.poll() is None and time.monotonic() - t0 < timeout_s:
            if t_job is None and job.is_file():
                t_job = time.monotonic() - t0
            time.sleep(0.02)
        if proc.poll() is None:
            proc.kill()
        if proc.wait() != 0:
            err.seek(0)
            raise RuntimeError(f"reference build failed ({proc.returncode}): {err.read()[-2000:]}")
    total = time.monotonic() - t0
    return (t_job if t_job is not None else 0.0), total


@dataclasses.dataclass
class KillTrial:
    """One kill: the drawn point ``u`` (< 0: that share of the pre-job time before the job file appears, e.g.
    while probing the inputs; ≥ 0: that share of the reference's work time after it), the seconds since start at
    the kill, where it landed, tries (a run that ended before the kill is retried on its own timing), the resume's
    exit status and note, the differences to the reference (empty = byte-identical), ``agloc verify``, and whether
    a ``STORE.partial`` directory was left behind."""

    u: float
    delay_s: float
    phase: str
    tries: int
    resume_rc: int
    resume_note: str
    diffs: list[str]
    verified: bool
    partial_left: bool

    @property
    def ok(self) -> bool:
        return not self.diffs and self.verified


def _start_and_kill(argv: list[str], job: Path, u: float, t_job: float, work_s: float
                    ) -> tuple[float, bool, float | None]:
    """Start ``argv``, SIGKILL it at point ``u`` (see :class:`KillTrial`); (seconds at the kill or at its end,
    whether it ended before the kill, seconds until its job file appeared)."""
    t0 = time.monotonic()
    proc = subprocess.Popen(argv, cwd=REPO, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    seen = None
    if u < 0:
        until = t0 + t_job * (1 + u)
    else:
        while proc.poll() is None and not job.is_file() and time.monotonic() - t0 < 900:
            time.sleep(0.01)
        seen = time.monotonic() - t0
        until = time.monotonic() + u * work_s
    while proc.poll() is None and time.monotonic() < until:
        time.sleep(0.005)
    ended = proc.poll() is not None
    _kill_session(proc)
    return time.monotonic() - t0, ended, seen


def kill_and_resume(argv_for: ArgvFor, out: Path, u: float, timing: list[float], ref_digest: dict[str, str],
                    check_verify: bool = True, timeout_s: float = 900, max_tries: int = 4) -> KillTrial:
    """Start the build, SIGKILL it at point ``u``, ``--resume`` it, compare with the reference. ``timing``
    ([seconds to the job file, to the end]) is updated in place when a run ends before its kill (the machine got
    quicker than the reference), and the point is tried again on the new timing."""
    partial = out.with_name(out.name + ".partial")
    tries, ended = 0, True
    while ended and tries < max_tries:
        tries += 1
        for p in (out, partial):
            shutil.rmtree(p, ignore_errors=True)
        delay, ended, seen = _start_and_kill(argv_for(out, False), partial / "job.json", u, timing[0],
                                             timing[1] - timing[0])
        if ended and seen is not None and seen < delay:
            timing[:] = [seen, delay]
    phase = "after the process ended" if ended else index_phase(out)
    r = subprocess.run(argv_for(out, True), cwd=REPO, env=_env(), capture_output=True, text=True, timeout=timeout_s)
    note = (r.stderr.strip().splitlines() or [""])[-1][:200] if r.returncode else ""
    diffs = digest_diff(ref_digest, store_digest(out)) if out.is_dir() else ["the store: missing"]
    ok_v = verify_ok(out)[0] if check_verify and out.is_dir() else out.is_dir()
    return KillTrial(u, delay, phase, tries, r.returncode, note, diffs, ok_v, partial.exists())


def kill_points(n: int, seed: int, before_share: float = 0.1) -> list[float]:
    """``n`` seeded random points (see :class:`KillTrial`), one in each equal slice of [-before_share·1.5, 1):
    about ``before_share`` of them before the job file, the rest spread over the work."""
    rng = np.random.default_rng(seed)
    edges = np.linspace(-1.5 * before_share, 1.0, n + 1)
    return [float(rng.uniform(a, b)) for a, b in zip(edges[:-1], edges[1:], strict=True)]


def index_kill_suite(argv_for: ArgvFor, work: Path, n: int, seed: int, *, ref: Path | None = None,
                     timing: tuple[float, float] | None = None, check_verify: bool = True,
                     log: Callable[[str], None] = print) -> tuple[float, list[KillTrial]]:
    """``n`` kill/resume trials against the reference ``ref`` built by ``argv_for`` in ``timing`` (seconds to
    the job file, to the end; both built here when not given); returns (reference seconds, trials)."""
    if ref is None or timing is None:
        ref = work / "ref"
        timing = reference_run(argv_for, ref)
    log(f"index reference: job file after {timing[0]:.1f} s, done after {timing[1]:.1f} s; "
        f"{len(store_digest(ref))} files")
    ref_digest = store_digest(ref)
    trials = []
    live = list(timing)
    for k, u in enumerate(kill_points(n, seed)):
        t = kill_and_resume(argv_for, work / "out", u, live, ref_digest, check_verify)
        trials.append(t)
        log(f"  kill {k + 1:2d} at u={t.u:+.2f} ({t.delay_s:5.1f} s, try {t.tries}) [{t.phase}] -> resume rc "
            f"{t.resume_rc}{' (' + t.resume_note + ')' if t.resume_note else ''}; "
            f"{'identical' if not t.diffs else ', '.join(t.diffs[:4])}; verify {'OK' if t.verified else 'FAIL'}"
            f"{'; partial dir left' if t.partial_left else ''}")
    shutil.rmtree(work / "out", ignore_errors=True)
    return timing[1], trials


# ----------------------------------------------------------------------------------------------------
# the server (agloc serve)


_STARTING = "starting"


def start_agloc_serve(store: Path, env_extra: dict[str, str] | None = None, wait_s: float = 180.0
                      ) -> tuple[subprocess.Popen, str, int, str]:
    """``agloc serve STORE`` on a free loopback port; waits until ``/readyz`` answers 200, or 503 with a reason
    other than "starting", or the process exits (it refuses a store it cannot load, saying why). Returns
    (process, url, readyz status (0: never answered), readyz detail, or its stderr when it exited)."""
    import httpx

    port = soak.fz._free_port()
    err = tempfile.TemporaryFile(mode="w+")
    proc = subprocess.Popen(agloc_argv("serve", str(store), "--host", "127.0.0.1", "--port", str(port),
                                       "--log-level", "critical"),
                            cwd=REPO, env={**_env(), **(env_extra or {})}, start_new_session=True, stderr=err)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + wait_s
    status, detail = 0, ""
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            r = httpx.get(f"{url}/readyz", timeout=5)
            status, detail = r.status_code, (r.json().get("detail") or r.json().get("status") or "")
            if status == 200 or not str(detail).startswith(_STARTING):
                return proc, url, status, str(detail)
        except (httpx.HTTPError, ValueError):
            pass
        time.sleep(0.2)
    if proc.poll() is not None:  # it refused to start: what it said
        err.seek(0)
        detail = err.read().strip()
    err.close()
    return proc, url, status, str(detail)


def alive_pids(pids: Sequence[int]) -> list[int]:
    """Those of ``pids`` still running (not zombies)."""
    out = []
    for p in pids:
        try:
            state = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except (OSError, IndexError):
            continue
        if state != "Z":
            out.append(p)
    return out


def payloads_for(store: Path) -> soak.Payloads:
    """The soak clients' payloads for an existing store: its tile ids and WGS84 extent, scans and fuzz seeds."""
    from indexer.store import Store

    with Store.open(store) as st:
        tiles = st.tiles_by_rows(range(len(st)))
    lon = [t.lon for t in tiles]
    lat = [t.lat for t in tiles]
    return soak.make_payloads(soak.SoakStore(store, [t.tile_id for t in tiles],
                                             (min(lon), min(lat), max(lon), max(lat))))


@dataclasses.dataclass
class ServerKillTrial:
    """One server kill: answers before the kill, what the clients saw, the restart, the store, the orphans."""

    answered: int
    server_errors: int
    dropped_after_kill: int
    restart_readyz: int
    restart_localize: int
    store_diffs: list[str]
    orphans: int

    @property
    def ok(self) -> bool:
        return (self.server_errors == 0 and self.restart_readyz == 200 and self.restart_localize == 200
                and not self.store_diffs)


def server_kill_trial(store: Path, pay: soak.Payloads, *, clients: int = 8, kill_after_s: float = 4.0,
                      seed: int = 0) -> ServerKillTrial:
    """Serve ``store`` under load, SIGKILL the server after ``kill_after_s``, restart it, check it serves."""
    import httpx

    before = raw_digest(store)
    proc, url, st, detail = start_agloc_serve(store)
    if st != 200:
        _kill_session(proc)
        raise RuntimeError(f"server not ready: {st} {detail}")
    result: list[soak.SoakReport] = []
    load = threading.Thread(target=lambda: result.append(
        soak.run_soak(url, pay, clients=clients, seconds=kill_after_s, seed=seed)), daemon=True)
    load.start()
    time.sleep(kill_after_s)
    kids = soak.fz._descendants(proc.pid)
    proc.send_signal(signal.SIGKILL)
    proc.wait(30)
    load.join(timeout=300)
    time.sleep(1.0)
    orphans = alive_pids(kids)
    for p in orphans:  # decoder processes of the killed server; ours to end
        try:
            os.kill(p, signal.SIGKILL)
        except ProcessLookupError:
            pass
    rep = result[0] if result else soak.SoakReport()
    proc2, url2, st2, _ = start_agloc_serve(store)
    try:
        name, data = pay.scans[0]
        loc = httpx.post(f"{url2}/localize", files={"file": (name, data)}, timeout=120).status_code if st2 == 200 else 0
    finally:
        soak.stop_server(proc2)
    return ServerKillTrial(rep.requests - rep.dropped, rep.server_errors, rep.dropped, st2, loc,
                           digest_diff(before, raw_digest(store)), len(orphans))


# ----------------------------------------------------------------------------------------------------
# 3. corrupt store files


def flip_bit(path: Path, seed: int = 0, skip: int = 128) -> None:
    """XOR one bit of one byte past the first ``skip`` bytes (an .npy header is 128 bytes)."""
    data = bytearray(path.read_bytes())
    rng = np.random.default_rng(seed)
    i = int(rng.integers(min(skip, len(data) - 1), len(data)))
    data[i] ^= 1 << int(rng.integers(8))
    path.write_bytes(bytes(data))


def truncate_half(path: Path) -> None:
    """Cut the file to half its size."""
    with open(path, "r+b") as fh:
        fh.truncate(path.stat().st_size // 2)


CORRUPTIONS: dict[str, tuple[str, Callable[[Path], None]]] = {
    "bit flip in descriptors.npy": ("descriptors.npy", flip_bit),
    "tiles.sqlite truncated": ("tiles.sqlite", truncate_half),
    "graph file missing": ("graph/neighbors.npy", Path.unlink),
    "raster file missing": ("rasters/dsm.tif", Path.unlink),
}


def readyz_in_process(store: Path, wait_s: float = 120.0) -> tuple[int, str]:
    """(status, reason) of ``/readyz`` of an app built by ``create_app(ServiceSettings(store=...))`` (the store and
    model load in its lifespan, as under ``uvicorn --factory``), served on loopback in this process."""
    import httpx
    from service_fixtures import LiveServer

    from service.app import create_app
    from service.settings import ServiceSettings

    with LiveServer(create_app(ServiceSettings(store=store, parse_sandbox=False))) as srv:
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            r = httpx.get(f"{srv.url}/readyz", timeout=10)
            detail = str(r.json().get("detail", ""))
            if r.status_code == 200 or not detail.startswith(_STARTING):
                return r.status_code, detail
            time.sleep(0.1)
    return 0, "still starting"


@dataclasses.dataclass
class CorruptTrial:
    """One corruption: the file; ``agloc verify``'s exit status and FAIL lines; ``agloc serve``'s exit status
    (None: it started) and message; ``/readyz``'s status and reason from an app that loads the store itself."""

    kind: str
    rel: str
    verify_rc: int
    verify_fails: list[str]
    serve_rc: int | None
    serve_message: str
    readyz_status: int
    readyz_detail: str

    @property
    def ok(self) -> bool:
        return (self.verify_rc != 0 and any(self.rel in f for f in self.verify_fails)
                and self.serve_rc not in (None, 0) and self.rel in self.serve_message
                and self.readyz_status == 503 and self.rel in self.readyz_detail)


def corrupt_trial(store: Path, work: Path, kind: str) -> CorruptTrial:
    """Copy ``store``, apply ``CORRUPTIONS[kind]``, run ``agloc verify``, ``agloc serve`` and an app on the copy."""
    rel, corrupt = CORRUPTIONS[kind]
    bad = work / "corrupt"
    shutil.rmtree(bad, ignore_errors=True)
    shutil.copytree(store, bad)
    corrupt(bad / rel)
    ok, text = verify_ok(bad)
    fails = [ln for ln in text.splitlines() if ln.startswith("FAIL")]
    proc, _url, _st, said = start_agloc_serve(bad)
    rc = proc.poll()
    soak.stop_server(proc)
    st, detail = readyz_in_process(bad)
    shutil.rmtree(bad, ignore_errors=True)
    return CorruptTrial(kind, rel, 0 if ok else 1, fails, rc, said if rc is not None else "", st, detail)


# ----------------------------------------------------------------------------------------------------
# 4. a full disk (RLIMIT_FSIZE)


def run_with_fsize_limit(argv: list[str], limit_bytes: int, timeout_s: float = 900) -> subprocess.CompletedProcess:
    """Run ``argv`` with ``RLIMIT_FSIZE`` = ``limit_bytes``: writing past it fails with EFBIG (Python ignores
    SIGXFSZ), as on a full disk for every file larger than the limit."""
    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))

    return subprocess.run(argv, cwd=REPO, env=_env(), capture_output=True, text=True, timeout=timeout_s,
                          preexec_fn=limit)


@dataclasses.dataclass
class DiskTrial:
    """One limited run: exit status, its last stderr line, whether it printed a traceback (and the last
    frame in agloc's code), the previous store's differences (empty = intact), and the recovery run."""

    limit_bytes: int
    rc: int
    message: str
    traceback: bool
    where: str
    store_diffs: list[str]
    recover_rc: int
    recover_verified: bool

    @property
    def intact(self) -> bool:
        return self.rc != 0 and not self.store_diffs


def _last_frame(stderr: str) -> str:
    frames = re.findall(r'File "([^"]*/(?:indexer|model|service)/[^"]+)", line (\d+), in (\w+)', stderr)
    if not frames:
        return ""
    path, line, fn = frames[-1]
    return f"{Path(path).parent.name}/{Path(path).name}:{line} {fn}"


def disk_full_trial(argv_for: ArgvFor, store: Path, limit_bytes: int, *, recover: bool = True) -> DiskTrial:
    """``argv_for(store, False)`` (an append) under the size limit; the old store must stay as it was."""
    before = raw_digest(store)
    r = run_with_fsize_limit(argv_for(store, False), limit_bytes)
    lines = r.stderr.strip().splitlines() or [""]
    diffs = digest_diff(before, raw_digest(store)) if r.returncode else ["(the run succeeded)"]
    rec_rc, rec_ok = -1, False
    if recover and r.returncode:
        rec = subprocess.run(argv_for(store, True), cwd=REPO, env=_env(), capture_output=True, text=True,
                             timeout=900)
        rec_rc = rec.returncode
        rec_ok = rec_rc == 0 and verify_ok(store)[0]
    return DiskTrial(limit_bytes, r.returncode, lines[-1][:240], "Traceback (most recent call last)" in r.stderr,
                     _last_frame(r.stderr), diffs, rec_rc, rec_ok)


# ----------------------------------------------------------------------------------------------------
# main


def synth_city(out: Path, size: int, seed: int, origin: tuple[int, int] | None = None) -> Path:
    """``agloc synth OUT --size SIZE``; returns its ALS LAZ file."""
    args = ["synth", str(out), "--size", str(size), "--seed", str(seed), "--trajectory-km", "0.1", "--no-progress"]
    if origin is not None:
        args += ["--origin", str(origin[0]), str(origin[1])]
    subprocess.run(agloc_argv(*args), cwd=REPO, env=_env(), check=True, capture_output=True, timeout=900)
    return sorted((out / "als").glob("*.laz"))[0]


def _section_index(work: Path, a: Path, n: int, seed: int, ref: Path, timing: tuple[float, float]) -> bool:
    (work / "idx").mkdir(exist_ok=True)
    t_ref, trials = index_kill_suite(cli_index_argv([a]), work / "idx", n, seed, ref=ref, timing=timing)
    ok = sum(t.ok for t in trials)
    shards = sorted(int(t.phase.split()[0]) for t in trials if t.phase.endswith(" shards"))
    phases = Counter(t.phase.split(" (")[0] for t in trials if not t.phase.endswith(" shards"))
    if shards:
        phases[f"after {shards[0]}–{shards[-1]} shards"] = len(shards)
    print(f"index kill -9: {ok}/{len(trials)} resumed to a byte-identical, verified store "
          f"(reference build {t_ref:.1f} s); kills landed: {', '.join(f'{k} ×{v}' for k, v in phases.items())}")
    return ok == len(trials)


def _section_server(store: Path, n: int, seed: int) -> bool:
    pay = payloads_for(store)
    good = 0
    for k in range(n):
        t = server_kill_trial(store, pay, clients=8, kill_after_s=3.0 + k, seed=seed + k)
        good += t.ok
        print(f"  server kill {k + 1}: {t.answered} answers before the kill, 5xx {t.server_errors}, "
              f"{t.dropped_after_kill} requests cut by the kill; restart /readyz {t.restart_readyz}, /localize "
              f"{t.restart_localize}; store {'byte-identical' if not t.store_diffs else t.store_diffs}; "
              f"decoder processes left behind {t.orphans}")
    print(f"server kill -9: {good}/{n} restarts served again with the store untouched")
    return good == n


def _section_corrupt(store: Path, work: Path) -> bool:
    good = 0
    for kind in CORRUPTIONS:
        t = corrupt_trial(store, work, kind)
        good += t.ok
        print(f"  {kind}: verify rc {t.verify_rc}: {' | '.join(t.verify_fails[:3])}\n"
              f"      agloc serve exit {t.serve_rc}: {t.serve_message[-240:]}\n"
              f"      /readyz {t.readyz_status}: {t.readyz_detail[:240]}")
    print(f"corrupt store: {good}/{len(CORRUPTIONS)} named by agloc verify, by agloc serve and by /readyz")
    return good == len(CORRUPTIONS)


def _section_disk(work: Path, a: Path, b: Path, store: Path, limits: Sequence[int]) -> bool:
    good = 0
    for lim in limits:
        base = work / "disk" / "store"
        shutil.rmtree(base.parent, ignore_errors=True)
        base.parent.mkdir(parents=True)
        shutil.copytree(store, base)
        t = disk_full_trial(cli_index_argv([a, b], "--append"), base, lim)
        good += t.intact and t.recover_verified
        print(f"  RLIMIT_FSIZE {lim:>9,} B: rc {t.rc}, traceback {t.traceback}"
              f"{' at ' + t.where if t.where else ''}; message: {t.message}\n"
              f"      previous store {'intact' if not t.store_diffs else t.store_diffs[:4]}; "
              f"--append --resume without the limit: rc {t.recover_rc}, verify {'OK' if t.recover_verified else 'FAIL'}")
    print(f"full disk: {good}/{len(limits)} left the previous store intact and recovered")
    return good == len(limits)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kills", type=int, default=20)
    ap.add_argument("--server-kills", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", default="index,server,corrupt,disk")
    ap.add_argument("--disk-limits", default="2000,30000,300000", help="RLIMIT_FSIZE values, bytes")
    args = ap.parse_args(argv)
    only = set(args.only.split(","))
    ok = True
    with tempfile.TemporaryDirectory(prefix="agloc-faults-") as tmp:
        work = Path(tmp)
        t = time.perf_counter()
        a = synth_city(work / "city_a", 200, 5)
        b_src = synth_city(work / "city_b", 200, 6, origin=(700200, 5660000))
        b = work / "extra" / "700200_5660000.laz"
        b.parent.mkdir()
        shutil.copy(b_src, b)
        store = work / "store"
        timing = reference_run(cli_index_argv([a]), store)
        print(f"inputs: {a.name} + {b.name} (synth --size 200), built in {time.perf_counter() - t:.0f} s; "
              f"store: {len(store_digest(store))} files, indexed in {timing[1]:.1f} s", flush=True)
        if "corrupt" in only:
            ok &= _section_corrupt(store, work)
        if "server" in only:
            ok &= _section_server(store, args.server_kills, args.seed)
        if "disk" in only:
            ok &= _section_disk(work, a, b, store, [int(v) for v in args.disk_limits.split(",")])
        if "index" in only:
            ok &= _section_index(work, a, args.kills, args.seed, store, timing)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
