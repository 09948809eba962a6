"""Tests of indexer.io: writers round-trip, format sniffing, real ALS files, chunking, bad input."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import plyfile
import pypcd4
import pyproj
import pytest

from indexer import io as aio
from indexer.io import (
    iter_las_chunks,
    las_info,
    read_point_cloud,
    sniff_format,
    write_las,
    write_pcd,
    write_ply,
)
from model.errors import InvalidPointCloud, UnsupportedFormat


def _cloud(n: int = 500, seed: int = 0, origin=(500_000.0, 5_600_000.0, 1_000.0)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(0.0, 100.0, (n, 3)) + np.asarray(origin)


# ----------------------------------------------------------------------------------------------------
# writers round-trip


@pytest.mark.parametrize("suffix", [".las", ".laz"])
@pytest.mark.parametrize("point_format", [6, 3, 1])
def test_write_las_roundtrip(tmp_path: Path, suffix: str, point_format: int) -> None:
    n = 400
    rng = np.random.default_rng(1)
    xyz = _cloud(n)
    cls = rng.choice(np.array([1, 2, 5, 6], np.uint8), n)
    inten = rng.integers(0, 4000, n)
    gps = rng.uniform(1e8, 1e8 + 100, n)
    rn = rng.integers(1, 3, n)
    path = tmp_path / f"t{suffix}"
    write_las(
        path,
        xyz,
        crs="EPSG:32611",
        classification=cls,
        intensity=inten,
        gps_time=gps,
        return_number=rn,
        number_of_returns=np.full(n, 2),
        point_format=point_format,
    )
    pc = read_point_cloud(path)
    assert pc.meta["format"] == suffix[1:]
    assert pc.meta["point_format"] == point_format
    assert pc.crs is not None and pc.crs.to_epsg() == 32611
    assert pc.meta["crs_source"] == "file"
    assert pc.xyz.dtype == np.float64 and pc.xyz.shape == (n, 3)
    np.testing.assert_allclose(pc.xyz, xyz, atol=0.005 + 1e-9)  # scale 0.01 m
    np.testing.assert_array_equal(pc.classification, cls)
    np.testing.assert_array_equal(pc.intensity, inten.astype(np.float32))
    np.testing.assert_allclose(pc.gps_time, gps, atol=1e-6)
    assert pc.intensity.dtype == np.float32 and pc.classification.dtype == np.uint8
    if point_format == 6:
        assert pc.meta["gps_time_type"] == "adjusted_standard"
        assert pc.meta["las_version"] == "1.4"
    info = las_info(path)
    assert info.point_count == n and info.crs.to_epsg() == 32611
    assert info.bounds[0] == pytest.approx(xyz[:, 0].min(), abs=0.01)
    assert info.bounds[5] == pytest.approx(xyz[:, 2].max(), abs=0.01)
    assert info.format == suffix[1:] and info.size_bytes == path.stat().st_size


def test_write_las_custom_crs_and_no_crs(tmp_path: Path) -> None:
    xyz = _cloud(50, origin=(1000.0, 2000.0, 10.0))
    custom = pyproj.CRS.from_proj4(
        "+proj=tmerc +lat_0=0 +lon_0=-114 +k=0.9996 +x_0=500000 +units=m +ellps=GRS80"
    )
    for pf in (6, 3):
        write_las(tmp_path / f"c{pf}.las", xyz, crs=custom, point_format=pf)
        got = read_point_cloud(tmp_path / f"c{pf}.las").crs
        assert got is not None and got.equals(custom, ignore_axis_order=True)
    write_las(tmp_path / "none.las", xyz, crs=None)
    assert read_point_cloud(tmp_path / "none.las").crs is None


def test_write_las_scale_offsets_date_reproducible(tmp_path: Path) -> None:
    import datetime

    xyz = _cloud(30)
    day = datetime.date(2024, 5, 1)
    write_las(tmp_path / "s.las", xyz, crs=32611, scale=0.001, creation_date=day, gps_time_type="week")
    write_las(tmp_path / "t.las", xyz, crs=32611, scale=0.001, creation_date=day, gps_time_type="week")
    assert (tmp_path / "s.las").read_bytes() == (tmp_path / "t.las").read_bytes()
    pc = read_point_cloud(tmp_path / "s.las")
    assert pc.meta["creation_date"] == day and pc.meta["gps_time_type"] == "week"
    assert pc.meta["scales"] == (0.001, 0.001, 0.001)
    assert pc.meta["offsets"] == tuple(float(v) for v in np.floor(xyz.min(axis=0)))
    np.testing.assert_allclose(pc.xyz, xyz, atol=0.0005 + 1e-9)


@pytest.mark.parametrize(
    "kw",
    [
        dict(binary=True),
        dict(binary=True, big_endian=True),
        dict(binary=False),
        dict(binary=True, double=True),
        dict(binary=True, big_endian=True, double=True),
    ],
)
def test_write_ply_roundtrip(tmp_path: Path, kw: dict) -> None:
    xyz = _cloud(300, origin=(0.0, 0.0, 0.0)) - 50.0
    inten = np.arange(300, dtype=np.float64)
    path = tmp_path / "t.ply"
    write_ply(path, xyz, intensity=inten, **kw)
    head = path.read_bytes()[:200]
    if not kw["binary"]:
        assert b"format ascii" in head
    elif kw.get("big_endian"):
        assert b"binary_big_endian" in head
    else:
        assert b"binary_little_endian" in head
    assert (b"property double x" in head) == bool(kw.get("double"))
    pc = read_point_cloud(path)
    tol = 1e-12 if kw.get("double") else 1e-4
    np.testing.assert_allclose(pc.xyz, xyz, atol=tol)
    np.testing.assert_array_equal(pc.intensity, inten.astype(np.float32))
    assert pc.crs is None and pc.classification is None and pc.gps_time is None
    assert pc.meta["format"] == "ply"


@pytest.mark.parametrize("binary", [True, False])
@pytest.mark.parametrize("double", [False, True])
def test_write_pcd_roundtrip(tmp_path: Path, binary: bool, double: bool) -> None:
    xyz = _cloud(200, origin=(0.0, 0.0, 0.0)) - 50.0
    path = tmp_path / "t.pcd"
    write_pcd(path, xyz, intensity=np.linspace(0, 1, 200), binary=binary, double=double)
    head = path.read_bytes()[:300]
    assert head.startswith(b"VERSION 0.7") and (b"DATA binary" if binary else b"DATA ascii") in head
    pc = read_point_cloud(path)
    tol = 1e-8 if double else 1e-4
    np.testing.assert_allclose(pc.xyz, xyz, atol=tol)
    np.testing.assert_allclose(pc.intensity, np.linspace(0, 1, 200), atol=1e-6)
    assert pc.meta["format"] == "pcd" and pc.meta["pcd_encoding"] == ("binary" if binary else "ascii")
    pc2 = write_pcd(tmp_path / "n.pcd", xyz)  # no intensity
    assert pc2 is None and read_point_cloud(tmp_path / "n.pcd").intensity is None


def test_read_pcd_binary_compressed_and_pcl_ascii(tmp_path: Path) -> None:
    xyz = np.repeat(np.arange(20, dtype=np.float32), 15).reshape(100, 3)  # compressible (lzf)
    pypcd4.PointCloud.from_xyz_points(xyz).save(
        tmp_path / "c.pcd", encoding=pypcd4.Encoding.BINARY_COMPRESSED
    )
    pc = read_point_cloud(tmp_path / "c.pcd")
    np.testing.assert_array_equal(pc.xyz, xyz.astype(np.float64))
    assert pc.meta["pcd_encoding"] == "binary_compressed"
    pcl = (
        b"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\n"
        b"TYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 3\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 3\nDATA ascii\n"
        b"1 2 3 4\n5 6 7 8\n9 10 11 12\n"
    )
    pc = read_point_cloud(pcl, name="pcl.pcd")
    np.testing.assert_array_equal(pc.xyz, [[1, 2, 3], [5, 6, 7], [9, 10, 11]])
    np.testing.assert_array_equal(pc.intensity, [4, 8, 12])
    assert pc.meta["source"] == "pcl.pcd"


def test_bytes_and_path_agree_and_bounds(tmp_path: Path) -> None:
    xyz = _cloud(300)
    write_las(tmp_path / "a.laz", xyz, crs=32611)
    a = read_point_cloud(tmp_path / "a.laz")
    b = read_point_cloud((tmp_path / "a.laz").read_bytes(), name="upload.laz")
    np.testing.assert_array_equal(a.xyz, b.xyz)
    assert (
        b.meta["source"] == "upload.laz"
        and read_point_cloud((tmp_path / "a.laz").read_bytes()).meta["source"] == "<upload>"
    )
    box = (500_020.0, 5_600_010.0, 500_060.0, 5_600_070.0)
    c = read_point_cloud(tmp_path / "a.laz", bounds=box)
    inside = (
        (a.xyz[:, 0] >= box[0]) & (a.xyz[:, 0] <= box[2]) & (a.xyz[:, 1] >= box[1]) & (a.xyz[:, 1] <= box[3])
    )
    np.testing.assert_array_equal(c.xyz, a.xyz[inside])
    write_ply(tmp_path / "a.ply", xyz, double=True)
    d = read_point_cloud(tmp_path / "a.ply", bounds=box)
    assert len(d) == int(inside.sum())


def test_writers_refuse_bad_arrays(tmp_path: Path) -> None:
    with pytest.raises(InvalidPointCloud, match="shape"):
        write_ply(tmp_path / "x.ply", np.zeros((5, 2)))
    bad = np.zeros((5, 3))
    bad[2, 1] = np.nan
    with pytest.raises(InvalidPointCloud, match="NaN"):
        write_las(tmp_path / "x.las", bad, crs=32611)
    with pytest.raises(InvalidPointCloud, match="intensity"):
        write_pcd(tmp_path / "x.pcd", np.zeros((5, 3)), intensity=np.zeros(4))


# ----------------------------------------------------------------------------------------------------
# classes


def test_noise_classes_dropped(tmp_path: Path) -> None:
    xyz = _cloud(8)
    cls = np.array([1, 2, 7, 18, 5, 7, 6, 2], np.uint8)
    write_las(tmp_path / "n.laz", xyz, crs=32611, classification=cls)
    pc = read_point_cloud(tmp_path / "n.laz")
    np.testing.assert_array_equal(pc.classification, [1, 2, 5, 6, 2])
    np.testing.assert_allclose(pc.xyz, xyz[~np.isin(cls, [7, 18])], atol=0.006)
    assert pc.meta["points_dropped"] == 3 and pc.meta["points_read"] == 8
    keep = read_point_cloud(tmp_path / "n.laz", drop_classes=())
    assert len(keep) == 8
    more = read_point_cloud(tmp_path / "n.laz", drop_classes=(7, 18, 2))
    np.testing.assert_array_equal(more.classification, [1, 5, 6])
    chunks = list(iter_las_chunks(tmp_path / "n.laz", chunk_size=3))
    assert [len(c) for c in chunks] == [2, 1, 2]  # [1,2,7] [18,5,7] [6,2]
    assert chunks[-1].meta["points_dropped"] == 3


# ----------------------------------------------------------------------------------------------------
# sniffing


def test_sniff_format(als_data: Path, tmp_path: Path) -> None:
    assert sniff_format((als_data / "simple.las").read_bytes()[:4096]) == "las"
    assert sniff_format((als_data / "simple.laz").read_bytes()[:4096]) == "laz"
    assert sniff_format((als_data / "autzen_trim.laz").read_bytes()[:4096]) == "laz"
    assert sniff_format((als_data / "simple.copc.laz").read_bytes()[:4096]) == "copc"
    write_ply(tmp_path / "a.ply", _cloud(3), binary=False)
    write_pcd(tmp_path / "a.pcd", _cloud(3))
    assert sniff_format((tmp_path / "a.ply").read_bytes()) == "ply"
    assert sniff_format((tmp_path / "a.pcd").read_bytes()) == "pcd"
    assert sniff_format(b"# .PCD v.7 - Point Cloud Data file format\nVERSION .7\n") == "pcd"
    assert sniff_format(b"\x89PNG\r\n") is None
    assert sniff_format(b"plyx") is None


def test_fmt_override(als_data: Path, tmp_path: Path) -> None:
    data = (als_data / "simple.copc.laz").read_bytes()
    assert read_point_cloud(data, fmt="laz").meta["format"] == "laz"
    assert read_point_cloud(data).meta["format"] == "copc"
    with pytest.raises(InvalidPointCloud, match="PLY"):
        read_point_cloud(data, fmt="ply", name="x.laz")
    with pytest.raises(UnsupportedFormat, match="unknown format 'xyz'"):
        read_point_cloud(data, fmt="xyz")


# ----------------------------------------------------------------------------------------------------
# real ALS files


def test_read_autzen(als_data: Path) -> None:
    pc = read_point_cloud(als_data / "autzen_trim.laz")
    assert len(pc) == 110_000 and pc.meta["header_point_count"] == 110_000
    assert set(np.unique(pc.classification).tolist()) == {1, 2}
    assert pc.crs is not None and pc.crs.is_projected
    assert pc.meta["crs_source"] == "file" and pc.meta["format"] == "laz"
    assert pc.gps_time is not None and pc.gps_time.dtype == np.float64
    assert pc.meta["creation_date"].year == 2015
    lo, hi = pc.xyz.min(axis=0), pc.xyz.max(axis=0)
    assert 636_000 < lo[0] < hi[0] < 637_200 and 848_900 < lo[1] < hi[1] < 849_500


def test_iter_las_chunks_matches_full_read(als_data: Path) -> None:
    full = read_point_cloud(als_data / "autzen_trim.laz")
    chunks = list(iter_las_chunks(als_data / "autzen_trim.laz", chunk_size=40_000))
    assert [len(c) for c in chunks] == [40_000, 40_000, 30_000]
    np.testing.assert_array_equal(np.concatenate([c.xyz for c in chunks]), full.xyz)
    assert all(c.crs is not None for c in chunks)


@pytest.mark.parametrize(
    "name,count,fmt,point_format,has_crs",
    [
        ("append-bug.laz", 37_805, "laz", 8, True),
        ("1_4_w_evlr.laz", 1_000, "laz", 6, True),
        ("simple.las", 1_065, "las", 3, False),
        ("simple.laz", 1_065, "laz", 3, False),
        ("extrabytes.las", 1_065, "las", 3, False),
        ("simple.copc.laz", 1_065, "copc", 7, True),
    ],
)
def test_read_real_files(
    als_data: Path, name: str, count: int, fmt: str, point_format: int, has_crs: bool
) -> None:
    pc = read_point_cloud(als_data / name)
    assert pc.meta["header_point_count"] == count
    assert pc.meta["points_read"] == count
    assert len(pc) == count - pc.meta["points_dropped"]
    assert pc.meta["format"] == fmt and pc.meta["point_format"] == point_format
    assert (pc.crs is not None) == has_crs
    assert np.isfinite(pc.xyz).all()
    info = las_info(als_data / name)
    assert info.point_count == count and info.format == fmt


def test_simple_las_equals_laz(als_data: Path) -> None:
    a = read_point_cloud(als_data / "simple.las")
    b = read_point_cloud(als_data / "simple.laz")
    np.testing.assert_array_equal(a.xyz, b.xyz)
    np.testing.assert_array_equal(a.classification, b.classification)


def test_copc_bounds_query(als_data: Path) -> None:
    path = als_data / "simple.copc.laz"
    full = read_point_cloud(path)
    lo, hi = full.xyz.min(axis=0), full.xyz.max(axis=0)
    box = (lo[0], lo[1], 0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]))
    part = read_point_cloud(path, bounds=box)
    assert part.meta["format"] == "copc" and part.meta["bounds_query"] == box
    inside = (
        (full.xyz[:, 0] >= box[0])
        & (full.xyz[:, 0] <= box[2])
        & (full.xyz[:, 1] >= box[1])
        & (full.xyz[:, 1] <= box[3])
    )
    assert 0 < len(part) < len(full)
    assert len(part) == int(inside.sum())
    key = np.lexsort(part.xyz.T)
    ref = full.xyz[inside]
    np.testing.assert_allclose(part.xyz[key], ref[np.lexsort(ref.T)], atol=1e-9)
    assert part.crs is not None and part.crs.is_compound
    empty = read_point_cloud(path, bounds=(0.0, 0.0, 1.0, 1.0))
    assert len(empty) == 0 and empty.xyz.shape == (0, 3)


def test_explicit_crs_overrides(als_data: Path) -> None:
    pc = read_point_cloud(als_data / "simple.las", crs="EPSG:2992")
    assert pc.crs.to_epsg() == 2992 and pc.meta["crs_source"] == "explicit" and pc.meta["file_crs"] is None
    pc = read_point_cloud(als_data / "append-bug.laz", crs=2154)
    assert pc.meta["crs_source"] == "explicit" and pc.meta["file_crs"].to_epsg() == 2154
    with pytest.raises(InvalidPointCloud, match="not understood"):
        read_point_cloud(als_data / "simple.las", crs="EPSG:not-a-code")


# ----------------------------------------------------------------------------------------------------
# bad input


def _raises(data: bytes | Path, match: str, **kw) -> InvalidPointCloud:
    with pytest.raises(InvalidPointCloud, match=match) as ei:
        read_point_cloud(data, **kw)
    return ei.value


def test_empty_inputs(tmp_path: Path) -> None:
    (tmp_path / "e.laz").write_bytes(b"")
    _raises(tmp_path / "e.laz", r"e\.laz: empty file")
    _raises(b"", "empty upload")
    _raises(tmp_path / "missing.laz", "no such file")


def test_unsupported_format(tmp_path: Path) -> None:
    (tmp_path / "x.png").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(100))
    err = _raises(tmp_path / "x.png", "unsupported")
    assert isinstance(err, UnsupportedFormat) and "x.png" in str(err)
    assert isinstance(_raises(b"hello world" * 5, "unsupported"), UnsupportedFormat)


@pytest.mark.parametrize("frac", [0.05, 0.5, 0.999])
def test_truncated_laz(als_data: Path, tmp_path: Path, frac: float) -> None:
    data = (als_data / "autzen_trim.laz").read_bytes()
    path = tmp_path / "cut.laz"
    path.write_bytes(data[: int(len(data) * frac)])
    err = _raises(path, r"cut\.laz: truncated LAZ file \(header says 110000 points")
    assert str(path) in str(err)


def test_truncated_las_and_header_count(als_data: Path, tmp_path: Path) -> None:
    data = (als_data / "simple.las").read_bytes()
    _raises(data[: len(data) // 2], r"truncated LAS file \(header says 1065 points, only \d+ fit")
    _raises(data[:100], r"truncated LAS header \(100 bytes")
    big = bytearray(data)
    big[107:111] = struct.pack("<I", 1_000_000)  # legacy point count
    _raises(bytes(big), r"header says 1000000 points")


def test_laz_header_count_larger_than_file(als_data: Path) -> None:
    big = bytearray((als_data / "autzen_trim.laz").read_bytes())
    big[107:111] = struct.pack("<I", 200_000)
    err = _raises(bytes(big), r"ends before the 200000 points its header promises", name="big.laz")
    assert "big.laz" in str(err) and "chunk table has room for 150000" in str(err)


@pytest.mark.parametrize("seed", [0, 1])
def test_corrupt_laz_flipped_bytes(als_data: Path, seed: int) -> None:
    data = bytearray((als_data / "autzen_trim.laz").read_bytes())
    rng = np.random.default_rng(seed)
    for i in rng.integers(2_000, len(data) - 100, 50):
        data[i] ^= 0xFF
    _raises(bytes(data), "LAZ", name="flipped.laz")


def test_lazrs_panic_is_converted(als_data: Path) -> None:
    # three bytes in simple.laz's LASzip VLR that make lazrs panic ("mid > len") as of lazrs 0.8
    data = bytearray((als_data / "simple.laz").read_bytes())
    for pos, val in ((227, 9), (305, 180), (323, 4)):
        data[pos] = val
    err = _raises(bytes(data), "panic.laz: ", name="panic.laz")
    cause = err.__cause__
    assert cause is not None
    if type(cause).__name__ == "PanicException":
        assert not isinstance(cause, Exception)


def test_converting_baseexceptions() -> None:
    class FakePanic(BaseException):
        pass

    with pytest.raises(InvalidPointCloud, match="src: doing it .FakePanic: boom"):
        with aio._converting("src", "doing it"):
            raise FakePanic("boom")
    for exc in (KeyboardInterrupt, SystemExit, GeneratorExit):
        with pytest.raises(exc):
            with aio._converting("src", "x"):
                raise exc()


def _ply_bytes(arr: np.ndarray, element: str = "vertex") -> bytes:
    import io

    buf = io.BytesIO()
    plyfile.PlyData([plyfile.PlyElement.describe(arr, element)]).write(buf)
    return buf.getvalue()


def _pcd_bytes(arrays: list[np.ndarray], fields: tuple[str, ...]) -> bytes:
    import io

    buf = io.BytesIO()
    pypcd4.PointCloud.from_points(arrays, fields, [a.dtype for a in arrays]).save(buf)
    return buf.getvalue()


def test_nonfinite_refused(tmp_path: Path) -> None:
    xyz = np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32)
    xyz[3, 0], xyz[9, 2] = np.nan, np.inf
    arr = np.empty(50, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    arr["x"], arr["y"], arr["z"] = xyz.T
    _raises(_ply_bytes(arr), r"scan\.ply: 2 of 50 points have non-finite", name="scan.ply")
    _raises(_pcd_bytes([xyz[:, 0], xyz[:, 1], xyz[:, 2]], ("x", "y", "z")), "non-finite")
    txt = b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n1 2 3\nnan 1 1\n"
    _raises(txt, "1 of 2 points have non-finite")


def test_missing_xyz_fields() -> None:
    arr = np.zeros(10, dtype=[("y", "f4"), ("z", "f4")])
    _raises(_ply_bytes(arr), r"lack the coordinate field\(s\) x")
    _raises(_ply_bytes(np.zeros(3, dtype=[("x", "f4")]), "face"), "no 'vertex' element")
    _raises(_pcd_bytes([np.zeros(5, np.float32)] * 2, ("x", "y")), r"lacks the coordinate field\(s\) z")
    _raises(_ply_bytes(np.zeros(0, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])), "holds no points")


def test_truncated_ply_and_pcd(tmp_path: Path) -> None:
    xyz = np.random.default_rng(0).normal(size=(100, 3))
    for binary in (True, False):
        write_ply(tmp_path / "a.ply", xyz, binary=binary)
        data = (tmp_path / "a.ply").read_bytes()
        _raises(data[: len(data) * 2 // 3], "PLY file")
        write_pcd(tmp_path / "a.pcd", xyz, binary=binary)
        data = (tmp_path / "a.pcd").read_bytes()
        _raises(data[: len(data) * 2 // 3], "PCD")
    write_pcd(tmp_path / "b.pcd", xyz, binary=True)
    data = (tmp_path / "b.pcd").read_bytes()
    _raises(data[:-12], r"truncated PCD data \(header says 100 points, only 99")  # one whole point short


# ----------------------------------------------------------------------------------------------------
# tools/fetch_test_data.py (offline: a fake downloader serves a local archive)


@pytest.fixture(scope="module")
def fetch_mod(repo_script):  # noqa: ANN001, ANN201
    return repo_script("tools/fetch_test_data.py")


def _make_archive(tmp_path: Path, kind: str) -> Path:
    import tarfile
    import zipfile

    src = tmp_path / "src"
    (src / "pkg-1.0" / "data").mkdir(parents=True)
    (src / "pkg-1.0" / "data" / "a.bin").write_bytes(b"\x00\x01payload")
    (src / "pkg-1.0" / "mod.py").write_text("X = 1\n")
    if kind == "sdist":
        arc = tmp_path / "pkg-1.0.tar.gz"
        with tarfile.open(arc, "w:gz") as tf:
            tf.add(src / "pkg-1.0", arcname="pkg-1.0")
    else:
        arc = tmp_path / "pkg-1.0-py3-none-any.whl"
        with zipfile.ZipFile(arc, "w") as zf:
            zf.write(src / "pkg-1.0" / "data" / "a.bin", "pkg-1.0/data/a.bin")
            zf.write(src / "pkg-1.0" / "mod.py", "pkg-1.0/mod.py")
    return arc


@pytest.mark.parametrize("kind", ["sdist", "wheel"])
def test_fetch_entry_offline(fetch_mod, tmp_path: Path, kind: str) -> None:
    import shutil

    arc = _make_archive(tmp_path, kind)
    calls: list[int] = []

    def fake_download(entry, dest: Path) -> Path:
        calls.append(1)
        return Path(shutil.copy(arc, dest))

    entry = fetch_mod.Entry(
        package="pkg",
        version="1.0",
        kind=kind,
        sha256=fetch_mod.sha256_of(arc),
        members={"pkg-1.0/data/a.bin": "d/a.bin", "pkg-1.0/mod.py": "third_party/pkg_mod.py"},
        shared_subdir="data",
    )
    shared, cache = tmp_path / "empty-shared", tmp_path / "cache"
    shared.mkdir()
    msg = fetch_mod.fetch_entry(entry, shared=shared, cache=cache, download=fake_download)
    assert "sha256 verified" in msg and len(calls) == 1
    assert (cache / "d" / "a.bin").read_bytes() == b"\x00\x01payload"
    assert (cache / "third_party" / "pkg_mod.py").read_text() == "X = 1\n"
    assert "already present" in fetch_mod.fetch_entry(
        entry, shared=shared, cache=cache, download=fake_download
    )
    assert len(calls) == 1  # idempotent: no second download
    fetch_mod.fetch_entry(entry, shared=shared, cache=cache, force=True, download=fake_download)
    assert len(calls) == 2
    # a complete shared folder is used as is
    (shared / "data").mkdir()
    (shared / "data" / "a.bin").write_bytes(b"x")
    (shared / "data" / "pkg_mod.py").write_text("")
    assert "using shared" in fetch_mod.fetch_entry(
        entry, shared=shared, cache=tmp_path / "c2", download=fake_download
    )
    # a wrong hash or a missing member is refused and writes nothing
    bad = fetch_mod.Entry("pkg", "1.0", kind, "0" * 64, entry.members)
    with pytest.raises(fetch_mod.FetchError, match="sha256 mismatch"):
        fetch_mod.fetch_entry(bad, shared=shared, cache=tmp_path / "c3", download=fake_download)
    assert not (tmp_path / "c3").exists()
    missing = fetch_mod.Entry("pkg", "1.0", kind, entry.sha256, {"pkg-1.0/nope.txt": "n.txt"})
    with pytest.raises(fetch_mod.FetchError, match="not found"):
        fetch_mod.fetch_entry(missing, shared=shared, cache=tmp_path / "c4", download=fake_download)


def test_fetch_table_and_no_shared_path(fetch_mod, als_data: Path, tmp_path: Path) -> None:
    import shutil

    laspy_entry, reid_entry = fetch_mod.ENTRIES
    assert (laspy_entry.package, laspy_entry.version, laspy_entry.kind) == ("laspy", "2.7.0", "sdist")
    assert sorted(Path(t).name for t in laspy_entry.members.values()) == sorted(fetch_mod.ALS_FILES)
    assert all(t.startswith("als-data/") for t in laspy_entry.members.values())
    assert list(reid_entry.members.values()) == ["third_party/torchreid_rerank.py"]
    assert all(len(e.sha256) == 64 and int(e.sha256, 16) >= 0 for e in fetch_mod.ENTRIES)
    empty, cache = tmp_path / "no-shared", tmp_path / "cache"
    empty.mkdir()
    assert fetch_mod.als_data_dir(shared=empty, cache=cache) is None
    # with the files already in the cache, the no-shared path needs no network
    for name in fetch_mod.ALS_FILES:
        (cache / "als-data").mkdir(parents=True, exist_ok=True)
        shutil.copy(als_data / name, cache / "als-data" / name)
    (cache / "third_party").mkdir()
    (cache / "third_party" / "torchreid_rerank.py").write_text("")
    assert fetch_mod.main(["--shared", str(empty), "--cache", str(cache)]) == 0
    assert fetch_mod.als_data_dir(shared=empty, cache=cache) == cache / "als-data"


@pytest.mark.parametrize("fmt", ["binary_little_endian", "ascii"])
def test_ply_header_count_larger_than_file(fmt: str) -> None:
    head = f"ply\nformat {fmt} 1.0\nelement vertex 1000000000000\nproperty float x\nproperty float y\n"
    data = (head + "property float z\nend_header\n").encode() + bytes(120)
    # refused from the header alone (no 10 TiB allocation)
    _raises(data, r"huge\.ply: truncated PLY file \(header says 1000000000000 vertex", name="huge.ply")
