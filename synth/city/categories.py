"""Per-scan difficulty category of a synthetic ground scan (``ground/scan_info.csv``).

Columns of ``scan_info.csv`` (one row per scan, same order as ``poses.csv``):

``scan_id``
    as in ``poses.csv``.
``category``
    the first that applies, in this order:
    ``open`` (``building_cover`` < :data:`OPEN_COVER`: few building façades around, e.g. parks, squares,
    wide intersections), ``changed`` (a building that differs between the ALS and ground epochs lies
    within :data:`CHANGED_M` of the sensor), ``slope`` (terrain slope at the sensor >
    :data:`SLOPE_PCT`), ``corner`` (within :data:`CORNER_M` of a vertex where the walk turns by more
    than 30°), ``normal``.
``building_cover``
    fraction of 36 azimuth sectors (10°) around the sensor holding ≥ 3 scan points of class building
    more than 1.5 m above the terrain within 40 m horizontally, in [0, 1] (statistics use a regular
    subsample of at most 10 000 of the scan's points).
``structure_frac``
    fraction of the scan's points more than 1.5 m above the terrain (what a BEV registration uses).
``slope_pct``
    terrain gradient magnitude at the sensor, percent (100 · rise / run, over ±5 m).
``corner_m``
    horizontal distance to the nearest turning vertex of the walk, metres (999 when none).
``change_m``
    horizontal distance to the nearest changed building (``building_new`` / ``building_removed``),
    metres (999 when none).
``n_changes_30m``
    number of recorded changes of any type (cars, trees, buildings) within 30 m.
``mls_easting``, ``mls_northing``, ``mls_yaw_rad``
    the pose the mobile scanner's own georeferencing reports (UTM 11N metres, radians): the world
    pose plus the MLS drift at the scan; it differs from ``poses.csv`` (the true pose in the ALS
    frame) by the ALS georeferencing motion (``city.json["georef"]``) and the drift.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from synth.city.layout import CityPlan

OPEN_COVER = 0.15
"""``building_cover`` below which a scan is ``open``."""
CHANGED_M = 30.0
"""Distance (m) to a changed building within which a scan is ``changed``."""
SLOPE_PCT = 6.0
"""Terrain slope (percent) above which a scan is ``slope``."""
CORNER_M = 10.0
"""Distance (m) to a walk turn within which a scan is ``corner``."""
CATEGORIES = ("open", "changed", "slope", "corner", "normal")
SCAN_INFO_COLUMNS = ["scan_id", "category", "building_cover", "structure_frac", "slope_pct", "corner_m",
                     "change_m", "n_changes_30m", "mls_easting", "mls_northing", "mls_yaw_rad"]
_CLASS_BUILDING = 6
_FAR = 999.0
_MAX_STATS_POINTS = 10_000


def walk_corners(poly: np.ndarray, min_turn_deg: float = 30.0) -> np.ndarray:
    """Vertices ``(C, 2)`` (city frame, m) of a walk polyline ``(K, 2)`` where it turns by > ``min_turn_deg``."""
    if len(poly) < 3:
        return np.zeros((0, 2))
    d = np.diff(poly, axis=0)
    ang = np.arctan2(d[:, 1], d[:, 0])
    turn = np.abs((np.diff(ang) + np.pi) % (2 * np.pi) - np.pi)
    return poly[1:-1][turn > math.radians(min_turn_deg)]


def scan_stats(rel: np.ndarray, cls: np.ndarray, sensor: np.ndarray, plan: CityPlan,
               corners: np.ndarray) -> dict:
    """Statistics and category of one scan.

    ``rel`` (N, 3) float64 scan points minus the sensor position (city axes, metres), ``cls`` (N,)
    ASPRS classes, ``sensor`` (3,) city-frame position, ``corners`` (C, 2) from :func:`walk_corners`.
    """
    H = plan.terrain.height
    if len(rel) > _MAX_STATS_POINTS:  # a regular subsample is enough for fractions (and 5× cheaper)
        step = -(-len(rel) // _MAX_STATS_POINTS)
        rel, cls = rel[::step], cls[::step]
    x, y = rel[:, 0] + sensor[0], rel[:, 1] + sensor[1]
    hag = rel[:, 2] + sensor[2] - H(x, y)
    above = hag > 1.5
    r = np.hypot(rel[:, 0], rel[:, 1])
    b = above & (cls == _CLASS_BUILDING) & (r <= 40.0) & (r > 1.0)
    sector = ((np.arctan2(rel[b, 1], rel[b, 0]) + np.pi) / (2 * np.pi) * 36).astype(np.int64) % 36
    cover = float(np.mean(np.bincount(sector, minlength=36) >= 3))
    sx, sy = float(sensor[0]), float(sensor[1])
    gx = (H(sx + 5.0, sy) - H(sx - 5.0, sy)) / 10.0
    gy = (H(sx, sy + 5.0) - H(sx, sy - 5.0)) / 10.0
    slope = 100.0 * float(np.hypot(gx, gy))
    corner = float(np.min(np.hypot(corners[:, 0] - sx, corners[:, 1] - sy))) if len(corners) else _FAR
    bchg = [(c["x"], c["y"]) for c in plan.changes if c["type"] in ("building_new", "building_removed")]
    change = min((math.hypot(cx - sx, cy - sy) for cx, cy in bchg), default=_FAR)
    n30 = sum(math.hypot(c["x"] - sx, c["y"] - sy) <= 30.0 for c in plan.changes)
    stats = {"building_cover": round(cover, 3), "structure_frac": round(float(np.mean(above)) if len(rel) else 0.0, 3),
             "slope_pct": round(slope, 2), "corner_m": round(min(corner, _FAR), 1),
             "change_m": round(min(change, _FAR), 1), "n_changes_30m": int(n30)}
    stats["category"] = categorize(stats)
    return stats


def categorize(stats: dict) -> str:
    """The category (one of :data:`CATEGORIES`) of a scan from its :func:`scan_stats` values."""
    if stats["building_cover"] < OPEN_COVER:
        return "open"
    if stats["change_m"] < CHANGED_M:
        return "changed"
    if stats["slope_pct"] > SLOPE_PCT:
        return "slope"
    if stats["corner_m"] < CORNER_M:
        return "corner"
    return "normal"


def write_scan_info(rows: list[dict], path: Path) -> None:
    """Write ``scan_info.csv`` (columns :data:`SCAN_INFO_COLUMNS`) from the ground rows."""
    with open(path, "w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=SCAN_INFO_COLUMNS, extrasaction="ignore")
        wr.writeheader()
        wr.writerows(rows)


__all__ = ["CATEGORIES", "SCAN_INFO_COLUMNS", "categorize", "scan_stats", "walk_corners", "write_scan_info"]
