"""Data-set builder (synth.dataset) and the CS-Campus3D-layout reader (model.campus3d) on tiny fake cities."""

from __future__ import annotations

import csv
import json
import math
import pickle
from pathlib import Path

import numpy as np
import pytest

from model.campus3d import Campus3D
from model.contract import N_POINTS

io = pytest.importorskip("indexer.io")
pytest.importorskip("indexer.crs")

E0, N0 = 500000.0, 4000000.0


def _scene(rng: np.random.Generator, size: float = 160.0) -> tuple[np.ndarray, np.ndarray]:
    """Flat-ish ground (class 2) with boxes (class 6) mostly east of the middle; UTM metres."""
    n = 12000
    g = np.c_[rng.uniform(0, size, (n, 2)), np.zeros(n)]
    g[:, 2] = 0.02 * g[:, 0] + rng.normal(0, 0.02, n)
    boxes = []
    for cx, cy, w, h in [(110, 80, 20, 10), (120, 30, 15, 8), (100, 130, 18, 12), (40, 40, 10, 6)]:
        m = 2500
        p = np.c_[rng.uniform((cx - w / 2, cy - w / 2), (cx + w / 2, cy + w / 2), (m, 2)), rng.uniform(1.0, h, m)]
        p[:, 2] += 0.02 * p[:, 0]
        boxes.append(p)
    obj = np.vstack(boxes)
    xyz = np.vstack([g, obj]) + [E0, N0, 100.0]
    cls = np.r_[np.full(len(g), 2), np.full(len(obj), 6)].astype(np.uint8)
    return xyz, cls


def _make_city(root: Path, name: str, seed: int, poses: list[tuple[str, float, float, float]]) -> Path:
    """A synthetic-city folder: city.json, als/*.laz (two files), ground/poses.csv and PLY scans."""
    rng = np.random.default_rng(seed)
    city = root / name
    (city / "als").mkdir(parents=True)
    xyz, cls = _scene(rng)
    west = xyz[:, 0] < E0 + 80.0
    for k, m in enumerate((west, ~west)):
        io.write_las(city / "als" / f"tile_{k}.laz", xyz[m], crs="EPSG:32611", classification=cls[m])
    (city / "city.json").write_text(json.dumps({"seed": seed, "epsg": 32611, "size_m": 160}))
    rows = []
    for i, (traj, e, n, yaw) in enumerate(poses):
        sensor = np.array([e, n, 100.0 + 0.02 * (e - E0) + 2.0])
        rel = xyz - sensor
        c, s = math.cos(yaw), math.sin(yaw)  # world -> sensor frame (x forward along yaw)
        local = np.c_[c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]]
        keep = np.linalg.norm(local[:, :2], axis=1) < 70.0
        d = city / "ground" / traj
        d.mkdir(parents=True, exist_ok=True)
        sid = f"{traj}_{i:04d}"
        io.write_ply(d / f"{sid}.ply", local[keep])
        rows.append([sid, traj, f"{traj}/{sid}.ply", e, n, sensor[2], yaw, int(keep.sum())])
    with (city / "ground" / "poses.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scan_id", "trajectory", "file", "easting", "northing", "z", "yaw_rad", "n_points"])
        w.writerows(rows)
    return city


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("cities")
    a = _make_city(root, "cityA", 1, [
        ("traj0", E0 + 60, N0 + 80, 0.0), ("traj0", E0 + 80, N0 + 80, math.pi / 2),
        ("traj1", E0 + 80, N0 + 60, 1.0), ("traj2", E0 + 70, N0 + 90, -2.0),
    ])
    b = _make_city(root, "cityB", 2, [("traj0", E0 + 80, N0 + 80, 0.5)])
    out = root / "ds"
    from synth.dataset import DatasetConfig, build_dataset

    config = DatasetConfig(test_trajectories=["traj2"], stride=38.0, min_points=200, workers=1)
    summary = build_dataset([a], [b], out, config)
    return out, summary


