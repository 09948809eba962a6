"""Partial views (model.visibility, model.pipeline.rescore_visible): the sectors a scan saw turn with it, packed
occupancy round-trips, embedding a tile's occupancy is embedding the tile, and the pipeline re-orders the first
rows of a partial view's shortlist by what they hold where the scan looked, and nothing else."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from model.embed import Embedder
from model.network.config import NetworkConfig, get_config
from model.network.model import build_network
from model.network.polar import PolarConfig
from model.pipeline import RERANK_NONE, InMemoryDatabase, LocalizeParameterError, Pipeline, Query, QueryConfig
from model.preprocess import rotate_z
from model.visibility import PackedOccupancy, pack, packed_bytes, tile_masks, unpack, visible_sectors

GRID = PolarConfig(rings=8, sectors=16, heights_m=(1.0, 5.0), channels=(4, 8, 8))


def _sector_points(sectors: list[int], n_sectors: int, seed: int = 0, per: int = 30) -> np.ndarray:
    """``(len(sectors) * per, 3)`` points inside the given sectors, clear of their edges, 2-8 m up."""
    rng = np.random.default_rng(seed)
    az = np.concatenate([(s + rng.uniform(0.2, 0.8, per)) * 2 * math.pi / n_sectors for s in sectors])
    r = rng.uniform(0.1, 0.95, len(az))
    return np.column_stack([r * np.cos(az), r * np.sin(az), rng.uniform(0.04, 0.16, len(az))]).astype(np.float32)


def test_the_sectors_seen_turn_with_the_scan() -> None:
    """The query turned by ``2 pi r / R`` fills the sectors :func:`tile_masks` gives for rotation r (no dilation);
    dilation adds one sector each side, around the circle."""
    pts = _sector_points([0, 1, 2, 63], 64)
    seen = visible_sectors(pts, 64)
    assert seen.sum() == 4 and seen[[0, 1, 2, 63]].all()
    for r in (1, 5, 15):
        turned = rotate_z(pts, 2 * math.pi * r / 16, np.random.default_rng(0))
        np.testing.assert_array_equal(tile_masks(seen, np.array([r]), 16, dilate=0)[0], visible_sectors(turned, 64))
    grown = tile_masks(seen, np.array([0]), 16, dilate=1)[0]
    assert grown.sum() == 6 and grown[[62, 3]].all()
    with pytest.raises(ValueError, match="whole sectors"):
        tile_masks(seen, np.array([0]), 24)
    assert not visible_sectors(np.array([[1.2, 0.0, 0.1]], np.float32), 64).any()  # outside the disc: unseen


def test_pack_round_trip() -> None:
    occ = np.random.default_rng(0).random((5, 2, 8, 16)) < 0.3
    bits = pack(occ)
    assert bits.shape == (5, packed_bytes((8, 16, (1.0, 5.0)))) == (5, 32) and bits.dtype == np.uint8
    np.testing.assert_array_equal(unpack(bits, (2, 8, 16)), occ)
    packed = PackedOccupancy(bits, (8, 16, (1.0, 5.0)))
    np.testing.assert_array_equal(packed.unpacked(np.array([3, 1])), occ[[3, 1]])
    np.testing.assert_array_equal(packed.take(np.array([4, 0])).bits, bits[[4, 0]])
    joined = PackedOccupancy.joined([packed.take(np.array([0])), packed.take(np.array([1, 2]))])
    assert joined is not None and np.array_equal(joined.bits, bits[:3])
    assert PackedOccupancy.joined([packed, None]) is None and PackedOccupancy.joined([]) is None
    assert PackedOccupancy.joined([packed, PackedOccupancy(bits, (8, 16, (2.0, 5.0)))]) is None


def _polar_embedder(**grid: object) -> Embedder:
    cfg = dataclasses.replace(get_config("polar"), name="p", descriptor_dim=12, polar=dataclasses.replace(GRID, **grid))
    torch.manual_seed(0)
    return Embedder(build_network(cfg), cfg, "p", device="cpu")


def _ensemble_embedder() -> Embedder:
    members = tuple(dataclasses.replace(get_config("polar"), name=n, descriptor_dim=12,
                                        polar=dataclasses.replace(GRID, **g))
                    for n, g in (("a", {}), ("b", {"sector_pooling": "none"})))
    cfg = NetworkConfig(name="ens", octree_depth=0, full_depth=0, stem_channels=(), stages=(), feature_depths=(),
                        descriptor_dim=8, members=members)
    torch.manual_seed(0)
    net = build_network(cfg).eval()
    with torch.no_grad():
        net.projection.copy_(torch.linalg.qr(torch.randn(24, 8))[0].T)
    return Embedder(net, cfg, "ens", device="cpu")


@pytest.mark.parametrize("make", [_polar_embedder, _ensemble_embedder])
def test_embedding_the_occupancy_is_embedding_the_cloud(make: object) -> None:
    emb = make()  # type: ignore[operator]
    pts = np.stack([np.resize(_sector_points(list(range(s, s + 9)), 16, seed=s), (512, 3)) for s in range(3)])
    occ = emb.occupancy(pts)
    assert emb.grid == (8, 16, (1.0, 5.0)) and occ.shape == (3, 2, 8, 16) and occ.dtype == bool
    np.testing.assert_allclose(emb.embed_occupancy(occ), emb.embed(pts), atol=1e-6)
    with pytest.raises(ValueError, match="not on the grid"):
        emb.embed_occupancy(occ[:, :, :4])


def test_an_embedder_without_a_polar_grid_has_no_occupancy() -> None:
    cfg = get_config("tiny")
    emb = Embedder(build_network(cfg), cfg, "tiny", device="cpu")
    assert emb.grid is None
    with pytest.raises(ValueError, match="reads no polar occupancy"):
        emb.occupancy(np.zeros((1, 16, 3), np.float32))


class FlatEmbedder:
    """A stand-in that reads a polar grid of 2 rings x 16 sectors, one height: the descriptor is the occupancy
    itself, flattened and L2-normalised, so cosines count shared cells (and turn with the heading)."""

    grid = (2, 16, (1.0,))
    query_rotations = 4

    def embed_occupancy(self, occupancy: np.ndarray) -> np.ndarray:
        x = np.asarray(occupancy, np.float32).reshape(len(occupancy), -1)
        return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def _cells(pairs: list[tuple[int, int]]) -> np.ndarray:
    occ = np.zeros((1, 2, 16), bool)
    for ring, sector in pairs:
        occ[0, ring, sector] = True
    return occ


def _partial_view_world() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A query that saw sectors 0-5 (6 of 16), its 4 rotations' descriptors, and 3 tiles: 0 holds two thirds of
    what the query saw and nothing else, 1 all of it and almost as much again in sectors 8-13 (outside the dilated
    view), 2 something else. Returns (query points (N, 3), turns (1, 4, 32), occupancy (3, 1, 2, 16))."""
    seen = [(ring, s) for ring in (0, 1) for s in range(6)]
    query = _cells(seen)
    clutter = [(0, s) for s in range(8, 14)] + [(1, s) for s in range(9, 13)]
    tiles = np.stack([_cells(seen[:8]), _cells(seen + clutter), _cells([(0, 7), (1, 14), (1, 15)])])
    turns = FlatEmbedder().embed_occupancy(np.stack([np.roll(query, 4 * r, axis=-1) for r in range(4)]))[None]
    return _sector_points(list(range(6)), 16), turns, tiles


