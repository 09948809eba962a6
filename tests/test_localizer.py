"""Unit tests of indexer.localizer (no HTTP): parameters, prior, batch, estimate and calibration."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from service_fixtures import ground_scan, shared_world_and_store, tile_centers

from indexer.io import PointCloud
from indexer.localizer import Calibration, GeoPrior, LocalizeParameterError, Localizer, estimate_position
from indexer.store import Store
from model.errors import TooSparse
from model.handcrafted import HandcraftedEmbedder


@pytest.fixture(scope="module")
def loc() -> Iterator[tuple[Localizer, Any]]:
    world, path = shared_world_and_store()
    store = Store.open(path)
    yield Localizer(store, HandcraftedEmbedder()), world
    store.close()


def _cloud(world: Any, i: int) -> PointCloud:
    return PointCloud(xyz=ground_scan(world, *tile_centers(world)[i]))


def test_check_params(loc: tuple[Localizer, Any]) -> None:
    lz, _ = loc
    assert lz.check_params(10, "er", None) == 8  # the store's default k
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
    res = lz.localize(_cloud(world, 10), top_k=25, rerank="er", k=5)
    prep = lz.prepare(_cloud(world, 10))
    desc = lz._embed(prep.points[None])[0]
    rows = np.arange(len(lz.store))
    ref = er_single(lz.store.graph, lz.store.descriptors, desc, 5, rows)
    by_id = {t.tile_id: float(ref[t.row]) for t in lz.store.tiles_by_rows(rows)}
    assert [m.distance for m in res.matches] == pytest.approx([by_id[m.tile_id] for m in res.matches], abs=1e-6)
    assert res.k == 5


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
    desc = lz._embed(lz.prepare(cloud).points[None])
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


def test_estimate_position() -> None:
    # shortlist in final order: four consistent tiles, an outlier at rank 4, two poor candidates
    c = np.array([[0.0, 0.0], [19.0, 0.0], [0.0, 19.0], [500.0, 500.0], [19.0, 19.0], [900.0, 0.0], [0.0, 900.0]])
    dist = np.array([0.05, 0.08, 0.09, 0.1, 0.3, 0.5, 0.6])
    xy, conf, note = estimate_position(c, dist, None)
    w = 1 / np.array([1, 2, 3, 5])
    expect = (c[[0, 1, 2, 4]] * w[:, None]).sum(0) / w.sum()
    assert xy == pytest.approx(expect)
    assert conf > 0.5 and "agree" in note
    scattered = np.array([[0.0, 0.0], [400.0, 0.0], [0.0, 400.0], [800.0, 0.0], [0.0, 800.0]])
    flat = np.full(5, 0.5)
    xy2, conf2, note2 = estimate_position(scattered, flat, None)
    assert xy2 == pytest.approx([0.0, 0.0]) and conf2 < 0.3 and note2.startswith("low confidence")
    capped = Calibration(max_density_ratio=4.0)
    _, conf3, note3 = estimate_position(c, dist, 6.0, calibration=capped)
    assert conf3 <= capped.low_confidence / 2 and "outside the indexed area" in note3 and "6.0x" in note3
    assert estimate_position(c, dist, 3.0, calibration=capped)[1] == conf


def test_calibration_sources() -> None:
    class S:
        manifest: dict = {"calibration": {"radius_m_90": 33.0, "low_confidence": 0.2}}

    class E:
        config: dict = {"calibration": {"radius_m_90": 77.0}}

    assert Calibration.resolve(S()).radius_m_90 == 33.0 and Calibration.resolve(S()).low_confidence == 0.2
    S.manifest = {"calibration": {"radius_m_90": 33.0, "max_density_ratio": 7.5, "density_k": 10}}
    assert (Calibration.resolve(S()).max_density_ratio, Calibration.resolve(S()).density_k) == (7.5, 10)
    assert Calibration.resolve(S()).separation_ref == 0.5 and Calibration().max_density_ratio is None
    S.manifest = {"extra": {"calibration": {"radius_m_90": 44.0}}}
    assert Calibration.resolve(S()).radius_m_90 == 44.0
    S.manifest = {}
    assert Calibration.resolve(S(), E()).radius_m_90 == 77.0 and Calibration.resolve(S(), E()).source == "model card"
    assert Calibration.resolve(S()).radius_m_90 == 100.0 and Calibration.resolve(S()).source == "default"
