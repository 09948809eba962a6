"""Slices of ``bench/faults.py`` and ``bench/soak.py``: ``agloc index`` killed with SIGKILL at random points
then ``--resume``d to a byte-identical store; ``agloc serve`` killed under load and restarted; corrupt store
files named by ``agloc verify`` and ``/readyz``; a full disk (``RLIMIT_FSIZE``) during ``--append`` leaving the
previous store intact; a short soak with 0 5xx and no dropped connections.

The indexer runs as the real CLI (``service.cli index``) in a child process with the deterministic stand-in
embedder of ``tests/test_index.py`` in place of the shipped model, on a tiny synthetic city of LAZ files.
"""

from __future__ import annotations

import shutil
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
sys.path.insert(0, str(TESTS.parent / "bench"))

import faults  # noqa: E402
import soak  # noqa: E402
from test_index import E0, N0, ToyEmbedder, _write_file  # noqa: E402

# `agloc index ARGS` with the stand-in embedder (whatever --model says)
TOY_INDEX = (
    "import sys; sys.path.insert(0, sys.argv[1]);"
    "import indexer.index_pipeline as ip; from test_index import ToyEmbedder;"
    "ip.load_embedder = lambda name: ToyEmbedder();"
    "from service.cli import main; sys.exit(main(['index', *sys.argv[2:]]))"
)


def toy_index_argv(inputs: list[Path], *extra: str) -> faults.ArgvFor:
    """The CLI indexing ``inputs`` with the stand-in embedder (city toy, --min-points 300, batches of 16)."""
    def argv(out: Path, resume: bool) -> list[str]:
        return [sys.executable, "-c", TOY_INDEX, str(TESTS), *map(str, inputs), "--out", str(out), "--city", "toy",
                "--min-points", "300", "--batch-size", "16", "--no-progress", *extra, *(["--resume"] if resume else [])]
    return argv


