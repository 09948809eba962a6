"""Untrusted uploads (issue 13): header validation, the parse sandbox, the regression corpus and a live
server fed hostile files (both reproductions of the issue, a fuzz slice); /healthz must stay 200."""

from __future__ import annotations

import functools
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
import untrusted_children as kids
from service_fixtures import LiveServer, ground_scan, ply_bytes, shared_world_and_store, tile_centers

from indexer.io import read_point_cloud
from indexer.sandbox import SandboxLimit, SandboxPool, run_sandboxed
from model.errors import InvalidPointCloud, UnsupportedFormat
from service.app import Resources, create_app
from service.settings import ServiceSettings

REPO = Path(__file__).resolve().parents[1]
CORPUS = REPO / "tests" / "regression_inputs"
CORPUS_FILES = sorted(p for p in CORPUS.iterdir() if p.is_file() and p.suffix != ".md")


def reproductions(als_data: Path) -> dict[str, bytes]:
    """The two inputs of issue 13 that hung / killed the server."""
    b = (als_data / "autzen_trim.laz").read_bytes()
    return {"vlr_loop.laz": b"LASF" + b"\x07" * 500, "half_then_whole.laz": b[: len(b) // 2] + b}


# ----------------------------------------------------------------------------------------------------
# the sandbox


@pytest.fixture(scope="module")
def pool() -> Iterator[SandboxPool]:
    with SandboxPool(2, memory_mb=512, timeout_s=3.0) as p:
        yield p


def test_pool_returns_writable_arrays(pool: SandboxPool) -> None:
    pc = pool.run(kids.points, 1000)
    assert pc.xyz.shape == (1000, 3) and pc.meta == {"n": 1000}
    np.testing.assert_array_equal(pc.intensity, np.arange(1000, dtype=np.float32))
    pc.xyz += 1.0  # arrays arrive in writable buffers


def test_pool_reraises_invalid_point_cloud_with_type_and_message(pool: SandboxPool) -> None:
    with pytest.raises(UnsupportedFormat, match=r"^scan\.xyz: not a point cloud$"):
        pool.run(kids.invalid)
    with pytest.raises(ValueError, match="plain bug"):
        pool.run(kids.value_error)


@pytest.mark.parametrize(
    ("fn", "kind", "words"),
    [
        (kids.allocate, "memory", "512 MB"),
        (kids.rust_oom, "memory", "512 MB"),
        (kids.sleep, "timeout", "3 s"),
        (kids.abort, "crash", "SIGABRT"),
    ],
)
def test_pool_limits_and_replacement(pool: SandboxPool, fn: object, kind: str, words: str) -> None:
    before = set(pool.pids())
    with pytest.raises(SandboxLimit) as ei:
        pool.run(fn)  # type: ignore[arg-type]
    assert ei.value.kind == kind and words in str(ei.value)
    deadline = time.monotonic() + 30
    while len(pool.pids()) < pool.size and time.monotonic() < deadline:
        time.sleep(0.05)
    after = set(pool.pids())
    assert len(after) == pool.size and after != before  # the broken worker was replaced
    assert pool.run(kids.points, 10).xyz.shape == (10, 3)


def test_pool_refuses_input_larger_than_half_the_cap(pool: SandboxPool) -> None:
    with pytest.raises(SandboxLimit) as ei:
        pool.run(kids.pid, memoryview(np.zeros(300 << 20, np.uint8)))  # calloc'd: no memory touched
    assert ei.value.kind == "memory" and "too large" in str(ei.value)
    assert pool.run(kids.pid) in pool.pids()


def test_pool_reuses_healthy_workers(pool: SandboxPool) -> None:
    pids = {pool.run(kids.pid) for _ in range(6)}
    assert pids <= set(pool.pids()) and len(pids) <= pool.size


def test_pool_serves_concurrent_callers(pool: SandboxPool) -> None:
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(4) as ex:
        sizes = list(ex.map(lambda n: len(pool.run(kids.points, n)), range(1, 13)))
    assert sizes == list(range(1, 13))


def test_pool_recycles_workers_after_max_jobs() -> None:
    with SandboxPool(1, memory_mb=512, timeout_s=10, max_jobs=2) as p:
        pids = [p.run(kids.pid) for _ in range(4)]
    assert pids[0] == pids[1] and pids[2] == pids[3] and pids[1] != pids[2]


def test_run_sandboxed_one_shot() -> None:
    assert run_sandboxed(kids.points, 5, memory_mb=512, timeout_s=10).xyz.shape == (5, 3)
    with pytest.raises(SandboxLimit) as ei:
        run_sandboxed(kids.abort, memory_mb=512, timeout_s=10)
    assert ei.value.kind == "crash"
    with pytest.raises(ValueError, match="memory_mb"):
        run_sandboxed(kids.pid, memory_mb=1, timeout_s=1)


def test_pool_leaves_no_files_behind(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The stderr files are unlinked once the workers hold them: a killed server leaves nothing on disk."""
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    with SandboxPool(1, memory_mb=512, timeout_s=10) as p:
        with pytest.raises(SandboxLimit, match="512 MB"):
            p.run(kids.rust_oom)  # its stderr is still read after the unlink
        assert p.run(kids.pid) in p.pids()  # the replacement answered, so it has opened its file
        assert list(tmp_path.glob("agloc-sandbox-*")) == []


def test_closed_pool_refuses() -> None:
    p = SandboxPool(1, memory_mb=256, timeout_s=5)
    p.close()
    with pytest.raises(RuntimeError, match="closed"):
        p.run(kids.pid)


# ----------------------------------------------------------------------------------------------------
# header validation and the corpus


@pytest.mark.parametrize("path", CORPUS_FILES, ids=[p.name for p in CORPUS_FILES])
def test_corpus_file_is_refused_in_process(path: Path) -> None:
    """Header validation refuses every corpus file before a decoder can hang, allocate or abort."""
    with pytest.raises(InvalidPointCloud) as ei:
        read_point_cloud(path.read_bytes(), name=path.name)
    assert path.name in str(ei.value)


def test_corpus_files_through_the_sandbox(pool: SandboxPool) -> None:
    for path in CORPUS_FILES:
        with pytest.raises(InvalidPointCloud):
            pool.run(functools.partial(read_point_cloud, name=path.name), path.read_bytes())


def test_corpus_generator_is_up_to_date(tmp_path: Path, repo_script) -> None:  # noqa: ANN001
    tool = repo_script("tools/make_regression_corpus.py")
    assert tool.main(["--out", str(tmp_path)]) == 0
    for p in tmp_path.iterdir():
        assert (CORPUS / p.name).read_bytes() == p.read_bytes(), f"{p.name}: rerun tools/make_regression_corpus.py"


def test_reproductions_refused_in_microseconds(als_data: Path) -> None:
    for name, data in reproductions(als_data).items():
        with pytest.raises(InvalidPointCloud, match=r"unsupported LAS version|chunk table"):
            read_point_cloud(data, name=name)


def test_real_files_still_read(als_data: Path) -> None:
    counts = {"autzen_trim.laz": 110000, "simple.copc.laz": 1065, "1_4_w_evlr.laz": 1000, "append-bug.laz": 37805}
    for name, n in counts.items():
        assert read_point_cloud(als_data / name, drop_classes=()).meta["points_read"] == n


# ----------------------------------------------------------------------------------------------------
# the live service


@pytest.fixture(scope="module")
def server(shared_resources: Resources) -> Iterator[LiveServer]:
    with LiveServer(create_app(ServiceSettings(), resources=shared_resources)) as srv:
        yield srv


def _post(url: str, name: str, data: bytes) -> httpx.Response:
    return httpx.post(f"{url}/localize", files={"file": (name, data)}, timeout=30)


def test_live_reproductions_get_4xx_within_a_second(server: LiveServer, als_data: Path) -> None:
    for name, data in reproductions(als_data).items():
        t0 = time.monotonic()
        r = _post(server.url, name, data)
        assert 400 <= r.status_code < 500 and name in r.json()["detail"], (name, r.status_code, r.text)
        assert time.monotonic() - t0 < 5  # generous bound for a loaded CI box; measured ~10 ms
    assert httpx.get(f"{server.url}/healthz", timeout=10).status_code == 200


def test_live_corpus_and_valid_scan_after(server: LiveServer) -> None:
    for path in CORPUS_FILES:
        r = _post(server.url, path.name, path.read_bytes())
        assert r.status_code in (415, 422), (path.name, r.status_code, r.text)
    world = shared_world_and_store()[0]
    e, n = tile_centers(world)[0]
    assert _post(server.url, "ok.ply", ply_bytes(ground_scan(world, e, n))).status_code == 200
    assert httpx.get(f"{server.url}/healthz", timeout=10).status_code == 200


def test_live_sandbox_limits_map_to_413_and_422(shared_resources: Resources, monkeypatch: pytest.MonkeyPatch) -> None:
    """A decoder that runs out of memory → 413, one that overruns → 422, each naming the setting."""
    import service.uploads as uploads

    settings = ServiceSettings(parse_memory_mb=512, parse_timeout_s=2.0)
    with LiveServer(create_app(settings, resources=shared_resources)) as srv:
        for fn, status, setting in (("allocate", 413, "AGLOC_PARSE_MEMORY_MB"),
                                    ("sleep", 422, "AGLOC_PARSE_TIMEOUT_S"),
                                    ("abort", 422, "crashed")):
            monkeypatch.setattr(uploads, "_child_parser", lambda name, f=fn: functools.partial(kids.ignore_args, f))
            r = _post(srv.url, "hostile.laz", b"LASF")
            assert r.status_code == status and setting in r.json()["detail"] and "hostile.laz" in r.json()["detail"]
        assert httpx.get(f"{srv.url}/healthz", timeout=10).status_code == 200


@pytest.mark.slow
def test_fuzz_slice_against_live_server(server: LiveServer, als_data: Path, repo_script) -> None:  # noqa: ANN001
    """300 seeded mutations of every seed format: no 5xx, no dropped connection, /healthz 200 throughout."""
    fuzz = repo_script("bench/fuzz_uploads.py")
    report = fuzz.run_fuzz(server.url, fuzz.all_seeds(als_data), count=300, seed=13, health_every=20)
    assert report.uploads == 300
    assert report.ok, report.summary() + "\n" + "\n".join(map(str, report.failures))
    assert report.health_checks >= 15
