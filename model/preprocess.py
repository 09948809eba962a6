"""The model's input contract: ground removal, cropping, normalisation and downsampling of one submap.

One function, :func:`preprocess_submap`, turns raw points (ALS tile points or a ground scan) into the
network's input: ``(N_POINTS, 3) float32`` in ``[-1, 1]``. Both domains share one frame:

* x, y relative to the submap centre (the tile centre for ALS, the sensor origin ``(0, 0)`` for a
  ground scan in its local frame), divided by ``half_size`` (50 m);
* z relative to the local ground height at that centre (median z of the detected ground points near
  the centre), divided by ``half_size``;
* points outside ``[-1, 1]`` on any axis are dropped; ground points are removed.

Ground methods (:func:`ground_mask`):

* ``"classification"`` — ASPRS class 2 (:data:`model.contract.GROUND_CLASS`), for classified ALS;
* ``"csf"`` — Cloth Simulation Filter (PyPI ``cloth-simulation-filter``, module ``CSF``), as in the
  paper, for unclassified ALS;
* ``"fast"`` — a vectorised progressive-morphological filter on a 2-D grid (lowest point per cell,
  openings with growing windows and slope-dependent height thresholds, then a height tolerance
  above the interpolated ground surface). A few ms per 100k points; robust on a ground scan seen
  from ~2 m on rolling terrain and usable for ALS too. The service uses it for queries, and the
  data-set builder uses it for ground submaps so that training sees exactly what the service sees.

Downsampling is deterministic: the RNG is seeded from a stable CRC-32 of ``str(submap_id)`` (never
Python's salted ``hash()``).
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import threading
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy import ndimage

from model.contract import GROUND_CLASS, MIN_POINTS, N_POINTS, TILE_SIZE_M
from model.errors import InvalidPointCloud, TooSparse

GroundMethod = Literal["classification", "csf", "fast"]
GROUND_METHODS: tuple[str, ...] = ("classification", "csf", "fast")

DEFAULT_SENSOR_HEIGHT_M: float = 2.0
"""Assumed sensor height above ground (m) for the ``sensor_z`` fallback when no ground is found."""

GROUND_RADIUS_M: float = 5.0
"""Initial radius (m) around the centre within which ground points give the ground height."""


@dataclass(frozen=True)
class FastGroundParams:
    """Parameters of the ``fast`` ground filter (all metres unless noted).

    cell: grid cell edge. windows: opening window edges, increasing. slope: terrain slope (rise/run)
    tolerated per metre of half-window. dh0 / dh_max: minimum / maximum height thresholds for
    flagging a cell as off-ground. tolerance: a point is ground when it lies at most this far above
    the ground surface. low_outlier: a cell minimum this far below its 3×3 median is treated as noise.
    """

    cell: float = 1.0
    windows: tuple[float, ...] = (3.0, 5.0, 9.0, 17.0, 33.0, 65.0)
    slope: float = 0.25
    dh0: float = 0.3
    dh_max: float = 2.5
    tolerance: float = 0.5
    low_outlier: float = 1.0


@dataclass(frozen=True)
class CSFParams:
    """Parameters passed to ``CSF.CSF().params`` (see the cloth-simulation-filter docs)."""

    cloth_resolution: float = 1.0
    """Cloth grid cell, metres."""
    rigidness: int = 2
    """Cloth rigidness: 1 steep terrain, 2 relief, 3 flat."""
    slope_smooth: bool = True
    """Post-process the cloth on steep slopes."""
    class_threshold: float = 0.5
    """Points within this distance of the cloth are ground, metres."""
    iterations: int = 500
    """Simulation steps at most."""
    time_step: float = 0.65
    """Simulation time step."""


@dataclass
class Submap:
    """One preprocessed submap: the network's input made from an ALS tile or a ground scan (*submap* is the
    paper's word for either; the indexer and the store call the 100 m square a *tile*, ``DEVELOPERS.md``).

    points: (n_points, 3) float32 in [-1, 1], normalised (see module docstring); rows beyond
    ``n_real`` repeat real points. n_input: points given. n_nonground: usable non-ground points in
    the normalised cube (the number compared with ``min_points``). n_real: distinct real points in
    ``points`` (<= n_points). ground_z: ground height at the centre (m, input frame). center_xy:
    (2,) metres, input frame. ground_method: the method used. ground_z_source: how ground_z was
    found (``"ground_points"``, ``"sensor_z"`` or ``"low_percentile"``).
    """

    points: np.ndarray
    n_input: int
    n_nonground: int
    n_real: int
    ground_z: float
    center_xy: tuple[float, float] = (0.0, 0.0)
    ground_method: str = "fast"
    ground_z_source: str = "ground_points"
    extra: dict = field(default_factory=dict)


def stable_seed(submap_id: int | str) -> int:
    """Stable 32-bit seed from ``str(submap_id)`` (CRC-32; identical across processes and runs)."""
    return zlib.crc32(str(submap_id).encode("utf-8")) & 0xFFFFFFFF


def validate_xyz(xyz: np.ndarray, what: str = "point cloud") -> np.ndarray:
    """Return ``xyz`` as (N, 3) float64; raise :class:`InvalidPointCloud` for bad shape / non-finite values."""
    try:
        arr = np.asarray(xyz, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidPointCloud(f"{what}: coordinates are not numeric ({exc})") from None
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InvalidPointCloud(f"{what}: expected an (N, 3) array of x, y, z, got shape {arr.shape}")
    if arr.size and not np.isfinite(arr).all():
        bad = int((~np.isfinite(arr)).any(axis=1).sum())
        raise InvalidPointCloud(f"{what}: {bad} of {len(arr)} points have non-finite coordinates")
    return arr


# --------------------------------------------------------------------------------------------- ground


def ground_mask(
    xyz: np.ndarray,
    method: str,
    classification: np.ndarray | None = None,
    *,
    fast_params: FastGroundParams | None = None,
    csf_params: CSFParams | None = None,
) -> np.ndarray:
    """Ground points of ``xyz`` ((N, 3) float64, metres) as an (N,) bool mask, by ``method``.

    ``classification`` ((N,) ASPRS codes) is required for ``"classification"`` and ignored otherwise.
    """
    xyz = validate_xyz(xyz)
    if method == "classification":
        if classification is None:
            raise InvalidPointCloud("ground method 'classification' needs per-point ASPRS classes, none given")
        cls = np.asarray(classification).reshape(-1)
        if len(cls) != len(xyz):
            raise InvalidPointCloud(f"classification has {len(cls)} entries for {len(xyz)} points")
        return cls == GROUND_CLASS
    if method == "fast":
        return _fast_ground(xyz, fast_params or FastGroundParams())
    if method == "csf":
        return _csf_ground(xyz, csf_params or CSFParams())
    raise InvalidPointCloud(f"unknown ground method {method!r}; expected one of {', '.join(GROUND_METHODS)}")


def _fill_nearest(grid: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Fill invalid cells of ``grid`` with the value of the nearest valid cell."""
    if valid.all():
        return grid
    idx = ndimage.distance_transform_edt(~valid, return_distances=False, return_indices=True)
    return grid[tuple(idx)]


