"""Tiling arithmetic (indexer.tiling) and the streaming tiler across file borders."""

from __future__ import annotations

import numpy as np
import pytest

from indexer.tiling import (
    ChunkSource,
    TilingReport,
    faiss_id,
    faiss_id_to_grid,
    grid_center,
    grid_index,
    sweep_tiles,
    tile_centers,
    tile_id,
    tiles_in_memory,
)


def test_centers_known_extent_each_policy() -> None:
    # 1 km² aligned on the 19 m grid at 0: multiples 0..988 -> 53 per axis.
    c = tile_centers(0, 0, 1000, 1000)
    assert len(c) == 53 * 53 == 2809
    assert len(tile_centers(0, 0, 1000, 1000, policy="contained")) == 48 * 48
    assert len(tile_centers(0, 0, 1000, 1000, policy="intersects")) == 58 * 58
    # Small, exact case: extent [500010, 500060] x [4000000, 4000020].
    c = tile_centers(500010, 4000000, 500060, 4000020)
    e = [26317 * 19, 26318 * 19, 26319 * 19]  # 500023, 500042, 500061 > 500060 is out
    assert e[0] == 500023 and e[2] == 500061
    n = [210527 * 19]  # 4000013
    assert c.tolist() == [[500023.0, 4000013.0], [500042.0, 4000013.0]]
    assert n[0] == 4000013
    # Anchored in UTM: a sub-extent yields a subset of the same grid points.
    big = {tuple(p) for p in tile_centers(0, 0, 2000, 2000)}
    assert {tuple(p) for p in tile_centers(333, 777, 1200, 1500)} <= big
    assert np.all(np.mod(c, 19.0) == 0)
    # Row-major, south to north.
    c = tile_centers(0, 0, 100, 100)
    assert np.all(np.diff(c[:, 1]) >= 0)


def test_ids_round_trip() -> None:
    i, j = grid_index((500023.0, 4000013.0))
    assert (i, j) == (26317, 210527)
    assert grid_center(i, j) == (500023.0, 4000013.0)
    assert tile_id("calgary", "11N", 702150.2, 5662311.4) == "calgary-11N-702150-5662311"
    for epsg in (None, 32611, 32601, 32660, 32701, 32760):
        fid = faiss_id(i, j, epsg)
        assert 0 <= fid < 2**63
        assert faiss_id_to_grid(fid) == (epsg, i, j)
    assert faiss_id(0, 1) != faiss_id(1, 0)
    with pytest.raises(ValueError):
        faiss_id(-1, 0)


