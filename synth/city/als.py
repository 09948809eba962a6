"""Airborne laser scanning (ALS) simulation and ALS file (LAZ) writing.

Model (documented simplifications):

- **Flight lines** run north–south (or at ``flight_angle_deg`` clockwise from north: the lines then
  cover the rotated bounding square of the city) at ``altitude_m`` (1000 m) above the city datum,
  alternating direction, at ``speed_mps`` (60 m/s). The swath is ±``max_scan_deg`` (20°) across track, so its
  width is ``2·H·tan 20° ≈ 728 m``; lines are spaced at ``(1 − overlap)`` of the swath (``overlap``
  30 %) and centred on the city, so every point of the city is covered at least once.
- **Pulses**: per line, ground targets are drawn uniformly in the swath ∩ city on the datum plane and
  sorted by along-track position (= emission order); each pulse is cast from the aircraft position
  abeam of its target, in the cross-track plane. The number of pulses per line is chosen so that the
  *pulse* density over the city is ``density`` (pts/m², default 14; overlap areas get more, as in
  real data). Roofs and crowns are dense, façades sparse, because rays are within 20° of nadir.
- **Returns**: a pulse that hits a tree crown may pass through it (see :mod:`synth.city.scene`);
  when the surface where it stops lies more than 1.5 m beyond the first hit, it gives a first return
  (1 of 2, on the leaves) and a last return (2 of 2, below); otherwise a single return (1 of 1).
- **Noise**: N(0, 0.2 m) on each horizontal axis and N(0, 0.1 m) vertically.
- **Intensity** (uint16): ``65535 · 0.8 · reflectance · (0.3 + 0.7 |cos incidence|)`` with 5 %
  multiplicative noise; split pulses share the energy 60/40.
- **GPS time**: adjusted standard GPS time (GPS seconds − 1e9) from the ALS epoch
  (``2020-07-15T17:00:00Z`` by default), increasing along each line; 120 s turns between lines.
- **Classes**: 2 ground, 5 vegetation (trunks, crowns, hedges), 6 building, 1 other (cars, poles,
  fences) — straight from the mesh material.
- **Files**: one ALS file per ``tile_m`` (500 m) square, the squares aligned to multiples of ``tile_m`` in UTM,
  each named by its SW corner in UTM metres: ``als/<E>_<N>.laz``. Coordinates are EPSG:32611 unless ``crs`` asks for another
  CRS, in which case x/y are transformed with pyproj and z is divided by the CRS's vertical unit
  (e.g. US survey feet); file names keep the UTM corner.
"""

from __future__ import annotations

import datetime as _dt
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from synth.city.scene import RayCaster

UTM_EPSG = 32611
GPS_EPOCH = _dt.datetime(1980, 1, 6, tzinfo=_dt.timezone.utc)
GPS_LEAP_S = 18.0
DEFAULT_ALS_EPOCH = _dt.datetime(2020, 7, 15, 17, 0, 0, tzinfo=_dt.timezone.utc)


def adjusted_gps_time(when: _dt.datetime) -> float:
    """Adjusted standard GPS time (GPS seconds − 1e9) of a UTC datetime."""
    return (when - GPS_EPOCH).total_seconds() + GPS_LEAP_S - 1e9


@dataclass
class AlsParams:
    """ALS simulation settings (metres, degrees, seconds, pts/m²)."""

    density: float = 14.0
    """Mean pulse density over the city, pts/m² (pulses; overlap strips get more, split pulses give 2 points)."""
    flight_angle_deg: float = 0.0
    """Heading of the flight lines, degrees clockwise from north (0: north–south); the lines then cover the
    rotated bounding square of the city."""
    altitude_m: float = 1000.0
    """Flying height above the city datum (city-frame z = 0), metres; with ``max_scan_deg`` it sets the swath."""
    max_scan_deg: float = 20.0
    """Largest scan angle off nadir across track, degrees: the swath spans ±this,
    ``2 · altitude_m · tan(max_scan_deg)`` wide."""
    overlap: float = 0.3
    """Side overlap of adjacent swaths, fraction in [0, 0.95): lines are ``(1 − overlap) · swath`` apart."""
    speed_mps: float = 60.0
    """Aircraft speed along the lines, m/s; it sets the GPS time of each pulse (and the line durations)."""
    sigma_xy_m: float = 0.2
    """Standard deviation of the Gaussian noise added to each horizontal coordinate of a point, metres."""
    sigma_z_m: float = 0.1
    """Standard deviation of the Gaussian noise added to the height of a point, metres."""
    split_min_m: float = 1.5
    """A pulse gives a first and a last return when the surface where it stops lies more than this far beyond
    its first hit along the ray, metres; otherwise a single return."""
    tile_m: float = 500.0
    """Edge of the square ALS files (aligned to multiples of it in UTM, named by their SW corner), metres."""
    chunk_rays: int = 1_000_000
    """Pulses ray-cast per batch (count; bounds memory); each batch covers its own along-track slice, so
    another value changes the random draws."""


