"""The synthetic city: procedural plan → meshes → ALS files (LAZ) + ground scans (``agloc synth``).

Output layout (``CITY`` = ``out_dir``)::

    CITY/city.json                  seed, size_m, origin_easting/northing (SW corner, whole metres),
                                    epsg (of the LAZ files), utm_epsg (32611), als_density, params,
                                    config (the whole CityConfig), style, scanner, difficulty (preset +
                                    options), georef (ALS motion), changes (temporal changes),
                                    categories (scans per category), trajectories, tiles (the names of the
                                    ALS files; the key predates the word), counts, timings
    CITY/als/<E>_<N>.laz            ALS files of 500 m squares named by their UTM SW corner
    CITY/ground/<traj>/<scan>.ply   ground scans in the sensor's local frame (binary LE PLY)
    CITY/ground/poses.csv           scan_id,trajectory,file,easting,northing,z,yaw_rad,n_points: the
                                    true sensor pose in the ALS frame (UTM 11N metres, yaw radians
                                    counter-clockwise from east)
    CITY/ground/scan_info.csv       per-scan difficulty category and its statistics, and the pose the
                                    scanner's own georeferencing reports (columns: :mod:`.categories`)

Options live in one typed :class:`~synth.city.config.CityConfig` (nested
:class:`~synth.city.als.AlsParams`, :class:`~synth.city.ground.GroundParams` from a named
scanner profile, :class:`~synth.city.config.Difficulty`, a town ``style``); see
:mod:`synth.city.config` for the profiles, styles and difficulty options. Defaults reproduce the
historical city byte for byte. Two epochs are meshed: the ALS epoch and the ground epoch
(moved/removed/added cars, new and demolished buildings, removed trees, seasonal crowns; see
:mod:`synth.city.layout`). Modules: ``config`` (options), ``layout`` (plan), ``scene`` (meshes,
Embree caster), ``als``, ``ground``, ``categories`` (per-scan category), ``render`` (PNGs),
``commands`` (CLI). Determinism: every random draw comes from ``numpy.random.default_rng`` seeded
by ``(seed, stage…)``; the options draw from streams of their own.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from synth.city.als import AlsPoints, simulate_als, write_als_files
from synth.city.categories import CATEGORIES, write_scan_info
from synth.city.config import (
    BASE_ELEVATION_M,
    DEFAULT_ORIGIN,
    DIFFICULTY_PRESETS,
    SCANNER_PROFILES,
    STYLES,
    CityConfig,
    Difficulty,
    config_from_kwargs,
    difficulty_preset,
    scanner_profile,
)
from synth.city.ground import Drift, simulate_trajectory, write_poses
from synth.city.layout import CityPlan, make_plan, resample
from synth.city.scene import RayCaster, build_scene

if TYPE_CHECKING:
    import pyproj

@dataclass
class CityInfo:
    """What :func:`generate_city` produced."""

    out_dir: Path
    seed: int
    size_m: float
    origin_easting: float
    origin_northing: float
    epsg: int | None
    als_files: list[Path]
    poses_csv: Path
    trajectories: list[str]
    n_als_points: int
    n_scans: int
    n_ground_points: int
    changes: list[dict]
    timings_s: dict[str, float] = field(default_factory=dict)
    rays: int = 0
    config: CityConfig = field(default_factory=CityConfig)
    georef: dict[str, float] = field(default_factory=dict)


def generate_city(out_dir: str | Path, *, seed: int, size_m: float | None = None,
                  config: CityConfig | None = None, render: bool = False, progress: bool = False,
                  **legacy: Any) -> CityInfo:
    """Generate a city of ``size_m × size_m`` metres into ``out_dir`` and return a :class:`CityInfo`.

    ``config`` (:class:`CityConfig`) holds every option; ``size_m`` overrides its edge length, and the
    historical keywords (``als_density`` pts/m², ``crs`` e.g. ``"EPSG:2263"``, ``trajectory_km``,
    ``n_trajectories``, ``origin`` UTM SW corner, ``max_points_per_scan``, ``window_m``,
    ``frame_spacing_m``, ``scan_spacing_m``, ``base_elevation_m``) override single fields (see
    :func:`synth.city.config.config_from_kwargs`). ``render`` writes PNGs.
    """
    import pyproj

    cfg = config_from_kwargs(size_m, config, **legacy)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    origin = (float(round(cfg.origin[0])), float(round(cfg.origin[1])))
    timings: dict[str, float] = {}
    t = time.perf_counter()
    plan, casters = _plan_and_scenes(int(seed), cfg)
    timings["plan_mesh"] = time.perf_counter() - t

    t = time.perf_counter()
    als = _simulate_als(casters["als"], int(seed), cfg, progress)
    georef = _georef_motion(int(seed), cfg, origin)
    _apply_georef(als.xyz, georef, cfg.size_m)
    timings["als_sim"] = time.perf_counter() - t
    t = time.perf_counter()
    als_files = write_als_files(als, out / "als", origin, cfg.als.tile_m, cfg.crs, cfg.base_elevation_m)
    timings["als_write"] = time.perf_counter() - t

    t = time.perf_counter()
    rows = _simulate_ground(casters["ground"], plan, int(seed), cfg, out, origin, progress)
    _georef_poses(rows, georef, origin, cfg.size_m)
    (out / "ground").mkdir(exist_ok=True)
    write_poses(rows, out / "ground" / "poses.csv")
    write_scan_info(rows, out / "ground" / "scan_info.csv")
    timings["ground"] = time.perf_counter() - t

    out_crs = pyproj.CRS.from_user_input(cfg.crs) if cfg.crs else pyproj.CRS.from_epsg(32611)
    epsg = out_crs.to_epsg()
    changes = [{**c, "easting": round(origin[0] + c["x"], 2), "northing": round(origin[1] + c["y"], 2)}
               for c in plan.changes]
    rays = casters["als"].rays_cast + casters["ground"].rays_cast
    info = CityInfo(out_dir=out, seed=int(seed), size_m=cfg.size_m, origin_easting=origin[0],
                    origin_northing=origin[1], epsg=epsg, als_files=als_files, poses_csv=out / "ground" / "poses.csv",
                    trajectories=list(plan.walks), n_als_points=len(als.xyz), n_scans=len(rows),
                    n_ground_points=int(sum(r["n_points"] for r in rows)), changes=changes,
                    timings_s=timings, rays=rays, config=cfg, georef=georef)
    if render:
        from synth.city.render import render_city

        t = time.perf_counter()
        render_city(out, plan=plan, als=als, origin=origin, base_elevation_m=cfg.base_elevation_m)
        timings["render"] = time.perf_counter() - t
    meta = _city_json(info, cfg, plan, als, rows, out_crs)
    (out / "city.json").write_text(json.dumps(meta, indent=1))
    return info


def _plan_and_scenes(seed: int, cfg: CityConfig) -> tuple[CityPlan, dict[str, RayCaster]]:
    """The plan and one ray caster per epoch (ground epoch with the seasonal crown options)."""
    d = cfg.difficulty
    plan = make_plan(seed, cfg.size_m, trajectory_km=cfg.trajectory_km, n_trajectories=cfg.n_trajectories,
                     difficulty=d, style=cfg.style)
    casters = {"als": RayCaster(build_scene(plan, "als")),
               "ground": RayCaster(build_scene(plan, "ground", crown_scale=d.crown_scale_ground),
                                   stop_prob=d.crown_stop_ground)}
    return plan, casters


def _simulate_als(caster: RayCaster, seed: int, cfg: CityConfig, progress: bool) -> AlsPoints:
    bar = _bar(progress, int(round(cfg.als.density * cfg.size_m**2)), "ALS pulses")
    als = simulate_als(caster, cfg.size_m, cfg.als, np.random.default_rng([seed, 4]),
                       progress=bar.update if bar else None)
    if bar:
        bar.close()
    return als


def _simulate_ground(caster: RayCaster, plan: CityPlan, seed: int, cfg: CityConfig, out: Path,
                     origin: tuple[float, float], progress: bool) -> list[dict]:
    gp = cfg.ground
    n_scans_est = sum(len(resample(w, gp.scan_spacing_m)[0]) for w in plan.walks.values())
    bar = _bar(progress, n_scans_est, "ground scans")
    drift = Drift(m=cfg.difficulty.mls_drift_m, deg=cfg.difficulty.mls_drift_deg)
    rows: list[dict] = []
    for ti, name in enumerate(plan.walks):
        rows += simulate_trajectory(caster, plan, name, ti, out, origin, gp, seed,
                                    progress=bar.update if bar else None, base_elevation_m=cfg.base_elevation_m,
                                    drift=drift)
    if bar:
        bar.close()
    return rows


def _georef_motion(seed: int, cfg: CityConfig, origin: tuple[float, float]) -> dict[str, float]:
    """The rigid motion world → ALS frame (``city.json["georef"]``): metres, degrees, UTM pivot."""
    d = cfg.difficulty
    rng = np.random.default_rng([seed, 11])
    th, sign_r, sign_z = rng.uniform(0, 2 * np.pi), rng.choice([-1.0, 1.0]), rng.choice([-1.0, 1.0])
    return {"dx_m": round(d.georef_offset_m * math.cos(th), 4), "dy_m": round(d.georef_offset_m * math.sin(th), 4),
            "dz_m": round(sign_z * d.georef_dz_m, 4), "rot_deg": round(sign_r * d.georef_rot_deg, 4),
            "pivot_easting": origin[0] + cfg.size_m / 2, "pivot_northing": origin[1] + cfg.size_m / 2}


def _rigid(x: np.ndarray, y: np.ndarray, g: dict[str, float], cx: float, cy: float) -> tuple[np.ndarray, np.ndarray]:
    """Apply ``g``'s rotation about ``(cx, cy)`` and its offset to coordinates (metres)."""
    a = math.radians(g["rot_deg"])
    c, s = math.cos(a), math.sin(a)
    return cx + c * (x - cx) - s * (y - cy) + g["dx_m"], cy + s * (x - cx) + c * (y - cy) + g["dy_m"]


