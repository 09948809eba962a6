"""``agloc index`` / ``agloc verify``: a tiny synthetic city (three LAZ files, UTM 11N) indexed with a
deterministic stand-in embedder; resume after a simulated ``kill -9``; append == from scratch; the real ALS
files checked against an independent tiling computed here with laspy + pyproj."""

from __future__ import annotations

import datetime as dt
import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from indexer.index_commands import configure_index, configure_verify, run_verify
from indexer.index_pipeline import IndexConfig, IndexJobError, run_index
from indexer.io import gps_to_utc
from indexer.store import MANIFEST, Store, verify_store

E0, N0 = 703000.0, 5662000.0  # multiples of the 19 m stride
GPS_T = 4.0e8  # adjusted standard GPS time (s): GPS 1.4e9 s
TESTS = Path(__file__).resolve().parent


class ToyEmbedder:
    """Deterministic stand-in: a 4×4×4 occupancy histogram, seeded random projection to 16 dims, L2-normalised.
    Each tile is embedded on its own, so the output does not depend on the batch."""

    name = "toy-histogram"
    model_hash = "0" * 63 + "1"
    config = {"bins": 4, "dim": 16}
    dim = 16

    def __init__(self) -> None:
        self.proj = np.random.default_rng(7).standard_normal((64, 16)).astype(np.float64)

    def embed(self, points: np.ndarray) -> np.ndarray:
        out = np.zeros((len(points), 16), dtype=np.float32)
        for b, p in enumerate(points):
            q = np.clip(((p + 1.0) * 2).astype(np.int64), 0, 3)
            h = np.bincount(q[:, 0] * 16 + q[:, 1] * 4 + q[:, 2], minlength=64).astype(np.float64)
            v = h @ self.proj
            out[b] = v / np.linalg.norm(v)
        return out


class PolarToyEmbedder(ToyEmbedder):
    """The stand-in with a polar occupancy grid (8 rings, 16 sectors, 2 heights) and test-time rotations, as a
    polar network that keeps its sectors has: the store then keeps each tile's occupancy."""

    name = "toy-histogram-polar"
    model_hash = "0" * 63 + "2"
    grid = (8, 16, (1.0, 3.0))
    query_rotations = 16

    def occupancy(self, points: np.ndarray) -> np.ndarray:
        import torch

        from model.network.polar import PolarConfig, polar_occupancy

        cfg = PolarConfig(rings=8, sectors=16, heights_m=(1.0, 3.0))
        return polar_occupancy(torch.from_numpy(np.asarray(points, np.float32)), cfg).numpy().astype(bool)


def crash_after(n: int) -> Callable[[int], None]:
    """An ``on_shard`` hook for ``run_index`` that ends the process with status 137 right after its ``n``-th shard
    (as a ``kill -9`` would, with no clean-up)."""
    def hook(count: int) -> None:
        if count >= n:
            os._exit(137)
    return hook


def _write_file(path: Path, x0: float, y0: float, w: float, h: float, seed: int) -> None:
    from indexer.io import write_las

    rng = np.random.default_rng(seed)
    n = int(w * h * 0.6)
    xy = rng.uniform((x0, y0), (x0 + w, y0 + h), (n, 2))
    ground = rng.random(n) < 0.55
    z = np.where(ground, 100.0 + 0.01 * (xy[:, 0] - E0), 100.0 + rng.uniform(2, 20, n))
    cls = np.where(ground, 2, 6).astype(np.uint8)
    write_las(path, np.column_stack([xy, z]), crs="EPSG:32611", classification=cls,
              gps_time=GPS_T + rng.uniform(0, 600, n))


