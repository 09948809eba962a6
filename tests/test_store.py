"""The geo-tagged store: round trip, determinism, refusal of mismatched model/version, (geo-filtered) search,
IVF-PQ option and ``verify``. Random descriptors on a small grid near Calgary (UTM 11N)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from indexer import store as st
from indexer.crs import lonlat_to_utm, utm_to_lonlat
from indexer.tiling import faiss_id, grid_center, tile_id
from model.files import sha256_file

EPSG = 32611
STRIDE = 19.0
HALF = 50.0
I0, J0 = 702150 // 19, 5662311 // 19


def _records(ni: int, nj: int) -> list[st.TileRecord]:
    recs = []
    for j in range(J0, J0 + nj):
        for i in range(I0, I0 + ni):
            e, n = grid_center(i, j, STRIDE)
            recs.append(st.TileRecord(
                tile_id=tile_id("calgary", "11N", e, n), faiss_id=faiss_id(i, j, EPSG), easting=e, northing=n,
                footprint_utm=(e - HALF, n - HALF, e + HALF, n + HALF), n_points=5000 + i % 7,
                n_nonground=3000 + j % 5, source_files=["a.laz"], acquisition_date="2024-05-01", date_source="gps_time"))
    return recs


def _desc(m: int, c: int = 32, seed: int = 0) -> np.ndarray:
    x = np.random.default_rng(seed).standard_normal((m, c)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


MODEL = st.ModelInfo(name="test-model", config={"dim": 32}, sha256="ab" * 32, dim=32)


def _build(out: Path, recs: list[st.TileRecord], desc: np.ndarray, **kw: object) -> Path:
    return st.build_store(out, descriptors=desc, tiles=recs, model=MODEL, city="calgary", utm_epsg=EPSG,
                          tile_size=100.0, stride=STRIDE, min_points=1000,
                          sources=[{"path": "a.laz", "size_bytes": 1, "sha256": "00"}],
                          created_utc="2026-01-01T00:00:00Z", **kw)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[st.TileRecord], np.ndarray]:
    recs = _records(12, 10)
    desc = _desc(len(recs))
    perm = np.random.default_rng(1).permutation(len(recs))  # writer must sort by faiss id
    path = _build(tmp_path_factory.mktemp("s") / "store", [recs[k] for k in perm], desc[perm])
    return path, recs, desc


def test_round_trip(built: tuple[Path, list[st.TileRecord], np.ndarray]) -> None:
    path, recs, desc = built
    with st.Store.open(path, expected_model_hash=MODEL.sha256) as s:
        assert len(s) == len(recs) == 120
        assert s.utm_epsg == EPSG and s.utm_zone == "11N" and s.city == "calgary"
        assert s.model_name == "test-model" and s.model_hash == MODEL.sha256 and s.dim == 32
        assert s.tile_size == 100.0 and s.stride == STRIDE
        assert not s.descriptors.flags.writeable
        ids = np.array([r.faiss_id for r in recs])
        order = np.argsort(ids)
        np.testing.assert_array_equal(np.asarray(s.faiss_ids), ids[order])
        np.testing.assert_array_equal(np.asarray(s.descriptors), desc[order])
        r0 = recs[int(order[5])]
        t = s.tile(r0.tile_id)
        assert t is not None and t.row == 5 and t.faiss_id == r0.faiss_id
        assert (t.easting, t.northing) == (r0.easting, r0.northing) and t.footprint_utm == r0.footprint_utm
        assert t.n_points == r0.n_points and t.n_nonground == r0.n_nonground and t.source_files == ["a.laz"]
        assert t.acquisition_date == "2024-05-01" and t.date_source == "gps_time"
        lon, lat = utm_to_lonlat(np.array([r0.easting]), np.array([r0.northing]), EPSG)
        assert t.lon == pytest.approx(float(lon[0])) and t.lat == pytest.approx(float(lat[0]))
        assert -114.2 < t.lon < -113.9 and 51.0 < t.lat < 51.2
        assert len(t.polygon_wgs84) == 5 and t.polygon_wgs84[0] == t.polygon_wgs84[-1]
        assert s.tile("nope") is None
        assert [x.row for x in s.tiles_by_rows([7, 3, 7])] == [7, 3, 7]
        m = s.manifest
        assert m["format_version"] == st.FORMAT_VERSION and m["counts"]["tiles"] == 120
        assert set(m["files"]) >= {st.DESCRIPTORS, st.FAISS_IDS, st.FAISS_INDEX, st.TILES_DB}
        assert s.graph is not None and st._graph_rows(s.graph) == 120
        assert s.default_k == 30 and s.k_max == 64
        assert m["rasters"] is None and s.rasters is None  # built without ALS points: no raster layer
        with pytest.raises(st.StoreError, match="no raster layer"):
            s.raster_window((0.0, 0.0, 10.0, 10.0), 1.0)


def test_deterministic_bytes(tmp_path: Path, built: tuple[Path, list[st.TileRecord], np.ndarray]) -> None:
    path, recs, desc = built
    other = _build(tmp_path / "again", recs, desc)
    for name in json.loads((path / st.MANIFEST).read_text())["files"]:
        assert (path / name).read_bytes() == (other / name).read_bytes(), name
    assert (path / st.MANIFEST).read_bytes() == (other / st.MANIFEST).read_bytes()


def test_search_exact(built: tuple[Path, list[st.TileRecord], np.ndarray]) -> None:
    path, _, _ = built
    with st.Store.open(path) as s:
        d = np.asarray(s.descriptors)
        q = d[[3, 50]] + 0.01 * _desc(2, seed=5)
        dist, rows = s.search(q, 5)
        assert dist.shape == rows.shape == (2, 5) and dist.dtype == np.float32 and rows.dtype == np.int64
        qn = q / np.linalg.norm(q, axis=1, keepdims=True)
        ref = np.argsort(-(qn @ d.T), axis=1)[:, :5]
        np.testing.assert_array_equal(rows, ref)
        np.testing.assert_allclose(dist, 1 - np.take_along_axis(qn @ d.T, ref, axis=1), atol=1e-5)
        assert list(rows[:, 0]) == [3, 50]
        dist, rows = s.search(d[0], 200)  # more than M: padded
        assert (rows[0, 120:] == -1).all() and np.isinf(dist[0, 120:]).all() and (rows[0, :120] >= 0).all()


def test_geo_filter(built: tuple[Path, list[st.TileRecord], np.ndarray], monkeypatch: pytest.MonkeyPatch) -> None:
    path, _, _ = built
    with st.Store.open(path) as s:
        e0, n0 = I0 * STRIDE + 100.0, J0 * STRIDE + 80.0
        lon, lat = utm_to_lonlat(np.array([e0]), np.array([n0]), EPSG)
        rows = s.rows_within(float(lon[0]), float(lat[0]), 60.0)
        tiles = s.tiles_by_rows(range(len(s)))
        ee, nn = lonlat_to_utm(lon, lat, EPSG)
        ref = [t.row for t in tiles if (t.easting - ee[0]) ** 2 + (t.northing - nn[0]) ** 2 <= 60.0**2]
        assert rows.tolist() == ref and 5 < len(ref) < 40
        assert s.rows_within(float(lon[0]) + 1.0, float(lat[0]), 60.0).size == 0
        q = np.asarray(s.descriptors)[[0, 1]]
        d1, r1 = s.search(q, 8, rows_allowed=rows)
        assert set(r1[r1 >= 0].tolist()) <= set(ref)
        sub = np.asarray(s.descriptors)[rows]
        ref_rows = rows[np.argsort(-(q @ sub.T), axis=1)[:, :8]]
        np.testing.assert_array_equal(r1, ref_rows)
        np.testing.assert_array_equal(s.search_within(q, 8, float(lon[0]), float(lat[0]), 60.0)[1], r1)
        monkeypatch.setattr(st, "EXACT_FILTER_MAX_ROWS", 0)  # the FAISS IDSelectorBatch path
        d2, r2 = s.search(q, 8, rows_allowed=rows)
        np.testing.assert_array_equal(r1, r2)
        np.testing.assert_allclose(d1, d2, atol=1e-5)
        _, r3 = s.search(q, 3, rows_allowed=np.array([], dtype=np.int64))
        assert (r3 == -1).all()


def test_bbox_and_coverage(built: tuple[Path, list[st.TileRecord], np.ndarray]) -> None:
    path, _, _ = built
    with st.Store.open(path) as s:
        t = s.tiles_by_rows([0])[0]
        page, total = s.tiles_in_bbox(t.lon - 1e-4, t.lat - 1e-4, t.lon + 1e-4, t.lat + 1e-4, limit=3)
        assert total >= 1 and len(page) == min(3, total) and page[0].row == 0
        _, all_total = s.tiles_in_bbox(-180, -90, 180, 90, limit=1)
        assert all_total == len(s)
        cov = s.coverage_geojson()
        assert cov["type"] == "Feature" and cov["geometry"]["type"] == "MultiPolygon"
        assert len(cov["geometry"]["coordinates"]) == 10  # one rectangle per grid row (contiguous runs)
        w, so, e, n = cov["bbox"]
        assert w < t.lon < e and so < t.lat < n


def test_refuses_version_and_model(tmp_path: Path, built: tuple[Path, list[st.TileRecord], np.ndarray]) -> None:
    path, _, _ = built
    with pytest.raises(st.StoreError, match="indexed with model 'test-model'"):
        st.Store.open(path, expected_model_hash="cd" * 32)
    bad = tmp_path / "v2"
    shutil.copytree(path, bad)
    m = json.loads((bad / st.MANIFEST).read_text())
    m["format_version"] = st.FORMAT_VERSION + 1
    (bad / st.MANIFEST).write_text(json.dumps(m))
    with pytest.raises(st.StoreError, match=f"format version {st.FORMAT_VERSION + 1} is not supported"):
        st.Store.open(bad)
    m["format_version"] = 1  # before the raster layer: refused with how to rebuild
    (bad / st.MANIFEST).write_text(json.dumps(m))
    with pytest.raises(st.StoreError, match=r"version 1 is older.*rebuild.*agloc index ALS_FILES\.\.\. --out"):
        st.Store.open(bad)
    with pytest.raises(st.StoreError, match="no such store"):
        st.Store.open(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(st.StoreError, match="not an agloc store"):
        st.Store.open(tmp_path / "empty")


def test_verify(tmp_path: Path, built: tuple[Path, list[st.TileRecord], np.ndarray]) -> None:
    path, _, _ = built
    rep = st.verify_store(path)
    assert rep.ok, rep.problems
    bad = tmp_path / "bad"
    shutil.copytree(path, bad)
    raw = bytearray((bad / st.DESCRIPTORS).read_bytes())
    raw[-1] ^= 0xFF
    (bad / st.DESCRIPTORS).write_bytes(bytes(raw))
    rep = st.verify_store(bad)
    assert not rep.ok and any("descriptors.npy: sha256 differs" in p for p in rep.problems)
    (bad / st.TILES_DB).unlink()
    with pytest.raises(st.StoreError, match="missing store file tiles.sqlite"):
        st.Store.open(bad)


def test_rasters_in_another_zone_refused(tmp_path: Path) -> None:
    from indexer.raster import build_rasters, memory_source

    xyz = np.random.default_rng(0).uniform((702150, 5662311, 100), (702250, 5662411, 110), (2000, 3))
    build_rasters([memory_source(xyz, np.full(2000, 2))], tmp_path / "r", utm_epsg=32612)
    recs = _records(3, 1)
    with pytest.raises(st.StoreError, match="EPSG:32612"):
        _build(tmp_path / "s", recs, _desc(3), rasters=tmp_path / "r")


def test_ivfpq_option(tmp_path: Path) -> None:
    recs = _records(40, 25)
    desc = _desc(len(recs), seed=3)
    path = _build(tmp_path / "pq", recs, desc, index="ivfpq")
    with st.Store.open(path) as s:
        assert s.manifest["index"]["type"] == "ivfpq"
        d = np.asarray(s.descriptors)
        _, rows = s.search(d[:50], 10)
        hit = np.mean([r in rows[r] for r in range(50)])
        assert hit > 0.8
        np.testing.assert_array_equal(d, desc[np.argsort([r.faiss_id for r in recs])])  # raw kept exact
    assert st.verify_store(path).ok


def test_ivfpq_search_reranks_candidates_exactly(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """IVF-PQ: the store returns the best n of the codes' first REFINE_FACTOR · n candidates by exact cosine, with
    exact distances (the PQ distances differ); a geo-filtered search through FAISS keeps to the allowed rows and
    is re-ranked the same way; the caller's normalised copy gives the same answer."""
    recs = _records(40, 25)
    path = _build(tmp_path / "pq", recs, _desc(len(recs), seed=3), index="ivfpq")
    with st.Store.open(path) as s:
        d = np.array(s.descriptors, dtype=np.float32)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        q = d[:20] + 0.05 * np.random.default_rng(4).standard_normal(d[:20].shape).astype(np.float32)
        q /= np.linalg.norm(q, axis=1, keepdims=True)

        def exact_best(ids: np.ndarray, qi: np.ndarray, n: int) -> np.ndarray:
            cand = s.rows_for_faiss_ids(ids)
            cand = np.unique(cand[cand >= 0])
            return cand[np.lexsort((cand, 1.0 - d[cand] @ qi))][:n]

        dist, rows = s.search(q, 5)
        pq_sims, ids = s.index.search(q, 5 * st.REFINE_FACTOR)
        assert not np.allclose(1.0 - pq_sims[:, :5], dist, atol=1e-4)  # the codes alone are approximate
        for i in range(len(q)):
            np.testing.assert_array_equal(rows[i], exact_best(ids[i], q[i], 5))
            np.testing.assert_allclose(dist[i], 1.0 - d[rows[i]] @ q[i], atol=1e-5)
        np.testing.assert_array_equal(s.search(q, 5, normalised=d)[1], rows)
        monkeypatch.setattr(st, "EXACT_FILTER_MAX_ROWS", 0)  # the FAISS selector path
        allowed = np.arange(0, len(s), 2)
        _, rows_sel = s.search(q, 5, rows_allowed=allowed)
        assert np.isin(rows_sel, allowed).all()
        import faiss

        ivf = faiss.extract_index_ivf(s.index)
        sel = faiss.IDSelectorBatch(np.ascontiguousarray(np.asarray(s.faiss_ids)[allowed]))
        params = faiss.SearchParametersIVF(sel=sel, nprobe=ivf.nprobe)
        _, ids_sel = s.index.search(q, 5 * st.REFINE_FACTOR, params=params)
        for i in range(len(q)):
            np.testing.assert_array_equal(rows_sel[i], exact_best(ids_sel[i], q[i], 5))