def _apply_georef(xyz: np.ndarray, g: dict[str, float], size_m: float) -> None:
    """Move ALS points ``(N, 3)`` float32 (city frame) into the ALS frame, in place."""
    if not (g["dx_m"] or g["dy_m"] or g["dz_m"] or g["rot_deg"]):
        return
    x, y = _rigid(xyz[:, 0].astype(np.float64), xyz[:, 1].astype(np.float64), g, size_m / 2, size_m / 2)
    xyz[:, 0], xyz[:, 1] = x, y
    xyz[:, 2] += np.float32(g["dz_m"])


def _georef_poses(rows: list[dict], g: dict[str, float], origin: tuple[float, float], size_m: float) -> None:
    """Express the true poses of ``rows`` in the ALS frame (easting, northing, z, yaw_rad), in place."""
    if not (g["dx_m"] or g["dy_m"] or g["dz_m"] or g["rot_deg"]):
        return
    for r in rows:
        x, y = _rigid(np.float64(r["easting"] - origin[0]), np.float64(r["northing"] - origin[1]), g,
                      size_m / 2, size_m / 2)
        r["easting"], r["northing"] = round(origin[0] + float(x), 3), round(origin[1] + float(y), 3)
        r["z"] = round(r["z"] + g["dz_m"], 3)
        r["yaw_rad"] = round(r["yaw_rad"] + math.radians(g["rot_deg"]), 6)