def _fast_ground(xyz: np.ndarray, p: FastGroundParams) -> np.ndarray:
    """Ground mask of the ``fast`` filter: a point is ground when it lies at most ``tolerance`` above
    the ground surface of :func:`fast_ground_surface`."""
    if len(xyz) == 0:
        return np.zeros(0, dtype=bool)
    return xyz[:, 2] <= fast_ground_surface(xyz, p) + p.tolerance


def fast_ground_surface(xyz: np.ndarray, p: FastGroundParams | None = None) -> np.ndarray:
    """(N,) float64 ground height (m) under each point of ``xyz`` ((N, 3) float64, metres).

    Progressive morphological filter on a 2-D grid (vectorised numpy/scipy):

    1. lowest z per ``cell`` (empty cells take their nearest occupied neighbour's value);
    2. cells more than ``low_outlier`` below their 3×3 grey closing are noise pits, replaced by it;
    3. openings with growing ``windows``: a cell whose lowest point rises more than
       ``min(dh0 + slope * window / 2, dh_max)`` above the opened surface is off-ground (roofs, cars,
       canopy without ground beneath); the threshold grows with the window so rolling terrain and
       slopes survive;
    4. the ground surface is the lowest z of the remaining cells, nearest-filled elsewhere.
    """
    p = p or FastGroundParams()
    n = len(xyz)
    if n == 0:
        return np.zeros(0, dtype=np.float64)
    inv = 1.0 / p.cell
    x0, y0 = float(xyz[:, 0].min()), float(xyz[:, 1].min())
    ix = ((xyz[:, 0] - x0) * inv).astype(np.int64)  # non-negative: truncation == floor
    iy = ((xyz[:, 1] - y0) * inv).astype(np.int64)
    nx, ny = int(ix.max()) + 1, int(iy.max()) + 1
    lin = ix * ny + iy
    zmin = np.full(nx * ny, np.inf)
    np.minimum.at(zmin, lin, xyz[:, 2])
    zmin = zmin.reshape(nx, ny)
    occupied = np.isfinite(zmin)
    z0 = _fill_nearest(np.where(occupied, zmin, 0.0), occupied)
    # Low outliers (multipath, noise below ground) would drag the opened surface down.
    closed = ndimage.grey_closing(z0, size=(3, 3), mode="nearest")
    low = occupied & (z0 < closed - p.low_outlier)
    z0 = np.where(low, closed, z0)
    flagged = np.zeros_like(occupied)
    surface = z0
    for w in p.windows:
        k = max(1, int(round(w / p.cell)))
        if k % 2 == 0:
            k += 1
        surface = ndimage.grey_opening(surface, size=(k, k), mode="nearest")
        thr = min(p.dh0 + p.slope * (k * p.cell) / 2.0, p.dh_max)
        flagged |= (z0 - surface) > thr
    good = occupied & ~flagged & ~low
    if not good.any():
        good = occupied
    return _fill_nearest(z0, good).ravel()[lin]