@dataclass
class AlsPoints:
    """Simulated ALS points in the city frame."""

    xyz: np.ndarray  # (N, 3) float32, metres, city frame (origin SW corner)
    classification: np.ndarray  # (N,) uint8
    intensity: np.ndarray  # (N,) uint16
    gps_time: np.ndarray  # (N,) float64 adjusted standard GPS seconds
    return_number: np.ndarray  # (N,) uint8
    number_of_returns: np.ndarray  # (N,) uint8
    n_pulses: int = 0


def flight_lines(size_m: float, p: AlsParams) -> np.ndarray:
    """Easting (city frame, m) of each north–south flight line, ``(L,)``."""
    swath = 2 * p.altitude_m * math.tan(math.radians(p.max_scan_deg))
    spacing = swath * (1 - p.overlap)
    n = max(1, math.ceil(size_m / spacing))
    return size_m / 2 + (np.arange(n) - (n - 1) / 2) * spacing


def _flight_frame(size_m: float, angle_deg: float) -> tuple[float, np.ndarray | None]:
    """Edge ``W`` (m) of the square the lines cover and the ``(3, 2)`` map (origin, across, along) to the
    city frame; ``None`` for north–south lines (the line frame is the city frame)."""
    if angle_deg % 360.0 == 0.0:
        return size_m, None
    a = math.radians(angle_deg)
    across, along = np.array([math.cos(a), -math.sin(a)]), np.array([math.sin(a), math.cos(a)])
    w = size_m * (abs(math.cos(a)) + abs(math.sin(a)))
    o = np.full(2, size_m / 2) - w / 2 * (across + along)
    return w, np.stack([o, across, along])


def simulate_als(caster: RayCaster, size_m: float, p: AlsParams, rng: np.random.Generator,
                 t0: float | None = None, progress=None) -> AlsPoints:
    """Fly all lines over the ``size_m`` city and return the points (clipped to the city square)."""
    t0 = adjusted_gps_time(DEFAULT_ALS_EPOCH) if t0 is None else t0
    half = p.altitude_m * math.tan(math.radians(p.max_scan_deg))
    size_city = size_m
    size_m, frame = _flight_frame(size_city, p.flight_angle_deg)  # line-frame square edge, m
    lines = flight_lines(size_m, p)
    x_lo = np.maximum(lines - half, 0.0)
    x_hi = np.minimum(lines + half, size_m)
    areas = (x_hi - x_lo) * size_m
    n_total = int(round(p.density * size_m * size_m))
    out: list[tuple[np.ndarray, ...]] = []
    t_line = t0
    n_pulses = 0
    for li, xl in enumerate(lines):
        n_line = int(round(n_total * areas[li] / areas.sum()))
        north = li % 2 == 0
        for c0 in range(0, n_line, p.chunk_rays):
            m = min(p.chunk_rays, n_line - c0)
            # stratify along track: this chunk covers its own slice of the line
            ya = size_m * c0 / n_line
            yb = size_m * (c0 + m) / n_line
            ty = np.sort(rng.uniform(ya, yb, m))
            tx = rng.uniform(x_lo[li], x_hi[li], m)
            if not north:
                ty = size_m - ty
            org = np.stack([np.full(m, xl), ty, np.full(m, p.altitude_m)], axis=1)
            d = np.stack([tx - xl, np.zeros(m), np.full(m, -p.altitude_m)], axis=1)
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            if frame is not None:  # line frame (across, along) → city frame
                org = np.column_stack([frame[0] + org[:, :1] * frame[1] + org[:, 1:2] * frame[2], org[:, 2]])
                d = np.column_stack([d[:, :1] * frame[1] + d[:, 1:2] * frame[2], d[:, 2]])
            h = caster.cast(org, d, rng)
            along = ty if north else size_m - ty
            gps = t_line + along / p.speed_mps
            out.append(_returns(caster, org, d, h, gps, p, rng))
            n_pulses += m
            if progress is not None:
                progress(m)
        t_line += size_m / p.speed_mps + 120.0
    cat = [np.concatenate([o[i] for o in out]) for i in range(6)] if out else [np.zeros((0, 3), np.float32)] + [
        np.zeros(0, t) for t in (np.uint8, np.uint16, np.float64, np.uint8, np.uint8)]
    xyz = cat[0]
    inside = (xyz[:, 0] >= 0) & (xyz[:, 0] < size_city) & (xyz[:, 1] >= 0) & (xyz[:, 1] < size_city)
    return AlsPoints(*[c[inside] for c in cat], n_pulses=n_pulses)


