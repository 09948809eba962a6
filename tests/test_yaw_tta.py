"""Heading test-time augmentation (``yaw_tta``, issue 14 item 4): the rotated copies, R = 1 being exactly the
plain path, R > 1 recovering matches a rotated scan misses, the batch path, and the parameter through the
pipeline, the ``agloc eval`` CLI and a live service (422 on bad values, the default from AGLOC_YAW_TTA)."""

from __future__ import annotations

import argparse
import math
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest
from service_fixtures import (
    LiveServer,
    ground_scan,
    make_world,
    ply_bytes,
    shared_world_and_store,
    tile_centers,
)

from indexer.localizer import LocalizeParameterError, Localizer
from model.pipeline import (
    MAX_YAW_TTA,
    InMemoryDatabase,
    Pipeline,
    Query,
    QueryConfig,
    embed,
    embed_query,
    pick_rotation,
    preprocess,
    search,
    yaw_copies,
)
from model.rerank import build_database_graph


class GridEmbedder:
    """A descriptor that is *not* rotation invariant: the highest point per cell of an 8 x 8 xy grid (centred)."""

    descriptor_dim = 64

    def embed(self, points: np.ndarray) -> np.ndarray:
        out = []
        for p in np.asarray(points, np.float32):
            ij = np.clip(((p[:, :2] + 1.0) * 4.0).astype(int), 0, 7)
            g = np.zeros((8, 8), np.float32)
            np.maximum.at(g, (ij[:, 0], ij[:, 1]), p[:, 2] + 1.0)
            v = g.ravel() - g.mean()
            out.append(v / max(float(np.linalg.norm(v)), 1e-12))
        return np.stack(out).astype(np.float32)


@pytest.fixture(scope="module")
def grid_world() -> tuple[Any, np.ndarray, Pipeline]:
    """A tiny world, 10 of its tile centres and a pipeline over an in-memory database of the *aligned* scans
    there (x east), embedded with :class:`GridEmbedder`."""
    world = make_world(200.0, n_buildings=35, seed=3)
    centers = tile_centers(world)[::2][:10]
    emb = GridEmbedder()
    pts = np.stack([preprocess(Query(xyz=ground_scan(world, e, n))).points for e, n in centers])
    fd = emb.embed(pts)
    db = InMemoryDatabase(fd, centers, build_database_graph(fd, k_max=8, k_default=4))
    return world, centers, Pipeline(db, emb)


def _turned(world: Any, centers: np.ndarray, yaw: float = math.pi / 2) -> list[Query]:
    """Scans at ``centers`` with the sensor's +x axis ``yaw`` from east (a heading the database never saw)."""
    return [Query(xyz=ground_scan(world, e, n, yaw_rad=yaw)) for e, n in centers]


def test_yaw_copies_rotate_about_z() -> None:
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.7, 0.7, (2, 512, 3)).astype(np.float32)  # inside the unit disc: nothing resampled
    c = yaw_copies(pts, 4)
    assert c.shape == (2, 4, 512, 3) and c.dtype == np.float32
    assert np.array_equal(c[:, 0], pts)  # r = 0: the cloud itself
    np.testing.assert_allclose(c[:, 1, :, 0], -pts[:, :, 1], atol=1e-6)  # r = 1 of 4: +90 degrees
    np.testing.assert_allclose(c[:, 1, :, 1], pts[:, :, 0], atol=1e-6)
    np.testing.assert_allclose(c[:, 2, :, :2], -pts[:, :, :2], atol=1e-6)
    assert np.array_equal(c[..., 2], np.repeat(pts[:, None, :, 2], 4, axis=1))
    corners = np.full((1, 64, 3), 0.95, np.float32)
    corners[0, :32, :2] = 0.1  # a 45-degree turn moves the (0.95, 0.95) points out of the square
    turned = yaw_copies(corners, 8)
    assert np.abs(turned).max() <= 1.0 and np.array_equal(turned, yaw_copies(corners, 8))  # resampled, seeded


