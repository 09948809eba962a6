"""The raster layer (``indexer.raster``): rasterisation of a box building on a sloping plane (known DSM, DTM and
nDSM cells), the COG layout (CRS, transform, tiles, overviews, IFDs before the data), windows (resampling,
snapping, boundless, threads), append == from scratch, and the store integration (verify, corruption, refusal of
version-1 stores, stores without rasters)."""

from __future__ import annotations

import json
import shutil
import struct
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import rasterio
from test_index import ToyEmbedder, _cfg, _write_file

from indexer import raster as rs
from indexer.index_pipeline import run_index
from indexer.store import MANIFEST, Store, StoreError, verify_store

E0, N0 = 703232.0, 5662208.0  # multiples of the 256 m block (512 cells of 0.5 m)
ROOF_Z = 115.0
ZERR = 2.0**-4  # heights are stored rounded to 1/8 m
BOX = (60.0, 60.0, 100.0, 100.0)  # building footprint, metres from (E0, N0)


def _plane(x: np.ndarray) -> np.ndarray:
    return 100.0 + 0.01 * (x - E0)


def _scene(seed: int = 0, size: float = 200.0, x0: float = E0, y0: float = N0) -> tuple[np.ndarray, np.ndarray]:
    """A sloping ground plane (class 2) of ``size`` m with a flat-roofed box (class 6), a 1 m² gap in the ground
    and a high noise point (class 7): (N, 3) float64 metres UTM, (N,) uint8."""
    rng = np.random.default_rng(seed)
    n = int(size * size * 24)  # 6 points per 0.5 m cell
    xy = rng.uniform((x0, y0), (x0 + size, y0 + size), (n, 2))
    rel = xy - (E0, N0)
    roof = (rel[:, 0] >= BOX[0]) & (rel[:, 0] < BOX[2]) & (rel[:, 1] >= BOX[1]) & (rel[:, 1] < BOX[3])
    gap = (rel[:, 0] >= 150) & (rel[:, 0] < 151) & (rel[:, 1] >= 150) & (rel[:, 1] < 151)
    xy = xy[~gap]
    roof = roof[~gap]
    z = np.where(roof, ROOF_Z, _plane(xy[:, 0]))
    cls = np.where(roof, 6, 2).astype(np.uint8)
    xyz = np.vstack([np.column_stack([xy, z]), [[E0 + 20.25, N0 + 20.25, 500.0]]])
    return xyz, np.append(cls, 7).astype(np.uint8)


@pytest.fixture(scope="module")
def layer(tmp_path_factory: pytest.TempPathFactory) -> rs.RasterLayer:
    xyz, cls = _scene()
    out = tmp_path_factory.mktemp("r") / "rasters"
    rs.build_rasters([rs.memory_source(xyz, cls)], out, utm_epsg=32611)
    lay = rs.RasterLayer.open(out)
    yield lay
    lay.close()


def _cell(lay: rs.RasterLayer, band: str, dx: float, dy: float) -> float:
    """The value of ``band`` in the 0.5 m cell holding (E0 + dx, N0 + dy)."""
    w = lay.window((E0 + dx, N0 + dy, E0 + dx + 0.01, N0 + dy + 0.01), 0.5, band)
    assert w.shape == (1, 1)
    return float(w.values[0, 0])


