"""`agloc route` (service.router) in front of two real serving nodes, each serving one half of a city: answers
merged to the single store's cosine top-k, a prior sent to its node only, the pose, tiles, errors passed on, and
a node down answered 502 naming it."""

from __future__ import annotations

import concurrent.futures
import contextlib
import math
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from service_fixtures import LiveServer, ground_scan, ply_bytes, shared_raster_world_and_store, tile_centers

from indexer.catalog import read_collection, split_store
from indexer.crs import utm_to_lonlat
from indexer.io import PointCloud
from indexer.localizer import Localizer
from indexer.store import Store
from model.handcrafted import HandcraftedEmbedder
from service.app import create_app
from service.router import RouterSettings, create_router, merge_answers
from service.settings import ServiceSettings

EPSG = 32611


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """The raster test city cut into two shard stores (west: one column of tiles, east: the rest), each served by
    its own node, and a router."""
    world, store = shared_raster_world_and_store()
    c = tile_centers(world)
    mid = float(np.unique(c[:, 0])[0]) + 1.0  # the west node holds one column: its footprints end 50 m east of it
    cat = split_store(store, tmp_path_factory.mktemp("nodes") / "cat", block_m=1000.0,
                      origin=(mid - 1000.0, float(c[:, 1].min()) - 500.0))
    shards = [s.path for s in read_collection(cat)[1]]
    with contextlib.ExitStack() as stack:
        nodes = [stack.enter_context(LiveServer(create_app(ServiceSettings(store=p, parse_sandbox=False))))
                 for p in shards]
        router = stack.enter_context(LiveServer(create_router(RouterSettings(nodes=[n.url for n in nodes]))))
        yield {"world": world, "store": store, "shards": shards, "nodes": nodes, "router": router, "mid": mid}


def _lonlat(e: float, n: float) -> tuple[float, float]:
    lon, lat = utm_to_lonlat(np.array([e]), np.array([n]), EPSG)
    return float(lon[0]), float(lat[0])


def _post(url: str, body: bytes, **params: Any) -> httpx.Response:
    return httpx.post(f"{url}/localize", params=params, files={"file": ("scan.ply", body)}, timeout=60)


def test_the_router_is_ready_over_its_nodes(cluster: dict[str, Any]) -> None:
    r = httpx.get(f"{cluster['router'].url}/readyz", timeout=30)
    assert r.status_code == 200, r.text
    with Store.open(cluster["store"]) as st:
        assert r.json()["tiles"] == len(st) and len(r.json()["nodes"]) == 2
    cov = httpx.get(f"{cluster['router'].url}/coverage", timeout=30).json()
    assert len(cov["features"]) == 2


def test_no_prior_merges_to_the_single_store_cosine_answer(cluster: dict[str, Any]) -> None:
    """rerank=none: the merged top 10 of the two nodes are the whole store's top 10, distances included."""
    world = cluster["world"]
    with Store.open(cluster["store"]) as st:
        loc = Localizer(st, HandcraftedEmbedder())
        for e, n in tile_centers(world)[::7]:
            scan = ground_scan(world, float(e), float(n))
            want = loc.localize(PointCloud(xyz=scan), top_k=10, rerank="none", verify=False)
            r = _post(cluster["router"].url, ply_bytes(scan), rerank="none", verify="false", top_k=10)
            assert r.status_code == 200, r.text
            assert len(r.headers["X-Agloc-Nodes"].split(",")) == 2
            got = r.json()["matches"]
            assert [m["tile_id"] for m in got] == [m.tile_id for m in want.matches]
            assert np.allclose([m["distance"] for m in got], [m.distance for m in want.matches], atol=1e-5)
            assert [m["rank"] for m in got] == list(range(1, 11)) and "route" in r.json()["timing_ms"]


def test_a_batch_is_merged_scan_by_scan(cluster: dict[str, Any]) -> None:
    """/localize/batch through the router: each scan's merged top 10 is the whole store's (rerank=none)."""
    world = cluster["world"]
    centres = tile_centers(world)[[0, -1]]
    scans = [ground_scan(world, float(e), float(n)) for e, n in centres]
    files = [("files", (f"s{i}.ply", ply_bytes(x))) for i, x in enumerate(scans)]
    r = httpx.post(f"{cluster['router'].url}/localize/batch", params={"rerank": "none", "verify": "false"},
                   files=files, timeout=60)
    assert r.status_code == 200, r.text
    results = r.json()["results"]
    assert len(results) == 2 and "route" in results[0]["timing_ms"] and "total" in r.json()["timing_ms"]
    with Store.open(cluster["store"]) as st:
        loc = Localizer(st, HandcraftedEmbedder())
        for scan, got in zip(scans, results, strict=True):
            want = loc.localize(PointCloud(xyz=scan), top_k=10, rerank="none", verify=False)
            assert [m["tile_id"] for m in got["matches"]] == [m.tile_id for m in want.matches]


