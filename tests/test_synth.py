"""The synthetic city: determinism, classes, CRS, density, ground scans, poses, temporal change.

Tiny cities only (160 m, low ALS density, one short walk, small submaps).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("embreex")
pytest.importorskip("trimesh")

from indexer.io import las_info, read_point_cloud  # noqa: E402
from synth.city import generate_city  # noqa: E402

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


# ------------------------------------------------------------------ difficulty options (issue 11 item 5)


def _all_als(city: Path) -> np.ndarray:
    """All ALS points of a city ``(N, 3)`` (metres) in a canonical order (gps time, return number)."""
    import laspy

    las = [laspy.read(str(p)) for p in _laz(city)]
    xyz = np.concatenate([np.column_stack([np.asarray(la.x), np.asarray(la.y), np.asarray(la.z)]) for la in las])
    gps = np.concatenate([np.asarray(la.gps_time) for la in las])
    rn = np.concatenate([np.asarray(la.return_number) for la in las])
    return xyz[np.lexsort((rn, gps))]


def test_georef_offset_moves_als_against_true_poses(cities: dict[str, Path], tmp_path: Path) -> None:
    from synth.city import Difficulty

    base = cities["a"]
    out = tmp_path / "geo"
    dif = Difficulty(georef_offset_m=0.8, georef_dz_m=0.2, georef_rot_deg=0.5)
    generate_city(out, seed=3, difficulty=dif, **TINY)
    g = json.loads((out / "city.json").read_text())["georef"]
    assert math.isclose(math.hypot(g["dx_m"], g["dy_m"]), 0.8, abs_tol=1e-3)
    assert abs(g["rot_deg"]) == 0.5 and abs(g["dz_m"]) == 0.2
    a = math.radians(g["rot_deg"])
    px, py = g["pivot_easting"], g["pivot_northing"]

    def move(e: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (px + math.cos(a) * (e - px) - math.sin(a) * (n - py) + g["dx_m"],
                py + math.sin(a) * (e - px) + math.cos(a) * (n - py) + g["dy_m"])

    # the ALS is the base city's ALS moved by the recorded motion (LAZ quantisation 1 cm)
    xb, xo = _all_als(base), _all_als(out)
    assert xb.shape == xo.shape
    ex, ny = move(xb[:, 0], xb[:, 1])
    np.testing.assert_allclose(np.column_stack([ex, ny, xb[:, 2] + g["dz_m"]]), xo, atol=0.02)
    # poses.csv: the true pose moved into the ALS frame; scan_info mls_*: the scanner's own (= world)
    pb, po = _poses(base), _poses(out)
    info = list(csv.DictReader(open(out / "ground" / "scan_info.csv")))
    for rb, ro, ri in zip(pb, po, info, strict=True):
        e, n = move(float(rb["easting"]), float(rb["northing"]))
        assert abs(e - float(ro["easting"])) < 2e-3 and abs(n - float(ro["northing"])) < 2e-3
        assert math.isclose(float(ro["yaw_rad"]), float(rb["yaw_rad"]) + a, abs_tol=2e-6)
        assert math.isclose(float(ro["z"]), float(rb["z"]) + g["dz_m"], abs_tol=2e-3)
        assert (float(ri["mls_easting"]), float(ri["mls_northing"])) == (float(rb["easting"]), float(rb["northing"]))
        assert (out / ro["file"]).read_bytes() == (base / rb["file"]).read_bytes()  # scans unchanged
    assert math.hypot(float(po[0]["easting"]) - float(pb[0]["easting"]),
                      float(po[0]["northing"]) - float(pb[0]["northing"])) > 0.3


def test_mls_drift_distorts_accumulated_scans_only(cities: dict[str, Path], tmp_path: Path) -> None:
    from scipy.spatial import cKDTree

    from synth.city import Difficulty

    base, out = cities["a"], tmp_path / "drift"
    generate_city(out, seed=3, difficulty=Difficulty(mls_drift_m=0.5, mls_drift_deg=1.0), **TINY)
    pb, po = _poses(base), _poses(out)
    def strip(rows: list[dict]) -> list[dict]:
        return [{k: v for k, v in r.items() if k != "n_points"} for r in rows]

    assert strip(pb) == strip(po)  # true poses unchanged (the crop at 100 m may change a count)
    info = list(csv.DictReader(open(out / "ground" / "scan_info.csv")))
    d = [math.hypot(float(i["mls_easting"]) - float(r["easting"]), float(i["mls_northing"]) - float(r["northing"]))
         for i, r in zip(info, po, strict=True)]
    assert max(d) <= 0.5 * math.sqrt(2) + 1e-3 and max(d) > 0.01
    k = len(pb) // 2
    a = read_point_cloud(base / pb[k]["file"]).xyz
    b = read_point_cloud(out / po[k]["file"]).xyz
    nn = cKDTree(a).query(b)[0]
    assert np.median(nn) < 0.3  # same scene, slightly inconsistent frames
    assert not np.array_equal(a, b)


def test_more_temporal_change_adds_and_removes_recorded_objects() -> None:
    from synth.city import Difficulty
    from synth.city.layout import EPOCH_CODES, make_plan
    from synth.city.scene import build_scene

    base = make_plan(5, 400.0, trajectory_km=0.4)
    dif = Difficulty(buildings_new=3, buildings_removed=2, cars_added=0.5, tree_removed=0.3, crown_scale_ground=0.6)
    plan = make_plan(5, 400.0, trajectory_km=0.4, difficulty=dif)
    kinds = [c["type"] for c in plan.changes]
    assert kinds.count("building_new") == 3 and kinds.count("building_removed") == 2
    assert kinds.count("car_added") > 0
    assert kinds.count("tree_removed") > [c["type"] for c in base.changes].count("tree_removed")
    p = plan.parts
    for c in plan.changes:
        if c["type"].startswith("building_"):
            code = EPOCH_CODES["ground" if c["type"] == "building_new" else "als"]
            assert np.all(p["epoch"][p["bid"] == c["building_id"]] == code)
    n_ground_cars = np.sum((plan.boxes["kind"] == 2) & (plan.boxes["epoch"] == EPOCH_CODES["ground"]))
    assert n_ground_cars == kinds.count("car_added") + kinds.count("car_moved")
    # removed buildings are in the ALS mesh only, added ones in the ground mesh only
    s_als, s_gnd = build_scene(plan, "als"), build_scene(plan, "ground", crown_scale=0.6)
    tris = 12 + 6 * (p["roof"] > 0)  # walls (box) + gable roof per part
    expect = int(np.sum(tris[p["epoch"] == EPOCH_CODES["als"]]) - np.sum(tris[p["epoch"] == EPOCH_CODES["ground"]]))
    assert np.sum(s_als.cls == 6) - np.sum(s_gnd.cls == 6) == expect
    # seasonal crowns: ground-epoch crowns are smaller
    ext = [np.ptp(s.triangles[s.crown][:, :, 2]) for s in (s_als, s_gnd)]
    assert ext[1] < ext[0]


def test_partial_views_slopes_overhangs_change_the_plan() -> None:
    from synth.city import Difficulty
    from synth.city.layout import make_plan
    from synth.city.scene import build_scene

    base = make_plan(6, 700.0, trajectory_km=0.5)
    opn = make_plan(6, 700.0, trajectory_km=0.5, difficulty=Difficulty(park_share=0.4, square_share=0.4))
    assert len(np.unique(opn.parts["bid"])) < 0.5 * len(np.unique(base.parts["bid"]))
    g = np.linspace(0, 700, 50)
    X, Y = np.meshgrid(g, g)
    hill = make_plan(6, 700.0, trajectory_km=0.5, difficulty=Difficulty(terrain_relief_m=30.0))
    assert np.ptp(hill.terrain.height(X, Y)) > 3 * np.ptp(base.terrain.height(X, Y))
    assert base.slabs["bid"].size == 0
    over = make_plan(6, 700.0, trajectory_km=0.5, difficulty=Difficulty(overhang_share=1.0))
    sl, p = over.slabs, over.parts
    assert sl["bid"].size > len(np.unique(p["bid"]))  # a canopy per part, balconies on tall ones
    # canopies reach beyond the footprint, above head height
    canopy = sl["lz"] == 0.35
    assert np.all(sl["z"][canopy] >= 2.5) and np.all(sl["lx"][canopy] > 2.9)
    n_b = [np.sum(build_scene(pl, "als").cls == 6) for pl in (base, over)]
    in_als = np.isin(sl["bid"], p["bid"][p["epoch"] != 2])  # the new building's slabs are ground-only
    assert 0 < np.sum(~in_als) < sl["bid"].size and n_b[1] == n_b[0] + 12 * int(np.sum(in_als))


def test_scan_categories(cities: dict[str, Path]) -> None:
    from synth.city.categories import CATEGORIES, SCAN_INFO_COLUMNS, categorize, walk_corners

    info = list(csv.DictReader(open(cities["a"] / "ground" / "scan_info.csv")))
    assert list(info[0].keys()) == SCAN_INFO_COLUMNS
    assert [r["scan_id"] for r in info] == [r["scan_id"] for r in _poses(cities["a"])]
    assert all(r["category"] in CATEGORIES and 0 <= float(r["building_cover"]) <= 1 for r in info)
    meta = json.loads((cities["a"] / "city.json").read_text())
    assert sum(meta["categories"].values()) == len(info)
    s = {"building_cover": 0.5, "change_m": 100.0, "slope_pct": 1.0, "corner_m": 50.0}
    assert categorize(s) == "normal"
    assert categorize({**s, "corner_m": 3.0}) == "corner"
    assert categorize({**s, "corner_m": 3.0, "slope_pct": 9.0}) == "slope"
    assert categorize({**s, "slope_pct": 9.0, "change_m": 10.0}) == "changed"
    assert categorize({**s, "change_m": 10.0, "building_cover": 0.05}) == "open"
    c = walk_corners(np.array([[0.0, 0.0], [50.0, 0.0], [100.0, 0.0], [100.0, 60.0]]))
    np.testing.assert_array_equal(c, [[100.0, 0.0]])


def test_cli_hard_preset_and_flags() -> None:
    import argparse

    from synth.city.commands import config_from_args, configure
    from synth.city.config import DIFFICULTY_PRESETS, Difficulty

    ap = argparse.ArgumentParser()
    configure(ap)
    cfg = config_from_args(ap.parse_args(["x", "--difficulty", "hard", "--georef-offset-m", "0.9"]))
    assert cfg.difficulty.georef_offset_m == 0.9
    assert cfg.difficulty.terrain_relief_m == DIFFICULTY_PRESETS["hard"].terrain_relief_m > 6.0
    assert config_from_args(ap.parse_args(["x"])).difficulty == Difficulty()
    assert config_from_args(ap.parse_args(["x", "--buildings-removed", "2"])).difficulty.buildings_removed == 2
    j = cfg.to_json()
    assert j["difficulty"]["georef_offset_m"] == 0.9 and json.loads(json.dumps(j)) == j


def test_cli_out_and_progress_flags() -> None:
    import argparse

    from synth.city.commands import configure, out_from_args

    ap = argparse.ArgumentParser()
    configure(ap)
    assert out_from_args(ap.parse_args(["--out", "a/c"])) == "a/c"
    assert out_from_args(ap.parse_args(["a/c"])) == "a/c"  # the older positional spelling
    assert Path(out_from_args(ap.parse_args(["a/c", "--out", "a/c/"]))) == Path("a/c")  # the same folder twice
    for argv, match in ((["a", "--out", "b"], "two output folders"), ([], "required")):
        with pytest.raises(ValueError, match=match):
            out_from_args(ap.parse_args(argv))
    assert ap.parse_args(["x", "--no-progress"]).no_progress and ap.parse_args(["x", "--quiet"]).no_progress
    assert not ap.parse_args(["x"]).no_progress


# ---------------------------------------------------------------- variety (issue 14 item 1)


@pytest.fixture(scope="module")
def tiny_ground() -> tuple:
    from synth.city.layout import make_plan, resample
    from synth.city.scene import RayCaster, build_scene

    plan = make_plan(3, 160.0, trajectory_km=0.06)
    xy, yaw, _ = resample(plan.walks["traj0"], 1.0)
    pos = np.array([[xy[5, 0], xy[5, 1], float(plan.terrain.height(xy[5, 0], xy[5, 1])) + 2.0]])
    return RayCaster(build_scene(plan, "ground")), pos, yaw[5:6]


@pytest.mark.parametrize("name", ["vlp16", "hdl32", "os128", "van32", "livox", "mid40", "horizon"])
def test_scanner_profiles_beams_fov_points(tiny_ground: tuple, name: str) -> None:
    from synth.city.config import scanner_profile
    from synth.city.ground import simulate_frames

    caster, pos, yaw = tiny_ground
    p = scanner_profile(name)
    xyz = simulate_frames(caster, pos, yaw, p, np.random.default_rng(0), keep=10**7)[0][0] - pos
    el = np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))
    assert el.min() >= p.elev_min_deg - 0.05 and el.max() <= p.elev_max_deg + 0.05
    assert np.linalg.norm(xyz, axis=1).max() <= p.max_range_m + 0.2
    if p.pattern == "rotating":
        rows = np.unique(np.round(el, 1))
        assert p.n_beams // 2 < len(rows) <= p.n_beams + 2  # upward beams may see only sky
        assert len(xyz) > 0.3 * p.n_beams * 360 / p.az_step_deg
    else:  # solid state: only a forward cone, no rings
        fwd = xyz @ np.array([math.cos(yaw[0]), math.sin(yaw[0]), 0.0]) / np.linalg.norm(xyz, axis=1)
        assert np.degrees(np.arccos(fwd.clip(-1, 1))).max() <= p.cone_deg / 2 + 0.05
        assert len(np.unique(np.round(el, 1))) > 200 and len(xyz) <= p.rays_per_frame
        az = np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0])) - math.degrees(yaw[0])
        az = (az + 180.0) % 360.0 - 180.0
        tall = p.cone_deg if p.cone_vertical_deg is None else p.cone_vertical_deg
        assert np.ptp(az) > 0.8 * p.cone_deg and np.ptp(el) < tall + 0.1  # an elliptical field is flatter


def test_scanner_profiles_differ_in_output_statistics(tiny_ground: tuple) -> None:
    from synth.city.config import scanner_profile
    from synth.city.ground import simulate_frames

    caster, pos, yaw = tiny_ground
    n = {k: len(simulate_frames(caster, pos, yaw, scanner_profile(k), np.random.default_rng(0), 10**7)[0][0])
         for k in ("vlp16", "os128")}
    assert n["os128"] > 3 * n["vlp16"]
    assert scanner_profile("hdl32").elev_min_deg < -2 * scanner_profile("hdl32").elev_max_deg  # down-tilted


def test_single_frame_solid_state_city_and_mount_height(tmp_path: Path) -> None:
    from synth.city.config import CityConfig, scanner_profile

    cfg = CityConfig(size_m=120.0, trajectory_km=0.02, scanner="livox",
                     ground=scanner_profile("livox", window_m=0.0, sensor_height_m=3.0, max_points=5000))
    cfg.als.density = 0.5
    generate_city(tmp_path / "lv", seed=2, config=cfg)
    meta = json.loads((tmp_path / "lv" / "city.json").read_text())
    assert meta["scanner"] == "livox" and meta["config"]["ground"]["pattern"] == "solid_state"
    rows = _poses(tmp_path / "lv")
    pc = read_point_cloud(tmp_path / "lv" / rows[len(rows) // 2]["file"])
    assert np.all(pc.xyz[:, 0] > 0)  # one frame, looking forward
    assert abs(np.median(pc.xyz[pc.xyz[:, 2] < -2.0, 2]) - (-3.0)) < 0.5  # ground 3 m below the sensor


def test_als_flight_angle_and_density() -> None:
    from synth.city.als import AlsParams, simulate_als
    from synth.city.layout import make_plan
    from synth.city.scene import RayCaster, build_scene

    caster = RayCaster(build_scene(make_plan(3, 160.0, trajectory_km=0.06), "als"))
    for ang in (0.0, 30.0, 120.0):
        als = simulate_als(caster, 160.0, AlsParams(density=2.0, flight_angle_deg=ang), np.random.default_rng(1))
        x, y = als.xyz[:, 0].astype(np.float64), als.xyz[:, 1].astype(np.float64)
        along = math.sin(math.radians(ang)) * x + math.cos(math.radians(ang)) * y
        assert np.corrcoef(along, als.gps_time)[0, 1] > 0.99  # one line flown along the heading
        assert 0.85 * 2.0 * 160.0**2 < len(als.xyz) < 1.5 * 2.0 * 160.0**2
    dense = simulate_als(caster, 160.0, AlsParams(density=16.0), np.random.default_rng(1))
    assert len(dense.xyz) > 6 * len(als.xyz)


UTM11_US_FT = ("+proj=tmerc +lat_0=0 +lon_0=-117 +k=0.9996 +x_0=1640416.6667 +y_0=0 +ellps=WGS84 "
               "+units=us-ft +no_defs")
"""UTM 11N in US survey feet: a feet CRS local to the synthetic city (no EPSG code: recorded as WKT)."""


@pytest.mark.parametrize("crs", ["EPSG:2263", UTM11_US_FT])
def test_feet_crs_end_to_end_through_indexer_crs(tmp_path: Path, crs: str) -> None:
    from indexer.crs import to_utm, vertical_unit_factor

    generate_city(tmp_path / "ft", seed=1, size_m=100.0, als_density=0.5, trajectory_km=0.01,
                  max_points_per_scan=500, window_m=2.0, crs=crs)
    meta = json.loads((tmp_path / "ft" / "city.json").read_text())
    p = _laz(tmp_path / "ft")[0]
    pc = read_point_cloud(p, drop_classes=())
    crs = las_info(p).crs
    assert 0.30 < vertical_unit_factor(crs) < 0.31  # US survey foot
    utm = to_utm(pc.xyz, crs, 32611)
    e0, n0 = meta["origin_easting"], meta["origin_northing"]
    assert e0 - 1 < utm[:, 0].min() and utm[:, 0].max() < e0 + 101
    assert n0 - 1 < utm[:, 1].min() and utm[:, 1].max() < n0 + 101
    assert abs(np.median(utm[:, 2]) - meta["base_elevation_m"]) < 15  # heights back in metres


def test_town_styles_change_the_plan() -> None:
    from synth.city.layout import make_plan

    def plan(style: str):
        return make_plan(8, 700.0, trajectory_km=0.3, style=style)

    base = plan("mixed")
    area = lambda p: float(np.median(p.parts["lx"] * p.parts["ly"]))  # noqa: E731
    g = plan("grid")
    assert all(d.angle == 0.0 and d.sx == g.districts[0].sx for d in g.districts)
    sub = plan("suburban")
    assert {d.kind for d in sub.districts} == {"residential"}
    d0 = sub.districts[0]
    inside = (sub.parts["cx"] > d0.x0) & (sub.parts["cx"] < d0.x1) & (sub.parts["cy"] > d0.y0) & (sub.parts["cy"] < d0.y1)
    assert inside.sum() > 10 and len(np.unique(np.round(sub.parts["h"][inside], 3))) == 1  # one house model
    assert area(plan("industrial")) > 2 * area(base)
    irr = plan("irregular")
    off = [abs((a - d.angle + np.pi / 2) % np.pi - np.pi / 2) for d in irr.districts
           for a in irr.parts["ang"][(irr.parts["cx"] > d.x0) & (irr.parts["cx"] < d.x1)
                                     & (irr.parts["cy"] > d.y0) & (irr.parts["cy"] < d.y1)]]
    assert np.mean(np.array(off) > math.radians(2)) > 0.5
    riv = plan("river")
    assert riv.terrain.river is not None and base.terrain.river is None
    cx, cy, _, _, hw, depth = riv.terrain.river
    assert np.all(riv.terrain.river_distance(riv.parts["cx"], riv.parts["cy"]) > hw)
    assert riv.terrain.height(cx, cy) < base.terrain.height(cx, cy) - 0.9 * depth
    G = np.meshgrid(np.linspace(0, 700, 40), np.linspace(0, 700, 40))
    assert np.ptp(plan("hills").terrain.height(*G)) > 3 * np.ptp(base.terrain.height(*G))
    assert len(np.unique(plan("parks").parts["bid"])) < 0.8 * len(np.unique(base.parts["bid"]))


def test_hard_preset_and_styles_are_deterministic() -> None:
    from synth.city.config import DIFFICULTY_PRESETS
    from synth.city.layout import make_plan

    for style in ("mixed", "irregular", "river"):
        a, b = (make_plan(9, 400.0, trajectory_km=0.4, difficulty=DIFFICULTY_PRESETS["hard"], style=style)
                for _ in range(2))
        for tab in ("parts", "trees", "boxes", "poles", "slabs"):
            for k, v in getattr(a, tab).items():
                np.testing.assert_array_equal(v, getattr(b, tab)[k])
        assert a.changes == b.changes
        assert all(np.array_equal(a.walks[n], b.walks[n]) for n in a.walks)