def _returns(caster: RayCaster, org: np.ndarray, d: np.ndarray, h, gps: np.ndarray, p: AlsParams,
             rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """Turn ray hits into first/last return points with noise and intensity."""
    hit = h.first_prim >= 0
    has_last = h.last_prim >= 0
    with np.errstate(invalid="ignore"):  # misses are inf − inf
        split = hit & has_last & (h.last_t - h.first_t > p.split_min_m)
    single = hit & ~split
    # single: the stop if there is one, else the first hit
    s_t = np.where(has_last, h.last_t, h.first_t)[single]
    s_p = np.where(has_last, h.last_prim, h.first_prim)[single]
    parts_t = [s_t, h.first_t[split], h.last_t[split]]
    parts_p = [s_p, h.first_prim[split], h.last_prim[split]]
    sel = [np.flatnonzero(single), np.flatnonzero(split), np.flatnonzero(split)]
    rn = [np.ones(len(s_t), np.uint8), np.ones(split.sum(), np.uint8), np.full(split.sum(), 2, np.uint8)]
    nr = [np.ones(len(s_t), np.uint8), np.full(split.sum(), 2, np.uint8), np.full(split.sum(), 2, np.uint8)]
    energy = [1.0, 0.6, 0.4]
    xyz, cls, inten, tt = [], [], [], []
    for t, pr, ix, e in zip(parts_t, parts_p, sel, energy, strict=True):
        pts = org[ix] + d[ix] * t[:, None]
        xyz.append(pts)
        cls.append(caster.scene.cls[pr])
        # geometric normal of the triangle (Ng only kept for stops; recompute from the triangle)
        tri = caster.scene.triangles[pr]
        nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        s = caster.intensity(pr, d[ix].astype(np.float32), nrm) * e
        inten.append(s)
        tt.append(gps[ix])
    xyz_a = np.concatenate(xyz)
    n = len(xyz_a)
    xyz_a[:, 0] += rng.normal(0, p.sigma_xy_m, n)
    xyz_a[:, 1] += rng.normal(0, p.sigma_xy_m, n)
    xyz_a[:, 2] += rng.normal(0, p.sigma_z_m, n)
    s = np.concatenate(inten) * (1 + rng.normal(0, 0.05, n))
    inten_u16 = np.clip(np.round(65535 * 0.8 * s), 0, 65535).astype(np.uint16)
    gps_a = np.concatenate(tt)
    order = np.argsort(gps_a, kind="stable")
    return (xyz_a[order].astype(np.float32), np.concatenate(cls)[order], inten_u16[order], gps_a[order],
            np.concatenate(rn)[order], np.concatenate(nr)[order])


def write_als_files(pts: AlsPoints, out_dir: Path, origin: tuple[float, float], tile_m: float,
                    crs: str | None = None, base_elevation_m: float = 0.0) -> list[Path]:
    """Write ``pts`` as LAZ files of ``tile_m`` squares under ``out_dir``; returns their paths (sorted by name).

    City-frame z is shifted by ``base_elevation_m`` (metres above the ellipsoid/datum) on output.
    """
    import pyproj

    from indexer.crs import horizontal_unit_factor, vertical_unit_factor
    from indexer.io import write_las

    out_dir.mkdir(parents=True, exist_ok=True)
    oe, on = origin
    e = pts.xyz[:, 0].astype(np.float64) + oe
    n = pts.xyz[:, 1].astype(np.float64) + on
    ix = np.floor(e / tile_m).astype(np.int64)
    iy = np.floor(n / tile_m).astype(np.int64)
    key = ix * 1_000_000 + iy
    order = np.argsort(key, kind="stable")
    keys, starts = np.unique(key[order], return_index=True)
    bounds = list(starts) + [len(order)]
    utm = pyproj.CRS.from_epsg(UTM_EPSG)
    out_crs = pyproj.CRS.from_user_input(crs) if crs else utm
    transformer = None
    zf = 1.0
    scale = 0.01
    if crs and not out_crs.equals(utm):
        transformer = pyproj.Transformer.from_crs(utm, out_crs, always_xy=True)
        zf = vertical_unit_factor(out_crs)
        scale = 0.01 / max(horizontal_unit_factor(out_crs), 1e-9) if not out_crs.is_geographic else 1e-7
    paths = []
    for k, (a, b) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
        sel = order[a:b]
        tx, ty = int(keys[k] // 1_000_000), int(keys[k] % 1_000_000)
        x, y = e[sel], n[sel]
        z = pts.xyz[sel, 2].astype(np.float64) + base_elevation_m
        if transformer is not None:
            x, y = transformer.transform(x, y)
            z = z / zf
        path = out_dir / f"{int(tx * tile_m)}_{int(ty * tile_m)}.laz"
        write_las(path, np.stack([x, y, z], axis=1), crs=out_crs, classification=pts.classification[sel],
                  intensity=pts.intensity[sel], gps_time=pts.gps_time[sel],
                  return_number=pts.return_number[sel], number_of_returns=pts.number_of_returns[sel],
                  scale=scale)
        paths.append(path)
    return sorted(paths)