def test_layout_and_summary(built: tuple[Path, dict]) -> None:
    out, summary = built
    for f in ("training_queries_umd_4096.pickle", "umd_evaluation_database.pickle",
              "umd_evaluation_query.pickle", "build.json"):
        assert (out / f).exists()
    assert json.loads((out / "build.json").read_text())["cities"]["cityA"]["split"] == {
        "train": ["traj0", "traj1"], "test": ["traj2"]}
    assert summary["cities"]["cityB"]["role"] == "test" and summary["cities"]["cityA"]["seed"] == 1
    bins = sorted(out.glob("umd/*/umd_aerial_cloud_20m_100coverage_4096/*.bin"))
    assert bins and all(b.stat().st_size == N_POINTS * 3 * 8 for b in bins)
    pts = np.fromfile(bins[0], dtype=np.float64).reshape(N_POINTS, 3)
    assert np.abs(pts).max() <= 1.0
    seqs = {p.name for p in (out / "umd").iterdir()}
    assert {"cityA_aerial", "cityA_ground_traj0", "cityA_ground_traj2", "cityB_aerial"} <= seqs
    with (out / "umd" / "cityA_aerial" / "umd_aerial_cloud_20m_100coverage_4096.csv").open() as f:
        assert next(csv.reader(f)) == ["file", "northing", "easting"]


def test_pickles_mirror_campus3d(built: tuple[Path, dict]) -> None:
    out, summary = built
    with (out / "training_queries_umd_4096.pickle").open("rb") as f:
        train = pickle.load(f)
    assert list(train) == list(range(len(train)))
    kinds = ["ground" in v["query"] for v in train.values()]
    assert kinds == sorted(kinds)  # aerial first, then ground
    assert sum(kinds) == 3 and summary["training"]["ground"] == 3  # traj0 + traj1 (traj2 is test)
    for i, v in train.items():
        assert {"query", "northing", "easting", "positives", "negatives"} <= set(v)
        assert i not in v["positives"] and not set(v["positives"]) & set(v["negatives"])
        for j in v["positives"]:
            d = math.hypot(v["northing"] - train[j]["northing"], v["easting"] - train[j]["easting"])
            assert d < 100.0
    with (out / "umd_evaluation_database.pickle").open("rb") as f:
        dbs = pickle.load(f)
    with (out / "umd_evaluation_query.pickle").open("rb") as f:
        qs = pickle.load(f)
    assert len(dbs) == len(qs) == 2  # cityA within-city (traj2), cityB held out
    assert len(qs[0]) == 1 and len(qs[1]) == 1
    q = qs[1][0]
    assert q[0] == [] and q[1]  # positives only in its own city's database
    assert all(isinstance(e["northing"], float) for e in dbs[1].values())


def test_reader_loads_the_layout(built: tuple[Path, dict]) -> None:
    out, _ = built
    ds = Campus3D(out)
    assert ds.train_queries and all(r.is_ground for r in ds.train_queries)
    assert ds.train_database and not any(r.is_ground for r in ds.train_database)
    assert len(ds.test_queries) == 1 and ds.test_database is ds.eval_sets[0].database
    pts = Campus3D.load(ds.test_queries[0])
    assert pts.shape == (N_POINTS, 3) and pts.dtype == np.float32
    for es in ds.eval_sets:
        computed = Campus3D.positives(es.queries, es.database, radius=100.0)
        for a, b in zip(computed, es.stored_positives(), strict=True):
            assert np.array_equal(a, b)


def test_ground_scan_rotated_into_east_north(built: tuple[Path, dict]) -> None:
    # Scan traj0_0001 at (80, 80) looks north (yaw 90°): the big box at (110, 80) is to its right in
    # the sensor frame and must come out east (+x) after the builder's rotation.
    out, _ = built
    p = out / "umd" / "cityA_ground_traj0" / "umd_aerial_cloud_20m_100coverage_4096" / "traj0_0001.bin"
    pts = np.fromfile(p, dtype=np.float64).reshape(-1, 3)
    assert pts[:, 0].mean() > 0.05  # about -0.28 without the rotation


def test_reader_reads_list_query_sets(tmp_path: Path) -> None:
    # The original CS-Campus3D query pickle holds lists, not dicts; both are read.
    rel = "umd/umcp_lidar5_ground_umd_gps_2/x/0.bin"
    (tmp_path / rel).parent.mkdir(parents=True)
    np.zeros((N_POINTS, 3)).tofile(tmp_path / rel)
    db = [{0: {"query": "umd/umcp_lidar5_cloud_7/x/0.bin", "northing": 10.0, "easting": 20.0}}]
    q = [[{"query": rel, "northing": 12.0, "easting": 20.0, 0: [0]}]]
    for name, obj in (("umd_evaluation_database.pickle", db), ("umd_evaluation_query.pickle", q)):
        with (tmp_path / name).open("wb") as f:
            pickle.dump(obj, f)
    ds = Campus3D(tmp_path)
    assert ds.test_queries[0].positives == {0: [0]} and ds.test_queries[0].is_ground
    assert Campus3D.load(ds.test_queries[0]).shape == (N_POINTS, 3)


