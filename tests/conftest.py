"""Shared pytest fixtures: the ones more than one test file uses (the rest live in their own test files)."""

from __future__ import annotations

import importlib.util
import os
import re
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

# Before torch is imported anywhere: with the default active OpenMP wait, two-thread torch slows
# down about tenfold when the cores are shared (measured in bench/bench_model.py).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

REPO = Path(__file__).resolve().parents[1]


def load_script(relative: str) -> ModuleType:
    """The repository's script ``relative`` (e.g. ``tools/card_metrics.py``, not a package) as a module, loaded once."""
    name = "_agloc_script_" + re.sub(r"\W", "_", relative)
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, REPO / relative)
        assert spec is not None and spec.loader is not None
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod  # dataclasses need the module registered
        spec.loader.exec_module(mod)
    return sys.modules[name]


@pytest.fixture(scope="session")
def repo_script() -> Callable[[str], ModuleType]:
    """:func:`load_script`, for the tests of the scripts in ``tools/`` and ``bench/``."""
    return load_script


def _fetch_module() -> ModuleType:
    return load_script("tools/fetch_test_data.py")


@pytest.fixture(scope="session")
def als_data() -> Path:
    """Directory holding the real ALS sample files (``../shared/data`` if present, else ``.cache/als-data``)."""
    d = _fetch_module().als_data_dir()
    if d is None:
        pytest.fail(
            "real ALS test files not found in ../shared/data or .cache/als-data; "
            "run `python tools/fetch_test_data.py` first (make test does)"
        )
    return d


@pytest.fixture
def single_torch_thread():  # noqa: ANN201
    """One intra-op torch thread for a test: tiny tensors gain nothing from two, and under CPU
    contention libgomp's spin-waiting makes 2-thread runs several times slower (bench/bench_model.py).
    The previous counts are restored after the test (:func:`model.runtime.threads`)."""
    from model.runtime import threads

    with threads(1):
        yield


def _store_resources(store_dir: Path) -> Iterator[Any]:
    """Resources (``service.app.Resources``) over the store at ``store_dir`` with the hand-crafted descriptor,
    closed after use."""
    from indexer.localizer import Localizer
    from indexer.store import Store
    from model.handcrafted import HandcraftedEmbedder
    from service.app import Resources

    store = Store.open(store_dir)
    emb = HandcraftedEmbedder()
    yield Resources(store, emb, Localizer(store, emb))
    store.close()


@pytest.fixture(scope="module")
def shared_resources():
    """The service's resources over the shared synthetic test store (``service_fixtures``), embedded with the
    hand-crafted descriptor: for tests that start their own apps (auth, untrusted uploads)."""
    from service_fixtures import shared_world_and_store

    yield from _store_resources(shared_world_and_store()[1])


@pytest.fixture(scope="module")
def raster_resources():
    """The same over the shared synthetic store *with* its raster layer (map tiles, metric pose;
    ``service_fixtures.shared_raster_world_and_store``): for the map tests."""
    from service_fixtures import shared_raster_world_and_store

    yield from _store_resources(shared_raster_world_and_store()[1])


@pytest.fixture(scope="session")
def s3_endpoint() -> Iterator[str]:
    """A local S3-compatible server (moto, in a thread on 127.0.0.1) with a bucket ``agloc``; yields its endpoint.
    For the session, fsspec's ``s3`` options point at it, and so do ``FSSPEC_S3_ENDPOINT_URL`` and the ``AWS_*``
    credentials for the processes the tests start."""
    import fsspec
    import fsspec.config
    from moto.server import ThreadedMotoServer

    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    endpoint = f"http://{host}:{port}"
    env = {"FSSPEC_S3_ENDPOINT_URL": endpoint, "AWS_ACCESS_KEY_ID": "agloc-test", "AWS_SECRET_ACCESS_KEY": "agloc-test",
           "AWS_DEFAULT_REGION": "us-east-1"}
    with pytest.MonkeyPatch.context() as mp:
        for k, v in env.items():
            mp.setenv(k, v)
        mp.setitem(fsspec.config.conf, "s3", {"endpoint_url": endpoint, "key": "agloc-test", "secret": "agloc-test"})
        fsspec.filesystem("s3").mkdir("agloc")
        yield endpoint
    server.stop()


@pytest.fixture
def s3_url(s3_endpoint: str, request: pytest.FixtureRequest) -> str:
    """A prefix of its own in the test bucket, ``s3://agloc/<test name>``."""
    return f"s3://agloc/{re.sub(r'[^A-Za-z0-9_-]+', '-', request.node.name)}"