def _run(db: InMemoryDatabase, points: np.ndarray, turns: np.ndarray, **config: object) -> tuple[list[int], list[float]]:
    pipe = Pipeline(db, FlatEmbedder(), config=QueryConfig(top_k=3, shortlist=3, rerank=RERANK_NONE, verify=False))
    [(cand, _)] = pipe.locate(turns, pipe.resolve(**config), queries=[Query(xyz=points, points=points)])
    order = cand.order()
    return cand.rows[order].tolist(), cand.distance[order].tolist()


def test_a_partial_view_is_scored_on_what_it_saw() -> None:
    points, turns, occupancy = _partial_view_world()
    fd = FlatEmbedder().embed_occupancy(occupancy)
    db, plain = InMemoryDatabase(fd, occupancy=occupancy), InMemoryDatabase(fd)
    cosine_rows, cosine_dist = _run(plain, points, turns)
    assert cosine_rows == [0, 1, 2]  # by cosine, the tile with less of the view but nothing else comes first
    rows, dist = _run(db, points, turns)
    assert rows == [1, 0, 2]  # masked to the query's sectors, tile 1 is the view itself
    assert dist == cosine_dist  # the ranks keep their distances: the estimate's confidence reads the same scale
    assert _run(db, points, turns, visibility_coverage=0.3)[0] == [0, 1, 2]  # 6/16 sectors is not below 0.3
    assert _run(db, points, turns, visibility_coverage=0.0)[0] == [0, 1, 2]  # off
    assert _run(db, points, turns, visibility_top=1)[0] == [0, 1, 2]  # only the first row: nothing to re-order
    full = _sector_points(list(range(16)), 16)
    assert _run(db, full, turns)[0] == [0, 1, 2]  # a full view keeps its cosine order
    outside = np.array([[0.9, 0.9, 0.1], [-0.95, 0.8, 0.1]], np.float32)  # corners: no point inside the disc
    assert _run(db, outside, turns)[0] == [0, 1, 2]
    assert _run(db, points, turns[:, :3])[0] == [0, 1, 2]  # 3 rotations do not turn 16 sectors by whole sectors
    invariant = FlatEmbedder()
    invariant.query_rotations = 1  # a heading-invariant network's rotations say nothing of how a tile lies
    pipe = Pipeline(db, invariant, config=QueryConfig(top_k=3, shortlist=3, rerank=RERANK_NONE, verify=False))
    [(cand, _)] = pipe.locate(turns, pipe.resolve(), queries=[Query(xyz=points, points=points)])
    assert cand.rows[cand.order()].tolist() == [0, 1, 2]
    with pytest.raises(LocalizeParameterError, match="visibility_coverage"):
        Pipeline(db, FlatEmbedder()).resolve(visibility_coverage=1.5)
    with pytest.raises(LocalizeParameterError, match="visibility_top"):
        Pipeline(db, FlatEmbedder()).resolve(visibility_top=0)
    with pytest.raises(ValueError, match="occupancy of 2 tiles"):
        InMemoryDatabase(fd, occupancy=occupancy[:2])