def test_a_prior_goes_to_its_node_only_and_the_pose_is_metric(cluster: dict[str, Any]) -> None:
    world, router, nodes = cluster["world"], cluster["router"], cluster["nodes"]
    c = tile_centers(world)
    e, n = (float(v) for v in c[-1])  # north-east corner: the eastern node's
    lon, lat = _lonlat(e, n)
    body = ply_bytes(ground_scan(world, e, n))
    prior = {"prior_lat": lat, "prior_lon": lon, "prior_radius_m": 20}
    r = _post(router.url, body, **prior)
    assert r.status_code == 200, r.text
    asked = r.headers["X-Agloc-Nodes"].split(",")
    assert len(asked) == 1
    direct = _post(asked[0], body, **prior).json()
    assert [m["tile_id"] for m in r.json()["matches"]] == [m["tile_id"] for m in direct["matches"]]
    pose = r.json()["pose"]
    assert pose is not None and math.hypot(pose["easting"] - e, pose["northing"] - n) < 2.0
    r = _post(router.url, body)  # no prior: both nodes, the pose still the right one
    assert r.status_code == 200 and len(r.headers["X-Agloc-Nodes"].split(",")) == 2
    pose = r.json()["pose"]
    assert pose is not None and math.hypot(pose["easting"] - e, pose["northing"] - n) < 2.0
    assert {u.rstrip("/") for u in r.headers["X-Agloc-Nodes"].split(",")} == {x.url for x in nodes}


def test_tiles_errors_and_a_node_down(cluster: dict[str, Any]) -> None:
    router = cluster["router"]
    with Store.open(cluster["shards"][0]) as a, Store.open(cluster["shards"][1]) as b:
        ids = [a.tiles_by_rows([0])[0].tile_id, b.tiles_by_rows([0])[0].tile_id]
    for tid in ids:
        r = httpx.get(f"{router.url}/tiles/{tid}", timeout=30)
        assert r.status_code == 200 and r.json()["id"] == tid
    assert httpx.get(f"{router.url}/tiles/nowhere-11N-1-2", timeout=30).status_code == 404
    r = httpx.get(f"{router.url}/tiles/{ids[1]}", timeout=30)
    assert all(ln["href"].startswith(router.url) for ln in r.json()["links"])
    with Store.open(cluster["store"]) as st:
        every = {t.tile_id for t in st.tiles_by_rows(range(len(st)))}
    whole = httpx.get(f"{router.url}/tiles", params={"limit": 1000}, timeout=30).json()
    assert whole["numberMatched"] == len(every) and {f["id"] for f in whole["features"]} == every
    paged, offset = [], 0
    while True:  # pages of 7 across the two nodes: every tile once
        page = httpx.get(f"{router.url}/tiles", params={"limit": 7, "offset": offset}, timeout=30).json()
        paged += [f["id"] for f in page["features"]]
        assert page["numberReturned"] == len(page["features"]) <= 7
        nxt = [ln["href"] for ln in page["links"] if ln["rel"] == "next"]
        if not nxt:
            break
        assert nxt[0].startswith(router.url)
        offset += 7
    assert sorted(paged) == sorted(every)
    lon, lat = _lonlat(*(float(v) for v in tile_centers(cluster["world"])[0]))
    box = f"{lon - 1e-4},{lat - 1e-4},{lon + 1e-4},{lat + 1e-4}"
    near = httpx.get(f"{router.url}/tiles", params={"bbox": box}, timeout=30).json()
    assert 0 < near["numberMatched"] < len(every)
    assert httpx.get(f"{router.url}/tiles", params={"bbox": "1,2"}, timeout=30).status_code == 422
    r = _post(router.url, b"ply\nformat binary_little_endian 1.0\nelement vertex 99\n")
    assert r.status_code == 422 and r.json()["detail"]  # the nodes' own answer to a bad scan
    r = _post(router.url, b"x", top_k=0)
    assert r.status_code == 422


