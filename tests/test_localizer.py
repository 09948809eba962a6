"""Unit tests of the query pipeline (model.pipeline) through indexer.localizer (no HTTP): parameters, prior,
batch, the database protocol over a store and in memory, the verify slot and the out-of-area test."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from service_fixtures import ground_scan, shared_world_and_store, tile_centers

from indexer.io import PointCloud
from indexer.localizer import Calibration, GeoPrior, LocalizeParameterError, Localizer, StoreDatabase
from indexer.store import Store
from model.errors import TooSparse
from model.handcrafted import HandcraftedEmbedder
from model.pipeline import (
    Candidates,
    InMemoryDatabase,
    Pipeline,
    Query,
    QueryConfig,
    Verification,
    dense_search,
    embed,
    preprocess,
    top_rows,
)


@pytest.fixture(scope="module")
def loc() -> Iterator[tuple[Localizer, Any]]:
    world, path = shared_world_and_store()
    store = Store.open(path)
    yield Localizer(store, HandcraftedEmbedder()), world
    store.close()


def _cloud(world: Any, i: int) -> PointCloud:
    return PointCloud(xyz=ground_scan(world, *tile_centers(world)[i]))


def _desc(lz: Localizer, cloud: PointCloud) -> np.ndarray:
    """(C,) descriptor of a scan through the pipeline's preprocess and embed stages."""
    return embed(lz.embedder, preprocess(Query(xyz=cloud.xyz)).points[None])[0]


def test_check_params(loc: tuple[Localizer, Any]) -> None:
    lz, _ = loc
    assert lz.check_params(10, "er", None) == 8  # the store's default er_k
    assert lz.check_params(10, "none", 16) == 16
    for args in ((0, "er", None), (101, "er", None), (5, "nope", None), (5, "er", 17), (5, "er", 0)):
        with pytest.raises(LocalizeParameterError):
            lz.check_params(*args)
    with pytest.raises(LocalizeParameterError):
        GeoPrior(lat=91, lon=0, radius_m=10)
    with pytest.raises(LocalizeParameterError):
        GeoPrior(lat=50, lon=0, radius_m=0)


def test_none_ranks_are_cosine_order(loc: tuple[Localizer, Any]) -> None:
    lz, world = loc
    res = lz.localize(_cloud(world, 6), top_k=10, rerank="none")
    assert [m.initial_rank for m in res.matches] == list(range(1, 11))
    d = [m.distance for m in res.matches]
    assert d == sorted(d) and d[0] < 1e-3  # the scan at a tile centre is (nearly) that tile
    assert res.estimate is not None and res.estimate.radius_m == 42.0
    assert set(res.timing_ms) == {"preprocess", "embed", "search", "rerank", "estimate", "total"}


def test_er_single_matches_shortlist_reference(loc: tuple[Localizer, Any]) -> None:
    from model.rerank import er_single

    lz, world = loc
    res = lz.localize(_cloud(world, 10), top_k=25, rerank="er", er_k=5)
    desc = _desc(lz, _cloud(world, 10))
    rows = np.arange(len(lz.store))
    ref = er_single(lz.store.graph, lz.store.descriptors, desc, 5, rows)
    by_id = {t.tile_id: float(ref[t.row]) for t in lz.store.tiles_by_rows(rows)}
    assert [m.distance for m in res.matches] == pytest.approx([by_id[m.tile_id] for m in res.matches], abs=1e-6)
    assert res.er_k == 5


def test_prior_restricts_rows(loc: tuple[Localizer, Any]) -> None:
    lz, world = loc
    t = lz.store.tiles_by_rows([12])[0]
    res = lz.localize(_cloud(world, 12), top_k=50, prior=GeoPrior(t.lat, t.lon, 25.0))
    assert 1 <= len(res.matches) <= 9
    assert all(np.hypot(m.easting - t.easting, m.northing - t.northing) <= 25 for m in res.matches)
    empty = lz.localize(_cloud(world, 12), prior=GeoPrior(0.0, 0.0, 10.0))
    assert empty.matches == [] and empty.estimate is None


