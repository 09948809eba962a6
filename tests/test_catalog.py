"""The sharded store (indexer.catalog): catalog build and split, routing with and without a prior, the same
answers as the single store, and `agloc serve CATALOG` through uvicorn."""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import replace
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from service_fixtures import (
    ORIGIN_E,
    ORIGIN_N,
    LiveServer,
    build_test_store,
    ground_scan,
    make_world,
    ply_bytes,
    tile_centers,
)

from indexer.catalog import COLLECTION, Catalog, CatalogError, build_catalog, read_collection, split_store
from indexer.crs import utm_to_lonlat
from indexer.io import PointCloud
from indexer.localizer import GeoPrior, Localizer
from indexer.store import Store, verify_store
from model.files import sha256_file
from model.handcrafted import HandcraftedEmbedder
from service.app import create_app
from service.cli import main as cli_main
from service.settings import ServiceSettings

EPSG = 32611


@pytest.fixture(scope="module")
def city(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A 260 m world (81 tiles, with rasters), its store, that store split west / east into a catalog of 2 shards
    (per-shard ER graphs) and a second catalog over the same shards with the global graph."""
    root = tmp_path_factory.mktemp("catalog")
    world = make_world(260.0, n_buildings=45, seed=5)
    whole = build_test_store(root / "whole", world, calibration={"radius_m_90": 42.0}, rasters=True)
    c = tile_centers(world)
    mid = (float(np.median(np.unique(c[:, 0]))) + 1.0, float(np.median(np.unique(c[:, 1]))) + 1.0)
    cat = split_store(whole, root / "cat", block_m=1000.0, origin=(mid[0] - 1000.0, mid[1] - 500.0))
    catg = build_catalog(root / "catg", [s.path for s in read_collection(cat)[1]], graph="global")
    return {"root": root, "world": world, "whole": whole, "cat": cat, "catg": catg, "mid": mid}


@pytest.fixture(scope="module")
def opened(city: dict[str, Any]) -> Any:
    emb = HandcraftedEmbedder()
    store, cat, catg = Store.open(city["whole"]), Catalog.open(city["cat"]), Catalog.open(city["catg"])
    yield store, cat, Localizer(store, emb), Localizer(cat, emb), Localizer(catg, emb)
    for db in (store, cat, catg):
        db.close()


def _cloud(world: Any, e: float, n: float) -> PointCloud:
    return PointCloud(xyz=ground_scan(world, e, n))


def _lonlat(e: float, n: float) -> tuple[float, float]:
    lon, lat = utm_to_lonlat(np.array([e]), np.array([n]), EPSG)
    return float(lon[0]), float(lat[0])


def test_split_writes_a_stac_collection_of_shard_stores(city: dict[str, Any]) -> None:
    coll = json.loads((city["cat"] / COLLECTION).read_text())
    assert coll["type"] == "Collection" and coll["agloc:format"] == "agloc-catalog"
    _, shards = read_collection(city["cat"])
    assert len(shards) == 2
    with Store.open(city["whole"]) as whole:
        assert coll["agloc:tiles"] == sum(s.tiles for s in shards) == len(whole)
    assert len(coll["extent"]["spatial"]["bbox"]) == 3  # the union, then one per shard
    for s in shards:
        item = json.loads((city["cat"] / "items" / f"{s.shard_id}.json").read_text())
        assert not Path(item["assets"]["store"]["href"]).is_absolute()
        assert item["properties"]["proj:code"] == f"EPSG:{EPSG}" and len(item["properties"]["proj:bbox"]) == 4
        assert s.manifest_sha256 == sha256_file(s.path / "manifest.json")
        assert verify_store(s.path).ok
        w, so, e, n = s.bbox_wgs84
        assert w < e and so < n


def test_cli_build_and_refusals(city: dict[str, Any], tmp_path: Path, capsys: Any) -> None:
    _, shards = read_collection(city["cat"])
    out = tmp_path / "again"
    assert cli_main(["catalog", "build", str(out), *[str(s.path) for s in shards]]) == 0
    assert "2 shards" in capsys.readouterr().out
    with Catalog.open(out) as cat:
        assert len(cat) == sum(s.tiles for s in shards) and cat.graph_kind == "shards"
    # a changed global graph file is refused
    gcopy = build_catalog(tmp_path / "gcopy", [s.path for s in shards], graph="global")
    with Catalog.open(gcopy) as cat:
        assert cat.graph_kind == "global" and cat.graph.n_rows == len(cat)
    g = gcopy / "graph" / "sims.npy"
    g.write_bytes(g.read_bytes()[:-4] + b"\0\0\0\0")
    with pytest.raises(CatalogError, match="sims.npy"):
        Catalog.open(gcopy)
    # a shard that overlaps another (the whole store holds every shard's tiles)
    with pytest.raises(CatalogError, match="both hold tile"):
        build_catalog(tmp_path / "bad", [city["whole"], shards[0].path])
    assert cli_main(["catalog", "build", str(tmp_path / "bad2"), str(city["whole"]), str(shards[1].path)]) == 2
    # a shard changed after the catalog was written is refused
    copy = tmp_path / "copy"
    shutil.copytree(city["cat"], copy)
    mp = copy / "shards" / shards[0].path.name / "manifest.json"
    mp.write_text(mp.read_text() + " ")
    with pytest.raises(CatalogError, match="differs from the one the catalog was built"):
        Catalog.open(copy)


def test_search_merges_to_the_single_store_answer(opened: Any) -> None:
    store, cat, *_ = opened
    rng = np.random.default_rng(0)
    q = np.asarray(store.descriptors[rng.choice(len(store), 6, replace=False)], np.float32)
    q = q + 0.05 * rng.standard_normal(q.shape).astype(np.float32)
    d1, r1 = store.search(q, 20)
    d2, r2 = cat.search(q, 20)
    np.testing.assert_allclose(d1, d2, atol=1e-6)
    ids = lambda db, rows: [t.tile_id for t in db.tiles_by_rows(rows)]  # noqa: E731
    for a, b, da in zip(r1, r2, d1, strict=True):
        # equal distances may swap places (rows differ between the two); compare the id sets per distance
        assert sorted(zip(np.round(da, 5), ids(store, a), strict=True)) == \
            sorted(zip(np.round(da, 5), ids(cat, b), strict=True))


def test_routing_with_and_without_prior(city: dict[str, Any], opened: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    store, cat, _, loc, _ = opened
    calls: list[int] = []
    for i, st in enumerate(cat.stores):
        orig = st.search
        monkeypatch.setattr(st, "search", lambda *a, _o=orig, _i=i, **k: (calls.append(_i), _o(*a, **k))[1])
    c = tile_centers(city["world"])
    e, n = float(c[:, 0].min()), float(c[:, 1].min())  # the south-west corner tile: one shard
    lon, lat = _lonlat(e, n)
    near = cat.shards_near(lon, lat, 10.0)
    assert len(near) == 1
    ids = lambda db, rows: {t.tile_id for t in db.tiles_by_rows(rows)}  # noqa: E731
    assert ids(cat, cat.rows_within(lon, lat, 60.0)) == ids(store, store.rows_within(lon, lat, 60.0))
    cloud = _cloud(city["world"], e, n)
    res = loc.localize(cloud, prior=GeoPrior(lat=lat, lon=lon, radius_m=10.0), verify=False)
    assert set(calls) == set(near) and res.matches
    calls.clear()
    loc.localize(cloud, verify=False)
    assert set(calls) == {0, 1}
    mid_lon, mid_lat = _lonlat(*city["mid"])
    assert len(cat.shards_near(mid_lon, mid_lat, 30.0)) == 2


def _right(matches: list[Any], e: float, n: float) -> bool:
    """A match within half a stride of the scan is among ``matches``."""
    return any(np.hypot(m.easting - e, m.northing - n) < 10.0 for m in matches)


def test_same_answers_as_the_single_store(city: dict[str, Any], opened: Any) -> None:
    """A scan at every third tile. Cosine order: the same tiles and distances. ER over the global graph: the same tiles and
    distances. ER over per-shard graphs (the documented approximation, indexer.catalog): the share of scans with
    the right tile in the top 5 within 20 points of the single store's (measured: 16 of 27 scans against 20).
    Pose: the same place (the rasters' mosaic is the store's cells)."""
    _, _, loc1, loc2, loc3 = opened
    pick = tile_centers(city["world"])[::3] + np.array([4.0, -3.0])
    right = np.zeros(2)
    for e, n in pick:
        cloud = _cloud(city["world"], e, n)
        for loc in (loc2, loc3):
            a = loc1.localize(cloud, rerank="none", verify=False)
            b = loc.localize(cloud, rerank="none", verify=False)
            assert [m.tile_id for m in a.matches] == [m.tile_id for m in b.matches]
            np.testing.assert_allclose([m.distance for m in a.matches], [m.distance for m in b.matches], atol=1e-6)
        a, b, g = (loc.localize(cloud, verify=False, top_k=5) for loc in (loc1, loc2, loc3))
        assert [m.tile_id for m in a.matches] == [m.tile_id for m in g.matches]
        np.testing.assert_allclose([m.distance for m in a.matches], [m.distance for m in g.matches], atol=1e-5)
        right += [_right(a.matches, e, n), _right(b.matches, e, n)]
    assert right[1] >= right[0] - 0.20 * len(pick)
    for e, n in pick[::13]:
        cloud = _cloud(city["world"], e, n)
        a, b = loc1.localize(cloud, top_k=5), loc2.localize(cloud, top_k=5)
        assert a.pose is not None and b.pose is not None
        assert abs(a.pose.easting - b.pose.easting) < 0.01 and abs(a.pose.northing - b.pose.northing) < 0.01


def test_raster_mosaic_equals_the_store(opened: Any) -> None:
    store, cat, *_ = opened
    b = store.rasters.bounds
    for res in (0.5, 3.0):
        w1 = store.raster_window(b, res, "ndsm")
        w2 = cat.raster_window(b, res, "ndsm")
        assert (w1.x_min, w1.y_max, w1.res) == (w2.x_min, w2.y_max, w2.res)
        np.testing.assert_array_equal(w1.values, w2.values)


def test_tiles_and_coverage(opened: Any) -> None:
    store, cat, *_ = opened
    for sh in cat.stores:
        t = sh.tiles_by_rows([0])[0]
        got, ref = cat.tile(t.tile_id), store.tile(t.tile_id)
        assert got is not None and ref is not None
        assert (got.easting, got.northing, got.footprint_utm) == (ref.easting, ref.northing, ref.footprint_utm)
        assert cat.tiles_by_rows([got.row])[0].tile_id == t.tile_id
    assert cat.tile("nowhere-11N-1-2") is None
    box = store.coverage_geojson()["bbox"]
    seen = []
    for off in range(0, len(store) + 10, 10):
        page, total = cat.tiles_in_bbox(*box, limit=10, offset=off)
        seen += [t.tile_id for t in page]
        assert total == len(store)
    assert sorted(seen) == sorted(t.tile_id for t in store.tiles_by_rows(range(len(store))))
    cov = cat.coverage_geojson()
    assert cov["properties"]["tiles"] == len(store) and cov["properties"]["shards"] == 2


def test_serve_a_catalog(city: dict[str, Any]) -> None:
    """`agloc serve CATALOG`'s loader (manifest → model, checksums) behind uvicorn."""
    settings = ServiceSettings(store=city["cat"], parse_sandbox=False)
    c = tile_centers(city["world"])
    e, n = float(c[-1, 0]), float(c[-1, 1])
    lon, lat = _lonlat(e, n)
    body = ply_bytes(ground_scan(city["world"], e, n))
    with LiveServer(create_app(settings)) as srv, httpx.Client(base_url=srv.url, timeout=60) as cl:
        r = cl.get("/readyz")
        assert r.status_code == 200, r.text
        ready = r.json()
        assert len(ready["shards"]) == 2 and sum(s["tiles"] for s in ready["shards"]) == ready["tiles"] == len(c)
        for params in ({"verify": "false"}, {}, {"prior_lat": lat, "prior_lon": lon, "prior_radius_m": 80}):
            r = cl.post("/localize", params=params, files={"file": ("scan.ply", body)})
            assert r.status_code == 200, r.text
            assert r.json()["matches"]
            pose = r.json()["pose"]
            assert (pose is None) == (params.get("verify") == "false")
            if pose is not None:  # registered against the shards' raster mosaic
                assert -1.0 <= pose["score"] <= 1.0 and math.hypot(pose["easting"] - e, pose["northing"] - n) < 2.0
        assert cl.get("/maps/tilejson.json").status_code == 404  # map tiles come from a single store
        tid = r.json()["matches"][0]["tile_id"]
        r = cl.get(f"/tiles/{tid}")
        assert r.status_code == 200 and r.json()["id"] == tid
        assert cl.get("/tiles/nowhere-11N-1-2").status_code == 404
        r = cl.get("/tiles", params={"limit": 1000})
        assert r.json()["numberMatched"] == len(c) == len({f["id"] for f in r.json()["features"]})
        assert cl.get("/coverage").json()["properties"]["tile_count"] == len(c)


# --------------------------------------------------------------------------------------------- two UTM zones


@pytest.fixture(scope="module")
def two_zones(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The 260 m world near the 11N/12N boundary (lon −114.1°) indexed as two shards of one catalog: its western
    tiles in 11N, its eastern part in 12N (the points converted, tiles on the 12N grid, rasters built in 12N),
    and the whole world in 11N with rasters for reference."""
    from indexer.crs import utm_to_utm
    from model.contract import STRIDE_M

    root = tmp_path_factory.mktemp("zones")
    world = make_world(260.0, n_buildings=45, seed=5)
    c = tile_centers(world)
    mid = float(np.quantile(np.unique(c[:, 0]), 0.6))
    west = build_test_store(root / "west", world, rasters=True, centers=c[c[:, 0] <= mid])
    e12, n12 = utm_to_utm(world.xyz[:, 0], world.xyz[:, 1], EPSG, 32612)
    world12 = replace(world, xyz=np.column_stack([e12, n12, world.xyz[:, 2]]))
    g = np.arange(np.floor(e12.min() / STRIDE_M), np.ceil(e12.max() / STRIDE_M) + 1) * STRIDE_M
    h = np.arange(np.floor(n12.min() / STRIDE_M), np.ceil(n12.max() / STRIDE_M) + 1) * STRIDE_M
    cand = np.array([(x, y) for y in h for x in g])
    corners = np.array([(-50.0, -50.0), (50.0, -50.0), (50.0, 50.0), (-50.0, 50.0)])
    keep = []
    for x, y in cand:  # the whole 100 m square inside the world, and the centre east of the 11N shard's part
        ex, ny = utm_to_utm(x + corners[:, 0], y + corners[:, 1], 32612, EPSG)
        (ce,), _ = utm_to_utm([x], [y], 32612, EPSG)
        inside = (ex.min() >= ORIGIN_E and ex.max() <= ORIGIN_E + 260 and ny.min() >= ORIGIN_N
                  and ny.max() <= ORIGIN_N + 260)
        keep.append(inside and ce > mid)
    east = build_test_store(root / "east", world12, rasters=True, epsg=32612, centers=cand[np.array(keep)])
    whole = build_test_store(root / "whole", world, rasters=True)
    cat = build_catalog(root / "cat", [west, east])
    return {"world": world, "cat": cat, "west": west, "east": east, "whole": whole, "mid": mid}


def test_a_catalog_across_two_zones_answers_in_one_frame(two_zones: dict[str, Any]) -> None:
    """Records of the 12N shard come converted into the frame (11N, the zone of most tiles); a prior routes to
    each shard in its own zone; a scan in the 12N part gets its metric pose in 11N, where it was taken."""
    from indexer.crs import utm_to_utm

    world = two_zones["world"]
    with Catalog.open(two_zones["cat"]) as cat, Store.open(two_zones["east"]) as east:
        assert cat.utm_epsg == EPSG and cat.utm_zone == "11N" and len(east) > 0
        assert len(cat.stores[0]) > len(east)
        t12 = max(east.tiles_by_rows(range(len(east))), key=lambda r: r.easting)  # the farthest from 11N
        t = cat.tile(t12.tile_id)
        assert t is not None and "-12N-" in t.tile_id and t.row == len(cat.stores[0]) + t12.row
        (e, ), (n, ) = utm_to_utm([t12.easting], [t12.northing], 32612, EPSG)
        assert math.hypot(t.easting - e, t.northing - n) < 1e-6 and (t.lon, t.lat) == (t12.lon, t12.lat)
        assert t.footprint_utm[0] < t.easting < t.footprint_utm[2]
        assert [r.tile_id for r in cat.tiles_by_rows([t.row])] == [t.tile_id]
        lon, lat = t12.lon, t12.lat
        near = cat.rows_within(lon, lat, 30.0)
        assert t.row in near.tolist()
        assert cat.shards_near(lon, lat, 10.0) == [1]

        loc = Localizer(cat, HandcraftedEmbedder())
        c = tile_centers(world)
        hits = 0
        east_centres = [(x, y) for x, y in c if x > two_zones["mid"] + 19.0][:4]
        for x, y in east_centres:
            res = loc.localize(_cloud(world, x, y), top_k=5)
            assert res.epsg == EPSG
            if res.pose is not None and math.hypot(res.pose.easting - x, res.pose.northing - y) < 2.0:
                hits += 1
        assert hits == len(east_centres)


def test_reprojected_rasters_match_the_native_ones(two_zones: dict[str, Any]) -> None:
    """The 12N shard's nDSM read in 11N (nearest cell) against the same points rasterised in 11N."""
    from indexer.catalog import ReprojectedLayer

    with Store.open(two_zones["east"]) as east, Store.open(two_zones["whole"]) as whole:
        layer = ReprojectedLayer(east.rasters, 32612, EPSG)
        x0 = two_zones["mid"] + 30.0
        box = (x0, ORIGIN_N + 40.0, x0 + 60.0, ORIGIN_N + 220.0)
        # base cells (0.5 m, 40 % of them hold points) and pooled 2 m cells (all but the world's edge hold some)
        for res, filled, agree in ((0.5, 0.25, 0.85), (2.0, 0.98, 0.95)):
            a = layer.window(box, res, "ndsm")
            b = whole.rasters.window(box, res, "ndsm")
            assert (a.x_min, a.y_max, a.values.shape) == (b.x_min, b.y_max, b.values.shape)
            assert abs(np.isfinite(a.values).mean() - np.isfinite(b.values).mean()) < 0.02
            both = np.isfinite(a.values) & np.isfinite(b.values)
            assert both.mean() > filled
            assert (np.abs(a.values[both] - b.values[both]) < 0.5).mean() > agree  # heights within 0.5 m
        assert layer.bounds[0] < x0 and layer.bounds[2] > x0 + 60.0
    from indexer.crs import utm_to_utm

    for size, most_mm in ((200.0, 0.2), (1000.0, 3.0), (4000.0, 50.0)):  # the affine fit against pyproj
        box = (ORIGIN_E, ORIGIN_N, ORIGIN_E + size, ORIGIN_N + size)
        cx, cy = ORIGIN_E + size / 2, ORIGIN_N + size / 2
        fit = layer._affine(box, cx, cy)
        gx, gy = np.meshgrid(np.linspace(box[0], box[2], 60), np.linspace(box[1], box[3], 60))
        u, v = utm_to_utm(gx.ravel(), gy.ravel(), EPSG, 32612)
        du = fit[0, 0] * (gx.ravel() - cx) + fit[0, 1] * (gy.ravel() - cy) + fit[0, 2] - u
        dv = fit[1, 0] * (gx.ravel() - cx) + fit[1, 1] * (gy.ravel() - cy) + fit[1, 2] - v
        assert np.hypot(du, dv).max() * 1000 < most_mm