@pytest.fixture(scope="module")
def toy_city(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    d = tmp_path_factory.mktemp("faultcity")
    _write_file(d / "a.laz", E0, N0, 150, 120, 1)
    _write_file(d / "b.laz", E0 + 150, N0, 150, 120, 2)
    _write_file(d / "c.laz", E0, N0 + 120, 300, 80, 3)
    return [d / "a.laz", d / "b.laz", d / "c.laz"]


@pytest.fixture(scope="module")
def toy_ref(toy_city: list[Path], tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, tuple[float, float]]:
    """The store of a.laz + b.laz built by the CLI, uninterrupted, and its timing (s to the job file, to the end)."""
    out = tmp_path_factory.mktemp("faultref") / "store"
    timing = faults.reference_run(toy_index_argv(toy_city[:2]), out)
    return out, timing


@pytest.mark.slow
def test_index_kill_at_random_points_resumes_byte_identical(toy_city: list[Path], toy_ref: tuple[Path, tuple[float, float]],
                                                            tmp_path: Path) -> None:
    from indexer.store import verify_store

    ref, timing = toy_ref
    assert verify_store(ref).ok
    _, trials = faults.index_kill_suite(toy_index_argv(toy_city[:2]), tmp_path, 3, seed=13, ref=ref, timing=timing,
                                        check_verify=False)
    assert len(trials) == 3
    for t in trials:
        assert t.ok, (t.phase, t.resume_rc, t.resume_note, t.diffs)


def test_digest_diff_names_changed_missing_and_extra_files(toy_ref: tuple[Path, tuple[float, float]],
                                                           tmp_path: Path) -> None:
    ref, _ = toy_ref
    copy = tmp_path / "copy"
    shutil.copytree(ref, copy)
    assert faults.digest_diff(faults.store_digest(ref), faults.store_digest(copy)) == []
    faults.flip_bit(copy / "descriptors.npy", seed=1)
    (copy / "graph" / "neighbors.npy").unlink()
    (copy / "stray.txt").write_text("x")
    assert faults.digest_diff(faults.store_digest(ref), faults.store_digest(copy)) == [
        "descriptors.npy: differs", "graph/neighbors.npy: missing", "stray.txt: extra"]


@pytest.fixture
def toy_model(monkeypatch: pytest.MonkeyPatch) -> None:
    """The service loads the stand-in embedder for whatever model the manifest names."""
    import service.app

    monkeypatch.setattr(service.app, "_load_embedder", lambda ref, config, from_manifest: ToyEmbedder())


@pytest.mark.parametrize("kind", [None, *faults.CORRUPTIONS])
def test_corrupt_store_file_is_named_by_verify_and_readyz(kind: str | None, toy_ref: tuple[Path, tuple[float, float]],
                                                          tmp_path: Path, toy_model: None,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    from service.cli import main

    ref, _ = toy_ref
    store = tmp_path / "store"
    shutil.copytree(ref, store)
    if kind is None:  # the control: an intact copy verifies and serves
        assert main(["verify", str(store), "-q"]) == 0
        assert faults.readyz_in_process(store)[0] == 200
        return
    rel, corrupt = faults.CORRUPTIONS[kind]
    corrupt(store / rel)
    assert main(["verify", str(store), "-q"]) == 1
    fails = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("FAIL")]
    assert any(rel in ln for ln in fails), fails
    status, detail = faults.readyz_in_process(store)
    assert status == 503 and rel in detail, detail


@pytest.fixture(scope="module")
def disk_trial(toy_city: list[Path], toy_ref: tuple[Path, tuple[float, float]],
               tmp_path_factory: pytest.TempPathFactory) -> faults.DiskTrial:
    """``--append`` of c.laz to a copy of the reference with ``RLIMIT_FSIZE`` 20 kB (it fails in the raster pass),
    then ``--append --resume`` without the limit."""
    store = tmp_path_factory.mktemp("disk") / "store"
    shutil.copytree(toy_ref[0], store)
    return faults.disk_full_trial(toy_index_argv(toy_city, "--append"), store, 20_000)


@pytest.mark.slow
def test_full_disk_during_append_keeps_the_previous_store(disk_trial: faults.DiskTrial) -> None:
    t = disk_trial
    assert t.rc != 0 and t.store_diffs == [], t
    assert t.recover_rc == 0 and t.recover_verified, t


@pytest.mark.slow
def test_full_disk_gives_one_clear_message(disk_trial: faults.DiskTrial) -> None:
    t = disk_trial
    assert t.rc == 2 and not t.traceback and t.message.startswith("agloc index: error:"), t


@pytest.fixture
def served_store(tmp_path: Path) -> Path:
    from service_fixtures import shared_world_and_store

    store = tmp_path / "store"
    shutil.copytree(shared_world_and_store()[1], store)
    return store


@pytest.mark.slow
def test_server_kill_9_under_load_then_restart_serves(served_store: Path) -> None:
    pay = faults.payloads_for(served_store)
    t = faults.server_kill_trial(served_store, pay, clients=4, kill_after_s=2.0)
    assert t.answered > 0 and t.server_errors == 0, t
    assert t.restart_readyz == 200 and t.restart_localize == 200, t
    assert t.store_diffs == [], t.store_diffs


@pytest.fixture
def soak_server(tmp_path: Path) -> Iterator[tuple[str, int, soak.Payloads]]:
    store = soak.build_soak_store(tmp_path / "store", 400)
    pay = soak.make_payloads(store)
    proc, url = soak.start_server(store.path)
    try:
        yield url, proc.pid, pay
    finally:
        soak.stop_server(proc)


@pytest.mark.slow
def test_soak_slice_no_5xx_no_drops(soak_server: tuple[str, int, soak.Payloads]) -> None:
    url, pid, pay = soak_server
    rep = soak.run_soak(url, pay, clients=8, seconds=15, seed=3, server_pid=pid, sample_every_s=1.0)
    assert rep.server_errors == 0 and rep.dropped == 0, rep.failures[:5]
    assert all(rep.statuses[ep] for ep in soak.ENDPOINTS), dict(rep.statuses)
    assert set(rep.statuses["oversize"]) <= {413, 503}, rep.statuses["oversize"]
    assert rep.samples and all(smp[3] > 0 for smp in rep.samples)  # open fds of a live server
