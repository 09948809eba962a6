"""The map endpoints (:mod:`service.maps`) over HTTP on a live server: TileJSON, PNG tiles from the store's
rasters (opaque inside, transparent outside, 404/422 for tiles that do not exist, the LRU cache), the page and
its static files without a key, and ``/localize?scan_points=`` drawing the scan at its pose."""

from __future__ import annotations

import io
import math
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest
from PIL import Image
from service_fixtures import LiveServer, ground_scan, ply_bytes, shared_raster_world_and_store, tile_centers

from indexer.crs import lonlat_to_utm
from service.app import Resources, create_app
from service.maps import (
    SUN_ALTITUDE_DEG,
    TILE_PX,
    ground_pixel_m,
    hillshade,
    shade_buffer_px,
    smooth_surface,
    tile_latitude,
)
from service.settings import ServiceSettings

KEY = "map-key"


def _xyz_tile(lon: float, lat: float, z: int) -> tuple[int, int]:
    """The XYZ tile (x, y) holding (lon, lat) at zoom z."""
    n = 2**z
    x = int((lon + 180.0) / 360.0 * n)
    y = int((1.0 - math.asinh(math.tan(math.radians(lat))) / math.pi) / 2.0 * n)
    return x, y


@pytest.fixture(scope="module")
def server(raster_resources: Resources) -> Iterator[LiveServer]:
    with LiveServer(create_app(ServiceSettings(api_keys=KEY), resources=raster_resources)) as srv:
        yield srv


@pytest.fixture(scope="module")
def client(server: LiveServer) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, timeout=60, headers={"X-API-Key": KEY}) as c:
        yield c


@pytest.fixture(scope="module")
def tilejson(client: httpx.Client) -> dict[str, Any]:
    r = client.get("/maps/tilejson.json")
    assert r.status_code == 200, r.text
    return r.json()


def test_tilejson_describes_the_store_layer(tilejson: dict[str, Any], server: LiveServer) -> None:
    assert tilejson["tilejson"] == "3.0.0" and tilejson["tiles"] == [f"{server.url}/maps/{{z}}/{{x}}/{{y}}.png"]
    w, s, e, n = tilejson["bounds"]
    lon, lat, zoom = tilejson["center"]
    assert w < lon < e and s < lat < n and 0 <= tilejson["minzoom"] < zoom <= tilejson["maxzoom"] <= 24
    assert (e - w) < 0.01 and (n - s) < 0.01  # the 256 m raster grid of the 200 m world, not the globe


def test_tiles_are_opaque_inside_transparent_outside_and_cached(
        client: httpx.Client, tilejson: dict[str, Any], server: LiveServer) -> None:
    lon, lat, zoom = tilejson["center"]
    x, y = _xyz_tile(lon, lat, zoom)
    r = client.get(f"/maps/{zoom}/{x}/{y}.png")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    img = np.asarray(Image.open(io.BytesIO(r.content)).convert("RGBA"))
    assert img.shape == (TILE_PX, TILE_PX, 4)
    assert (img[..., 3] == 255).mean() > 0.9  # the world's middle: data everywhere
    assert img[..., :3].std() > 5  # buildings and ground differ
    renderer = server.server.config.app.state.map_renderer[1]
    hits = renderer.cache_info().hits
    assert client.get(f"/maps/{zoom}/{x}/{y}.png").content == r.content
    assert renderer.cache_info().hits == hits + 1
    far = client.get(f"/maps/{zoom}/0/0.png")  # the north-west corner of the world
    assert far.status_code == 200
    assert (np.asarray(Image.open(io.BytesIO(far.content)).convert("RGBA"))[..., 3] == 0).all()
    low = client.get("/maps/3/1/2.png")  # a low zoom tile holding the city: still rendered
    assert low.status_code == 200 and low.headers["content-type"] == "image/png"


@pytest.mark.parametrize(("path", "status"), [
    ("/maps/3/8/0.png", 404), ("/maps/3/0/8.png", 404), ("/maps/25/0/0.png", 422), ("/maps/-1/0/0.png", 422),
    ("/maps/a/0/0.png", 422), ("/maps/0/0/0.jpg", 404),
])
def test_tiles_that_do_not_exist(client: httpx.Client, path: str, status: int) -> None:
    r = client.get(path)
    assert r.status_code == status and r.json()["detail"]
    if status == 404 and path.endswith(".png"):
        assert "0 .. 7 at zoom 3" in r.json()["detail"]


def test_maps_need_the_key_but_the_page_does_not(server: LiveServer) -> None:
    with httpx.Client(base_url=server.url, timeout=30) as anon:
        assert anon.get("/maps/tilejson.json").status_code == 401
        assert anon.get("/maps/0/0/0.png").status_code == 401
        page = anon.get("/")
        assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
        for src in ("static/leaflet/leaflet.js", "static/leaflet/leaflet.css", "static/agloc/map.js"):
            assert src in page.text
            assert anon.get(f"/{src}").status_code == 200
        assert anon.get("/static/leaflet/leaflet.js").headers["content-type"].startswith("text/javascript")
        for bad in ("/static/agloc/index.html", "/static/../maps.py", "/static/leaflet/../../maps.py", "/static/"):
            assert anon.get(bad).status_code in (401, 404)


def test_a_store_without_rasters_has_no_map(shared_resources: Resources) -> None:
    with LiveServer(create_app(ServiceSettings(), resources=shared_resources)) as srv, \
            httpx.Client(base_url=srv.url, timeout=30) as c:
        for path in ("/maps/tilejson.json", "/maps/18/0/0.png"):
            r = c.get(path)
            assert r.status_code == 404 and "no raster layer" in r.json()["detail"]
        assert c.get("/").status_code == 200