def test_r1_is_the_plain_path_bit_for_bit() -> None:
    """``yaw_tta`` 1 (the default) answers exactly what the pipeline answered before it existed: preprocess,
    embed, locate (single and joint batch)."""
    from indexer.store import Store
    from model.handcrafted import HandcraftedEmbedder

    world, path = shared_world_and_store()
    store = Store.open(path)
    try:
        lz = Localizer(store, HandcraftedEmbedder())
        pipe = lz.pipeline
        clouds = [ground_scan(world, *tile_centers(world)[i], yaw_rad=0.7 * i) for i in (3, 11, 19)]
        cfg = pipe.resolve(top_k=10)
        for xyz in clouds:
            q = preprocess(Query(xyz=xyz))
            [(old, old_est)] = pipe.locate(embed(lz.embedder, q.points[None]), cfg, None, queries=[q])
            for tta in ({}, {"yaw_tta": 1}):
                new = pipe.run(Query(xyz=xyz), pipe.resolve(top_k=10, **tta))
                assert np.array_equal(new.candidates.rows, old.rows)
                assert np.array_equal(new.candidates.distance, old.distance)
                assert np.array_equal(new.rows, old.rows[old.order()[:10]])
                assert new.estimate is not None and old_est is not None
                assert np.array_equal(new.estimate.xy, old_est.xy) and new.estimate.confidence == old_est.confidence
        qs = [preprocess(Query(xyz=x)) for x in clouds]
        old_b = pipe.locate(embed(lz.embedder, np.stack([q.points for q in qs])), cfg, None, joint=True, queries=qs)
        new_b = pipe.run_batch([Query(xyz=x) for x in clouds], pipe.resolve(top_k=10, yaw_tta=1))
        for (o, _), n in zip(old_b, new_b, strict=True):
            assert np.array_equal(n.candidates.rows, o.rows) and np.array_equal(n.candidates.distance, o.distance)
    finally:
        store.close()


def test_tta_recovers_turned_scans(grid_world: tuple[Any, np.ndarray, Pipeline]) -> None:
    """Scans turned by 90 degrees against a database of aligned ones: R = 1 finds (almost) none of their tiles,
    R = 4 (one of its rotations undoes the turn) finds them all, in ``run`` and in ``run_batch``."""
    world, centers, pipe = grid_world
    truth = np.arange(len(centers))

    def hits(tta: int) -> tuple[int, int]:
        cfg = QueryConfig(top_k=3, rerank="none", yaw_tta=tta)
        single = [pipe.run(q, cfg).rows[0] for q in _turned(world, centers)]
        batch = [r.rows[0] for r in pipe.run_batch(_turned(world, centers), cfg)]
        return int(np.sum(np.array(single) == truth)), int(np.sum(np.array(batch) == truth))

    r1, r4 = hits(1), hits(4)
    assert r1[0] <= 2 and r1[1] <= 2
    assert r4 == (len(centers), len(centers))
    pts = np.stack([preprocess(q).points for q in _turned(world, centers)])
    kept = [c.rotation for c in search(pipe.db, embed_query(pipe.embedder, pts, 4), 5)]
    assert kept == [1] * len(centers)  # the +90 degree copy undoes the sensor's -90 degree frame
    assert pick_rotation(pipe.db, embed_query(pipe.embedder, pts, 4))[1].tolist() == kept
    res = pipe.run_batch(_turned(world, centers[:3]), QueryConfig(top_k=3, yaw_tta=4))  # joint ER runs too
    assert len(res) == 3 and all(len(r.rows) == 3 for r in res)


def test_tta_honours_the_allowed_rows(grid_world: tuple[Any, np.ndarray, Pipeline]) -> None:
    """The rotation is chosen against the rows the query may search: with none, r = 0 (the scan as sent)."""
    world, centers, pipe = grid_world
    turns = embed_query(pipe.embedder, preprocess(_turned(world, centers[:1])[0]).points[None], 4)
    for allowed, want in ((np.zeros(0, np.int64), 0), (np.array([0]), 1)):
        assert [c.rotation for c in search(pipe.db, turns, 5, allowed)] == [want]
        assert pick_rotation(pipe.db, turns, allowed)[1].tolist() == [want]


@pytest.mark.parametrize("bad", [0, -1, MAX_YAW_TTA + 1])
def test_yaw_tta_validated(grid_world: tuple[Any, np.ndarray, Pipeline], bad: int) -> None:
    _, _, pipe = grid_world
    with pytest.raises(LocalizeParameterError, match="yaw_tta must be between 1 and 16"):
        pipe.resolve(yaw_tta=bad)
    assert pipe.resolve(yaw_tta=MAX_YAW_TTA).yaw_tta == MAX_YAW_TTA


