"""The preprocessing contract (model.preprocess): size, determinism, padding, frame, sparsity, ground."""

from __future__ import annotations

import numpy as np
import pytest

from model.contract import GROUND_CLASS, N_POINTS
from model.errors import InvalidPointCloud, TooSparse
from model.preprocess import ground_mask, preprocess_submap, stable_seed


def _terrain(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Sloped, rolling terrain (m)."""
    return 0.05 * x + 2.0 * np.sin(x / 40.0) * np.cos(y / 50.0)


def _scene(seed: int = 0, n_ground: int = 20000, half: float = 50.0) -> tuple[np.ndarray, np.ndarray]:
    """Sloped terrain with box buildings; returns xyz (N, 3) and ASPRS classes (2 ground, 6 building)."""
    rng = np.random.default_rng(seed)
    gx, gy = rng.uniform(-half, half, (2, n_ground))
    ground = np.c_[gx, gy, _terrain(gx, gy) + rng.normal(0, 0.02, n_ground)]
    boxes = []
    for cx, cy, w, h in [(-25, -20, 15, 8), (20, 15, 12, 12), (5, -30, 8, 5), (-20, 25, 18, 10), (30, -15, 6, 4)]:
        m = 1500
        px, py = rng.uniform(cx - w / 2, cx + w / 2, (2, m))
        base = _terrain(np.float64(cx), np.float64(cy))
        roof = np.c_[px, py, np.full(m, base + h)]
        t = rng.uniform(0, 1, m)
        wall = np.c_[np.full(m, cx - w / 2), py, base + 0.5 + t * (h - 0.5)]
        boxes += [roof, wall]
    objs = np.vstack(boxes)
    xyz = np.vstack([ground, objs])
    cls = np.r_[np.full(len(ground), GROUND_CLASS), np.full(len(objs), 6)].astype(np.uint8)
    return xyz, cls


def _random_cloud(n: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-40, 40, (n, 2)), rng.uniform(1, 30, n)]


def test_exactly_n_points_and_deterministic_by_id() -> None:
    xyz, cls = _scene()
    a = preprocess_submap(xyz, (0, 0), ground="classification", classification=cls, submap_id="t-1")
    b = preprocess_submap(xyz, (0, 0), ground="classification", classification=cls, submap_id="t-1")
    c = preprocess_submap(xyz, (0, 0), ground="classification", classification=cls, submap_id="t-2")
    assert a.points.shape == (N_POINTS, 3) and a.points.dtype == np.float32
    assert np.array_equal(a.points, b.points)
    assert not np.array_equal(a.points, c.points)
    assert a.n_real == N_POINTS and a.n_nonground >= N_POINTS
    assert np.abs(a.points).max() <= 1.0
    assert stable_seed("t-1") == stable_seed("t-1") and stable_seed(7) == stable_seed("7")


def test_padding_reports_real_points() -> None:
    xyz = _random_cloud(1500)
    cls = np.full(len(xyz), 6, np.uint8)
    s = preprocess_submap(xyz, (0, 0), ground="classification", classification=cls, submap_id=3)
    assert s.points.shape == (N_POINTS, 3)
    assert s.n_real == 1500 == s.n_nonground
    assert len(np.unique(s.points, axis=0)) == 1500


def test_normalisation_frame_and_drop_outside() -> None:
    # Ground plane at z = 10 m, a sample of non-ground points, centre at (1000, 2000).
    rng = np.random.default_rng(2)
    c = np.array([1000.0, 2000.0])
    g = np.c_[c + rng.uniform(-50, 50, (5000, 2)), np.full(5000, 10.0)]
    ng = np.c_[c + rng.uniform(-40, 40, (2000, 2)), 10.0 + rng.uniform(1, 20, 2000)]
    special = np.array([[c[0], c[1], 10.0 + 1e-6], [c[0] + 25.0, c[1] - 50.0, 35.0], [c[0], c[1], 70.0]])
    xyz = np.vstack([g, ng, special])
    cls = np.r_[np.full(5000, 2), np.full(2000, 6), [6, 6, 6]].astype(np.uint8)
    s = preprocess_submap(xyz, c, ground="classification", classification=cls, submap_id="f", n_points=8192)
    assert s.ground_z == pytest.approx(10.0)
    # The point at the centre at ground height maps to (0, 0, 0); (25, -50, +25) to (0.5, -1, 0.5).
    assert np.isclose(np.abs(s.points).sum(axis=1), 0.0, atol=1e-5).any()
    assert np.isclose(s.points, [0.5, -1.0, 0.5], atol=1e-5).all(axis=1).any()
    # z = 60 m above ground is outside [-1, 1] and dropped; n_nonground counts the kept ones.
    assert not np.isclose(s.points[:, 2], 1.2, atol=1e-3).any()
    assert s.n_nonground == 2002
    # Points outside the square are not used at all.
    far = np.vstack([xyz, [[c[0] + 80, c[1], 15.0]] * 10])
    cls2 = np.r_[cls, np.full(10, 6, np.uint8)]
    s2 = preprocess_submap(far, c, ground="classification", classification=cls2, submap_id="f", n_points=8192)
    assert s2.n_nonground == 2002


def test_too_sparse_and_invalid_input() -> None:
    xyz = _random_cloud(500)
    cls = np.full(500, 6, np.uint8)
    with pytest.raises(TooSparse, match=r"500 non-ground points.*1000"):
        preprocess_submap(xyz, (0, 0), ground="classification", classification=cls, submap_id=1)
    s = preprocess_submap(xyz, (0, 0), ground="classification", classification=cls, submap_id=1, min_points=100)
    assert s.n_real == 500
    bad = xyz.copy()
    bad[3, 2] = np.nan
    with pytest.raises(InvalidPointCloud, match="non-finite"):
        preprocess_submap(bad, (0, 0), ground="fast", submap_id=1)
    with pytest.raises(InvalidPointCloud, match=r"\(N, 3\)"):
        preprocess_submap(np.zeros((10, 2)), (0, 0), ground="fast", submap_id=1)
    with pytest.raises(InvalidPointCloud, match="classes"):
        preprocess_submap(xyz, (0, 0), ground="classification", submap_id=1)
    with pytest.raises(InvalidPointCloud, match="unknown ground method"):
        preprocess_submap(xyz, (0, 0), ground="magic", submap_id=1)


@pytest.mark.parametrize("method", ["fast", "csf"])
def test_ground_methods_find_ground_on_sloped_terrain(method: str) -> None:
    xyz, cls = _scene(seed=4, n_ground=12000)
    truth = cls == GROUND_CLASS
    g = ground_mask(xyz, method)
    assert (g & truth).sum() / truth.sum() > 0.97  # ground found
    assert (g & ~truth).sum() / (~truth).sum() < 0.03  # roofs and walls kept
    s = preprocess_submap(xyz, (0, 0), ground=method, submap_id="s")
    assert s.ground_z == pytest.approx(_terrain(np.float64(0), np.float64(0)), abs=0.15)


def test_classification_uses_class_2() -> None:
    xyz, cls = _scene(seed=5)
    assert np.array_equal(ground_mask(xyz, "classification", cls), cls == GROUND_CLASS)


def test_ground_scan_frame_from_sensor() -> None:
    # A scan in its sensor frame: sensor at the origin, 2 m above sloped ground.
    xyz, cls = _scene(seed=6)
    xyz[:, 2] -= _terrain(np.float64(0), np.float64(0)) + 2.0
    s = preprocess_submap(xyz, (0.0, 0.0), ground="fast", submap_id="scan", sensor_z=0.0)
    assert s.ground_z == pytest.approx(-2.0, abs=0.15)
    # No ground visible at all: fall back to the sensor height.
    roofs = xyz[cls != GROUND_CLASS]
    s2 = preprocess_submap(roofs, (0.0, 0.0), ground="classification", classification=cls[cls != 2],
                           submap_id="scan", sensor_z=0.0)
    assert s2.ground_z == pytest.approx(-2.0) and s2.ground_z_source == "sensor_z"
