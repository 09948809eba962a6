"""The synthetic city: procedural plan → meshes → ALS LAZ tiles + ground scans (``agloc synth``).

Output layout (``CITY`` = ``out_dir``)::

    CITY/city.json                 seed, size_m, origin_easting/northing (SW corner, whole metres),
                                   epsg (of the LAZ files), utm_epsg (32611), als_density, params,
                                   changes (temporal changes), trajectories, tiles, counts, timings
    CITY/als/<E>_<N>.laz           500 m ALS tiles named by their UTM SW corner
    CITY/ground/<traj>/<scan>.ply  ground submaps in the sensor's local frame (binary LE PLY)
    CITY/ground/poses.csv          scan_id,trajectory,file,easting,northing,z,yaw_rad,n_points (UTM)

Two epochs are meshed: the ALS epoch and the ground epoch (moved/removed/added cars, one new
building, removed trees; see :mod:`indexer.synth.layout`). Modules: ``layout`` (plan), ``scene``
(meshes, Embree caster), ``als``, ``ground``, ``render`` (PNGs), ``commands`` (CLI).
Determinism: every random draw comes from ``numpy.random.default_rng`` seeded by ``(seed, stage…)``.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

DEFAULT_ORIGIN: tuple[float, float] = (700000.0, 5660000.0)
"""UTM 11N SW corner of the city (near Calgary), metres."""
BASE_ELEVATION_M: float = 1045.0
"""Height of the city datum (terrain mean) in output coordinates, metres."""


@dataclass
class CityInfo:
    """What :func:`generate_city` produced."""

    out_dir: Path
    seed: int
    size_m: float
    origin_easting: float
    origin_northing: float
    epsg: int | None
    tiles: list[Path]
    poses_csv: Path
    trajectories: list[str]
    n_als_points: int
    n_scans: int
    n_ground_points: int
    changes: list[dict]
    timings_s: dict[str, float] = field(default_factory=dict)
    rays: int = 0


def generate_city(
    out_dir: str | Path,
    *,
    seed: int,
    size_m: float = 1000.0,
    als_density: float = 14.0,
    crs: str | None = None,
    trajectory_km: float = 3.0,
    n_trajectories: int | None = None,
    origin: tuple[float, float] = DEFAULT_ORIGIN,
    max_points_per_scan: int = 50_000,
    window_m: float = 30.0,
    frame_spacing_m: float = 1.0,
    scan_spacing_m: float = 2.0,
    base_elevation_m: float = BASE_ELEVATION_M,
    render: bool = False,
    progress: bool = False,
) -> CityInfo:
    """Generate a city of ``size_m × size_m`` metres into ``out_dir`` and return a :class:`CityInfo`.

    ``als_density`` is the ALS pulse density (pts/m²); ``crs`` (e.g. ``"EPSG:2263"``) writes the LAZ
    tiles in another CRS (default EPSG:32611); ``trajectory_km`` is the total length of the ground
    walks; ``max_points_per_scan`` caps each ground submap; ``base_elevation_m`` is added to every
    output height (LAZ z, pose z; Calgary lies ~1045 m above sea level); ``render`` writes PNGs.
    """
    import pyproj

    from indexer.synth.als import AlsParams, simulate_als, write_tiles
    from indexer.synth.ground import GroundParams, simulate_trajectory, write_poses
    from indexer.synth.layout import make_plan
    from indexer.synth.scene import RayCaster, build_scene

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    origin = (float(round(origin[0])), float(round(origin[1])))
    timings: dict[str, float] = {}
    t = time.perf_counter()
    plan = make_plan(seed, float(size_m), trajectory_km=trajectory_km, n_trajectories=n_trajectories)
    scene_als = build_scene(plan, "als")
    scene_gnd = build_scene(plan, "ground")
    caster_als = RayCaster(scene_als)
    caster_gnd = RayCaster(scene_gnd)
    timings["plan_mesh"] = time.perf_counter() - t

    ap = AlsParams(density=als_density)
    gp = GroundParams(max_points=max_points_per_scan, window_m=window_m, frame_spacing_m=frame_spacing_m,
                      scan_spacing_m=scan_spacing_m)
    bar = _bar(progress, int(round(als_density * size_m**2)), "ALS pulses")
    t = time.perf_counter()
    als = simulate_als(caster_als, float(size_m), ap, np.random.default_rng([seed, 4]),
                       progress=bar.update if bar else None)
    if bar:
        bar.close()
    timings["als_sim"] = time.perf_counter() - t
    t = time.perf_counter()
    tiles = write_tiles(als, out / "als", origin, ap.tile_m, crs, base_elevation_m)
    timings["als_write"] = time.perf_counter() - t

    from indexer.synth.layout import resample

    n_scans_est = sum(len(resample(w, scan_spacing_m)[0]) for w in plan.walks.values())
    bar = _bar(progress, n_scans_est, "ground scans")
    t = time.perf_counter()
    rows: list[dict] = []
    for ti, name in enumerate(plan.walks):
        rows += simulate_trajectory(caster_gnd, plan, name, ti, out, origin, gp, seed,
                                    progress=bar.update if bar else None, base_elevation_m=base_elevation_m)
    if bar:
        bar.close()
    (out / "ground").mkdir(exist_ok=True)
    write_poses(rows, out / "ground" / "poses.csv")
    timings["ground"] = time.perf_counter() - t

    out_crs = pyproj.CRS.from_user_input(crs) if crs else pyproj.CRS.from_epsg(32611)
    epsg = out_crs.to_epsg()
    changes = [{**c, "easting": round(origin[0] + c["x"], 2), "northing": round(origin[1] + c["y"], 2)}
               for c in plan.changes]
    info = CityInfo(out_dir=out, seed=int(seed), size_m=float(size_m), origin_easting=origin[0],
                    origin_northing=origin[1], epsg=epsg, tiles=tiles, poses_csv=out / "ground" / "poses.csv",
                    trajectories=list(plan.walks), n_als_points=len(als.xyz), n_scans=len(rows),
                    n_ground_points=int(sum(r["n_points"] for r in rows)), changes=changes,
                    timings_s=timings, rays=caster_als.rays_cast + caster_gnd.rays_cast)
    meta: dict[str, Any] = {
        "seed": int(seed), "size_m": float(size_m), "origin_easting": origin[0], "origin_northing": origin[1],
        "epsg": epsg, "crs_wkt": out_crs.to_wkt() if epsg is None else None, "utm_epsg": 32611,
        "base_elevation_m": base_elevation_m,
        "density": als_density, "als_density": als_density,
        "params": {"als": asdict(ap), "ground": asdict(gp), "trajectory_km": trajectory_km,
                   "n_trajectories": len(plan.walks), "crs": crs},
        "epochs": {"als": "2020-07-15", "ground": "2022-08-20"},
        "trajectories": {n: {"length_m": float(np.sum(np.linalg.norm(np.diff(w, axis=0), axis=1))),
                             "n_scans": sum(r["trajectory"] == n for r in rows)} for n, w in plan.walks.items()},
        "changes": changes,
        "tiles": [p.name for p in tiles],
        "counts": {"als_points": info.n_als_points, "als_pulses": als.n_pulses, "scans": info.n_scans,
                   "ground_points": info.n_ground_points, "buildings": int(len(np.unique(plan.parts["bid"]))),
                   "trees": int(len(plan.trees["x"])), "rays": info.rays},
        "timings_s": {k: round(v, 3) for k, v in timings.items()},
    }
    if render:
        from indexer.synth.render import render_city

        t = time.perf_counter()
        render_city(out, plan=plan, als=als, origin=origin, base_elevation_m=base_elevation_m)
        timings["render"] = time.perf_counter() - t
    (out / "city.json").write_text(json.dumps(meta, indent=1))
    return info


def _bar(enabled: bool, total: int, desc: str):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit_scale=True, leave=False)


__all__ = ["BASE_ELEVATION_M", "CityInfo", "DEFAULT_ORIGIN", "generate_city"]