_CSF_LOCK = threading.Lock()


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Silence C-level stdout (CSF prints progress) for the duration of the block."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):
        yield
        return
    sys.stdout.flush()
    saved = os.dup(fd)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
        yield
    finally:
        os.dup2(saved, fd)
        os.close(saved)
        os.close(devnull)


def _csf_ground(xyz: np.ndarray, p: CSFParams) -> np.ndarray:
    """Cloth Simulation Filter ground mask (points shifted to a local origin for float precision)."""
    import CSF  # cloth-simulation-filter

    n = len(xyz)
    mask = np.zeros(n, dtype=bool)
    if n == 0:
        return mask
    local = xyz - xyz.min(axis=0)
    csf = CSF.CSF()
    csf.params.bSloopSmooth = bool(p.slope_smooth)
    csf.params.cloth_resolution = float(p.cloth_resolution)
    csf.params.rigidness = int(p.rigidness)
    csf.params.class_threshold = float(p.class_threshold)
    csf.params.interations = int(p.iterations)
    csf.params.time_step = float(p.time_step)
    ground, off = CSF.VecInt(), CSF.VecInt()
    with _CSF_LOCK, _quiet_stdout():
        csf.setPointCloud(np.ascontiguousarray(local))
        csf.do_filtering(ground, off, False)
    idx = np.asarray(list(ground), dtype=np.int64)
    mask[idx] = True
    return mask


def ground_height_at(
    xyz: np.ndarray,
    ground: np.ndarray,
    center_xy: np.ndarray,
    *,
    radius: float = GROUND_RADIUS_M,
    max_radius: float = TILE_SIZE_M,
    sensor_z: float | None = None,
    sensor_height: float = DEFAULT_SENSOR_HEIGHT_M,
) -> tuple[float, str]:
    """Ground height (m) at ``center_xy`` and its source.

    Median z of the ground points within ``radius`` of the centre, doubling the radius up to
    ``max_radius`` when there are none. Without any ground point: ``sensor_z - sensor_height`` when
    ``sensor_z`` is given (ground scans), else the 1st percentile of all z (a low-lying fallback).
    """
    gxyz = xyz[ground]
    if len(gxyz):
        d2 = ((gxyz[:, :2] - center_xy) ** 2).sum(axis=1)
        r = radius
        while True:
            near = d2 <= r * r
            if near.any():
                return float(np.median(gxyz[near, 2])), "ground_points"
            if r >= max_radius:
                break
            r *= 2.0
        return float(np.median(gxyz[:, 2])), "ground_points"
    if sensor_z is not None:
        return float(sensor_z) - sensor_height, "sensor_z"
    if len(xyz) == 0:
        return 0.0, "low_percentile"
    return float(np.percentile(xyz[:, 2], 1.0)), "low_percentile"


# ----------------------------------------------------------------------------------------- preprocess


def downsample_indices(n: int, n_points: int, submap_id: int | str) -> np.ndarray:
    """(n_points,) int64 indices into ``n`` points: a seeded random choice without replacement, or,
    when ``n < n_points``, a seeded permutation of all ``n`` repeated cyclically (padding)."""
    if n <= 0:
        raise ValueError("cannot downsample zero points")
    rng = np.random.default_rng(stable_seed(submap_id))
    if n >= n_points:
        return rng.choice(n, size=n_points, replace=False).astype(np.int64)
    return np.resize(rng.permutation(n), n_points).astype(np.int64)