@pytest.fixture(scope="module")
def city(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("city")
    _write_file(d / "a.laz", E0, N0, 150, 120, 1)
    _write_file(d / "b.laz", E0 + 150, N0, 150, 120, 2)
    _write_file(d / "c.laz", E0, N0 + 120, 300, 80, 3)
    return d


def _cfg(inputs: list[str], out: Path, **kw: object) -> IndexConfig:
    base: dict[str, object] = {"city": "toy", "min_points": 300, "batch_size": 16, "progress": False}
    base.update(kw)
    return IndexConfig(inputs=inputs, out=out, **base)  # type: ignore[arg-type]


def _same_store(a: Path, b: Path) -> None:
    ma = json.loads((a / MANIFEST).read_text())
    mb = json.loads((b / MANIFEST).read_text())
    ma.pop("created_utc")
    mb.pop("created_utc")
    assert ma == mb
    for name in ma["files"]:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name


def test_index_city(tmp_path: Path, city: Path) -> None:
    out = tmp_path / "store"
    summary = run_index(_cfg([str(city / "a.laz"), str(city / "b.laz")], out), embedder=ToyEmbedder())
    # Centres: multiples of 19 m inside [E0, E0+300) × [N0, N0+120): 16 × 7, all dense enough.
    assert summary.tiles == summary.embedded == 112 and not summary.skipped
    assert "tiles written: 112" in summary.text() and "peak RSS" in summary.text()
    with Store.open(out, expected_model_hash=ToyEmbedder.model_hash) as s:
        assert len(s) == 112 and s.utm_zone == "11N" and s.city == "toy" and s.dim == 16
        t = s.tile("toy-11N-703038-5662057")
        assert t is not None and t.easting == E0 + 38 and t.northing == N0 + 57
        assert t.source_files == ["a.laz"] and 0 < t.n_nonground < t.n_points
        expect = (dt.datetime(1980, 1, 6) + dt.timedelta(seconds=GPS_T + 1e9 + 300)).date().isoformat()
        assert t.acquisition_date == expect and t.date_source == "gps_time"
        border = s.tile("toy-11N-703152-5662057")
        assert border is not None and border.source_files == ["a.laz", "b.laz"]  # cut across the file border
        m = s.manifest
        assert [src["name"] for src in m["sources"]] == ["a.laz", "b.laz"]
        assert all(len(src["sha256"]) == 64 and src["size_bytes"] > 0 for src in m["sources"])
        assert m["model"]["name"] == "toy-histogram" and m["tile_size_m"] == 100 and m["stride_m"] == 19
    assert verify_store(out).ok
    with pytest.raises(IndexJobError, match="exists"):
        run_index(_cfg([str(city / "a.laz")], out), embedder=ToyEmbedder())
    with pytest.raises(IndexJobError, match="no tiles to write"):
        run_index(_cfg([str(city / "a.laz")], tmp_path / "empty", min_points=10**6), embedder=ToyEmbedder())
    par = tmp_path / "par"  # preprocessing in 2 worker processes, overlapped with embedding: same store
    run_index(_cfg([str(city / "a.laz"), str(city / "b.laz")], par, workers=2), embedder=ToyEmbedder())
    _same_store(out, par)
    strips = tmp_path / "strips"  # tiled in strips of 3 grid columns: same store
    run_index(_cfg([str(city / "a.laz"), str(city / "b.laz")], strips, strip_width=57), embedder=ToyEmbedder())
    _same_store(out, strips)


def test_resume_after_kill(tmp_path: Path, city: Path) -> None:
    inputs = [str(city / "a.laz"), str(city / "b.laz")]
    ref = tmp_path / "ref"
    run_index(_cfg(inputs, ref), embedder=ToyEmbedder())
    out = tmp_path / "out"
    script = (
        "import sys; from pathlib import Path; sys.path.insert(0, sys.argv[1]);"
        "from test_index import ToyEmbedder, _cfg, crash_after; from indexer.index_pipeline import run_index;"
        "run_index(_cfg(sys.argv[3:], Path(sys.argv[2])), embedder=ToyEmbedder(), on_shard=crash_after(3))"
    )
    proc = subprocess.run([sys.executable, "-c", script, str(TESTS), str(out), *inputs],
                          cwd=str(TESTS.parent), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 137, proc.stderr
    partial = tmp_path / "out.partial"
    assert not out.exists() and len(list((partial / "shards").glob("*.json"))) == 3
    (partial / "shards" / "000003.npz.tmp").write_bytes(b"torn write")  # a half-written shard is discarded
    with pytest.raises(IndexJobError, match="different job"):
        run_index(_cfg(inputs, out, min_points=301, resume=True), embedder=ToyEmbedder())
    summary = run_index(_cfg(inputs, out, resume=True), embedder=ToyEmbedder())
    assert summary.resumed_tiles == 48 and not partial.exists()
    _same_store(ref, out)


def test_append_equals_scratch(tmp_path: Path, city: Path) -> None:
    """With an embedder that reads a polar grid, so the old tiles' occupancy is carried over too."""
    ab = [str(city / "a.laz"), str(city / "b.laz")]
    out = tmp_path / "store"
    run_index(_cfg(ab, out), embedder=PolarToyEmbedder())
    with Store.open(out) as s:
        assert s.occupancy is not None and len(s.occupancy) == len(s) and s.occupancy.grid == PolarToyEmbedder.grid
        assert s.manifest["occupancy"]["bytes_per_tile"] == 2 * 8 * 16 // 8
        assert s.occupancy.unpacked(np.arange(len(s))).any(axis=(1, 2, 3)).all()  # every tile stands above 1 m
    assert verify_store(out).ok
    summary = run_index(_cfg([str(city)], out, append=True), embedder=PolarToyEmbedder())  # c.laz is new
    # Rows n = 0..57 m (4 rows × 16) are untouched by c.laz (footprints end ≤ N0+107 < N0+120 - 1 m).
    assert summary.kept == 64 and summary.tiles == 16 * 11 and summary.embedded == 16 * 11 - 64
    assert (tmp_path / "store.prev").is_dir()
    scratch = tmp_path / "scratch"
    run_index(_cfg([str(city)], scratch), embedder=PolarToyEmbedder())
    _same_store(scratch, out)
    with pytest.raises(IndexJobError, match="already in the store"):
        run_index(_cfg([str(city / "c.laz")], out, append=True), embedder=PolarToyEmbedder())
    with pytest.raises(IndexJobError, match="--min-points 99 differs"):
        run_index(_cfg([str(city / "c.laz")], tmp_path / "store.prev", append=True, min_points=99),
                  embedder=PolarToyEmbedder())
    # A crash between the two renames of the swap: --append --resume finishes it.
    import shutil

    shutil.copytree(out, tmp_path / "store.partial" / "store")
    shutil.rmtree(out)
    summary = run_index(_cfg([str(city)], out, append=True, resume=True), embedder=PolarToyEmbedder())
    assert summary.tiles == 176 and not (tmp_path / "store.partial").exists()
    _same_store(scratch, out)


def test_append_to_a_store_without_occupancy(tmp_path: Path, city: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A store indexed before stores kept the tiles' occupancy grows without it, and says so."""
    out = tmp_path / "store"
    run_index(_cfg([str(city / "a.laz"), str(city / "b.laz")], out), embedder=PolarToyEmbedder())
    manifest = json.loads((out / MANIFEST).read_text())
    del manifest["occupancy"], manifest["files"]["occupancy.npy"]
    (out / "occupancy.npy").unlink()
    (out / MANIFEST).write_text(json.dumps(manifest))
    capsys.readouterr()
    run_index(_cfg([str(city)], out, append=True), embedder=PolarToyEmbedder())
    assert "holds no tile occupancy" in capsys.readouterr().err
    with Store.open(out) as s:
        assert s.occupancy is None and len(s) == 176
    assert verify_store(out).ok


def test_out_url_builds_locally_then_pushes_and_append_pulls_first(tmp_path: Path, city: Path, s3_url: str) -> None:
    """``--out s3://...``: the store is built in the work directory and pushed; a second plain build to the URL is
    refused as for a local store; ``--append`` from another machine's empty work directory pulls the store first,
    and the pushed result equals a from-scratch build."""
    from indexer.remote import RemoteError, pull

    ab = [str(city / "a.laz"), str(city / "b.laz")]
    summary = run_index(_cfg(ab, tmp_path / "work", push_to=s3_url), embedder=ToyEmbedder())
    assert summary.pushed_to == s3_url and summary.pushed_bytes > 0 and "pushed to s3://" in summary.text()
    _same_store(tmp_path / "work", pull(s3_url, tmp_path / "copy"))
    with pytest.raises(RemoteError, match="holds a store; pass --append"):
        run_index(_cfg(ab, tmp_path / "other", push_to=s3_url), embedder=ToyEmbedder())
    run_index(_cfg([str(city)], tmp_path / "elsewhere", push_to=s3_url, append=True), embedder=ToyEmbedder())
    scratch = tmp_path / "scratch"
    run_index(_cfg([str(city)], scratch), embedder=ToyEmbedder())
    _same_store(scratch, pull(s3_url, tmp_path / "copy"))


def test_append_resume_after_kill(tmp_path: Path, city: Path) -> None:
    """``--append`` killed after its first shard, then ``--append --resume``: the swap (``STORE`` → ``STORE.prev``)
    runs and the store equals a from-scratch build (regression: ``prev`` was rebound to the job dict)."""
    out = tmp_path / "store"
    run_index(_cfg([str(city / "a.laz"), str(city / "b.laz")], out), embedder=ToyEmbedder())
    script = (
        "import sys; from pathlib import Path; sys.path.insert(0, sys.argv[1]);"
        "from test_index import ToyEmbedder, _cfg, crash_after; from indexer.index_pipeline import run_index;"
        "run_index(_cfg([sys.argv[3]], Path(sys.argv[2]), append=True), embedder=ToyEmbedder(),"
        " on_shard=crash_after(1))"
    )
    proc = subprocess.run([sys.executable, "-c", script, str(TESTS), str(out), str(city)],
                          cwd=str(TESTS.parent), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 137, proc.stderr
    assert (tmp_path / "store.partial" / "job.json").is_file() and not (tmp_path / "store.prev").exists()
    summary = run_index(_cfg([str(city)], out, append=True, resume=True), embedder=ToyEmbedder())
    assert summary.resumed_tiles > 0 and summary.tiles == 176 and summary.kept == 64
    assert (tmp_path / "store.prev").is_dir() and not (tmp_path / "store.partial").exists()
    scratch = tmp_path / "scratch"
    run_index(_cfg([str(city)], scratch), embedder=ToyEmbedder())
    _same_store(scratch, out)


def test_bad_file_stops_or_is_skipped(tmp_path: Path, city: Path, als_data: Path,
                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """A truncated real LAZ among the inputs: by default the job stops before writing anything, naming the file
    and the problem; with ``skip_bad_files`` it is listed in the manifest and the others are indexed. A decoder
    that dies in the sandbox (a Rust abort) is reported the same way."""
    import shutil

    d = tmp_path / "in"
    d.mkdir()
    shutil.copy(city / "a.laz", d / "a.laz")
    raw = (als_data / "autzen_trim.laz").read_bytes()
    (d / "bad.laz").write_bytes(raw[: len(raw) // 2])
    out = tmp_path / "store"
    with pytest.raises(IndexJobError, match=r"bad\.laz: truncated LAZ file.*--skip-bad-files"):
        run_index(_cfg([str(d)], out), embedder=ToyEmbedder())
    assert not out.exists() and not (tmp_path / "store.partial").exists()
    summary = run_index(_cfg([str(d)], out, skip_bad_files=True), embedder=ToyEmbedder())
    m = json.loads((out / MANIFEST).read_text())
    assert [s["name"] for s in m["sources"]] == ["a.laz"] and summary.tiles > 0
    assert "skipped files (unreadable): bad.laz: truncated LAZ file" in summary.text()
    (bad,) = m["skipped_sources"]
    assert bad["name"] == "bad.laz" and bad["path"] == str(d / "bad.laz") and "truncated" in bad["reason"]
    assert verify_store(out).ok
    import indexer.sandbox

    def crash(*args: object, **kw: object) -> None:
        raise indexer.sandbox.SandboxLimit("crash", "the decoder process died (signal 6)")

    monkeypatch.setattr(indexer.sandbox, "run_sandboxed", crash)
    with pytest.raises(IndexJobError, match=r"a\.laz: decoding hit the crash limit .*signal 6"):
        run_index(_cfg([str(d / "a.laz")], tmp_path / "s2"), embedder=ToyEmbedder())


def test_gps_to_utc_leap_seconds() -> None:
    from synth.city.als import adjusted_gps_time

    utc = dt.timezone.utc
    # GPS − UTC went from 17 to 18 s at 2017-01-01T00:00:00Z, when GPS clocks read 00:00:18.
    epoch = dt.datetime(1980, 1, 6, tzinfo=utc)
    gps_clock = dt.datetime(2017, 1, 1, 0, 0, 10, tzinfo=utc)
    assert gps_to_utc((gps_clock - epoch).total_seconds() - 1e9) == dt.datetime(2016, 12, 31, 23, 59, 53, tzinfo=utc)
    gps_clock = dt.datetime(2017, 1, 1, 0, 0, 20, tzinfo=utc)
    assert gps_to_utc((gps_clock - epoch).total_seconds() - 1e9) == dt.datetime(2017, 1, 1, 0, 0, 2, tzinfo=utc)
    when = dt.datetime(2020, 7, 15, 23, 59, 59, tzinfo=utc)  # the synthetic ALS's convention (18 leap seconds)
    assert gps_to_utc(adjusted_gps_time(when)) == when


def test_tile_dates_from_each_tiles_gps_time(tmp_path: Path) -> None:
    """One file flown on two days (west half on the 4th, east half on the 5th): each tile is dated by the median
    GPS time of its own points. A file with GPS week time is dated by its header's creation date."""
    from indexer.io import write_las
    from synth.city.als import adjusted_gps_time

    rng = np.random.default_rng(5)
    n = 200 * 120
    xy = rng.uniform((E0, N0), (E0 + 200, N0 + 120), (n, 2))
    ground = rng.random(n) < 0.5
    z = np.where(ground, 100.0, 100.0 + rng.uniform(2, 20, n))
    cls = np.where(ground, 2, 6).astype(np.uint8)
    day = [adjusted_gps_time(dt.datetime(2021, 3, d, 23, 0, tzinfo=dt.timezone.utc)) for d in (4, 5)]
    gps = np.where(xy[:, 0] < E0 + 100, day[0], day[1]) + rng.uniform(0, 600, n)  # 23:00-23:10 UTC
    write_las(tmp_path / "two_days.laz", np.column_stack([xy, z]), crs="EPSG:32611", classification=cls,
              gps_time=gps, creation_date=dt.date(2021, 3, 9))
    write_las(tmp_path / "week.laz", np.column_stack([xy + [1000.0, 0.0], z]), crs="EPSG:32611",
              classification=cls, gps_time=gps % 604800, gps_time_type="week", creation_date=dt.date(2019, 5, 6))
    run_index(_cfg([str(tmp_path / "two_days.laz")], tmp_path / "s1"), embedder=ToyEmbedder())
    with Store.open(tmp_path / "s1") as s:
        tiles = s.tiles_by_rows(range(len(s)))
        west = [t for t in tiles if t.easting + 50 < E0 + 100]
        east = [t for t in tiles if t.easting - 50 > E0 + 100]
        assert west and east and all(t.date_source == "gps_time" for t in tiles)
        assert {t.acquisition_date for t in west} == {"2021-03-04"}
        assert {t.acquisition_date for t in east} == {"2021-03-05"}
    run_index(_cfg([str(tmp_path / "week.laz")], tmp_path / "s2"), embedder=ToyEmbedder())
    with Store.open(tmp_path / "s2") as s:
        assert {(t.acquisition_date, t.date_source) for t in s.tiles_by_rows(range(len(s)))} == {
            ("2019-05-06", "header_creation_date")}


def test_cli_verify(tmp_path: Path, city: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import argparse

    out = tmp_path / "store"
    run_index(_cfg([str(city / "a.laz")], out), embedder=ToyEmbedder())
    p = argparse.ArgumentParser()
    configure_verify(p)
    assert run_verify(p.parse_args([str(out), "--sources"])) == 0
    assert "a.laz: sha256 matches" in capsys.readouterr().out
    (out / "tiles.sqlite").write_bytes((out / "tiles.sqlite").read_bytes() + b"x")
    assert run_verify(p.parse_args([str(out)])) == 1
    assert "FAIL" in capsys.readouterr().out
    pi = argparse.ArgumentParser()
    configure_index(pi)
    a = pi.parse_args(["x.laz", "--out", "s", "--city", "calgary", "--utm-zone", "11N", "--min-points", "50",
                       "--resume"])
    assert a.city == "calgary" and a.min_points == 50 and a.resume and a.tile_size == 100 and a.stride == 19
    assert a.raster_res == 0.5 and not a.skip_bad_files
    a = pi.parse_args(["x.laz", "--out", "s", "--raster-res", "1", "--skip-bad-files"])
    assert a.raster_res == 1.0 and a.skip_bad_files and a.engine == "local" and a.address is None
    a = pi.parse_args(["x.laz", "--out", "s", "--engine", "ray", "--address", "auto"])
    assert a.engine == "ray" and a.address == "auto"
    from indexer.index_commands import run_index as cli_index

    assert cli_index(pi.parse_args(["x.laz", "--out", str(tmp_path / "n"), "--batch-size", "0", "--stride", "0"])) == 2
    assert "--stride: Input should be greater than 0" in capsys.readouterr().err
    assert cli_index(pi.parse_args(["x.laz", "--out", str(tmp_path / "n"), "--work-dir", str(tmp_path / "w")])) == 2
    assert "--work-dir is for --out URL" in capsys.readouterr().err
    a = pi.parse_args(["x.laz", "--out", "s3://bucket/city", "--work-dir", "w"])
    assert a.out == "s3://bucket/city" and a.work_dir == "w"


# ------------------------------------------------------------------------------------------- real files


def _independent(path: Path, utm_epsg: int, min_points: int) -> dict[tuple[int, int], int]:
    """Centres (whole metres) → point count, for stride-multiple centres inside the data's UTM extent with at
    least ``min_points`` points in their 100 m square and as many non-ground (class != 2) ones."""
    import laspy
    import pyproj

    las = laspy.read(path)
    cls = np.asarray(las.classification)
    keep = ~np.isin(cls, (7, 18))
    tr = pyproj.Transformer.from_crs(las.header.parse_crs(), f"EPSG:{utm_epsg}", always_xy=True)
    e, n = tr.transform(np.asarray(las.x)[keep], np.asarray(las.y)[keep])
    cls = cls[keep]
    out = {}
    i0, i1 = int(np.ceil(e.min() / 19)), int(np.floor(e.max() / 19))
    j0, j1 = int(np.ceil(n.min() / 19)), int(np.floor(n.max() / 19))
    for j in range(j0, j1 + 1):
        for i in range(i0, i1 + 1):
            m = (np.abs(e - i * 19) <= 50) & (np.abs(n - j * 19) <= 50)
            if m.sum() >= min_points and (cls[m] != 2).sum() >= min_points:
                out[(i * 19, j * 19)] = int(m.sum())
    return out


@pytest.mark.parametrize(("name", "min_points", "zone", "lon_range", "lat_range", "date_source"), [
    ("autzen_trim.laz", 1000, "10N", (-123.2, -122.9), (43.9, 44.2), "header_creation_date"),
    ("append-bug.laz", 40, "31N", (2.0, 4.0), (43.0, 44.0), "gps_time"),
])
def test_real_files(tmp_path: Path, als_data: Path, name: str, min_points: int, zone: str,
                    lon_range: tuple[float, float], lat_range: tuple[float, float], date_source: str) -> None:
    out = tmp_path / "store"
    summary = run_index(_cfg([str(als_data / name)], out, city="real", min_points=min_points), embedder=ToyEmbedder())
    with Store.open(out) as s:
        assert s.utm_zone == zone
        expect = _independent(als_data / name, s.utm_epsg, min_points)
        tiles = s.tiles_by_rows(range(len(s)))
        got = {(round(t.easting), round(t.northing)): t.n_points for t in tiles}
        assert len(expect) > 5 and got == expect, summary.text()
        for t in tiles:
            assert lon_range[0] < t.lon < lon_range[1] and lat_range[0] < t.lat < lat_range[1]
            assert t.date_source == date_source and t.source_files == [name]
        x0, y0, x1, y1 = s.manifest["sources"][0]["utm_bounds"]  # the raster layer, z in metres (autzen: feet)
        dtm = s.raster_window((x0, y0, x1, y1), 1.0, "dtm").values
        ndsm = s.raster_window((x0, y0, x1, y1), 1.0, "ndsm").values
        assert np.isfinite(dtm).any() and np.nanmin(ndsm) >= 0.0
        if name == "autzen_trim.laz":  # Eugene, Oregon: ground ≈ 125 m; houses and trees
            assert np.isfinite(dtm).mean() > 0.95 and 110.0 < np.nanmedian(dtm) < 140.0
            assert np.nanpercentile(ndsm, 99) > 10.0
    assert verify_store(out).ok


# ------------------------------------------------------------------------------------------- stages alone


def _plan(inputs: list[str], out: Path, **kw: object) -> object:
    from indexer.index_pipeline import model_er_k
    from indexer.index_plan import check_target, plan_job
    from indexer.store import ModelInfo

    cfg = _cfg(inputs, out, **kw)
    emb = ToyEmbedder()
    return plan_job(cfg, check_target(cfg), ModelInfo.from_embedder(emb), model_er_k(emb))


def test_plan_stage_writes_nothing_and_picks_the_cells(tmp_path: Path, city: Path) -> None:
    """The plan of a fresh build covers every cell; the plan of an append restricts to the cells c.laz touches
    or that are new, the 176 − 64 the append test embeds; neither writes anything."""
    plan = _plan([str(city / "a.laz"), str(city / "b.laz")], tmp_path / "s")
    assert plan.restrict is None and plan.zone == "11N" and plan.utm_epsg == 32611  # type: ignore[attr-defined]
    assert [s.path.name for s in plan.sources] == ["a.laz", "b.laz"]  # type: ignore[attr-defined]
    assert plan.fingerprint()["inputs"][0][2] == plan.sources[0].sha256  # type: ignore[attr-defined]
    assert list(tmp_path.iterdir()) == []
    run_index(_cfg([str(city / "a.laz"), str(city / "b.laz")], tmp_path / "s"), embedder=ToyEmbedder())
    before = sorted(p.name for p in tmp_path.iterdir())
    plan = _plan([str(city)], tmp_path / "s", append=True)
    assert len(plan.restrict) == 16 * 11 - 64 and [s.path.name for s in plan.new_sources] == ["c.laz"]  # type: ignore
    plan.old.close()  # type: ignore[attr-defined]
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_strip_stage_in_process_equals_any_strip_width(tmp_path: Path, city: Path) -> None:
    """Stages 2–3 for each strip run in this process (no worker): the prepared tiles of narrow strips are those
    of one wide strip, numbered the same way, and resuming past tile 20 prepares only the later ones."""
    from indexer.index_stream import PreparedTile, StripJob, StripReport, plan_strips, prepare_strip

    def prepared(width: float, done_through: int = 0) -> tuple[dict[str, PreparedTile], int]:
        plan = _plan([str(city / "a.laz"), str(city / "b.laz")], tmp_path / "s", strip_width=width)
        job, tiles, consumed = StripJob.from_plan(plan), {}, 0  # type: ignore[arg-type]
        for strip in plan_strips(plan):  # type: ignore[arg-type]
            for item in prepare_strip(job, strip, consumed, done_through):
                if isinstance(item, StripReport):
                    consumed += item.tiles
                else:
                    tiles[item.tile_id] = item
        return tiles, consumed

    wide, n = prepared(1000.0)
    narrow, n_narrow = prepared(57.0)
    assert len(wide) == 112 and n == n_narrow == 112
    assert sorted(narrow) == sorted(wide)
    t = wide["toy-11N-703038-5662057"]
    assert t.points is not None and t.points.shape == (4096, 3) and t.source_files == ["a.laz"]
    assert np.array_equal(t.points, narrow[t.tile_id].points)
    later, n_later = prepared(1000.0, done_through=20)
    assert n_later == 112 and sorted(x.idx for x in later.values()) == list(range(21, 113))


def test_worker_stream_order_and_errors(tmp_path: Path) -> None:
    """A pool keeps the order of its inputs; an error in a worker process reaches the caller as itself."""
    from indexer.index_stream import Strip, StripJob, ordered_map, prepare_strip, stream_from_child
    from model.errors import InvalidPointCloud

    got = list(ordered_map(abs, [(i, -i) for i in range(30)], workers=2, window=2))
    assert got == [(i, i) for i in range(30)]
    job = StripJob(utm_epsg=32611, crs=None, stride=19.0, tile_size=100.0, min_points=300, policy="center",
                  chunk_size=1000, ground="auto", city="toy", zone="11N", workers=1, sources=(), restrict=None)
    bad = tmp_path / "bad.laz"
    bad.write_bytes(b"LASF" + bytes(400))
    with pytest.raises(InvalidPointCloud, match="bad.laz"):
        list(stream_from_child(prepare_strip, job, Strip((E0, N0, E0 + 100, N0 + 100), (str(bad),)), 0, 0))


def test_shards_roundtrip_and_torn_writes(tmp_path: Path) -> None:
    """Shards written, rescanned (a torn write and a shard without its json dropped) and read back."""
    from indexer.index_pipeline import Shards
    from indexer.store import TileRecord

    rec = TileRecord(tile_id="t", faiss_id=5, easting=1.0, northing=2.0, footprint_utm=(0, 0, 3, 4), n_points=9,
                     n_nonground=4)
    calls: list[int] = []
    s = Shards(tmp_path, on_shard=calls.append)
    s.write(np.ones((1, 16), np.float32), [rec], ["sparse"], 7)
    s.write(np.zeros((0, 16), np.float32), [], ["sparse"], 9)
    (tmp_path / "000002.npz").write_bytes(b"half")
    (tmp_path / "000002.json.tmp").write_bytes(b"torn")
    back = Shards.scan(tmp_path)
    assert calls == [1, 2] and (back.count, back.consumed, back.embedded) == (2, 9, 1)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["000000.json", "000000.npz", "000001.json", "000001.npz"]
    desc, occupancy, recs, skipped = back.read()
    assert desc.shape == (1, 16) and occupancy is None and recs == [rec] and skipped == {"sparse": 2}


def test_shards_keep_the_occupancy(tmp_path: Path) -> None:
    """A shard written with its tiles' occupancy reads back with it; one shard without makes the whole None."""
    from indexer.index_pipeline import Shards
    from indexer.store import TileRecord
    from model.visibility import PackedOccupancy

    recs = [TileRecord(tile_id=f"t{i}", faiss_id=i, easting=1.0, northing=2.0, footprint_utm=(0, 0, 3, 4), n_points=9,
                       n_nonground=4) for i in range(3)]
    bits = np.random.default_rng(0).integers(0, 256, (3, 32), dtype=np.uint8)
    grid = PolarToyEmbedder.grid
    s = Shards(tmp_path)
    s.write(np.ones((2, 16), np.float32), recs[:2], [], 2, PackedOccupancy(bits[:2], grid))
    s.write(np.zeros((0, 16), np.float32), [], ["sparse"], 3, None)  # no tiles: says nothing about occupancy
    s.write(np.ones((1, 16), np.float32), recs[2:], [], 4, PackedOccupancy(bits[2:], grid))
    _, occupancy, _, _ = Shards.scan(tmp_path).read()
    assert occupancy is not None and occupancy.grid == grid and np.array_equal(occupancy.bits, bits)
    s.write(np.ones((1, 16), np.float32), recs[:1], [], 5, None)
    assert Shards.scan(tmp_path).read()[1] is None


# ------------------------------------------------------------------------------------------- Ray engine


@pytest.fixture(scope="module")
def ray_cluster() -> object:
    """A local Ray cluster of 2 CPUs for the module (the workers import this test module for the stand-in)."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}})
    yield ray
    ray.shutdown()


class Interrupted(Exception):
    """Raised by the ``on_shard`` hook to stop a job in this process, leaving its partial directory."""


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # Ray Data's own deprecated settings
def test_ray_engine_equals_local_and_resumes(tmp_path: Path, city: Path, ray_cluster: object) -> None:
    """``engine="ray"`` on a 2-CPU local cluster, strips of 5 grid columns: the same store as the local engine,
    byte for byte; stopped after 3 shards and resumed on Ray (strip starts from ``strips.json``), the same again."""
    inputs = [str(city)]
    run_index(_cfg(inputs, tmp_path / "local", strip_width=95), embedder=ToyEmbedder())
    run_index(_cfg(inputs, tmp_path / "ray", strip_width=95, engine="ray"), embedder=ToyEmbedder())
    _same_store(tmp_path / "local", tmp_path / "ray")
    run_index(_cfg(inputs, tmp_path / "local-polar", strip_width=95), embedder=PolarToyEmbedder())
    run_index(_cfg(inputs, tmp_path / "ray-polar", strip_width=95, engine="ray"), embedder=PolarToyEmbedder())
    _same_store(tmp_path / "local-polar", tmp_path / "ray-polar")  # the occupancy too

    def stop(n: int) -> None:
        if n >= 3:
            raise Interrupted

    out = tmp_path / "resumed"
    with pytest.raises(Interrupted):
        run_index(_cfg(inputs, out, strip_width=95, engine="ray"), embedder=ToyEmbedder(), on_shard=stop)
    counts = json.loads((tmp_path / "resumed.partial" / "strips.json").read_text())["counts"]
    assert counts and all(c > 0 for c in counts)
    summary = run_index(_cfg(inputs, out, strip_width=95, engine="ray", resume=True), embedder=ToyEmbedder())
    assert summary.resumed_tiles == 48
    _same_store(tmp_path / "local", out)