def test_a_store_re_orders_as_the_in_memory_database(tmp_path: object) -> None:
    """The same partial view against a store indexed with its tiles' occupancy (the service's database) and against
    an in-memory database (the eval's): the same shortlist order, which the stage changed."""
    from pathlib import Path

    from indexer.localizer import StoreDatabase
    from indexer.store import ModelInfo, Store, TileRecord, build_store
    from indexer.tiling import faiss_id, grid_center, tile_id
    from model.pipeline import embed_query

    emb = _ensemble_embedder()
    rng = np.random.default_rng(0)
    tiles = np.stack([np.resize(_sector_points(list(range(16)), 16, seed=s, per=40), (640, 3))
                      for s in range(24)]).astype(np.float32)
    tiles[:, :, 2] = rng.uniform(0.0, 0.3, tiles.shape[:2])
    desc = emb.embed(tiles)
    recs = []
    for k in range(len(tiles)):
        i, j = 37000 + k % 6, 298000 + k // 6
        e, n = grid_center(i, j, 19.0)
        recs.append(TileRecord(tile_id=tile_id("t", "11N", e, n), faiss_id=faiss_id(i, j, 32611), easting=e, northing=n,
                               footprint_utm=(e - 50, n - 50, e + 50, n + 50), n_points=640, n_nonground=640))
    path = build_store(Path(str(tmp_path)) / "store", descriptors=desc, tiles=recs,
                       model=ModelInfo(name="ens", config={}, sha256="cd" * 32, dim=8), city="t", utm_epsg=32611,
                       tile_size=100.0, stride=19.0, min_points=1, occupancy=PackedOccupancy.of(emb, tiles))
    view = tiles[5][np.isin(np.floor(np.arctan2(tiles[5, :, 1], tiles[5, :, 0]) * 16 / (2 * math.pi)) % 16,
                            [0, 1, 2, 3])]
    view = rotate_z(np.resize(view, (640, 3)), 2 * math.pi * 3 / 8, np.random.default_rng(1))
    turns = embed_query(emb, view[None])
    assert turns.shape == (1, 8, 8)
    config = QueryConfig(top_k=10, shortlist=10, rerank=RERANK_NONE, verify=False)
    with Store.open(path) as store:
        answers = []
        for db in (StoreDatabase(store), InMemoryDatabase(store.descriptors[:] / np.linalg.norm(
                store.descriptors[:], axis=1, keepdims=True), occupancy=store.occupancy.unpacked(np.arange(len(store))))):
            for coverage in (0.4, 0.0):
                pipe, timing = Pipeline(db, emb, config=config), {}
                [(cand, _)] = pipe.locate(turns, pipe.resolve(visibility_coverage=coverage), timing=timing,
                                          queries=[Query(xyz=view, points=view)])
                answers.append(cand.rows[cand.order()].tolist())
                assert ("visibility" in timing) == (coverage > 0)
    assert answers[0] == answers[2] and answers[1] == answers[3] and answers[0] != answers[1]