def _city_json(info: CityInfo, cfg: CityConfig, plan: CityPlan, als: AlsPoints, rows: list[dict],
               out_crs: pyproj.CRS) -> dict[str, Any]:
    """The ``city.json`` record (see the module docstring)."""
    cats = [r["category"] for r in rows]
    return {
        "seed": info.seed, "size_m": cfg.size_m, "origin_easting": info.origin_easting,
        "origin_northing": info.origin_northing, "epsg": info.epsg,
        "crs_wkt": out_crs.to_wkt() if info.epsg is None else None, "utm_epsg": 32611,
        "base_elevation_m": cfg.base_elevation_m, "density": cfg.als.density, "als_density": cfg.als.density,
        "params": {"als": asdict(cfg.als), "ground": asdict(cfg.ground), "trajectory_km": cfg.trajectory_km,
                   "n_trajectories": len(plan.walks), "crs": cfg.crs},
        "config": cfg.to_json(), "style": cfg.style, "scanner": cfg.scanner,
        "difficulty": {"preset": cfg.difficulty_preset, **asdict(cfg.difficulty)},
        "georef": {**info.georef, "note": "ALS frame = world rotated by rot_deg about the pivot, then offset; "
                   "poses.csv is the true pose in the ALS frame, scan_info.csv mls_* the scanner's own"},
        "epochs": {"als": "2020-07-15", "ground": "2022-08-20"},
        "trajectories": {n: {"length_m": float(np.sum(np.linalg.norm(np.diff(w, axis=0), axis=1))),
                             "n_scans": sum(r["trajectory"] == n for r in rows)} for n, w in plan.walks.items()},
        "changes": info.changes,
        "categories": {c: cats.count(c) for c in CATEGORIES},
        "tiles": [p.name for p in info.als_files],
        "counts": {"als_points": info.n_als_points, "als_pulses": als.n_pulses, "scans": info.n_scans,
                   "ground_points": info.n_ground_points, "buildings": int(len(np.unique(plan.parts["bid"]))),
                   "trees": int(len(plan.trees["x"])), "overhang_slabs": int(plan.slabs["bid"].size),
                   "rays": info.rays},
        "timings_s": {k: round(v, 3) for k, v in info.timings_s.items()},
    }


def _bar(enabled: bool, total: int, desc: str):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit_scale=True, leave=False)


__all__ = ["BASE_ELEVATION_M", "CityConfig", "CityInfo", "DEFAULT_ORIGIN", "DIFFICULTY_PRESETS", "Difficulty",
           "SCANNER_PROFILES", "STYLES", "difficulty_preset", "generate_city", "scanner_profile"]