def test_rasterize_box_on_plane(layer: rs.RasterLayer) -> None:
    assert layer.res == 0.5 and layer.crs_epsg == 32611
    assert layer.bounds == (E0, N0, E0 + 256.0, N0 + 256.0)  # the data's 200 m, snapped out to one block
    # Ground cell: DTM = mean of its class-2 points, DSM = their max (the class-7 point at 500 m is dropped).
    assert _cell(layer, "dtm", 20.25, 20.25) == pytest.approx(_plane(E0 + 20.25), abs=0.003 + ZERR)
    assert _cell(layer, "dsm", 20.25, 20.25) == pytest.approx(_plane(E0 + 20.25), abs=0.003 + ZERR)
    assert 0.0 <= _cell(layer, "ndsm", 20.25, 20.25) < 0.006 + ZERR
    # Roof: DSM = the roof, DTM filled from the nearest ground cell (≈ 20 m away: plane 100.6 .. 101.0 m).
    assert _cell(layer, "dsm", 80.25, 80.25) == pytest.approx(ROOF_Z, abs=ZERR)
    dtm_roof = _cell(layer, "dtm", 80.25, 80.25)
    assert 100.55 < dtm_roof < 101.05
    assert _cell(layer, "ndsm", 80.25, 80.25) == pytest.approx(ROOF_Z - dtm_roof, abs=3 * ZERR)
    assert _cell(layer, "ndsm", 99.75, 80.25) > 13.9 and _cell(layer, "ndsm", 100.25, 80.25) < 0.02  # the wall
    # The 1 m² gap: DTM filled from the nearest ground; DSM left empty (dsm_fill_m 0), so nDSM too.
    assert _cell(layer, "dtm", 150.25, 150.25) == pytest.approx(_plane(E0 + 150.25), abs=0.02 + ZERR)
    assert np.isnan(_cell(layer, "dsm", 150.25, 150.25)) and np.isnan(_cell(layer, "ndsm", 150.75, 150.75))
    # Outside the data: DTM filled up to 40 m, then NaN; DSM / nDSM NaN.
    assert np.isfinite(_cell(layer, "dtm", 220.0, 100.0)) and np.isnan(_cell(layer, "dsm", 220.0, 100.0))
    assert np.isnan(_cell(layer, "ndsm", 220.0, 100.0)) and np.isnan(_cell(layer, "dtm", 250.0, 250.0))
    nd = layer.window(layer.bounds, 0.5, "ndsm").values
    fin = nd[np.isfinite(nd)]
    assert fin.size > 0.5 * nd.size and fin.min() >= 0.0 and fin.max() == pytest.approx(ROOF_Z - 100.6, abs=0.45)