def test_tiny_stores(tmp_path: Path) -> None:
    recs = _records(3, 1)
    desc = _desc(3)
    with st.Store.open(_build(tmp_path / "three", recs, desc)) as s:
        assert len(s) == 3 and s.graph is not None and st._graph_rows(s.graph) == 3 and s.k_max == 2
        _, rows = s.search(desc[1], 2)
        assert rows[0, 0] == 1
    with st.Store.open(_build(tmp_path / "one", recs[:1], desc[:1])) as s:
        assert len(s) == 1 and s.graph is None
        assert s.search(desc[0], 2)[1].tolist() == [[0, -1]]
    assert st.verify_store(tmp_path / "one").ok
    with pytest.raises(st.StoreError, match="not empty"):
        _build(tmp_path / "one", recs[:1], desc[:1])


def test_ivf_nprobe_rule(tmp_path: Path) -> None:
    """nprobe = clamp(nlist // 16, 16, 256), at most nlist: built into the index, recorded in the manifest, and a
    floor for stores whose manifest records less (every store written before the rule says 16)."""
    import faiss

    assert [st.ivf_nprobe(n) for n in (1, 10, 25, 300, 1789, 2191, 4000, 12649, 65536)] == \
        [1, 10, 16, 18, 111, 136, 250, 256, 256]
    assert st.search_nprobe(4000, 16) == 250 and st.search_nprobe(4000, 400) == 400 and st.search_nprobe(25, 64) == 25
    assert st.search_nprobe(None, None) == st.DEFAULT_NPROBE
    # a few thousand clustered vectors (places of 10): the index as built probes the rule's lists, and the exact
    # nearest row of a noisy copy is in the IVF-PQ top 10 (it is not at nprobe 1)
    rng = np.random.default_rng(7)
    m, c = 11_000, 32
    places = _desc(m // 10, c, seed=8)
    x = places[rng.integers(0, len(places), m)] + 0.9 * rng.standard_normal((m, c)).astype(np.float32) / np.sqrt(c)
    x = (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)
    index, info = st._build_faiss(x, np.arange(m, dtype=np.int64), "ivfpq")
    ivf = faiss.extract_index_ivf(index)
    assert info["nlist"] == ivf.nlist == 282 and info["nprobe"] == ivf.nprobe == st.ivf_nprobe(282) == 17
    q = x[:200] + 0.3 * rng.standard_normal((200, c)).astype(np.float32) / np.sqrt(c)
    q = (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)
    nn = np.argmax(q @ x.T, axis=1)

    def hit() -> float:
        return float(np.mean([nn[i] in row for i, row in enumerate(index.search(q, 10)[1])]))

    assert hit() >= 0.99
    ivf.nprobe = 1
    assert hit() < 0.95
    # a store: the manifest records the rule's value; a manifest that says less is raised to it, more is kept
    recs = _records(40, 25)
    path = _build(tmp_path / "pq", recs, _desc(len(recs), seed=3), index="ivfpq")
    mpath = path / st.MANIFEST
    man = json.loads(mpath.read_text())
    nlist = man["index"]["nlist"]
    assert man["index"]["nprobe"] == st.ivf_nprobe(nlist)
    for recorded, used in ((1, st.ivf_nprobe(nlist)), (nlist - 1, nlist - 1)):
        man["index"]["nprobe"] = recorded
        mpath.write_text(json.dumps(man))
        with st.Store.open(path) as s:
            assert faiss.extract_index_ivf(s.index).nprobe == used


def test_indexed_with_compares_the_weights_hash(tmp_path: Path) -> None:
    """The demo and the benches index a cached store again when it was made with other weights."""
    weights = tmp_path / "w.safetensors"
    weights.write_bytes(b"weights")
    recs = _records(3, 3)
    desc = _desc(len(recs))
    model = st.ModelInfo(name="w", config={"dim": 32}, sha256=sha256_file(weights), dim=32)
    path = st.build_store(tmp_path / "store", descriptors=desc, tiles=recs, model=model, city="calgary",
                          utm_epsg=EPSG, tile_size=100.0, stride=STRIDE, min_points=1000,
                          sources=[{"path": "a.laz", "size_bytes": 1, "sha256": "00"}],
                          created_utc="2026-01-01T00:00:00Z")
    assert st.indexed_with(path, weights)
    weights.write_bytes(b"other weights")
    assert not st.indexed_with(path, weights)


def test_occupancy_round_trip_verify_and_shards(tmp_path: Path) -> None:
    """Tiles' packed polar occupancy: written in FAISS-id order with the rows (records given shuffled), read back
    by row, counted by ``verify``; a truncated file is refused; a split keeps each shard's rows and a catalog reads
    them by global row; a store built without occupancy has none and no manifest key."""
    from indexer.catalog import Catalog, split_store
    from indexer.localizer import StoreDatabase
    from model.visibility import PackedOccupancy

    recs = _records(6, 5)
    desc = _desc(len(recs))
    occ = np.random.default_rng(3).random((len(recs), 2, 8, 16)) < 0.2
    packed = PackedOccupancy.of(_Grid(occ), np.zeros((len(recs), 1, 3)))
    perm = np.random.default_rng(1).permutation(len(recs))
    path = _build(tmp_path / "store", [recs[k] for k in perm], desc[perm], occupancy=packed.take(perm))
    m = json.loads((path / st.MANIFEST).read_text())
    assert m["occupancy"] == {"file": "occupancy.npy", "rings": 8, "sectors": 16, "heights_m": [1.0, 5.0],
                              "bytes_per_tile": 32}
    with st.Store.open(path) as s:
        assert s.occupancy is not None and s.occupancy.grid == (8, 16, (1.0, 5.0))
        rows = {t.tile_id: t.row for t in s.tiles_by_rows(range(len(s)))}
        got = s.occupancy.unpacked(np.array([rows[r.tile_id] for r in recs]))
        np.testing.assert_array_equal(got, occ)
        np.testing.assert_array_equal(StoreDatabase(s).occupancy(np.array([rows[r.tile_id] for r in recs])), occ)
    rep = st.verify_store(path)
    assert rep.ok and any("occupancy.npy: grid (2, 8, 16)" in line for line in rep.lines), rep.lines
    cut = split_store(path, tmp_path / "cat", block_m=60.0, origin=(recs[0].easting - 10, recs[0].northing - 10))
    with Catalog.open(cut) as cat:
        assert len(cat.stores) > 1 and cat.occupancy is not None
        rows = {t.tile_id: t.row for t in cat.tiles_by_rows(range(len(cat)))}
        got = cat.occupancy.unpacked(np.array([rows[r.tile_id] for r in recs]))
        np.testing.assert_array_equal(got, occ)
    bad = tmp_path / "bad"
    shutil.copytree(path, bad)
    np.save(bad / st.OCCUPANCY, np.load(bad / st.OCCUPANCY)[:-1])
    manifest = json.loads((bad / st.MANIFEST).read_text())
    manifest["files"][st.OCCUPANCY]["size"] = (bad / st.OCCUPANCY).stat().st_size
    (bad / st.MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(st.StoreError, match="occupancy.npy uint8 .* does not match the manifest"):
        st.Store.open(bad)
    assert not st.verify_store(bad).ok
    plain = _build(tmp_path / "plain", recs, desc)
    assert "occupancy" not in json.loads((plain / st.MANIFEST).read_text())
    with st.Store.open(plain) as s:
        assert s.occupancy is None and not (plain / st.OCCUPANCY).exists()
        assert StoreDatabase(s).occupancy(np.arange(3)) is None


class _Grid:
    """An embedder stand-in whose occupancy is a given array (one row per cloud asked for)."""

    grid = (8, 16, (1.0, 5.0))

    def __init__(self, occupancy: np.ndarray) -> None:
        self._occ = occupancy

    def occupancy(self, points: np.ndarray) -> np.ndarray:
        return self._occ[: len(points)]
