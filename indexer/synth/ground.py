"""Ground (mobile) LiDAR simulation: a 16-beam spinning sensor walked along sidewalks.

Sensor: 16 beams at elevations evenly spaced over ±15°, 0.2° azimuth steps (1800 per turn, 28 800
rays per frame), 100 m maximum range, 1 m minimum range, N(0, 3 cm) range noise, carried
``sensor_height_m`` (2 m) above the terrain, level (no roll/pitch), x forward along the walking
direction. Rays are cast with occlusion against the *ground epoch* scene; crowns are partly
transparent. Each frame has a random azimuth phase.

Frames are simulated once per trajectory every ``frame_spacing_m`` (1 m) of arc length and shared by
all scans. A ground **scan** (submap) is taken every ``scan_spacing_m`` (2 m): the frames within
±``window_m`` (30 m) of path around the scan point, each cast from its own pose, are accumulated,
cropped to ``radius_m`` (100 m) around the scan pose, capped at ``max_points`` (random subset; each
frame is pre-thinned to its share of the cap) and expressed in the **local frame of the central
pose**: origin at the sensor, z up, x = heading. Files: ``ground/<traj>/<traj>_<k:05d>.ply`` (binary
little-endian, float32 x y z + float32 intensity in [0, 1]); ``ground/poses.csv`` holds the true UTM
pose of each scan's sensor (``scan_id,trajectory,file,easting,northing,z,yaw_rad,n_points``; yaw
counter-clockwise from east, radians).
"""

from __future__ import annotations

import csv
import math
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from indexer.synth.layout import CityPlan, resample
from indexer.synth.scene import RayCaster

POSES_COLUMNS = ["scan_id", "trajectory", "file", "easting", "northing", "z", "yaw_rad", "n_points"]


@dataclass
class GroundParams:
    """Ground-sensor and submap settings (metres, degrees)."""

    n_beams: int = 16
    fov_deg: float = 15.0
    az_step_deg: float = 0.2
    max_range_m: float = 100.0
    min_range_m: float = 1.0
    sigma_range_m: float = 0.03
    sensor_height_m: float = 2.0
    frame_spacing_m: float = 1.0
    scan_spacing_m: float = 2.0
    window_m: float = 30.0
    radius_m: float = 100.0
    max_points: int = 50_000
    frames_per_batch: int = 24


def beam_directions(p: GroundParams) -> np.ndarray:
    """Unit ray directions in the sensor frame, ``(n_beams * n_az, 3)`` float64."""
    el = np.radians(np.linspace(-p.fov_deg, p.fov_deg, p.n_beams))
    az = np.radians(np.arange(0.0, 360.0, p.az_step_deg))
    E, A = np.meshgrid(el, az, indexing="ij")
    return np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], axis=-1).reshape(-1, 3)


