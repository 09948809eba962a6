"""Registration of a ground scan to an nDSM raster (model.registration) on tiny synthetic towns."""

from __future__ import annotations

import math

import numpy as np
import pytest

from model.registration import (
    DEFAULT_REGISTRATION,
    EdgeMap,
    Registrar,
    Registration,
    array_reader,
    edge_band,
    register,
    register_candidates,
    register_prior,
    scan_structure,
)

RES = 0.5
ORIGIN = (500_000.0, 5_000_000.0)  # SW corner of the synthetic raster, UTM metres
SIZE_M = 400.0


def _town(seed: int) -> tuple[np.ndarray, list[tuple[float, float, float, float, float]]]:
    """A north-up nDSM (H, W) of random box buildings (UTM rectangles x0, y0, x1, y1, height)."""
    rng = np.random.default_rng(seed)
    n = int(SIZE_M / RES)
    ndsm = np.zeros((n, n), np.float32)
    boxes = []
    for _ in range(70):
        w, d = rng.uniform(8, 30, 2)
        x0 = ORIGIN[0] + rng.uniform(0, SIZE_M - w)
        y0 = ORIGIN[1] + rng.uniform(0, SIZE_M - d)
        hgt = float(rng.uniform(4, 20))
        boxes.append((x0, y0, x0 + w, y0 + d, hgt))
        c0, c1 = int((x0 - ORIGIN[0]) / RES), int((x0 + w - ORIGIN[0]) / RES)
        r0, r1 = int((ORIGIN[1] + SIZE_M - (y0 + d)) / RES), int((ORIGIN[1] + SIZE_M - y0) / RES)
        ndsm[r0:r1, c0:c1] = np.maximum(ndsm[r0:r1, c0:c1], hgt)
    return ndsm, boxes


def _scan(boxes, sensor: tuple[float, float], yaw: float, seed: int, radius: float = 55.0) -> np.ndarray:
    """Points on the walls of ``boxes`` within ``radius`` of the sensor plus a ground plane 2 m below it,
    in the sensor frame (no occlusion)."""
    rng = np.random.default_rng(seed)
    pts = []
    for x0, y0, x1, y1, h in boxes:
        for (ax, ay), (bx, by) in (((x0, y0), (x1, y0)), ((x1, y0), (x1, y1)), ((x1, y1), (x0, y1)), ((x0, y1), (x0, y0))):
            m = int(math.hypot(bx - ax, by - ay) * 12)
            t = rng.uniform(0, 1, m)
            p = np.column_stack([ax + t * (bx - ax), ay + t * (by - ay), rng.uniform(0, min(h, 12), m) - 2.0])
            pts.append(p)
    wall = np.concatenate(pts)
    ground = np.column_stack([rng.uniform(-radius, radius, (20000, 2)) + sensor, np.full(20000, -2.0)])
    world = np.concatenate([wall, ground])
    rel = world[:, :2] - sensor
    keep = np.hypot(rel[:, 0], rel[:, 1]) <= radius
    rel, z = rel[keep], world[keep, 2]
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.column_stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], z])
    return local + rng.normal(0, 0.03, local.shape)


def _reader(ndsm: np.ndarray):
    return array_reader(ndsm, ORIGIN[0], ORIGIN[1] + SIZE_M, RES)


def _yaw_err(a: float, b: float) -> float:
    return abs((math.degrees(a - b) + 180.0) % 360.0 - 180.0)


def test_edge_band_marks_outlines_only():
    nd = np.zeros((20, 20), np.float32)
    nd[5:15, 5:15] = 10.0
    band = edge_band(nd, 0.5, DEFAULT_REGISTRATION.__class__(band_m=0.0))
    assert band[5, 5:15].all() and band[5:15, 5].all() and band[14, 5:15].all()
    assert band[6:14, 6:14].sum() == 0 and band[:5].sum() == 0


def test_scan_structure_keeps_walls_drops_ground():
    _, boxes = _town(1)
    xyz = _scan(boxes, (ORIGIN[0] + 200, ORIGIN[1] + 200), 0.3, seed=2)
    st = scan_structure(xyz)
    assert len(st) > 100
    assert np.hypot(st.xy[:, 0], st.xy[:, 1]).max() <= DEFAULT_REGISTRATION.scan_radius_m + 1
    only_ground = xyz[xyz[:, 2] < -1.5]
    assert len(scan_structure(only_ground)) == 0