def test_eval_cli_option() -> None:
    from pydantic import ValidationError

    from model.commands import configure_eval, eval_config_from_args
    from model.evaluate import EvalConfig

    p = argparse.ArgumentParser()
    configure_eval(p)
    base = ["small", "--data", "d", "--out", "o"]
    assert eval_config_from_args(p.parse_args(base)).yaw_tta == 1
    assert eval_config_from_args(p.parse_args([*base, "--yaw-tta", "8"])).yaw_tta == 8
    with pytest.raises(SystemExit):
        p.parse_args([*base, "--yaw-tta", "x"])
    for bad in ("0", "17"):  # the EvalConfig rejects these (agloc eval: exit 2, tests/test_evaluate.py)
        with pytest.raises(ValidationError, match="yaw_tta"):
            eval_config_from_args(p.parse_args([*base, "--yaw-tta", bad]))
    with pytest.raises(ValidationError, match="yaw_tta"):
        EvalConfig(yaw_tta=0)


# -- service -----------------------------------------------------------------------------------------------
class RecordingLocalizer(Localizer):
    """Records the ``yaw_tta`` each call received."""

    def __init__(self, *a: Any, **kw: Any) -> None:
        super().__init__(*a, **kw)
        self.seen: list[int] = []

    def localize(self, *a: Any, **kw: Any) -> Any:
        self.seen.append(kw.get("yaw_tta", -1))
        return super().localize(*a, **kw)

    def localize_batch(self, *a: Any, **kw: Any) -> Any:
        self.seen.append(kw.get("yaw_tta", -1))
        return super().localize_batch(*a, **kw)


@pytest.fixture(scope="module")
def tta_server(shared_resources: Any) -> Iterator[tuple[LiveServer, RecordingLocalizer]]:
    """A live service over the shared test store whose default ``yaw_tta`` is 2 (``AGLOC_YAW_TTA``)."""
    from service.app import Resources, create_app
    from service.settings import ServiceSettings

    lz = RecordingLocalizer(shared_resources.store, shared_resources.embedder)
    res = Resources(shared_resources.store, shared_resources.embedder, lz)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("AGLOC_YAW_TTA", "2")
        settings = ServiceSettings()
    with LiveServer(create_app(settings, resources=res)) as srv:
        yield srv, lz


def _scan_bytes(i: int = 0) -> bytes:
    world, _ = shared_world_and_store()
    return ply_bytes(ground_scan(world, *tile_centers(world)[i]))


def test_service_yaw_tta(tta_server: tuple[LiveServer, RecordingLocalizer]) -> None:
    srv, lz = tta_server
    data = _scan_bytes(6)
    url = f"{srv.url}/localize"
    for bad in ("0", "17", "-3", "two"):
        r = httpx.post(url, files={"file": ("s.ply", data)}, params={"yaw_tta": bad}, timeout=60)
        assert r.status_code == 422 and "yaw_tta" in r.json()["detail"], r.text
        r = httpx.post(f"{url}/batch", files=[("files", ("s.ply", data))], params={"yaw_tta": bad}, timeout=60)
        assert r.status_code == 422 and "yaw_tta" in r.json()["detail"], r.text
    assert lz.seen == []
    plain = httpx.post(url, files={"file": ("s.ply", data)}, params={"yaw_tta": 1, "verify": False}, timeout=60)
    tta = httpx.post(url, files={"file": ("s.ply", data)}, params={"yaw_tta": 4, "verify": False}, timeout=60)
    dflt = httpx.post(url, files={"file": ("s.ply", data)}, params={"verify": False}, timeout=60)
    batch = httpx.post(f"{url}/batch", files=[("files", ("a.ply", data)), ("files", ("b.ply", _scan_bytes(9)))],
                       params={"yaw_tta": 3, "verify": False}, timeout=60)
    assert [r.status_code for r in (plain, tta, dflt, batch)] == [200] * 4
    assert lz.seen == [1, 4, 2, 3]  # the default from AGLOC_YAW_TTA
    # the hand-crafted descriptor is rotation invariant: every rotation matches alike, the answer stays
    assert tta.json()["matches"][0]["tile_id"] == plain.json()["matches"][0]["tile_id"]


def test_settings_bound_matches_the_pipeline() -> None:
    from pydantic import ValidationError

    from service.settings import ServiceSettings

    assert ServiceSettings().yaw_tta == 1 and ServiceSettings(yaw_tta=MAX_YAW_TTA).yaw_tta == MAX_YAW_TTA
    for bad in (0, MAX_YAW_TTA + 1):
        with pytest.raises(ValidationError):
            ServiceSettings(yaw_tta=bad)


