"""``agloc synth --out CITY --seed 0 --size 1000 [--difficulty hard] [--scanner vlp16] [--style mixed] …``.

The output folder may also be given as a positional (``agloc synth CITY …``, the older spelling).

Generates a synthetic city (see :mod:`synth.city`) with a progress bar and prints a summary.
Every :class:`~synth.city.config.Difficulty` field is a flag (``--georef-offset-m 0.5``,
``--buildings-removed 3`` …) that overrides the ``--difficulty`` preset. ``configure`` imports only
the light config module; ``run`` does the work.
"""

from __future__ import annotations

import argparse
import dataclasses


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the ``synth`` arguments to ``parser``."""
    from synth.city.config import DIFFICULTY_PRESETS, SCANNER_PROFILES, STYLES, Difficulty

    parser.add_argument("out", nargs="?", default=None, metavar="CITY",
                        help="output folder, created if missing (same as --out; give one of the two)")
    parser.add_argument("--out", dest="out_opt", default=None, metavar="CITY",
                        help="output folder, created if missing")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--size", type=float, default=1000.0, help="city edge in metres (default 1000)")
    parser.add_argument("--density", type=float, default=14.0, help="ALS pulse density, pts/m² (default 14)")
    parser.add_argument("--flight-angle", type=float, default=0.0,
                        help="ALS flight-line heading, degrees clockwise from north (default 0: north–south)")
    parser.add_argument("--overlap", type=float, default=0.3, help="ALS side overlap of swaths, [0, 0.95) (0.3)")
    parser.add_argument("--crs", default=None,
                        help="write the ALS files in this CRS instead of EPSG:32611 (e.g. EPSG:2263, US feet; or "
                        "UTM 11N in US feet: '+proj=tmerc +lon_0=-117 +k=0.9996 +x_0=1640416.6667 +units=us-ft')")
    parser.add_argument("--trajectory-km", type=float, default=3.0, help="total ground walk length, km (default 3)")
    parser.add_argument("--trajectories", type=int, default=None, help="number of walks (default: ~0.6 km each)")
    parser.add_argument("--max-scan-points", type=int, default=50_000, help="cap per ground scan (default 50000)")
    parser.add_argument("--window", type=float, default=30.0,
                        help="ground scan: frames within ±WINDOW m of path (0: a single frame; default 30)")
    parser.add_argument("--scanner", choices=sorted(SCANNER_PROFILES), default="vlp16",
                        help="ground scanner profile (default vlp16; see synth/city/config.py)")
    parser.add_argument("--sensor-height", type=float, default=None, help="override the profile's mounting height, m")
    parser.add_argument("--max-range", type=float, default=None, help="override the profile's maximum range, m")
    parser.add_argument("--style", choices=STYLES, default="mixed", help="town style (default mixed)")
    parser.add_argument("--origin", type=float, nargs=2, metavar=("EASTING", "NORTHING"),
                        default=(700000.0, 5660000.0), help="UTM 11N SW corner (default 700000 5660000)")
    parser.add_argument("--base-elevation", type=float, default=1045.0,
                        help="height of the terrain datum in the output, metres (default 1045, Calgary)")
    parser.add_argument("--difficulty", choices=sorted(DIFFICULTY_PRESETS), default="none",
                        help="difficulty preset (default none; 'hard' switches every option on)")
    g = parser.add_argument_group("difficulty options (override the preset)")
    for f in dataclasses.fields(Difficulty):
        g.add_argument("--" + f.name.replace("_", "-"), dest="dif_" + f.name, type=type(f.default), default=None,
                       metavar="X", help=f"(none: {f.default}, hard: {getattr(DIFFICULTY_PRESETS['hard'], f.name)})")
    parser.add_argument("--render", action="store_true", help="also write city_top.png and a submap PNG")
    parser.add_argument("--no-progress", "--quiet", dest="no_progress", action="store_true",
                        help="no progress bar (--quiet: deprecated alias)")


def out_from_args(args: argparse.Namespace) -> str:
    """The output folder from the positional ``CITY`` or ``--out``; ValueError if neither, or both and they differ."""
    from pathlib import Path

    pos, opt = args.out, args.out_opt
    if pos is None and opt is None:
        raise ValueError("the output folder is required: --out CITY")
    if pos is not None and opt is not None and Path(pos) != Path(opt):
        raise ValueError(f"two output folders given: CITY {pos!r} and --out {opt!r}")
    return opt if opt is not None else pos


def config_from_args(args: argparse.Namespace):
    """The :class:`~synth.city.config.CityConfig` described by parsed ``args``."""
    from synth.city.als import AlsParams
    from synth.city.config import CityConfig, difficulty_preset, scanner_profile

    over = {k[4:]: v for k, v in vars(args).items() if k.startswith("dif_") and v is not None}
    ground = {"max_points": args.max_scan_points, "window_m": args.window}
    if args.sensor_height is not None:
        ground["sensor_height_m"] = args.sensor_height
    if args.max_range is not None:
        ground["max_range_m"] = args.max_range
    return CityConfig(size_m=args.size, crs=args.crs, trajectory_km=args.trajectory_km,
                      n_trajectories=args.trajectories, origin=tuple(args.origin),
                      base_elevation_m=args.base_elevation, style=args.style, scanner=args.scanner,
                      difficulty_preset=args.difficulty,
                      als=AlsParams(density=args.density, flight_angle_deg=args.flight_angle, overlap=args.overlap),
                      ground=scanner_profile(args.scanner, **ground),
                      difficulty=difficulty_preset(args.difficulty, **over)).validate()


def run(args: argparse.Namespace) -> int:
    """Generate the city described by ``args``; prints a summary; returns 0."""
    import time

    from synth.city import generate_city

    try:
        out = out_from_args(args)
        cfg = config_from_args(args)
    except ValueError as exc:
        raise SystemExit(f"agloc synth: error: {exc}") from None
    t = time.perf_counter()
    info = generate_city(out, seed=args.seed, config=cfg, render=args.render, progress=not args.no_progress)
    dt = time.perf_counter() - t
    print(f"city {info.out_dir}: {info.size_m:.0f} m x {info.size_m:.0f} m, seed {info.seed}, "
          f"EPSG:{info.epsg if info.epsg else '(WKT)'}, style {cfg.style}, scanner {cfg.scanner}, "
          f"difficulty {cfg.difficulty_preset}")
    print(f"  ALS: {info.n_als_points:,} points in {len(info.als_files)} ALS files "
          f"({info.n_als_points / info.size_m**2:.1f} pts/m2)")
    print(f"  ground: {info.n_scans} scans on {len(info.trajectories)} trajectories, "
          f"{info.n_ground_points:,} points")
    print(f"  changes: {len(info.changes)}; rays cast: {info.rays:,}")
    print("  time: " + ", ".join(f"{k} {v:.1f}s" for k, v in info.timings_s.items()) + f"; total {dt:.1f}s")
    return 0