def _rot(yaw: np.ndarray) -> np.ndarray:
    """Rotation matrices about z, ``(M, 3, 3)``."""
    c, s = np.cos(yaw), np.sin(yaw)
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def simulate_frames(caster: RayCaster, pos: np.ndarray, yaw: np.ndarray, p: GroundParams,
                    rng: np.random.Generator, keep: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Ray-cast frames at sensor poses ``pos (M,3)``, ``yaw (M,)``; each thinned to ``keep`` points.

    Returns per frame ``(xyz (K,3) float32 city frame, intensity (K,) float32)``.
    """
    base = beam_directions(p)
    nr = len(base)
    m = len(pos)
    phase = rng.uniform(0, math.radians(p.az_step_deg), m)
    R = _rot(yaw + phase)
    dirs = np.einsum("mij,nj->mni", R, base).reshape(-1, 3)
    org = np.repeat(pos, nr, axis=0)
    h = caster.cast(org, dirs, rng, max_dist=p.max_range_m)
    t = h.last_t + rng.normal(0, p.sigma_range_m, len(dirs))
    ok = (h.last_prim >= 0) & (t >= p.min_range_m) & (t <= p.max_range_m)
    frames = []
    for f in range(m):
        sl = slice(f * nr, (f + 1) * nr)
        idx = np.flatnonzero(ok[sl]) + f * nr
        if idx.size > keep:
            idx = np.sort(rng.choice(idx, keep, replace=False))
        pts = org[idx] + dirs[idx] * t[idx, None]
        inten = caster.intensity(h.last_prim[idx], dirs[idx].astype(np.float32), h.last_normal[idx])
        frames.append((pts.astype(np.float32), inten.astype(np.float32)))
    return frames


def simulate_trajectory(caster: RayCaster, plan: CityPlan, name: str, ti: int, out_dir: Path,
                        origin: tuple[float, float], p: GroundParams, seed: int,
                        progress=None, base_elevation_m: float = 0.0) -> list[dict]:
    """Simulate one walk, write its scans under ``out_dir/ground/<name>/``; returns pose rows.

    Pose ``z`` is the sensor height in the output datum (city-frame z + ``base_elevation_m``).
    """
    from indexer.io import write_ply

    xy, yaw, s = resample(plan.walks[name], p.frame_spacing_m)
    z = plan.terrain.height(xy[:, 0], xy[:, 1]) + p.sensor_height_m
    pos = np.column_stack([xy, z])
    step = max(1, int(round(p.scan_spacing_m / p.frame_spacing_m)))
    scan_idx = np.arange(0, len(s), step)
    w = int(round(p.window_m / p.frame_spacing_m))
    keep = max(64, int(math.ceil(p.max_points / (2 * w + 1) * 1.3)))
    folder = out_dir / "ground" / name
    folder.mkdir(parents=True, exist_ok=True)
    cache: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()
    next_frame = 0
    rows: list[dict] = []
    oe, on = origin
    for k, c in enumerate(scan_idx):
        need_hi = min(len(s) - 1, c + w)
        while next_frame <= need_hi:
            b = min(len(s), next_frame + p.frames_per_batch)
            rng = np.random.default_rng([seed, 2, ti, next_frame])
            for f, fr in enumerate(simulate_frames(caster, pos[next_frame:b], yaw[next_frame:b], p, rng, keep)):
                cache[next_frame + f] = fr
            next_frame = b
        for f in [f for f in cache if f < c - w]:
            del cache[f]
        ids = [f for f in range(max(0, c - w), need_hi + 1)]
        pts = np.concatenate([cache[f][0] for f in ids]).astype(np.float64)
        inten = np.concatenate([cache[f][1] for f in ids])
        rel = pts - pos[c]
        sel = np.hypot(rel[:, 0], rel[:, 1]) <= p.radius_m
        rel, inten = rel[sel], inten[sel]
        if len(rel) > p.max_points:
            r = np.random.default_rng([seed, 3, ti, k])
            pick = np.sort(r.choice(len(rel), p.max_points, replace=False))
            rel, inten = rel[pick], inten[pick]
        local = rel @ _rot(np.array([yaw[c]]))[0]  # R^T applied to row vectors
        scan_id = f"{name}_{k:05d}"
        write_ply(folder / f"{scan_id}.ply", local, intensity=inten)
        rows.append({"scan_id": scan_id, "trajectory": name, "file": f"ground/{name}/{scan_id}.ply",
                     "easting": round(oe + float(pos[c, 0]), 3), "northing": round(on + float(pos[c, 1]), 3),
                     "z": round(float(pos[c, 2]) + base_elevation_m, 3), "yaw_rad": round(float(yaw[c]), 6), "n_points": len(local)})
        if progress is not None:
            progress(1)
    return rows


def write_poses(rows: list[dict], path: Path) -> None:
    """Write ``poses.csv`` (columns :data:`POSES_COLUMNS`)."""
    with open(path, "w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=POSES_COLUMNS)
        wr.writeheader()
        wr.writerows(rows)