# -- agloc eval --------------------------------------------------------------------------------------------
def test_eval_records_and_measures_yaw_tta(tmp_path: Any) -> None:
    """``agloc eval --yaw-tta R``: R = 1 is the eval as before; R > 1 embeds every query as
    :func:`model.pipeline.embed_query` does against the set's database, and results.json records R."""
    import json

    import torch
    from tiny_dataset import make_tiny_dataset

    from model.embed import Embedder, save_model
    from model.evaluate import EvalConfig, _database_descriptors, _eval_set, evaluate, run_full_eval
    from model.network.config import get_config
    from model.network.model import RetrievalModel
    from model.train import rotate_batch

    root = make_tiny_dataset(tmp_path / "ds")
    torch.manual_seed(0)
    cfg = get_config("tiny")
    save_model(RetrievalModel(cfg), cfg, tmp_path / "m.safetensors", {"metrics": {}})
    emb = Embedder.load(tmp_path / "m.safetensors", device="cpu")
    kw = {"eval_set": "heldout", "k": 5, "seed": 1, "baselines": False, "plots": False}
    plain, one = evaluate(emb, root, **kw), evaluate(emb, root, **kw, yaw_tta=1)
    assert plain["yaw_tta"] == one["yaw_tta"] == 1 and plain["methods"] == one["methods"]
    cache: dict[Any, Any] = {}
    four = evaluate(emb, root, **kw, yaw_tta=4, cache=cache)
    assert four["yaw_tta"] == 4 and four["n_queries"] == plain["n_queries"]
    data = _eval_set(root, four["eval_set"], cache)
    fd = _database_descriptors(emb, data, cache)
    want, pick = pick_rotation(InMemoryDatabase(fd), embed_query(emb, rotate_batch(data.queries, 1)[0], 4))
    assert pick.any()  # a random network is not rotation invariant: some query keeps another rotation
    got = [v for key, v in cache.items() if key[0] == "fq_rot"]
    assert len(got) == 1 and np.allclose(got[0][np.arange(len(pick)), pick], want, atol=1e-6)
    s = run_full_eval(str(tmp_path / "m.safetensors"), root, tmp_path / "ev",
                      EvalConfig(er_k=5, baselines=False, handcrafted=False, yaw_tta=2), device="cpu")
    saved = json.loads((tmp_path / "ev" / "results.json").read_text())
    assert s["yaw_tta"] == saved["yaw_tta"] == 2
    assert saved["runs"]["heldout_unknown_heading"]["yaw_tta"] == 2
    assert "yaw TTA 2" in (tmp_path / "ev" / "table.txt").read_text()


def test_search_scores_each_row_by_the_best_rotation() -> None:
    """With the queries' rotations (``turns``) a row's cosine is that of the rotation that fits it best, for a
    dense database and, merged from one search per rotation, for any other; the rotation of the first row is
    kept (among the allowed rows) and ER gets its similarities."""
    rng = np.random.default_rng(3)
    fd = rng.standard_normal((40, 16)).astype(np.float32)
    fd /= np.linalg.norm(fd, axis=1, keepdims=True)
    turns = np.stack([fd[5] + 0.3 * fd[9], fd[20] + 0.1 * fd[5], rng.standard_normal(16)]).astype(np.float32)[None]
    turns /= np.linalg.norm(turns, axis=2, keepdims=True)
    dense = InMemoryDatabase(fd)

    class Searched:  # the same rows behind a top-n search only (a store's FAISS index)
        descriptors, graph, normalised = fd, None, fd

        def search(self, q: np.ndarray, n: int, *, rows_allowed: np.ndarray | None = None):
            return dense.search(q, n, rows_allowed=rows_allowed)

    want = 1.0 - (turns[0] @ fd.T).max(axis=0)
    order = np.argsort(want, kind="stable")[:6]
    for db in (dense, Searched()):
        (c,) = search(db, turns, 6)
        assert c.rows.tolist() == order.tolist() and c.rows[0] == 20 and c.rotation == 1
        np.testing.assert_allclose(c.cosine, want[order], atol=1e-6)
        (c,) = search(db, turns, 6, rows_allowed=np.array([5, 9]))
        assert c.rows.tolist() == [5, 9] and c.rotation == 0  # row 20 may not be searched: rotation 0 fits best
    (c,) = search(dense, turns, 6)
    np.testing.assert_allclose(c.sims, turns[0, 1] @ fd.T, atol=1e-6)  # ER's: the kept rotation's
    (plain,) = search(dense, turns[:, 0], 6)
    assert plain.rows[0] == 5 and plain.rotation == 0  # one rotation alone
