"""Ground (mobile) LiDAR simulation: a scanner profile walked (or driven) along sidewalks.

Sensor (default: the ``vlp16`` profile of :data:`synth.city.config.SCANNER_PROFILES`):
``pattern="rotating"``: ``n_beams`` beams at elevations evenly spaced over
[``elev_min_deg``, ``elev_max_deg``] (default 16 over ±15°; a down-tilted profile has
``elev_min_deg < −elev_max_deg``), ``az_step_deg`` azimuth steps (0.2°: 1800 per turn, 28 800 rays
per frame), random azimuth phase per frame. ``pattern="solid_state"``: a Livox-like non-repetitive
pattern: ``rays_per_frame`` rays in a cone of ``cone_deg`` around the heading, denser at the centre
(off-axis angle uniform, a 2-D low-discrepancy sequence with a random offset per frame); with
``cone_vertical_deg`` set, the field is an ellipse ``cone_deg`` wide and ``cone_vertical_deg`` tall
(a Livox Horizon's 81.7° × 25.1°).
``max_range_m`` (100 m) maximum and 1 m minimum range, N(0, 3 cm) range noise, carried
``sensor_height_m`` (2 m) above the terrain (backpack ≈ 1.6–2 m, car roof ≈ 2.3–3 m), level (no
roll/pitch), x forward along the walking direction. Rays are cast with occlusion against the *ground
epoch* scene; crowns are partly transparent.

Frames are simulated once per trajectory every ``frame_spacing_m`` (1 m) of arc length and shared by
all scans. A ground **scan** (submap) is taken every ``scan_spacing_m`` (2 m): the frames within
±``window_m`` (30 m) of path around the scan point (``window_m = 0``: a single frame), each cast from
its own pose, are accumulated, cropped to ``radius_m`` (100 m) around the scan pose, capped at
``max_points`` (random subset; each frame is pre-thinned to its share of the cap) and expressed in
the **local frame of the central pose**: origin at the sensor, z up, x = heading. With MLS drift
(:class:`Drift`) each frame is placed with its own smoothly varying pose error relative to the
central frame's. Files: ``ground/<traj>/<traj>_<k:05d>.ply`` (binary little-endian, float32 x y z +
float32 intensity in [0, 1]); ``ground/poses.csv`` holds the true UTM pose of each scan's sensor
(``scan_id,trajectory,file,easting,northing,z,yaw_rad,n_points``; yaw counter-clockwise from east,
radians); ``ground/scan_info.csv`` the difficulty category of each scan (:mod:`.categories`).
"""

from __future__ import annotations

import csv
import math
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from synth.city.layout import CityPlan, resample
from synth.city.scene import RayCaster

POSES_COLUMNS = ["scan_id", "trajectory", "file", "easting", "northing", "z", "yaw_rad", "n_points"]


@dataclass
class GroundParams:
    """Ground-sensor and submap settings (metres, degrees)."""

    n_beams: int = 16
    """Beams of a rotating scanner (count), at elevations evenly spaced over [``elev_min_deg``, ``elev_max_deg``]."""
    elev_min_deg: float = -15.0
    """Elevation of the lowest beam of a rotating scanner, degrees above the horizontal (negative: down)."""
    elev_max_deg: float = 15.0
    """Elevation of the highest beam of a rotating scanner, degrees above the horizontal."""
    az_step_deg: float = 0.2
    """Azimuth step of a rotating scanner, degrees (360 / step columns per frame; random phase per frame)."""
    pattern: str = "rotating"
    """Scan pattern: ``rotating`` (beams × azimuth steps, one turn per frame) or ``solid_state`` (a non-repetitive
    forward pattern of ``rays_per_frame`` rays in ``cone_deg``)."""
    cone_deg: float = 70.0
    """Full angle of the solid-state field around the heading (x forward), degrees; its width when
    ``cone_vertical_deg`` is set."""
    cone_vertical_deg: float | None = None
    """Full height of an elliptical solid-state field, degrees; None: a circular cone of ``cone_deg``."""
    rays_per_frame: int = 24_000
    """Rays of one solid-state frame (count); a rotating frame has ``n_beams · 360 / az_step_deg``."""
    max_range_m: float = 100.0
    """Maximum range, metres: rays are cast this far and noisy ranges beyond it are dropped."""
    min_range_m: float = 1.0
    """Minimum range, metres: returns nearer than this (after the range noise) are dropped."""
    sigma_range_m: float = 0.03
    """Standard deviation of the Gaussian noise added to each range along its ray, metres."""
    sensor_height_m: float = 2.0
    """Height of the sensor above the terrain under the walk, metres (backpack ≈ 1.6–2, car roof ≈ 2.3–3)."""
    frame_spacing_m: float = 1.0
    """Arc length along the walk between simulated frames (sensor poses), metres."""
    scan_spacing_m: float = 2.0
    """Arc length along the walk between ground scans (submaps), metres, rounded to a whole number of frames."""
    window_m: float = 30.0
    """Half-length of path whose frames are accumulated into a scan: frames within ±this of the scan point,
    metres (0: a single frame)."""
    radius_m: float = 100.0
    """Horizontal radius of the crop around the scan's sensor, metres."""
    max_points: int = 50_000
    """Cap on the points of one scan (count; a random subset beyond it, each frame pre-thinned to about its share)."""
    frames_per_batch: int = 24
    """Frames ray-cast per batch (count; bounds memory); the random draws are seeded per batch, so another
    value changes them."""


