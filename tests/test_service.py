"""Integration tests of the HTTP service: real uvicorn on a free 127.0.0.1 port over a tiny real store.

Every endpoint and every hardening case (size limit incl. chunked uploads, 415, 422 for bad scans and
parameters, API keys, saturation → 503 + Retry-After, /readyz for a broken store, OpenAPI drift,
schemathesis) is exercised against a live server; /healthz is checked during and after each.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from service_fixtures import (
    LiveServer,
    ground_scan,
    ply_bytes,
    shared_world_and_store,
    tile_centers,
)

from indexer.localizer import Localizer
from indexer.store import Store
from model.handcrafted import HandcraftedEmbedder
from service.app import Resources, create_app
from service.settings import ServiceSettings

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def world() -> Any:
    return shared_world_and_store()[0]


@pytest.fixture(scope="session")
def store_dir() -> Path:
    return shared_world_and_store()[1]


@pytest.fixture(scope="session")
def resources(store_dir: Path) -> Iterator[Resources]:
    store = Store.open(store_dir)
    emb = HandcraftedEmbedder()
    yield Resources(store, emb, Localizer(store, emb))
    store.close()


@pytest.fixture(scope="session")
def server(resources: Resources) -> Iterator[LiveServer]:
    with LiveServer(create_app(ServiceSettings(), resources=resources)) as srv:
        yield srv


@pytest.fixture(scope="session")
def strict(resources: Resources) -> Iterator[LiveServer]:
    """Small upload limit, API keys, at most 2 files per batch."""
    settings = ServiceSettings(max_upload_mb=0.2, api_keys="s3cret,other", max_batch_files=2, linger_s=2.0)
    with LiveServer(create_app(settings, resources=resources)) as srv:
        yield srv


@pytest.fixture(scope="session")
def client(server: LiveServer) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, timeout=30) as c:
        yield c


def _scan(world: Any, i: int = 0, **kw: Any) -> tuple[bytes, str]:
    e, n = tile_centers(world)[i]
    from indexer.tiling import tile_id

    return ply_bytes(ground_scan(world, e, n, **kw)), tile_id("testville", "11N", e, n)


def _healthy(url: str) -> None:
    assert httpx.get(f"{url}/healthz", timeout=10).json() == {"status": "ok"}


# -- operations -------------------------------------------------------------------------------------
def test_health_and_ready(client: httpx.Client) -> None:
    assert client.get("/healthz").json() == {"status": "ok"}
    r = client.get("/readyz")
    assert r.status_code == 200
    body = r.json()
    assert body["status"] == "ready" and body["tiles"] == 25 and body["model"] == "scancontext"
    assert "er" in body["rerankers"] and "none" in body["rerankers"]
    assert body["default_rerank"] == "er"  # the hand-crafted embedder has no card naming another


# -- /localize --------------------------------------------------------------------------------------
def test_localize_finds_the_tile(client: httpx.Client, world: Any) -> None:
    data, truth = _scan(world, 14)
    r = client.post("/localize", files={"file": ("scan.ply", data)}, params={"top_k": 5, "rerank": "none"})
    assert r.status_code == 200 and r.json()["matches"][0]["tile_id"] == truth
    r = client.post("/localize", files={"file": ("scan.ply", data)}, params={"top_k": 5})
    assert r.status_code == 200, r.text
    body = r.json()
    assert [m["rank"] for m in body["matches"]] == [1, 2, 3, 4, 5]
    assert truth in [m["tile_id"] for m in body["matches"]]
    m = body["matches"][0]
    assert m["epsg"] == 32611 and m["utm_zone"] == "11N" and 50 < m["lat"] < 52 and -115 < m["lon"] < -113
    est = body["estimate"]
    assert abs(est["easting"] - m["easting"]) < 100 and est["radius_m"] == 42.0  # calibration from the store
    assert 0 <= est["confidence"] <= 1 and est["note"]
    q = body["query"]
    assert q["points_read"] > q["points_after_ground_removal"] >= q["points_used"] > 0 and q["points_used"] <= 4096
    assert set(body["timing_ms"]) >= {"parse", "preprocess", "embed", "search", "rerank", "estimate", "total"}
    assert body["rerank"] == "er" and body["k"] == 8
    for method in ("alpha_qe", "superglobal"):  # the shortlist baselines
        r = client.post("/localize", files={"file": ("scan.ply", data)}, params={"top_k": 3, "rerank": method})
        assert r.status_code == 200 and r.json()["rerank"] == method
        assert r.json()["matches"][0]["tile_id"] == truth


def test_localize_formats_and_none(client: httpx.Client, world: Any, tmp_path: Path) -> None:
    from indexer.io import write_las, write_pcd

    e, n = tile_centers(world)[18]
    xyz = ground_scan(world, e, n)
    write_pcd(tmp_path / "s.pcd", xyz)
    write_las(tmp_path / "s.laz", xyz, crs=None)
    first = None
    for name, data in [
        ("s.pcd", (tmp_path / "s.pcd").read_bytes()),
        ("s.laz", (tmp_path / "s.laz").read_bytes()),
        ("s.ply", ply_bytes(xyz, binary=False)),
    ]:
        r = client.post("/localize", files={"file": (name, data)}, params={"rerank": "none", "top_k": 3})
        assert r.status_code == 200, (name, r.text)
        top = r.json()["matches"][0]
        assert top["initial_rank"] == 1
        first = first or top["tile_id"]
        assert top["tile_id"] == first


def test_prior(client: httpx.Client, world: Any, resources: Resources) -> None:
    data, truth = _scan(world, 7)
    tile = resources.store.tile(truth)
    params = {"prior_lat": tile.lat, "prior_lon": tile.lon, "prior_radius_m": 30, "top_k": 20}
    r = client.post("/localize", files={"file": ("s.ply", data)}, params=params)
    assert r.status_code == 200, r.text
    matches = r.json()["matches"]
    assert matches[0]["tile_id"] == truth
    assert all(np.hypot(m["easting"] - tile.easting, m["northing"] - tile.northing) <= 30 for m in matches)
    far = {"prior_lat": 10.0, "prior_lon": 10.0, "prior_radius_m": 100}
    r = client.post("/localize", files={"file": ("s.ply", data)}, params=far)
    assert r.status_code == 200 and r.json()["matches"] == [] and r.json()["estimate"] is None


@pytest.mark.parametrize(
    "params, needle",
    [
        ({"top_k": 0}, "top_k"),
        ({"top_k": 101}, "top_k"),
        ({"rerank": "bogus"}, "rerank"),
        ({"k": 17}, "K_max=16"),
        ({"prior_lat": 51.0}, "prior"),
        ({"prior_lat": 95, "prior_lon": 0, "prior_radius_m": 5}, "prior_lat"),
    ],
)
def test_parameter_errors(client: httpx.Client, world: Any, params: dict, needle: str) -> None:
    data, _ = _scan(world, 0)
    r = client.post("/localize", files={"file": ("s.ply", data)}, params=params)
    assert r.status_code == 422
    assert isinstance(r.json()["detail"], str) and needle in r.json()["detail"]


def _bad_scans(world: Any) -> list[tuple[str, bytes, int, str]]:
    good, _ = _scan(world, 0)
    nan = ground_scan(world, *tile_centers(world)[0])
    nan[5] = np.nan
    sparse = ground_scan(world, *tile_centers(world)[0], max_points=50)
    return [
        ("truncated.ply", good[: len(good) // 2], 422, "truncated.ply"),
        ("empty.ply", b"", 422, "empty"),
        ("nan.ply", ply_bytes(nan), 422, "NaN"),
        ("sparse.ply", ply_bytes(sparse), 422, "non-ground points"),
        ("zero.ply", ply_bytes(np.zeros((0, 3))), 422, "zero.ply"),
        ("notes.txt", b"hello, this is not a point cloud\n" * 10, 415, "unsupported"),
    ]


def test_bad_scans(client: httpx.Client, server: LiveServer, world: Any) -> None:
    for name, data, status, needle in _bad_scans(world):
        r = client.post("/localize", files={"file": (name, data)})
        assert r.status_code == status, (name, r.status_code, r.text)
        assert needle.lower() in r.json()["detail"].lower(), (name, r.json())
        _healthy(server.url)


def test_not_multipart_is_415(client: httpx.Client, world: Any) -> None:
    data, _ = _scan(world, 0)
    r = client.post("/localize", content=data, headers={"content-type": "application/octet-stream"})
    assert r.status_code == 415 and "multipart" in r.json()["detail"]


# -- /localize/batch --------------------------------------------------------------------------------
def test_batch(client: httpx.Client, world: Any, strict: LiveServer, resources: Resources) -> None:
    from indexer.io import read_point_cloud

    scans = [_scan(world, i) for i in (3, 12, 22)]
    files = [("files", (f"s{i}.ply", d)) for i, (d, _) in enumerate(scans)]
    r = client.post("/localize/batch", files=files, params={"top_k": 3, "rerank": "none"})
    assert r.status_code == 200, r.text
    assert [res["matches"][0]["tile_id"] for res in r.json()["results"]] == [t for _, t in scans]
    # ER re-ranks the batch jointly: the same answers as the in-process joint re-ranking, in upload order
    r = client.post("/localize/batch", files=files, params={"top_k": 3})
    assert r.status_code == 200, r.text
    joint = resources.localizer.localize_batch([read_point_cloud(d) for d, _ in scans], top_k=3)
    got = [[m["tile_id"] for m in res["matches"]] for res in r.json()["results"]]
    assert got == [[m.tile_id for m in res.matches] for res in joint]
    assert all(res["rerank"] == "er" and set(res["timing_ms"]) >= {"parse", "rerank", "total"} for res in r.json()["results"])
    assert {"total", "per_scan"} <= set(r.json()["timing_ms"])
    # one bad file fails the batch, naming it
    bad = [*files[:1], ("files", ("broken.ply", b"ply\nnonsense"))]
    r = client.post("/localize/batch", files=bad)
    assert r.status_code == 422 and "files[1] (broken.ply)" in r.json()["detail"]
    tiny = [("files", (f"t{i}.ply", b"ply\n")) for i in range(3)]
    r = httpx.post(f"{strict.url}/localize/batch", files=tiny, headers={"X-API-Key": "s3cret"})
    assert r.status_code == 422 and "at most 2" in r.json()["detail"]


# -- tiles and coverage -----------------------------------------------------------------------------
def test_tiles(client: httpx.Client, resources: Resources) -> None:
    t = resources.store.tiles_by_rows([5])[0]
    r = client.get(f"/tiles/{t.tile_id}")
    assert r.status_code == 200 and r.headers["content-type"].startswith("application/geo+json")
    item = r.json()
    assert item["type"] == "Feature" and item["id"] == t.tile_id
    assert any("projection/v2" in x for x in item["stac_extensions"])
    p = item["properties"]
    assert p["proj:code"] == "EPSG:32611" and p["proj:bbox"] == list(t.footprint_utm)
    assert p["datetime"] == "2024-05-01T00:00:00Z" and p["agloc:source_files"] == ["world.laz"]
    assert item["geometry"]["type"] == "Polygon" and len(item["geometry"]["coordinates"][0]) == 5
    w, s, e, n = item["bbox"]
    assert w < t.lon < e and s < t.lat < n
    r = client.get("/tiles/nope-11N-1-2")
    assert r.status_code == 404 and r.headers["content-type"] == "application/json" and "nope" in r.json()["detail"]
    # bbox listing, paged
    r = client.get("/tiles", params={"bbox": f"{w},{s},{e},{n}", "limit": 4})
    page = r.json()
    assert r.status_code == 200 and page["numberReturned"] == 4 and page["numberMatched"] > 4
    assert any(link["rel"] == "next" for link in page["links"])
    r2 = client.get("/tiles", params={"bbox": f"{w},{s},{e},{n}", "limit": 4, "offset": 4})
    assert {f["id"] for f in page["features"]}.isdisjoint(f["id"] for f in r2.json()["features"])
    assert client.get("/tiles", params={"bbox": "1,2,3"}).status_code == 422
    assert client.get("/tiles", params={"bbox": "10,0,5,1"}).status_code == 422


def test_coverage(client: httpx.Client) -> None:
    r = client.get("/coverage")
    assert r.status_code == 200 and r.headers["content-type"].startswith("application/geo+json")
    body = r.json()
    p = body["properties"]
    assert p["city"] == "testville" and p["model"] == "scancontext" and p["tile_count"] == 25
    assert p["tile_size_m"] == 100 and p["stride_m"] == 19 and p["utm_zone"] == "11N"
    assert body["geometry"]["type"] in ("Polygon", "MultiPolygon") and len(body["bbox"]) == 4


def test_metrics(client: httpx.Client, world: Any) -> None:
    client.post("/localize", files={"file": ("s.ply", _scan(world, 1)[0])})
    text = client.get("/metrics").text
    assert 'agloc_http_requests_total{endpoint="/localize",method="POST",status="200"}' in text
    assert 'agloc_stage_duration_seconds_count{endpoint="/localize",stage="embed"}' in text
    assert 'endpoint="/tiles/{tile_id}"' in text or "agloc_http_request_duration_seconds" in text


# -- hardening ----------------------------------------------------------------------------------------
def test_upload_limit_declared_length(strict: LiveServer) -> None:
    r = httpx.post(f"{strict.url}/localize", files={"file": ("big.ply", b"x" * 600_000)}, headers={"X-API-Key": "s3cret"})
    assert r.status_code == 413 and "limit" in r.json()["detail"]
    _healthy(strict.url)


def test_upload_limit_chunked_without_length(strict: LiveServer) -> None:
    boundary = "agloc-test-boundary"
    head = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"big.ply\"\r\n"
            "Content-Type: application/octet-stream\r\n\r\n").encode()
    sent = {"bytes": 0}

    def body() -> Iterator[bytes]:
        yield head
        for _ in range(40):  # 40 × 64 KB = 2.6 MB, far over the 0.2 MB limit
            sent["bytes"] += 65536
            yield b"\0" * 65536
        yield f"\r\n--{boundary}--\r\n".encode()

    headers = {"content-type": f"multipart/form-data; boundary={boundary}", "X-API-Key": "s3cret"}
    with httpx.Client(timeout=30) as c:
        r = c.post(f"{strict.url}/localize", content=body(), headers=headers)
    assert "content-length" not in {k.lower() for k in r.request.headers}
    assert r.status_code == 413 and "limit" in r.json()["detail"]
    _healthy(strict.url)


def test_upload_limit_expect_100_continue(strict: LiveServer) -> None:
    """curl-style: a large declared body with Expect: 100-continue gets the 413 before sending it."""
    import socket

    with socket.create_connection(("127.0.0.1", strict.port), timeout=10) as s:
        s.sendall(b"POST /localize HTTP/1.1\r\nHost: t\r\nX-API-Key: s3cret\r\n"
                  b"Content-Type: multipart/form-data; boundary=b\r\nContent-Length: 5000000\r\n"
                  b"Expect: 100-continue\r\n\r\n")
        head = s.recv(65536)
    assert head.startswith(b"HTTP/1.1 413"), head[:80]
    _healthy(strict.url)


def test_api_keys(strict: LiveServer, world: Any) -> None:
    data, _ = _scan(world, 2, max_points=14_000)  # under the strict server's 0.2 MB limit
    url = strict.url
    assert httpx.get(f"{url}/healthz").status_code == 200
    assert httpx.get(f"{url}/readyz").status_code == 200
    for path in ("/coverage", "/metrics", "/tiles"):
        r = httpx.get(f"{url}{path}")
        assert r.status_code == 401 and "API key" in r.json()["detail"]
    assert httpx.get(f"{url}/coverage", headers={"X-API-Key": "wrong"}).status_code == 401
    assert httpx.post(f"{url}/localize", files={"file": ("s.ply", data)}).status_code == 401
    assert httpx.get(f"{url}/coverage", headers={"X-API-Key": "s3cret"}).status_code == 200
    assert httpx.get(f"{url}/coverage", headers={"Authorization": "Bearer other"}).status_code == 200
    r = httpx.post(f"{url}/localize", files={"file": ("s.ply", data)}, headers={"Authorization": "Bearer s3cret"})
    assert r.status_code == 200


class GatedLocalizer(Localizer):
    """A localizer whose localize() waits until the test opens the gate (deterministic slowness)."""

    def __init__(self, *a: Any, **kw: Any) -> None:
        super().__init__(*a, **kw)
        self.gate = threading.Event()
        self.entered = threading.Event()

    def localize(self, *a: Any, **kw: Any) -> Any:
        self.entered.set()
        assert self.gate.wait(30)
        return super().localize(*a, **kw)


def test_saturation_503_and_healthz_during_slow_request(resources: Resources, world: Any) -> None:
    slow = GatedLocalizer(resources.store, resources.embedder)
    res = Resources(resources.store, resources.embedder, slow)
    data, _ = _scan(world, 4)
    with LiveServer(create_app(ServiceSettings(workers=1, queue=0, retry_after_s=3), resources=res)) as srv:
        out: dict[str, Any] = {}
        t = threading.Thread(target=lambda: out.update(r=httpx.post(f"{srv.url}/localize", files={"file": ("s.ply", data)}, timeout=60)))
        t.start()
        assert slow.entered.wait(30)
        _healthy(srv.url)  # the event loop is free while the worker is busy
        r = httpx.post(f"{srv.url}/localize", files={"file": ("s.ply", data)}, timeout=30)
        assert r.status_code == 503 and r.headers["retry-after"] == "3" and "busy" in r.json()["detail"]
        slow.gate.set()
        t.join(60)
        assert out["r"].status_code == 200
        _healthy(srv.url)
        assert 'agloc_pool_rejections_total 1.0' in httpx.get(f"{srv.url}/metrics").text


def test_broken_store_is_not_ready(store_dir: Path, tmp_path: Path) -> None:
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(store_dir, broken)
    (broken / "descriptors.npy").write_bytes(b"truncated")
    for settings in (ServiceSettings(store=broken), ServiceSettings(store=tmp_path / "missing"), ServiceSettings()):
        with LiveServer(create_app(settings)) as srv:
            _healthy(srv.url)
            r = httpx.get(f"{srv.url}/readyz")
            assert r.status_code == 503 and r.json()["detail"].startswith("not ready: ")
            r2 = httpx.get(f"{srv.url}/coverage")
            assert r2.status_code == 503 and r2.json()["detail"] == r.json()["detail"]  # never half-serves


def test_load_resources_and_model_hash_mismatch(store_dir: Path, world: Any, tmp_path: Path, capsys: Any) -> None:
    import argparse

    from service_fixtures import build_test_store

    from service.app import ResourceError, load_resources
    from service.commands import configure_serve, run_serve

    res = load_resources(ServiceSettings(store=store_dir))  # the `agloc serve` path: manifest → model
    assert len(res.store) == 25 and res.embedder.model_hash == res.store.model_hash
    res.close()

    class Tampered(HandcraftedEmbedder):
        def __init__(self) -> None:
            super().__init__()
            self.model_hash = "0" * 64

    other = build_test_store(tmp_path / "other", world, Tampered())
    with pytest.raises(ResourceError, match="sha256"):
        load_resources(ServiceSettings(store=other))
    parser = argparse.ArgumentParser()
    configure_serve(parser)
    assert run_serve(parser.parse_args([str(other), "--port", "0"])) == 1
    assert "sha256" in capsys.readouterr().err
    with LiveServer(create_app(ServiceSettings(store=other))) as srv:
        r = httpx.get(f"{srv.url}/readyz")
        assert r.status_code == 503 and "sha256" in r.json()["detail"]


def test_cli_client_and_openapi_check(server: LiveServer, world: Any, tmp_path: Path, capsys: Any,
                                      monkeypatch: pytest.MonkeyPatch) -> None:
    import argparse

    from service.commands import configure_localize, configure_openapi, run_localize, run_openapi

    data, truth = _scan(world, 9)
    scan = tmp_path / "scan.ply"
    scan.write_bytes(data)
    p = argparse.ArgumentParser()
    configure_localize(p)
    assert run_localize(p.parse_args([str(scan), "--url", server.url, "--rerank", "none"])) == 0
    out = capsys.readouterr().out
    assert truth in out and "estimate:" in out and "confidence" in out
    monkeypatch.setenv("AGLOC_URL", server.url)  # after the parser was built: read when the command runs
    assert run_localize(p.parse_args([str(scan), "--rerank", "none"])) == 0
    assert truth in capsys.readouterr().out
    monkeypatch.setenv("AGLOC_URL", "http://127.0.0.1:9")  # --url beats the environment
    assert run_localize(p.parse_args([str(scan), "--url", server.url, "--rerank", "none"])) == 0
    capsys.readouterr()
    assert run_localize(p.parse_args([str(scan), str(scan), "--url", server.url, "--batch", "--json"])) == 0
    assert len(json.loads(capsys.readouterr().out)) == 1  # same name twice → one key
    (tmp_path / "bad.ply").write_bytes(b"nope")
    assert run_localize(p.parse_args([str(tmp_path / "bad.ply"), "--url", server.url])) == 1
    assert "HTTP 415" in capsys.readouterr().err
    q = argparse.ArgumentParser()
    configure_openapi(q)
    assert run_openapi(q.parse_args(["--check", "--out", str(REPO / "openapi" / "openapi.json")])) == 0


def test_cli_serve_threads_flag(capsys: Any) -> None:
    import argparse

    from service.commands import configure_serve

    p = argparse.ArgumentParser()
    configure_serve(p)
    assert p.parse_args(["s", "--threads", "3"]).workers == 3  # → ServiceSettings.workers (threads)
    assert "--threads" in p.format_help() and "--workers" not in p.format_help()
    with pytest.raises(SystemExit):
        p.parse_args(["s", "--workers", "3"])  # --workers means processes elsewhere: a clear error, not threads
    assert "--workers is now --threads" in capsys.readouterr().err


def test_settings_from_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("AGLOC_API_KEYS", "a, b,,c")
    monkeypatch.setenv("AGLOC_MAX_UPLOAD_MB", "12.5")
    monkeypatch.setenv("AGLOC_WORKERS", "3")
    s = ServiceSettings()
    assert s.api_keys == ["a", "b", "c"] and s.max_upload_bytes == 12_500_000 and s.workers == 3


# -- contract -------------------------------------------------------------------------------------------
def test_openapi_file_matches_app() -> None:
    committed = json.loads((REPO / "openapi" / "openapi.json").read_text())
    assert committed == json.loads(json.dumps(create_app(ServiceSettings()).openapi())), (
        "openapi/openapi.json differs from the app: run `agloc openapi --out openapi/openapi.json`"
    )


def test_schemathesis_no_server_errors(server: LiveServer) -> None:
    """Property-based requests against the live server: no 5xx, responses conform to the schema."""
    import schemathesis
    from hypothesis import HealthCheck, given, settings
    from schemathesis.checks import not_a_server_error, response_schema_conformance, status_code_conformance

    schema = schemathesis.openapi.from_dict(create_app(ServiceSettings()).openapi())
    checks = [not_a_server_error, status_code_conformance, response_schema_conformance]
    for result in schema.get_all_operations():
        op = result.ok()
        n = 8 if op.method.upper() == "POST" else 15

        @settings(max_examples=n, deadline=None, database=None, derandomize=True,
                  suppress_health_check=list(HealthCheck))
        @given(case=op.as_strategy())
        def run(case: Any) -> None:
            case.call_and_validate(base_url=server.url, checks=checks, timeout=30)

        run()