def test_cli_builds(tmp_path: Path, built: tuple[Path, dict]) -> None:
    import argparse

    from synth import dataset_commands

    parser = argparse.ArgumentParser(prog="agloc dataset")
    dataset_commands.configure(parser)
    city = built[0].parent / "cityB"
    args = parser.parse_args(["--train", str(city), "--out", str(tmp_path / "o"), "--stride", "57",
                              "--min-points", "200", "--workers", "2", "--no-negatives"])
    assert dataset_commands.run(args) == 0
    with (tmp_path / "o" / "training_queries_umd_4096.pickle").open("rb") as f:
        train = pickle.load(f)
    assert train and "negatives" not in train[0]


def _dataset_args(*argv: str) -> object:
    import argparse

    from synth import dataset_commands

    parser = argparse.ArgumentParser(prog="agloc dataset")
    dataset_commands.configure(parser)
    return parser.parse_args(list(argv))


def test_cli_defaults_are_the_config_defaults() -> None:
    from synth.dataset import DatasetConfig
    from synth.dataset_commands import dataset_config_from_args

    assert dataset_config_from_args(_dataset_args("--train", "a", "--out", "o")) == DatasetConfig()  # type: ignore[arg-type]


@pytest.mark.parametrize(("argv", "option"), [
    (["--stride", "0"], "--stride"),
    (["--stride", "nan"], "--stride"),
    (["--tile-size", "-100"], "--tile-size"),
    (["--positive-radius", "0"], "--positive-radius"),
    (["--negative-radius", "50"], "--negative-radius"),  # inside the positive radius (100 m)
    (["--positive-radius", "60", "--negative-radius", "59.9"], "--negative-radius"),
    (["--test-fraction", "1.5"], "--test-fraction"),
    (["--ground-half-size", "0"], "--ground-half-size"),
    (["--min-points", "0"], "--min-points"),
    (["--scan-step", "0"], "--scan-step"),
    (["--workers", "0"], "--workers"),
    (["--test-trajectories", "traj1", ":traj2"], "--test-trajectories"),
])
def test_cli_refuses_invalid_options_before_writing(tmp_path: Path, built: tuple[Path, dict],
                                                    capsys: pytest.CaptureFixture[str], argv: list[str],
                                                    option: str) -> None:
    from synth import dataset_commands

    city = built[0].parent / "cityB"
    args = _dataset_args("--train", str(city), "--out", str(tmp_path / "o"), *argv)
    assert dataset_commands.run(args) == 2  # type: ignore[arg-type]
    err = capsys.readouterr().err
    assert err.startswith(f"agloc dataset: error: {option}: ") and err.count(":") >= 3, err
    assert not (tmp_path / "o").exists()


def test_cli_main_exit_code_and_missing_city(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from service.cli import main

    assert main(["dataset", "--train", str(tmp_path), "--out", str(tmp_path / "o"), "--scan-step", "-1"]) == 2
    assert "--scan-step: Input should be greater than or equal to 1" in capsys.readouterr().err
    assert main(["dataset", "--train", str(tmp_path / "nocity"), "--out", str(tmp_path / "o")]) == 2
    assert "not a synthetic city" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()  # the city folders are checked before the output folder is made


def test_config_is_frozen_strict_and_recorded(built: tuple[Path, dict]) -> None:
    from pydantic import ValidationError

    from synth.dataset import DatasetConfig

    with pytest.raises(ValidationError, match="extra"):
        DatasetConfig(negative_radiuss=200.0)  # type: ignore[call-arg]
    cfg = DatasetConfig(positive_radius=60.0, tile_size=90.0)
    with pytest.raises(ValidationError):
        cfg.stride = 20.0  # type: ignore[misc]
    assert cfg.effective_negative_radius == 120.0 and cfg.effective_ground_half_size == 45.0
    with pytest.raises(ValidationError, match="edge_policy"):
        DatasetConfig(edge_policy="inside")  # type: ignore[arg-type]
    # build.json records the resolved config; it reads back to the same params (what model.train reads included)
    out, summary = built
    params = json.loads((out / "build.json").read_text())["params"]
    want = DatasetConfig(test_trajectories=["traj2"], stride=38.0, min_points=200, workers=1)
    assert params == summary["params"] == want.params()
    assert params["negative_radius"] == 200.0 and params["positive_radius"] == 100.0 and params["ground_half_size"] == 50.0
    again = DatasetConfig.from_params(params, test_trajectories=["traj2"])
    assert again == want.model_copy(update={"negative_radius": 200.0, "ground_half_size": 50.0})
    assert again.params() == params