def test_batch_none_equals_singles(loc: tuple[Localizer, Any]) -> None:
    lz, world = loc
    clouds = [_cloud(world, i) for i in (1, 8, 19)]
    batch = lz.localize_batch(clouds, top_k=5, rerank="none")
    singles = [lz.localize(c, top_k=5, rerank="none") for c in clouds]
    # same answers up to float noise between batched and single embedding (near-ties may swap)
    assert [r.matches[0].tile_id for r in batch] == [r.matches[0].tile_id for r in singles]
    for b, s1 in zip(batch, singles, strict=True):
        assert [m.distance for m in b.matches] == pytest.approx([m.distance for m in s1.matches], abs=1e-5)
    er = lz.localize_batch(clouds, top_k=5)
    assert all(r.rerank == "er" and len(r.matches) == 5 and r.estimate is not None for r in er)
    assert lz.localize_batch([]) == []


def test_default_rerank_is_the_calibrated_one(loc: tuple[Localizer, Any]) -> None:
    lz, world = loc
    cloud = _cloud(world, 3)
    assert lz.default_rerank() == "er" and lz.localize(cloud).rerank == "er"  # no calibration.rerank: ER
    none = Localizer(lz.store, lz.embedder, calibration=Calibration(radius_m_90=30.0, rerank="none"))
    assert none.default_rerank() == "none"
    got, want = none.localize(cloud, verify=False), lz.localize(cloud, rerank="none", verify=False)
    assert got.rerank == "none" and [m.tile_id for m in got.matches] == [m.tile_id for m in want.matches]
    assert none.localize_batch([cloud])[0].rerank == "none" and none.localize(cloud, rerank="er").rerank == "er"
    # a calibrated re-ranker the store cannot run (ER without its graph) falls back to the cosine order
    no_graph = Pipeline(InMemoryDatabase(lz.pipeline.db.normalised, lz.pipeline.db.centers),
                        calibration=Calibration(rerank="er"))
    assert no_graph.available_rerankers()[0] == "none" and no_graph.resolve().rerank == "none"


def test_too_sparse(loc: tuple[Localizer, Any]) -> None:
    lz, world = loc
    few = ground_scan(world, *tile_centers(world)[0], max_points=40)
    with pytest.raises(TooSparse, match="non-ground points"):
        lz.localize(PointCloud(xyz=few))


def test_calibrated_area_test(loc: tuple[Localizer, Any]) -> None:
    from model.estimate import density_ratio

    lz, world = loc
    cloud = _cloud(world, 3)
    free = lz.localize(cloud, rerank="none").estimate
    desc = _desc(lz, cloud)[None]
    cos, rows = lz.store.search(desc, 20)
    ratio = density_ratio(cos[0], rows[0], lz.store.graph.sims, 20)
    assert ratio is not None and ratio > 0
    for limit, flagged in ((ratio * 0.99, True), (ratio * 1.01, False)):
        cal = Calibration(radius_m_90=30.0, max_density_ratio=limit, source="test")
        lzc = Localizer(lz.store, lz.embedder, calibration=cal)
        single, batch = lzc.localize(cloud, rerank="none").estimate, lzc.localize_batch([cloud])[0].estimate
        assert single.radius_m == batch.radius_m == 30.0
        # the batch path computes the same ratio from its own cosine distances
        assert ("outside the indexed area" in single.note) == ("outside the indexed area" in batch.note) == flagged
        if flagged:
            assert single.confidence <= 0.15 and batch.confidence <= 0.15
        else:
            assert single.confidence == free.confidence