@pytest.mark.parametrize("seed", [3, 4, 5])
def test_register_recovers_pose(seed):
    ndsm, boxes = _town(seed)
    rng = np.random.default_rng(seed)
    sensor = (ORIGIN[0] + rng.uniform(120, 280), ORIGIN[1] + rng.uniform(120, 280))
    yaw = float(rng.uniform(-math.pi, math.pi))
    xyz = _scan(boxes, sensor, yaw, seed)
    off = rng.uniform(-40, 40, 2)
    cx, cy = sensor[0] + off[0], sensor[1] + off[1]
    reg = register(scan_structure(xyz), (cx - 50, cy - 50, cx + 50, cy + 50), _reader(ndsm))
    assert isinstance(reg, Registration)
    assert math.hypot(reg.easting - sensor[0], reg.northing - sensor[1]) < 0.5
    assert _yaw_err(reg.yaw_rad, yaw) < 1.0
    assert reg.score > 0.2 and reg.peak_ratio > 1.3
    assert reg.heading_deg == pytest.approx((90 - math.degrees(reg.yaw_rad)) % 360)


def test_scan_from_another_town_scores_low():
    ndsm, _ = _town(6)
    _, other = _town(7)
    xyz = _scan(other, (ORIGIN[0] + 200, ORIGIN[1] + 200), 1.0, seed=8)
    reg = register(scan_structure(xyz), (ORIGIN[0] + 150, ORIGIN[1] + 150, ORIGIN[0] + 250, ORIGIN[1] + 250),
                   _reader(ndsm))
    ndsm_true, boxes = _town(7)
    true = register(scan_structure(xyz), (ORIGIN[0] + 150, ORIGIN[1] + 150, ORIGIN[0] + 250, ORIGIN[1] + 250),
                    _reader(ndsm_true))
    assert reg is not None and true is not None
    assert true.score > 2 * reg.score
    assert true.peak_ratio > reg.peak_ratio


def test_too_little_structure_gives_none():
    ndsm, _ = _town(9)
    flat = np.column_stack([np.random.default_rng(0).uniform(-30, 30, (5000, 2)), np.full(5000, -2.0)])
    assert register(scan_structure(flat), (ORIGIN[0] + 100, ORIGIN[1] + 100, ORIGIN[0] + 200, ORIGIN[1] + 200),
                    _reader(ndsm)) is None


def test_blocks_shared_between_regions_give_the_same_map():
    """The coarse map of a region does not depend on which other regions were searched before."""
    ndsm, boxes = _town(10)
    sensor = (ORIGIN[0] + 210, ORIGIN[1] + 190)
    st = scan_structure(_scan(boxes, sensor, 0.7, seed=11))
    region = (sensor[0] - 50, sensor[1] - 50, sensor[0] + 50, sensor[1] + 50)
    a = Registrar(st, EdgeMap(_reader(ndsm))).coarse_map(region)[0]
    warm = Registrar(st, EdgeMap(_reader(ndsm)))
    warm.coarse_map((sensor[0] - 150, sensor[1] - 20, sensor[0] - 60, sensor[1] + 80))
    b = warm.coarse_map(region)[0]
    np.testing.assert_array_equal(a, b)


def test_array_reader_windows_and_pooling():
    nd = np.arange(16, dtype=np.float32).reshape(4, 4)
    read = array_reader(nd, 0.0, 4.0, 1.0)
    w = read((0.0, 0.0, 4.0, 4.0), 2.0)
    np.testing.assert_array_equal(w.values, [[5, 7], [13, 15]])
    assert (w.x_min, w.y_max, w.res) == (0.0, 4.0, 2.0)
    out = read((-2.0, 2.0, 2.0, 6.0), 1.0)
    assert np.isnan(out.values[:2]).all() and out.values[2, 2] == 0.0


def test_register_candidates_ranks_the_true_place_first():
    ndsm, boxes = _town(12)
    sensor = (ORIGIN[0] + 190, ORIGIN[1] + 230)
    st = scan_structure(_scan(boxes, sensor, -2.0, seed=13))
    centers = np.array([[ORIGIN[0] + 80, ORIGIN[1] + 90], [sensor[0] + 30, sensor[1] - 20], [ORIGIN[0] + 320, ORIGIN[1] + 70]])
    peaks, best = register_candidates(st, EdgeMap(_reader(ndsm)), centers, 50.0)
    assert best is not None and math.hypot(best.easting - sensor[0], best.northing - sensor[1]) < 0.5
    scores = [p.zncc for p in peaks]
    assert int(np.argmax(scores)) == 1


def test_register_prior_searches_a_circle():
    ndsm, boxes = _town(14)
    sensor = (ORIGIN[0] + 150, ORIGIN[1] + 260)
    st = scan_structure(_scan(boxes, sensor, 2.5, seed=15))
    edges = EdgeMap(_reader(ndsm))
    reg = register_prior(st, edges, (sensor[0] + 60, sensor[1] - 40), 100.0)
    assert reg is not None and math.hypot(reg.easting - sensor[0], reg.northing - sensor[1]) < 0.5
    # the true place outside the circle: the answer stays inside it
    far = register_prior(st, edges, (sensor[0] + 120, sensor[1]), 50.0)
    assert far is None or math.hypot(far.easting - sensor[0] - 120, far.northing - sensor[1]) <= 52.0
