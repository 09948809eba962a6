"""Tiny synthetic towns for the registration tests: a north-up nDSM of box buildings and a wall-point
ground scan of them in the sensor frame (no occlusion)."""

from __future__ import annotations

import math

import numpy as np

from model.registration import array_reader

RES = 0.5
ORIGIN = (500_000.0, 5_000_000.0)  # SW corner of the synthetic raster, UTM metres
SIZE_M = 400.0


def town(seed: int) -> tuple[np.ndarray, list[tuple[float, float, float, float, float]]]:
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


def wall_scan(boxes, sensor: tuple[float, float], yaw: float, seed: int, radius: float = 55.0) -> np.ndarray:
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


def town_reader(ndsm: np.ndarray):
    return array_reader(ndsm, ORIGIN[0], ORIGIN[1] + SIZE_M, RES)