def test_pose_points_put_the_scan_on_the_buildings(client: httpx.Client) -> None:
    """A scan turned by 35°: its structure points, placed at the answered pose, lie on the world's walls."""
    from scipy.spatial import cKDTree

    world, _ = shared_raster_world_and_store()
    e, n = tile_centers(world)[12]
    scan = ply_bytes(ground_scan(world, e, n, yaw_rad=math.radians(35.0)))
    r = client.post("/localize", params={"top_k": 3, "scan_points": 500}, files={"file": ("s.ply", scan)})
    assert r.status_code == 200, r.text
    out = r.json()
    pose = out["pose"]
    assert abs(pose["heading_deg"] - 55.0) < 1.0 and math.hypot(pose["easting"] - e, pose["northing"] - n) < 1.5
    pts = np.array(out["pose_points"])
    assert 100 < len(pts) <= 500
    pe, pn = lonlat_to_utm(pts[:, 0], pts[:, 1], pose["epsg"])
    assert np.hypot(pe - pose["easting"], pn - pose["northing"]).max() < 61.0
    walls = world.xyz[(world.classification == 6) & (world.xyz[:, 2] > 1.5)]
    dist, _ = cKDTree(walls[:, :2]).query(np.column_stack([pe, pn]))
    assert np.median(dist) < 0.5 and (dist < 1.5).mean() > 0.9
    plain = client.post("/localize", params={"top_k": 3}, files={"file": ("s.ply", scan)}).json()
    assert plain.get("pose_points") is None and plain["pose"] == pose
    batch = client.post("/localize/batch", params={"top_k": 3, "scan_points": 50},
                        files=[("files", ("a.ply", scan)), ("files", ("b.ply", scan))])
    assert batch.status_code == 200 and [len(x["pose_points"]) for x in batch.json()["results"]] == [50, 50]
    assert client.post("/localize", params={"scan_points": 2001}, files={"file": ("s.ply", scan)}).status_code == 422


def test_hillshade_and_tile_geometry() -> None:
    assert tile_latitude(0.0, 0) == pytest.approx(85.0511, abs=1e-4) and tile_latitude(1.0, 1) == pytest.approx(0.0)
    assert ground_pixel_m(2**17, 18) == pytest.approx(2 * math.pi * 6378137.0 / (256 * 2**18), rel=1e-6)
    flat = hillshade(np.zeros((10, 10), np.float32), 1.0)
    assert flat.shape == (8, 8) and np.allclose(flat, math.sin(math.radians(SUN_ALTITUDE_DEG)))
    rows, cols = np.mgrid[0:10, 0:10].astype(np.float32)
    towards_sun = hillshade(rows + cols, 1.0)  # rises to the south-east: faces the north-west sun (row 0 north)
    away = hillshade(-(rows + cols), 1.0)
    assert (towards_sun > flat).all() and (away < flat).all()
    holed = np.zeros((10, 10), np.float32)
    holed[4, 4] = np.nan
    assert np.isfinite(hillshade(holed, 1.0)).all()


def test_smoothing_takes_the_height_quantum_out_of_the_shade() -> None:
    """A 2 % slope stored on the rasters' 1/8 m quantum is a staircase: shaded as it is, every step is a line
    (the shade jumps where the step is); smoothed first (:func:`smooth_surface`) the jumps become a ripple of
    well under half their size around the true slope's shade. NaN cells stay NaN and the result has the
    one-cell border :func:`hillshade` takes."""
    pixel_m, buf, n = 0.5, shade_buffer_px(0.5), 64
    cols = np.arange(n + 2 * buf, dtype=np.float32)[None, :].repeat(n + 2 * buf, 0)
    stairs = np.round(0.02 * pixel_m * cols / 0.125) * 0.125
    raw = hillshade(stairs[buf - 1 : buf + n + 1, buf - 1 : buf + n + 1], pixel_m)
    smooth_in = smooth_surface(stairs, pixel_m, buf)
    assert smooth_in.shape == (n + 2, n + 2)
    smooth = hillshade(smooth_in, pixel_m)
    true = hillshade(0.02 * pixel_m * cols[: n + 2, : n + 2], pixel_m)
    assert np.ptp(raw) > 0.05 and np.ptp(smooth) < 0.45 * np.ptp(raw)  # a line at each step; a soft ripple
    assert abs(float(smooth.mean()) - float(true.mean())) < 0.005
    holed = stairs.copy()
    holed[buf + 10, buf + 10] = np.nan
    assert np.isnan(smooth_surface(holed, pixel_m, buf)[11, 11])


def test_schemathesis_map_operations_on_a_store_with_rasters(server: LiveServer) -> None:
    """The map operations against the store with rasters (test_service's run covers a store without): no 5xx,
    answers as documented."""
    import schemathesis
    from hypothesis import HealthCheck, given, settings
    from schemathesis.checks import not_a_server_error, response_schema_conformance, status_code_conformance

    schema = schemathesis.openapi.from_dict(create_app(ServiceSettings()).openapi())
    checks = [not_a_server_error, status_code_conformance, response_schema_conformance]
    ops = [r.ok() for r in schema.get_all_operations() if r.ok().path.startswith("/maps/")]
    assert len(ops) == 2
    for op in ops:
        @settings(max_examples=15, deadline=None, database=None, derandomize=True,
                  suppress_health_check=list(HealthCheck))
        @given(case=op.as_strategy())
        def run(case: Any) -> None:
            case.call_and_validate(base_url=server.url, checks=checks, headers={"X-API-Key": KEY}, timeout=30)

        run()