def test_a_node_down_is_named_and_a_prior_elsewhere_still_answers(tmp_path: Path,
                                                                          cluster: dict[str, Any]) -> None:
    world, shards = cluster["world"], cluster["shards"]
    c = tile_centers(world)
    west = [(float(x), float(y)) for x, y in c if x < cluster["mid"]][0]
    body = ply_bytes(ground_scan(world, *west))
    live = LiveServer(create_app(ServiceSettings(store=shards[1], parse_sandbox=False)))
    with LiveServer(create_app(ServiceSettings(store=shards[0], parse_sandbox=False))) as node_w:
        with live:
            nodes = [node_w.url, live.url]
            with LiveServer(create_router(RouterSettings(nodes=nodes, timeout_s=10))) as router:
                assert httpx.get(f"{router.url}/readyz", timeout=30).status_code == 200
                live.__exit__(None, None, None)  # the eastern node goes away
                r = _post(router.url, body, verify="false")  # the router learns it on this request
                assert r.status_code == 502 and live.url in r.json()["detail"]
                r = _post(router.url, body, verify="false")  # and knows it is not ready from then on
                assert r.status_code == 503 and live.url in r.json()["detail"] and r.headers["Retry-After"] == "5"
                lon, lat = _lonlat(*west)
                r = _post(router.url, body, verify="false", prior_lat=lat, prior_lon=lon, prior_radius_m=10)
                assert r.status_code == 200 and r.headers["X-Agloc-Nodes"] == node_w.url
                ready = httpx.get(f"{router.url}/readyz", timeout=30)
                assert ready.status_code == 503 and not ready.json()["nodes"][1]["ready"]


def _answer(node: int, distances: list[float], pose: dict[str, Any] | None) -> dict[str, Any]:
    return {"matches": [{"rank": i + 1, "tile_id": f"n{node}-{i}", "distance": d} for i, d in enumerate(distances)],
            "pose": pose, "estimate": {"node": node}, "timing_ms": {"total": 10.0 * (node + 1)}, "query": {}}


def test_merge_answers() -> None:
    """Matches by distance; the verified pose of the highest score; two verified places far apart: unverified."""
    here = {"lat": 51.0, "lon": -114.0, "verified": True, "score": 0.6}
    near = {**here, "lat": 51.00003, "score": 0.5}  # 3 m away
    far = {**here, "lat": 51.001, "score": 0.5}  # 111 m away
    out = merge_answers([_answer(0, [0.1, 0.3], here), _answer(1, [0.2, 0.25], near)], top_k=3)
    assert [m["tile_id"] for m in out["matches"]] == ["n0-0", "n1-0", "n1-1"]
    assert [m["rank"] for m in out["matches"]] == [1, 2, 3]
    assert out["pose"] == here and out["estimate"] == {"node": 0} and out["timing_ms"]["total"] == 20.0
    out = merge_answers([_answer(0, [0.1], {**far, "verified": False, "score": 0.9}), _answer(1, [0.2], here)], 5)
    assert out["pose"] == here and out["estimate"] == {"node": 1}  # verified beats a higher unverified score
    out = merge_answers([_answer(0, [0.1], here), _answer(1, [0.2], far)], 5)
    assert out["pose"]["verified"] is False and out["pose"]["score"] == 0.6


def _slow_node(release: threading.Event, arrived: list[int]) -> Any:
    """A stand-in node: ready, one shard, and a /localize that answers only once ``release`` is set."""
    from fastapi import FastAPI

    app = FastAPI()

    @app.get("/readyz")
    def ready() -> dict[str, Any]:
        return {"status": "ready", "tiles": 1, "model_hash": "m", "shards": None}

    @app.get("/coverage")
    def coverage() -> dict[str, Any]:
        return {"bbox": [-114.2, 51.0, -114.1, 51.1], "properties": {"tile_size_m": 100.0}}

    @app.post("/localize")
    def localize() -> dict[str, Any]:
        arrived.append(1)
        release.wait(30)
        return {"matches": [], "pose": None, "estimate": None, "timing_ms": {"total": 1.0}, "query": {}}

    return app


def test_the_router_sheds_load_past_its_limit() -> None:
    """max_inflight 1: one request forwarded, one waiting, and one more answered 503 with Retry-After at once."""
    release, arrived = threading.Event(), []
    with LiveServer(_slow_node(release, arrived)) as node, \
            LiveServer(create_router(RouterSettings(nodes=[node.url], max_inflight=1))) as router:
        with concurrent.futures.ThreadPoolExecutor(3) as pool:
            first = pool.submit(_post, router.url, b"x")
            deadline = time.monotonic() + 20
            while not arrived and time.monotonic() < deadline:
                time.sleep(0.01)
            later = [pool.submit(_post, router.url, b"x") for _ in range(2)]
            done, _ = concurrent.futures.wait(later, timeout=20, return_when=concurrent.futures.FIRST_COMPLETED)
            shed = done.pop().result()  # whichever came second: the other one is waiting for the slot
            assert shed.status_code == 503 and shed.headers["Retry-After"] == "1"
            assert "MAX_INFLIGHT" in shed.json()["detail"]
            release.set()
            assert first.result().status_code == 200
            assert sorted(f.result().status_code for f in later) == [200, 503]
        assert len(arrived) == 2