def preprocess_submap(
    xyz: np.ndarray,
    center_xy: np.ndarray | tuple[float, float],
    *,
    ground: str,
    classification: np.ndarray | None = None,
    submap_id: int | str,
    n_points: int = N_POINTS,
    half_size: float = TILE_SIZE_M / 2,
    min_points: int = MIN_POINTS,
    sensor_z: float | None = None,
    crop_half_size: float | None = None,
    fast_params: FastGroundParams | None = None,
    csf_params: CSFParams | None = None,
) -> Submap:
    """Preprocess one submap into the network's input.

    xyz: (N, 3) float64, metres (UTM for ALS, the sensor frame for a ground scan). center_xy: (2,)
    metres, the submap centre (tile centre; ``(0, 0)`` for a ground scan). ground: ground method
    (see :func:`ground_mask`). classification: (N,) ASPRS codes (for ``"classification"``).
    submap_id: seeds the downsampling. half_size: normalisation scale (m). crop_half_size: half edge
    (m) of the square of points kept around the centre (default ``half_size``). sensor_z: sensor z in
    the input frame (0 for a scan in its sensor frame), used only as a ground-height fallback.

    Raises :class:`InvalidPointCloud` for bad input and :class:`TooSparse` when fewer than
    ``min_points`` non-ground points remain inside the normalised cube.
    """
    xyz = validate_xyz(xyz)
    if ground not in GROUND_METHODS:
        raise InvalidPointCloud(f"unknown ground method {ground!r}; expected one of {', '.join(GROUND_METHODS)}")
    c = np.asarray(center_xy, dtype=np.float64).reshape(-1)
    if c.shape != (2,) or not np.isfinite(c).all():
        raise InvalidPointCloud(f"submap centre must be two finite numbers, got {center_xy!r}")
    if n_points <= 0 or half_size <= 0:
        raise ValueError("n_points and half_size must be positive")
    n_input = len(xyz)
    cls = None
    if classification is not None:
        cls = np.asarray(classification).reshape(-1)
        if len(cls) != n_input:
            raise InvalidPointCloud(f"classification has {len(cls)} entries for {n_input} points")
    crop = half_size if crop_half_size is None else float(crop_half_size)
    inside = (np.abs(xyz[:, 0] - c[0]) <= crop) & (np.abs(xyz[:, 1] - c[1]) <= crop)
    pts = xyz[inside]
    if cls is not None:
        cls = cls[inside]
    if len(pts) == 0:
        raise TooSparse(
            f"submap {submap_id}: 0 non-ground points (of {n_input} input, none within {crop:g} m of the "
            f"centre); at least {min_points} needed"
        )
    gmask = ground_mask(pts, ground, cls, fast_params=fast_params, csf_params=csf_params)
    ground_z, source = ground_height_at(pts, gmask, c, max_radius=2.0 * crop, sensor_z=sensor_z)
    ng = pts[~gmask]
    norm = np.empty_like(ng)
    norm[:, :2] = (ng[:, :2] - c) / half_size
    norm[:, 2] = (ng[:, 2] - ground_z) / half_size
    keep = (np.abs(norm) <= 1.0).all(axis=1)
    norm = norm[keep]
    n_ng = len(norm)
    if n_ng < min_points:
        raise TooSparse(
            f"submap {submap_id}: {n_ng} non-ground points (of {n_input} input, {int(gmask.sum())} ground "
            f"removed by {ground!r}); at least {min_points} needed"
        )
    idx = downsample_indices(n_ng, n_points, submap_id)
    out = norm[idx].astype(np.float32)
    np.clip(out, -1.0, 1.0, out=out)
    return Submap(
        points=out,
        n_input=n_input,
        n_nonground=n_ng,
        n_real=min(n_ng, n_points),
        ground_z=ground_z,
        center_xy=(float(c[0]), float(c[1])),
        ground_method=ground,
        ground_z_source=source,
    )


# -------------------------------------------------------------- rotations of a preprocessed submap
def crop_resample(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Replace points outside ``[-1, 1]^2`` in xy by copies of random inside points (``(N, 3)``)."""
    inside = np.abs(points[:, :2]).max(1) <= 1.0
    if inside.all():
        return points
    if not inside.any():
        return np.clip(points, -1.0, 1.0)
    idx = np.nonzero(inside)[0]
    out = points.copy()
    bad = np.nonzero(~inside)[0]
    out[bad] = points[rng.choice(idx, size=len(bad))]
    return out


def rotate_z(points: np.ndarray, yaw: float, rng: np.random.Generator) -> np.ndarray:
    """Rotate ``(N, 3)`` points about z by ``yaw`` radians, then :func:`crop_resample`."""
    c, s = math.cos(yaw), math.sin(yaw)
    out = points.copy()
    out[:, 0] = c * points[:, 0] - s * points[:, 1]
    out[:, 1] = s * points[:, 0] + c * points[:, 1]
    return crop_resample(out, rng)
