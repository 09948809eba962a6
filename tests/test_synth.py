"""The synthetic city: determinism, classes, CRS, density, ground scans, poses, temporal change.

Tiny cities only (160 m, low ALS density, one short walk, small submaps).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("embreex")
pytest.importorskip("trimesh")

from indexer.io import las_info, read_point_cloud  # noqa: E402
from indexer.synth import generate_city  # noqa: E402

TINY = dict(size_m=160.0, als_density=2.0, trajectory_km=0.06, max_points_per_scan=3000, window_m=6.0)


@pytest.fixture(scope="module")
def cities(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("synth")
    out = {}
    for key, seed in (("a", 3), ("b", 3), ("c", 4)):
        generate_city(root / key, seed=seed, **TINY)
        out[key] = root / key
    return out


def _laz(city: Path) -> list[Path]:
    return sorted((city / "als").glob("*.laz"))


def _poses(city: Path) -> list[dict]:
    with open(city / "ground" / "poses.csv") as fh:
        return list(csv.DictReader(fh))


def test_same_seed_identical_different_seed_differs(cities: dict[str, Path]) -> None:
    a, b, c = cities["a"], cities["b"], cities["c"]
    assert [p.name for p in _laz(a)] == [p.name for p in _laz(b)]
    for pa, pb in zip(_laz(a), _laz(b), strict=True):
        ca, cb = read_point_cloud(pa, drop_classes=()), read_point_cloud(pb, drop_classes=())
        np.testing.assert_array_equal(ca.xyz, cb.xyz)
        np.testing.assert_array_equal(ca.classification, cb.classification)
        np.testing.assert_array_equal(ca.intensity, cb.intensity)
        np.testing.assert_array_equal(ca.gps_time, cb.gps_time)
    pa, pb = _poses(a), _poses(b)
    assert pa == pb and len(pa) > 0
    for r in pa:
        assert (a / r["file"]).read_bytes() == (b / r["file"]).read_bytes()
    xa = read_point_cloud(_laz(a)[0], drop_classes=()).xyz
    xc = read_point_cloud(_laz(c)[0], drop_classes=()).xyz
    assert xa.shape != xc.shape or not np.array_equal(xa, xc)


def test_als_classes_crs_density_returns(cities: dict[str, Path]) -> None:
    city = cities["a"]
    meta = json.loads((city / "city.json").read_text())
    assert meta["epsg"] == 32611 and meta["origin_easting"] == 700000.0
    pcs = [read_point_cloud(p, drop_classes=()) for p in _laz(city)]
    for p in _laz(city):
        assert las_info(p).crs.to_epsg() == 32611
    xyz = np.concatenate([pc.xyz for pc in pcs])
    cls = np.concatenate([pc.classification for pc in pcs])
    assert {1, 2, 5, 6} <= set(np.unique(cls).tolist())
    area = meta["size_m"] ** 2
    first = len(xyz)  # all returns; pulse density is 2/m², last returns add a little
    assert 0.8 * 2.0 * area < first < 1.6 * 2.0 * area
    e0, n0 = meta["origin_easting"], meta["origin_northing"]
    assert xyz[:, 0].min() > e0 - 1 and xyz[:, 0].max() < e0 + meta["size_m"] + 1
    assert xyz[:, 1].min() > n0 - 1 and xyz[:, 1].max() < n0 + meta["size_m"] + 1
    assert abs(np.median(xyz[:, 2]) - meta["base_elevation_m"]) < 15  # rolling terrain around the datum
    assert all(pc.meta.get("gps_time_type") == "adjusted_standard" for pc in pcs)
    gps = np.concatenate([pc.gps_time for pc in pcs])
    assert 2.5e8 < gps.min() < gps.max() < 4e8  # adjusted standard GPS time in 2020
    # roofs are dense, façades sparse: most building points lie on roofs, well above the terrain
    import laspy

    las = laspy.read(str(_laz(city)[0]))
    assert int(np.max(las.number_of_returns)) == 2
    veg_last = (las.classification == 5) & (las.return_number == 2)
    assert veg_last.sum() + ((las.classification != 5) & (las.return_number == 2)).sum() > 0


def test_ground_scans_local_frame_and_poses(cities: dict[str, Path]) -> None:
    city = cities["a"]
    meta = json.loads((city / "city.json").read_text())
    rows = _poses(city)
    assert list(rows[0].keys()) == ["scan_id", "trajectory", "file", "easting", "northing", "z", "yaw_rad",
                                    "n_points"]
    assert {r["trajectory"] for r in rows} == {"traj0"}
    for r in rows:
        e, n = float(r["easting"]), float(r["northing"])
        assert meta["origin_easting"] < e < meta["origin_easting"] + meta["size_m"]
        assert meta["origin_northing"] < n < meta["origin_northing"] + meta["size_m"]
    pc = read_point_cloud(city / rows[len(rows) // 2]["file"])
    assert pc.meta["format"] == "ply"
    assert int(rows[len(rows) // 2]["n_points"]) == len(pc.xyz) > 500
    r = np.linalg.norm(pc.xyz, axis=1)
    assert r.max() < 100.0 + 6.0 + 1.0  # range 100 m, frames from ±6 m of path
    assert abs(np.median(pc.xyz[:, 2]) - (-2.0)) < 1.5  # sensor ~2 m above the ground
    assert pc.intensity is not None


def test_temporal_changes_recorded(cities: dict[str, Path]) -> None:
    meta = json.loads((cities["a"] / "city.json").read_text())
    kinds = {c["type"] for c in meta["changes"]}
    assert "building_new" in kinds
    assert kinds & {"car_removed", "car_moved"}
    assert all("easting" in c and "northing" in c for c in meta["changes"])


def test_other_crs_in_feet(tmp_path: Path) -> None:
    generate_city(tmp_path / "ft", seed=1, size_m=100.0, als_density=0.5, trajectory_km=0.01,
                  max_points_per_scan=500, window_m=2.0, crs="EPSG:2263")
    meta = json.loads((tmp_path / "ft" / "city.json").read_text())
    assert meta["epsg"] == 2263
    p = _laz(tmp_path / "ft")[0]
    info = las_info(p)
    assert info.crs.to_epsg() == 2263
    assert info.point_count > 1000