def test_in_memory_database_gives_the_store_answers(loc: tuple[Localizer, Any]) -> None:
    lz, world = loc
    store_db = lz.pipeline.db
    mem = InMemoryDatabase(store_db.normalised, store_db.centers, lz.store.graph, default_k=lz.store.default_k)
    descs = np.stack([_desc(lz, _cloud(world, i)) for i in (2, 9, 15)])
    for rerank in ("er", "none", "alpha_qe"):
        cfg = lz.pipeline.resolve(rerank=rerank, shortlist=12)
        a = lz.pipeline.locate(descs, cfg)
        b = Pipeline(mem, calibration=lz.calibration).locate(descs, cfg)
        for (ca, ea), (cb, eb) in zip(a, b, strict=True):
            assert ca.sims is None and cb.sims is not None and len(ca.rows) == 12
            assert ca.rows[ca.order()].tolist() == cb.rows[cb.order()].tolist()
            assert ca.distance[ca.order()] == pytest.approx(cb.distance[cb.order()], abs=1e-5)
            assert ea is not None and eb is not None and ea.xy == pytest.approx(eb.xy)
            assert ea.confidence == pytest.approx(eb.confidence, abs=1e-5)
            assert ca.area_ratio == pytest.approx(cb.area_ratio, rel=1e-4)


def test_batch_er_reranks_the_database_search_shortlists(loc: tuple[Localizer, Any]) -> None:
    from model.rerank import er_batch

    lz, world = loc
    calls: list[int] = []

    class Counting(StoreDatabase):
        def search(self, query: np.ndarray, n: int, *, rows_allowed: np.ndarray | None = None):
            calls.append(len(query))
            return super().search(query, n, rows_allowed=rows_allowed)

    lz6 = Localizer(lz.store, lz.embedder, shortlist=6)
    lz6.pipeline.db = Counting(lz.store)
    clouds = [_cloud(world, i) for i in (4, 11)]
    res = lz6.localize_batch(clouds, top_k=6, er_k=5)
    assert calls == [2]  # one search of the store for the whole batch (flat or IVF-PQ), no dense scan
    descs = np.stack([_desc(lz, c) for c in clouds])
    _, rows = lz.store.search(descs, 6)
    joint = er_batch(lz.store.graph, lz.store.descriptors, descs, 5)
    for i, r in enumerate(res):
        got = [t.row for t in lz.store.tiles_by_rows(rows[i])]
        by_id = {t.tile_id: t.row for t in lz.store.tiles_by_rows(got)}
        assert {by_id[m.tile_id] for m in r.matches} == set(got)  # the shortlist of the store's search
        assert [m.distance for m in r.matches] == pytest.approx([float(joint[i, by_id[m.tile_id]]) for m in r.matches],
                                                                abs=1e-5)


def test_a_batch_defaults_to_the_calibrations_joint_k(loc: tuple[Localizer, Any]) -> None:
    from dataclasses import replace

    lz, world = loc
    clouds = [_cloud(world, i) for i in (4, 11)]
    joint = Localizer(lz.store, lz.embedder, calibration=replace(lz.calibration, joint_er_k=5))
    batch = joint.localize_batch(clouds, top_k=6, rerank="er")
    assert [r.er_k for r in batch] == [5, 5]  # the calibration's joint k, not the store's default of 8
    assert [m.distance for m in batch[0].matches] == [m.distance for m in
                                                      lz.localize_batch(clouds, top_k=6, rerank="er", er_k=5)[0].matches]
    assert joint.localize(clouds[0], top_k=6, rerank="er").er_k == 8  # one query keeps the store's default
    assert joint.localize_batch(clouds, top_k=6, rerank="er", er_k=3)[0].er_k == 3  # a request's k wins
    assert lz.localize_batch(clouds, top_k=6, rerank="er")[0].er_k == 8  # no joint k calibrated: the store's
    assert Calibration.from_mapping({"radius_m_90": 30.0, "joint_er_k": 10}, "card").joint_er_k == 10