def test_lerc_stores_the_rounded_heights_exactly(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """LERC with MAX_Z_ERROR = quantum / 2 gives back every base and overview cell of a lossless (DEFLATE +
    predictor) build bit for bit."""
    xyz, cls = _scene(seed=3)
    rs.build_rasters([rs.memory_source(xyz, cls)], tmp_path / "lerc", utm_epsg=32611)
    monkeypatch.setattr(rs, "_compression", lambda params: {"COMPRESS": "DEFLATE", "PREDICTOR": "YES"})
    rs.build_rasters([rs.memory_source(xyz, cls)], tmp_path / "deflate", utm_epsg=32611)
    for band in rs.BANDS:
        for level in range(len(rs.OVERVIEWS) + 1):
            kw = {"OVERVIEW_LEVEL": str(level - 1)} if level else {}
            with rasterio.open(tmp_path / "lerc" / f"{band}.tif", **kw) as a, \
                    rasterio.open(tmp_path / "deflate" / f"{band}.tif", **kw) as b:
                va, vb = a.read(1), b.read(1)
            assert np.isfinite(vb).any()
            np.testing.assert_array_equal(va, vb)


def test_dsm_fill(tmp_path: Path) -> None:
    """With ``dsm_fill_m`` 1 m the 1 m² gap takes the min of its neighbours (ground, not the roof)."""
    xyz, cls = _scene(seed=2)
    rs.build_rasters([rs.memory_source(xyz, cls)], tmp_path / "r", utm_epsg=32611,
                     params=rs.RasterParams(dsm_fill_m=1.0))
    lay = rs.RasterLayer.open(tmp_path / "r")
    try:
        for dx in (150.25, 150.75):
            assert _cell(lay, "dsm", dx, 150.25) == pytest.approx(_plane(E0 + dx), abs=0.02 + ZERR)
            assert 0.0 <= _cell(lay, "ndsm", dx, 150.75) < 0.03 + ZERR
        assert np.isnan(_cell(lay, "dsm", 210.0, 100.0))  # 10 m from data: not filled
    finally:
        lay.close()


def test_unclassified_uses_ground_filter(tmp_path: Path) -> None:
    xyz, _ = _scene(seed=1)
    rs.build_rasters([rs.memory_source(xyz[:-1], None)], tmp_path / "r", utm_epsg=32611)
    lay = rs.RasterLayer.open(tmp_path / "r")
    try:
        assert _cell(lay, "ndsm", 80.25, 80.25) == pytest.approx(ROOF_Z - 100.8, abs=0.6)
        assert _cell(lay, "ndsm", 20.25, 20.25) < 0.3 and _cell(lay, "ndsm", 170.25, 30.25) < 0.3
        assert _cell(lay, "dtm", 170.25, 30.25) == pytest.approx(_plane(E0 + 170.25), abs=0.3)
    finally:
        lay.close()
    with pytest.raises(rs.RasterError, match="closed"):
        lay.window((E0, N0, E0 + 10, N0 + 10), 1.0)


def _ifd_layout(path: Path) -> tuple[list[int], list[list[int]]]:
    """IFD offsets and the tile offsets of each IFD of a little-endian classic TIFF."""
    b = path.read_bytes()
    assert b[:4] == b"II*\x00", "expected a little-endian classic TIFF"
    off = struct.unpack_from("<I", b, 4)[0]
    ifds, tiles = [], []
    while off:
        ifds.append(off)
        (n,) = struct.unpack_from("<H", b, off)
        t: list[int] = []
        for e in range(n):
            tag, typ, cnt, val = struct.unpack_from("<HHII", b, off + 2 + 12 * e)
            if tag == 324:  # TileOffsets
                assert typ == 4
                t = [val] if cnt == 1 else list(struct.unpack_from(f"<{cnt}I", b, val))
        tiles.append(t)
        off = struct.unpack_from("<I", b, off + 2 + 12 * n)[0]
    return ifds, tiles


def test_cog_layout(layer: rs.RasterLayer) -> None:
    for band in rs.BANDS:
        path = layer.root / f"{band}.tif"
        with rasterio.open(path) as d:
            assert d.crs.to_epsg() == 32611 and d.count == 1 and d.dtypes[0] == "float32"
            assert tuple(d.transform)[:6] == (0.5, 0.0, E0, 0.0, -0.5, N0 + 256.0)
            assert np.isnan(d.nodata) and d.block_shapes[0] == (512, 512) and d.overviews(1) == [2, 4, 8, 16]
            st = d.tags(ns="IMAGE_STRUCTURE")
            assert st["LAYOUT"] == "COG" and st["COMPRESSION"] == "LERC_DEFLATE"
            assert d.tags()["AGLOC_BAND"] == band and d.descriptions[0] == band
        head = path.read_bytes()[:400]
        assert b"LAYOUT=IFDS_BEFORE_DATA" in head and b"BLOCK_ORDER=ROW_MAJOR" in head
        ifds, tiles = _ifd_layout(path)
        assert len(ifds) == 5  # the image and its four overviews
        data = [o for t in tiles for o in t if o]
        assert max(ifds) < min(data)  # every IFD before any tile data
        assert max(o for o in tiles[-1] if o) < min(o for o in tiles[0] if o)  # smallest overview first
    with rasterio.open(layer.root / "ndsm.tif", OVERVIEW_LEVEL="0") as d:
        ovr = d.read(1)
    base = layer.window(layer.bounds, 0.5, "ndsm").values
    np.testing.assert_array_equal(ovr, rs._pool(base.reshape(256, 2, 256, 2), "max"))
    assert np.array_equal(rs.quantize(base, 2.0**-3), base, equal_nan=True)  # stored on the 1/8 m lattice


def _reference(base: np.ndarray, lay: rs.RasterLayer, w: rs.MapWindow, how: str) -> np.ndarray:
    """The expected window: base cells (NaN-padded) pooled by the window's factor."""
    k = int(round(w.res / lay.res))
    h, wd = w.shape
    c0 = int(round((w.x_min - lay.bounds[0]) / lay.res))
    r0 = int(round((lay.bounds[3] - w.y_max) / lay.res))
    pad = 512
    big = np.full((base.shape[0] + 2 * pad, base.shape[1] + 2 * pad), np.nan, np.float32)
    big[pad:-pad, pad:-pad] = base
    sub = big[pad + r0:pad + r0 + h * k, pad + c0:pad + c0 + wd * k]
    return rs._pool(sub.reshape(h, k, wd, k), how)


@pytest.mark.parametrize(("band", "res", "bounds"), [
    ("ndsm", 0.5, (E0 + 10.2, N0 + 30.0, E0 + 70.0, N0 + 90.4)),
    ("ndsm", 1.0, (E0 + 10.0, N0 + 10.0, E0 + 110.0, N0 + 60.0)),
    ("ndsm", 1.5, (E0 - 20.0, N0 + 40.0, E0 + 99.0, N0 + 99.0)),  # factor 3: max of the 0.5 m cells, boundless
    ("dsm", 4.0, (E0 + 200.0, N0 + 200.0, E0 + 300.0, N0 + 330.0)),  # over the north-east corner
    ("dtm", 2.0, (E0 + 0.0, N0 + 0.0, E0 + 256.0, N0 + 256.0)),
])
def test_window_resampling(layer: rs.RasterLayer, band: str, res: float,
                           bounds: tuple[float, float, float, float]) -> None:
    base = layer.window(layer.bounds, 0.5, band).values
    w = layer.window(bounds, res, band)
    assert w.values.dtype == np.float32 and w.res == res
    x0, y0, x1, y1 = w.bounds
    assert x0 <= bounds[0] < x0 + res and y0 <= bounds[1] < y0 + res  # snapped outward to multiples of res
    assert x1 - res < bounds[2] <= x1 and y1 - res < bounds[3] <= y1
    assert x0 / res == pytest.approx(round(x0 / res)) and y1 / res == pytest.approx(round(y1 / res))
    ref = _reference(base, layer, w, rs.RESAMPLING[band])
    if rs.RESAMPLING[band] == "max":
        np.testing.assert_array_equal(w.values, ref)
    else:  # the mean, rounded to 1/8 m in the overview
        np.testing.assert_allclose(w.values, ref, atol=ZERR, rtol=0)


def test_window_outside_and_errors(layer: rs.RasterLayer) -> None:
    w = layer.window((E0 - 500.0, N0 - 500.0, E0 - 300.0, N0 - 300.0), 1.0)
    assert w.shape == (200, 200) and np.isnan(w.values).all() and (w.x_min, w.y_max) == (E0 - 500.0, N0 - 300.0)
    with pytest.raises(ValueError, match="not a multiple"):
        layer.window((E0, N0, E0 + 10, N0 + 10), 0.7)
    with pytest.raises(ValueError, match="x_min < x_max"):
        layer.window((E0 + 10, N0, E0, N0 + 10), 1.0)
    with pytest.raises(ValueError, match="unknown band"):
        layer.window((E0, N0, E0 + 10, N0 + 10), 1.0, "rgb")
    with pytest.raises(ValueError, match="larger than"):
        layer.window((E0, N0, E0 + 1e6, N0 + 1e6), 0.5)


def test_window_threads(layer: rs.RasterLayer) -> None:
    rng = np.random.default_rng(3)
    boxes = [(E0 + a, N0 + b, E0 + a + 80, N0 + b + 60) for a, b in rng.uniform(-40, 200, (40, 2))]
    want = [layer.window(b, 1.0).values for b in boxes]
    with ThreadPoolExecutor(4) as ex:
        got = list(ex.map(lambda b: layer.window(b, 1.0).values, boxes * 3))
    for i, g in enumerate(got):
        np.testing.assert_array_equal(g, want[i % len(boxes)])
    assert all(len(v) <= rs.MAX_IDLE_HANDLES for v in layer._free.values())  # open handles stay bounded


class _Counting:
    """A chunk source that counts its reads."""

    def __init__(self, src: object) -> None:
        self.src, self.reads = src, 0
        self.bounds, self.name = src.bounds, src.name  # type: ignore[attr-defined]

    def read(self):  # noqa: ANN201
        self.reads += 1
        return self.src.read()  # type: ignore[attr-defined]


def test_append_equals_scratch(tmp_path: Path) -> None:
    a_pts = _scene(seed=4)
    b_pts = _scene(seed=5, size=150.0, x0=E0 + 700.0, y0=N0 + 300.0)  # 2 blocks east, 1 north: the grid grows
    params = rs.RasterParams(strip_width_m=256.0)  # one block column per strip
    rs.build_rasters([rs.memory_source(*a_pts)], tmp_path / "old", utm_epsg=32611, params=params)
    old = rs.RasterLayer.open(tmp_path / "old")
    a, b = _Counting(rs.memory_source(*a_pts)), _Counting(rs.memory_source(*b_pts))
    hm = params.halo * params.res + 1.0

    def touched(bx: int, by: int) -> bool:
        x0, y0, x1, y1 = b.bounds
        bm = params.block_m
        return bx * bm - hm <= x1 and (bx + 1) * bm + hm >= x0 and by * bm - hm <= y1 and (by + 1) * bm + hm >= y0

    rs.build_rasters([a, b], tmp_path / "app", utm_epsg=32611, params=params, old=old, recompute=touched)
    old.close()
    assert a.reads == 0 and b.reads >= 1  # the old blocks were copied, not recomputed
    rs.build_rasters([rs.memory_source(*a_pts), rs.memory_source(*b_pts)], tmp_path / "new", utm_epsg=32611,
                     params=params)
    for band in rs.BANDS:
        assert (tmp_path / "app" / f"{band}.tif").read_bytes() == (tmp_path / "new" / f"{band}.tif").read_bytes()
        with rasterio.open(tmp_path / "app" / f"{band}.tif") as x, rasterio.open(tmp_path / "new" / f"{band}.tif") as y:
            assert x.read(1).tobytes() == y.read(1).tobytes() and x.transform == y.transform
    lay = rs.RasterLayer.open(tmp_path / "app")
    try:
        assert lay.bounds == (E0, N0, E0 + 1024.0, N0 + 512.0)
        assert _cell(lay, "dsm", 80.25, 80.25) == pytest.approx(ROOF_Z, abs=ZERR)
    finally:
        lay.close()


def test_params_take_the_cell_values_of_an_older_layer(tmp_path: Path) -> None:
    """An append to a store rounded to another quantum (or other fill radii) keeps the store's values."""
    xyz, cls = _scene(seed=6)
    rs.build_rasters([rs.memory_source(xyz, cls)], tmp_path / "r", utm_epsg=32611,
                     params=rs.RasterParams(quantum_m=2.0**-5, dsm_fill_m=1.0))
    lay = rs.RasterLayer.open(tmp_path / "r")
    try:
        got = rs.RasterParams(strip_width_m=256.0).with_values_of(lay)
    finally:
        lay.close()
    assert (got.quantum_m, got.dsm_fill_m, got.res, got.strip_width_m) == (2.0**-5, 1.0, 0.5, 256.0)


def test_bad_inputs(tmp_path: Path) -> None:
    with pytest.raises(rs.RasterError, match="finite"):
        rs.memory_source(np.array([[0.0, np.nan, 1.0]]))
    with pytest.raises(rs.RasterError, match="no points"):
        rs.memory_source(np.zeros((1, 3)), np.array([7]))
    with pytest.raises(rs.RasterError, match="raster res"):
        rs.RasterParams(res=0.0)
    with pytest.raises(rs.RasterError, match="missing raster band"):
        rs.RasterLayer.open(tmp_path)


# ------------------------------------------------------------------------------------------------- store


@pytest.fixture(scope="module")
def als_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("als")
    _write_file(d / "a.laz", 703000.0, 5662000.0, 150, 120, 1)
    run_index(_cfg([str(d / "a.laz")], d / "store"), embedder=ToyEmbedder())
    return d / "store"


def test_store_rasters(als_store: Path) -> None:
    with Store.open(als_store) as s:
        assert s.rasters is not None and s.rasters.crs_epsg == s.utm_epsg == 32611 and s.rasters.res == 0.5
        sec = s.manifest["rasters"]
        assert sec["bands"]["ndsm"]["path"] == "rasters/ndsm.tif" and sec["overviews"] == [2, 4, 8, 16]
        assert {f"rasters/{b}.tif" for b in rs.BANDS} <= set(s.manifest["files"])
        x0, y0, x1, y1 = sec["bounds"]
        assert x0 <= 703000.0 and y0 <= 5662000.0 and x1 >= 703150.0 and y1 >= 5662120.0
        w = s.raster_window((703010.0, 5662010.0, 703130.0, 5662110.0), 1.0, "ndsm")
        assert w.shape == (100, 120) and np.nanmax(w.values) > 2.0
        dtm = s.raster_window((703010.0, 5662010.0, 703130.0, 5662110.0), 1.0, "dtm").values
        assert np.isfinite(dtm).all() and np.abs(dtm - 100.0 - 0.01 * (np.arange(120) + 10.5)).max() < 0.1
    rep = verify_store(als_store)
    assert rep.ok, rep.problems
    assert any("rasters/ndsm.tif: every block of the image and its overviews decodes" in ln for ln in rep.lines)


def test_store_raster_corruption(tmp_path: Path, als_store: Path) -> None:
    bad = tmp_path / "bad"
    shutil.copytree(als_store, bad)
    f = bad / "rasters" / "ndsm.tif"
    raw = bytearray(f.read_bytes())
    raw[len(raw) // 2:len(raw) // 2 + 64] = b"\xff" * 64
    f.write_bytes(bytes(raw))
    rep = verify_store(bad)
    assert not rep.ok and any(p.startswith("rasters/ndsm.tif") for p in rep.problems)
    f.write_bytes(bytes(raw[: len(raw) // 3]))
    rep = verify_store(bad)
    assert not rep.ok and any("rasters/ndsm.tif" in p for p in rep.problems)
    with pytest.raises(StoreError, match="rasters/ndsm.tif"):
        Store.open(bad)


def test_store_manifest_mismatch_and_version(tmp_path: Path, als_store: Path) -> None:
    moved = tmp_path / "moved"
    shutil.copytree(als_store, moved)
    m = json.loads((moved / MANIFEST).read_text())
    m["rasters"]["transform"][0] += 19.0
    (moved / MANIFEST).write_text(json.dumps(m))
    with pytest.raises(StoreError, match="transform"):
        Store.open(moved)
    assert any("transform and size differ" in p for p in verify_store(moved).problems)
    m["format_version"] = 1
    (moved / MANIFEST).write_text(json.dumps(m))
    with pytest.raises(StoreError, match=r"version 1 is older.*agloc index ALS_FILES\.\.\. --out"):
        Store.open(moved)


def test_store_without_rasters(tmp_path: Path, als_store: Path) -> None:
    src = json.loads((als_store / MANIFEST).read_text())["sources"][0]["path"]
    run_index(_cfg([src], tmp_path / "s", raster_res=0), embedder=ToyEmbedder())
    with Store.open(tmp_path / "s") as s:
        assert s.rasters is None and s.manifest["rasters"] is None and not (tmp_path / "s" / "rasters").exists()
        with pytest.raises(StoreError, match="no raster layer"):
            s.raster_window((0.0, 0.0, 1.0, 1.0), 1.0)
    assert verify_store(tmp_path / "s").ok