@dataclass
class Drift:
    """Smooth MLS pose error along a walk: amplitudes in metres (x, y) and degrees (heading)."""

    m: float = 0.0
    """Amplitude of the position error, metres: dx and dy are each ``m`` times a mean of three sinusoids of arc
    length (wavelengths 80–250 m, random phases), so ``|dx|, |dy| ≤ m``; 0: none."""
    deg: float = 0.0
    """Amplitude of the heading error, degrees (``deg`` times another such mean, ``|dyaw| ≤ deg``); 0: none."""

    @property
    def active(self) -> bool:
        return self.m > 0 or self.deg > 0

    def error(self, s: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Pose error ``(M, 3)`` (dx m, dy m, dyaw rad) at arc lengths ``s (M,)`` metres; |each| ≤ amplitude."""
        amp = np.array([self.m, self.m, math.radians(self.deg)])
        lam = rng.uniform(80.0, 250.0, (3, 3))
        ph = rng.uniform(0, 2 * np.pi, (3, 3))
        waves = np.sin(2 * np.pi * s[:, None, None] / lam[None] + ph[None])  # (M, 3 comps, 3 waves)
        return amp * waves.mean(axis=2)


def beam_directions(p: GroundParams) -> np.ndarray:
    """Unit ray directions in the sensor frame of a rotating scanner, ``(n_beams * n_az, 3)`` float64."""
    el = np.radians(np.linspace(p.elev_min_deg, p.elev_max_deg, p.n_beams))
    az = np.radians(np.arange(0.0, 360.0, p.az_step_deg))
    E, A = np.meshgrid(el, az, indexing="ij")
    return np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], axis=-1).reshape(-1, 3)


def solid_state_directions(p: GroundParams, rng: np.random.Generator) -> np.ndarray:
    """One frame of a non-repetitive solid-state pattern, ``(rays_per_frame, 3)`` unit, x forward.

    Off-axis angle ``ρ = cone/2 · u`` and roll ``φ = 2π v`` with ``(u, v)`` an R2 low-discrepancy
    sequence shifted by a random offset per frame (denser at the centre, as a rosette is).
    """
    n = p.rays_per_frame
    i = np.arange(1, n + 1, dtype=np.float64)
    g = 1.32471795724474602596  # plastic number: R2 sequence
    off = rng.random(2)
    u = (off[0] + i / g) % 1.0
    v = (off[1] + i / g**2) % 1.0
    rho = math.radians(p.cone_deg) / 2 * u
    phi = 2 * np.pi * v
    if p.cone_vertical_deg is None:
        return np.stack([np.cos(rho), np.sin(rho) * np.cos(phi), np.sin(rho) * np.sin(phi)], axis=-1)
    az = rho * np.cos(phi)  # elliptical field: azimuth and elevation scaled apart
    el = rho * np.sin(phi) * (p.cone_vertical_deg / p.cone_deg)
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)


def _rot(yaw: np.ndarray) -> np.ndarray:
    """Rotation matrices about z, ``(M, 3, 3)``."""
    c, s = np.cos(yaw), np.sin(yaw)
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def simulate_frames(caster: RayCaster, pos: np.ndarray, yaw: np.ndarray, p: GroundParams,
                    rng: np.random.Generator, keep: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Ray-cast frames at sensor poses ``pos (M,3)``, ``yaw (M,)``; each thinned to ``keep`` points.

    Returns per frame ``(xyz (K,3) float32 city frame, intensity (K,) float32, class (K,) uint8)``.
    """
    m = len(pos)
    if p.pattern == "solid_state":
        base = np.stack([solid_state_directions(p, rng) for _ in range(m)])  # (M, n, 3)
        dirs = np.einsum("mij,mnj->mni", _rot(yaw), base).reshape(-1, 3)
        nr = base.shape[1]
    else:
        base = beam_directions(p)
        nr = len(base)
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
        frames.append((pts.astype(np.float32), inten.astype(np.float32), caster.scene.cls[h.last_prim[idx]]))
    return frames


def simulate_trajectory(caster: RayCaster, plan: CityPlan, name: str, ti: int, out_dir: Path,
                        origin: tuple[float, float], p: GroundParams, seed: int,
                        progress=None, base_elevation_m: float = 0.0, drift: Drift | None = None) -> list[dict]:
    """Simulate one walk, write its scans under ``out_dir/ground/<name>/``; returns pose rows.

    Pose ``z`` is the sensor height in the output datum (city-frame z + ``base_elevation_m``). Each row
    also carries the :mod:`.categories` statistics and the MLS-reported pose (``mls_*``, UTM).
    """
    from indexer.io import write_ply
    from synth.city.categories import scan_stats, walk_corners

    xy, yaw, s = resample(plan.walks[name], p.frame_spacing_m)
    z = plan.terrain.height(xy[:, 0], xy[:, 1]) + p.sensor_height_m
    pos = np.column_stack([xy, z])
    err = (drift.error(s, np.random.default_rng([seed, 12, ti])) if drift is not None and drift.active
           else np.zeros((len(s), 3)))
    step = max(1, int(round(p.scan_spacing_m / p.frame_spacing_m)))
    scan_idx = np.arange(0, len(s), step)
    w = int(round(p.window_m / p.frame_spacing_m))
    keep = max(64, int(math.ceil(p.max_points / (2 * w + 1) * 1.3)))
    folder = out_dir / "ground" / name
    folder.mkdir(parents=True, exist_ok=True)
    corners = walk_corners(plan.walks[name])
    cache: OrderedDict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = OrderedDict()
    next_frame = 0
    rows: list[dict] = []
    oe, on = origin
    for k, c in enumerate(scan_idx):
        need_hi = min(len(s) - 1, c + w)
        while next_frame <= need_hi:
            b = min(len(s), next_frame + p.frames_per_batch)
            rng = np.random.default_rng([seed, 2, ti, next_frame])
            for f, fr in enumerate(simulate_frames(caster, pos[next_frame:b], yaw[next_frame:b], p, rng, keep)):
                cache[next_frame + f] = _displace(fr, pos[next_frame + f], err[next_frame + f])
            next_frame = b
        for f in [f for f in cache if f < c - w]:
            del cache[f]
        ids = [f for f in range(max(0, c - w), need_hi + 1)]
        pts = np.concatenate([cache[f][0] for f in ids]).astype(np.float64)
        inten = np.concatenate([cache[f][1] for f in ids])
        cls = np.concatenate([cache[f][2] for f in ids])
        rel = pts - pos[c]
        if np.any(err[c]):  # undo the central frame's error: the scan is exact at its centre
            rel[:, :2] -= err[c, :2]
            rel = rel @ _rot(np.array([err[c, 2]]))[0]
        sel = np.hypot(rel[:, 0], rel[:, 1]) <= p.radius_m
        rel, inten, cls = rel[sel], inten[sel], cls[sel]
        if len(rel) > p.max_points:
            r = np.random.default_rng([seed, 3, ti, k])
            pick = np.sort(r.choice(len(rel), p.max_points, replace=False))
            rel, inten, cls = rel[pick], inten[pick], cls[pick]
        local = rel @ _rot(np.array([yaw[c]]))[0]  # R^T applied to row vectors
        scan_id = f"{name}_{k:05d}"
        write_ply(folder / f"{scan_id}.ply", local, intensity=inten)
        rows.append({"scan_id": scan_id, "trajectory": name, "file": f"ground/{name}/{scan_id}.ply",
                     "easting": round(oe + float(pos[c, 0]), 3), "northing": round(on + float(pos[c, 1]), 3),
                     "z": round(float(pos[c, 2]) + base_elevation_m, 3), "yaw_rad": round(float(yaw[c]), 6),
                     "n_points": len(local),
                     "mls_easting": round(oe + float(pos[c, 0] + err[c, 0]), 3),
                     "mls_northing": round(on + float(pos[c, 1] + err[c, 1]), 3),
                     "mls_yaw_rad": round(float(yaw[c] + err[c, 2]), 6),
                     **scan_stats(rel, cls, pos[c], plan, corners)})
        if progress is not None:
            progress(1)
    return rows


def _displace(frame: tuple[np.ndarray, np.ndarray, np.ndarray], sensor: np.ndarray,
              err: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Place a frame ``(xyz (K,3) float32, …)`` with pose error ``err`` (dx, dy m, dyaw rad) about ``sensor``."""
    if not np.any(err):
        return frame
    xyz = frame[0].astype(np.float64) - sensor
    c, s = math.cos(err[2]), math.sin(err[2])
    x = c * xyz[:, 0] - s * xyz[:, 1] + sensor[0] + err[0]
    y = s * xyz[:, 0] + c * xyz[:, 1] + sensor[1] + err[1]
    return np.column_stack([x, y, xyz[:, 2] + sensor[2]]).astype(np.float32), frame[1], frame[2]


def write_poses(rows: list[dict], path: Path) -> None:
    """Write ``poses.csv`` (columns :data:`POSES_COLUMNS`)."""
    with open(path, "w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=POSES_COLUMNS, extrasaction="ignore")
        wr.writeheader()
        wr.writerows(rows)