def test_dense_search_pads_and_filters() -> None:
    sims = np.array([[0.1, 0.9, 0.5, 0.9], [0.2, 0.3, 0.4, 0.0]], np.float32)
    dist, rows = dense_search(sims, 3)
    assert rows.tolist() == [[1, 3, 2], [2, 1, 0]]  # ties by row
    assert dist[0] == pytest.approx([0.1, 0.1, 0.5])
    dist, rows = dense_search(sims, 3, rows_allowed=np.array([0, 2]))
    assert rows.tolist() == [[2, 0, -1], [2, 0, -1]] and np.isinf(dist[:, 2]).all()
    mem = InMemoryDatabase(np.eye(4, dtype=np.float32), np.array([[0.0, 0.0], [10, 0], [20, 0], [30, 0]]))
    with pytest.raises(LocalizeParameterError):
        mem.rows_within(0.0, 0.0, 5.0)  # no coordinate reference
    near = InMemoryDatabase(mem.descriptors, mem.centers, lonlat_to_xy=lambda lon, lat: (lon, lat))
    assert near.rows_within(12.0, 0.0, 9.0).tolist() == [1, 2] and near.raster_window((0, 0, 1, 1), 1.0, "dsm") is None


def test_top_rows_is_the_head_of_a_stable_descending_sort() -> None:
    """:func:`top_rows` (a partition) picks what the first ``n`` of a full stable sort would, on scores with many
    ties (ties at the n-th value included), excluded rows (-inf) and ``n`` from 0 to past the row length."""
    rng = np.random.default_rng(0)
    for trial in range(200):
        q, m = int(rng.integers(1, 6)), int(rng.integers(1, 50))
        scores = rng.integers(0, 6, size=(q, m)).astype(np.float64) if trial % 2 else rng.normal(size=(q, m))
        if trial % 3 == 0:
            scores[:, rng.random(m) < 0.5] = -np.inf
        for n in (0, 1, 3, 10, m, m + 2):
            assert np.array_equal(top_rows(scores, n), np.argsort(-scores, axis=1, kind="stable")[:, :n])


def test_verify_stage_sees_the_full_scan(loc: tuple[Localizer, Any]) -> None:
    lz, world = loc
    cloud = _cloud(world, 7)
    seen: list[tuple[int, int]] = []

    def verify(db: Any, query: Query, cand: Candidates, config: QueryConfig, prior: Any) -> Candidates:
        seen.append((len(query.xyz), config.verify_top))
        assert db.raster_window((0.0, 0.0, 10.0, 10.0), 1.0, "dsm") is None  # the test store has no rasters
        order = cand.order()
        # verification promotes the last shortlisted tile to rank 1
        cand.verification = Verification(fits={}, order=np.concatenate([order[-1:], order[:-1]]), pose=None)
        return cand

    lzv = Localizer(lz.store, lz.embedder, calibration=lz.calibration, shortlist=8)
    assert lzv.pipeline.verify is None  # no rasters in the store: no registration stage
    plain = lzv.localize(cloud, rerank="none", top_k=8)
    lzv.pipeline.verify = verify
    got = lzv.localize(cloud, rerank="none", top_k=8, verify_top=5)
    assert seen == [(len(cloud.xyz), 5)] and "verify" in got.timing_ms and got.pose is None
    assert got.matches[0].tile_id == plain.matches[-1].tile_id and got.matches[0].initial_rank == 8
    assert [m.tile_id for m in got.matches[1:]] == [m.tile_id for m in plain.matches[:-1]]
    assert got.estimate is not None and got.estimate.xy == pytest.approx(plain.estimate.xy)  # retrieval's, unchanged
    off = lzv.localize(cloud, rerank="none", top_k=8, verify=False)
    assert len(seen) == 1 and [m.tile_id for m in off.matches] == [m.tile_id for m in plain.matches]
    assert QueryConfig().n_short == 100 and QueryConfig(shortlist=3, top_k=8).n_short == 8