def test_the_service_setting_reaches_the_pipeline(tmp_path: object, monkeypatch: pytest.MonkeyPatch) -> None:
    """``AGLOC_VISIBILITY_COVERAGE`` (0 = off) is the service's default threshold; out of 0..1 it is refused."""
    from pathlib import Path

    from pydantic import ValidationError
    from service_fixtures import build_test_store, make_world

    from service.app import load_resources
    from service.settings import ServiceSettings

    store = build_test_store(Path(str(tmp_path)) / "store", make_world(120.0, n_buildings=8, seed=3))
    monkeypatch.setenv("AGLOC_VISIBILITY_COVERAGE", "0")
    settings = ServiceSettings(store=str(store))
    assert settings.visibility_coverage == 0.0
    res = load_resources(settings)
    try:
        assert res.localizer.pipeline.config.visibility_coverage == 0.0
    finally:
        res.close()
    monkeypatch.delenv("AGLOC_VISIBILITY_COVERAGE")
    assert ServiceSettings().visibility_coverage == QueryConfig.visibility_coverage == 0.4
    with pytest.raises(ValidationError):
        ServiceSettings(visibility_coverage=1.5)


def test_the_service_scores_a_partial_view(tmp_path: object, monkeypatch: pytest.MonkeyPatch) -> None:
    """Through uvicorn with the default model: a scan cut to a 120° cone (towards most of its buildings) is a partial
    view, whose matches the stage re-orders (the same scan with ``AGLOC_VISIBILITY_COVERAGE=0`` answers in its cosine
    order); a whole scan is not."""
    from pathlib import Path

    import httpx
    from service_fixtures import (
        LiveServer,
        build_test_store,
        ground_scan,
        make_world,
        ply_bytes,
        tile_centers,
    )

    from model.contract import DEFAULT_MODEL
    from service.app import create_app
    from service.settings import ServiceSettings

    world = make_world(220.0, n_buildings=30, seed=7)
    store = build_test_store(Path(str(tmp_path)) / "store", world, Embedder.load(DEFAULT_MODEL, device="cpu"))
    e, n = (float(v) for v in tile_centers(world)[12])
    scan = ground_scan(world, e, n)
    azimuth = np.arctan2(scan[:, 1], scan[:, 0])
    above = np.histogram(azimuth[scan[:, 2] > -1.0], bins=12, range=(-math.pi, math.pi))[0]
    towards = -math.pi + (np.argmax(above) + 0.5) * math.pi / 6
    cone = scan[np.abs(np.angle(np.exp(1j * (azimuth - towards)))) < math.radians(60)]

    def answers(coverage: float) -> list[tuple[list[str], dict[str, float]]]:
        monkeypatch.setenv("AGLOC_VISIBILITY_COVERAGE", str(coverage))
        app = create_app(ServiceSettings(store=str(store), parse_sandbox=False))
        out = []
        with LiveServer(app) as srv, httpx.Client(base_url=srv.url, timeout=120) as client:
            for cloud in (cone, scan):
                r = client.post("/localize", params={"verify": "false", "top_k": 10},
                                files={"file": ("scan.ply", ply_bytes(cloud))})
                assert r.status_code == 200, r.text
                out.append(([m["tile_id"] for m in r.json()["matches"]], r.json()["timing_ms"]))
        return out

    (cone_on, timing), (whole_on, _) = answers(0.4)
    (cone_off, _), (whole_off, _) = answers(0.0)
    assert "visibility" in timing and cone_on != cone_off and whole_on == whole_off