def _tiles(nx: int = 2, ny: int = 1, seed: int = 0) -> tuple[np.ndarray, np.ndarray, list[ChunkSource]]:
    """nx × ny adjacent 200 m × 150 m 'files' (class 1 + k for file k), so tiles straddle them."""
    rng = np.random.default_rng(seed)
    parts, sources = [], []
    for k in range(nx * ny):
        x0, y0 = 200.0 * (k % nx), 150.0 * (k // nx)
        xy = rng.uniform((x0, y0), (x0 + 200.0, y0 + 150.0), (6000, 2))
        xyz = np.c_[xy, rng.uniform(0, 20, len(xy))]
        cls = np.full(len(xy), 1 + k, np.uint8)  # class = file number
        parts.append((xyz, cls))

        def read(xyz: np.ndarray = xyz, cls: np.ndarray = cls):
            for s in range(0, len(xyz), 1000):  # chunks
                yield xyz[s : s + 1000], cls[s : s + 1000]

        sources.append(ChunkSource(bounds=(x0, y0, x0 + 200.0, y0 + 150.0), read=read, name=f"f{k}"))
    xyz = np.vstack([p[0] for p in parts])
    cls = np.concatenate([p[1] for p in parts])
    return xyz, cls, sources


def _canon(xyz: np.ndarray) -> np.ndarray:
    return xyz[np.lexsort(xyz.T[::-1])]


def test_streaming_equals_in_memory_and_straddles() -> None:
    xyz, cls, sources = _tiles(2, 3)
    report = TilingReport()
    got = list(sweep_tiles(sources[::-1], min_points=10, report=report))
    centers = tile_centers(0, 0, 400, 450)
    assert report.n_centers == len(centers) == len(got) == report.n_yielded
    ref = tiles_in_memory(xyz, cls, centers)
    for sm, (rxyz, rcls) in zip(got, ref, strict=True):
        assert np.array_equal(_canon(sm.points), _canon(rxyz))
        assert sorted(sm.classification.tolist()) == sorted(rcls.tolist())
    straddle = [sm for sm in got if sm.center[0] == 190.0]
    assert straddle and all(len(set(sm.classification.tolist())) >= 2 for sm in straddle)
    corner = [sm for sm in got if tuple(sm.center) == (190.0, 152.0)]
    assert set(corner[0].classification.tolist()) == {1, 2, 3, 4}  # four files meet there
    # Memory: at most two rows of files are buffered (the band straddles a row border), not all three.
    assert report.peak_buffer_points <= 4 * 6000 < len(xyz)


def test_skips_sparse_tiles_and_records_why() -> None:
    _, _, sources = _tiles()
    report = TilingReport()
    got = list(sweep_tiles(sources, min_points=3000, report=report))
    assert len(got) + len(report.skipped) == report.n_centers
    assert report.skipped and all("min_points 3000" in s.reason for s in report.skipped)
    assert all(s.n_points < 3000 for s in report.skipped)


def test_iter_tiles_on_las_files(tmp_path) -> None:
    io = pytest.importorskip("indexer.io")
    pytest.importorskip("indexer.crs")
    from indexer.tiling import iter_tiles

    xyz, cls, _ = _tiles(seed=3)
    xyz = xyz + [500000.0, 4000000.0, 0.0]
    left = xyz[:, 0] < 500200.0
    files = []
    for k, m in enumerate((left, ~left)):
        p = tmp_path / f"t{k}.laz"
        io.write_las(p, xyz[m], crs="EPSG:32611", classification=cls[m], scale=0.001)
        files.append(p)
    extent = (500000.0, 4000000.0, 500400.0, 4000150.0)
    got = list(iter_tiles(files[::-1], utm_epsg=32611, min_points=10, extent=extent, chunk_size=2500))
    centers = tile_centers(*extent)
    assert [tuple(s.center) for s in got] == [tuple(c) for c in centers]
    ref = tiles_in_memory(np.round(xyz, 3), cls, centers)
    for sm, (rxyz, _) in zip(got, ref, strict=True):
        assert len(sm.points) == len(rxyz)
        assert np.allclose(_canon(sm.points), _canon(rxyz), atol=2e-3)
    assert any({1, 2} <= set(s.classification.tolist()) for s in got)


def test_buffer_bounded_by_extent_and_gps_time_carried() -> None:
    xyz, cls, sources = _tiles(4, 1)  # four 200 m files in a row; class = 1 + file number

    def with_gps(src: ChunkSource, k: int) -> ChunkSource:
        def read():  # even files give GPS time 1000 k s, odd ones none
            for part_xyz, part_cls in src.read():
                yield part_xyz, part_cls, (np.full(len(part_xyz), 1000.0 * k) if k % 2 == 0 else None)

        return ChunkSource(bounds=src.bounds, read=read, name=src.name)

    extent = (0.0, 0.0, 190.0, 150.0)
    report = TilingReport()
    got = list(sweep_tiles([with_gps(s, k) for k, s in enumerate(sources)], min_points=10, extent=extent,
                             report=report))
    centers = tile_centers(*extent)
    ref = tiles_in_memory(xyz, cls, centers)
    assert [tuple(s.center) for s in got] == [tuple(c) for c in centers]
    for sm, (rxyz, _) in zip(got, ref, strict=True):
        assert np.array_equal(_canon(sm.points), _canon(rxyz))
    # Only points inside some square of the extent are buffered: file 0 and the west 40 m of file 1.
    assert report.peak_buffer_points <= 6000 * 1.3 < 2 * 6000
    straddle = []
    for sm in got:
        from_1 = sm.classification == 2
        assert np.all(np.isnan(sm.gps_time[from_1])) and np.all(sm.gps_time[~from_1] == 0.0)
        if from_1.any():
            straddle.append(sm.center[0])
    assert straddle and set(straddle) == {152.0, 171.0, 190.0}  # the squares reaching into file 1 (x >= 200 m)
