"""``agloc synth OUT --seed 0 --size 1000 [--density 14] [--crs EPSG:xxxx] [--trajectory-km 3] [--render]``.

Generates a synthetic city (see :mod:`indexer.synth`) with a progress bar and prints a summary.
``configure`` imports nothing heavy; ``run`` does the work.
"""

from __future__ import annotations

import argparse


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the ``synth`` arguments to ``parser``."""
    parser.add_argument("out", help="output folder (CITY); created if missing")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--size", type=float, default=1000.0, help="city edge in metres (default 1000)")
    parser.add_argument("--density", type=float, default=14.0, help="ALS pulse density, pts/m² (default 14)")
    parser.add_argument("--crs", default=None,
                        help="write the LAZ tiles in this CRS instead of EPSG:32611 (e.g. EPSG:2263, feet)")
    parser.add_argument("--trajectory-km", type=float, default=3.0, help="total ground walk length, km (default 3)")
    parser.add_argument("--trajectories", type=int, default=None, help="number of walks (default: ~0.6 km each)")
    parser.add_argument("--max-scan-points", type=int, default=50_000, help="cap per ground submap (default 50000)")
    parser.add_argument("--window", type=float, default=30.0, help="ground submap: frames within ±WINDOW m of path")
    parser.add_argument("--origin", type=float, nargs=2, metavar=("EASTING", "NORTHING"),
                        default=(700000.0, 5660000.0), help="UTM 11N SW corner (default 700000 5660000)")
    parser.add_argument("--base-elevation", type=float, default=1045.0,
                        help="height of the terrain datum in the output, metres (default 1045, Calgary)")
    parser.add_argument("--render", action="store_true", help="also write city_top.png and a submap PNG")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Generate the city described by ``args``; prints a summary; returns 0."""
    import time

    from indexer.synth import generate_city

    if args.size <= 0 or args.density <= 0 or args.trajectory_km <= 0:
        raise SystemExit("agloc synth: --size, --density and --trajectory-km must be positive")
    t = time.perf_counter()
    info = generate_city(args.out, seed=args.seed, size_m=args.size, als_density=args.density, crs=args.crs,
                         trajectory_km=args.trajectory_km, n_trajectories=args.trajectories,
                         origin=tuple(args.origin), max_points_per_scan=args.max_scan_points,
                         window_m=args.window, base_elevation_m=args.base_elevation,
                         render=args.render, progress=not args.quiet)
    dt = time.perf_counter() - t
    print(f"city {info.out_dir}: {info.size_m:.0f} m x {info.size_m:.0f} m, seed {info.seed}, "
          f"EPSG:{info.epsg if info.epsg else '(WKT)'}")
    print(f"  ALS: {info.n_als_points:,} points in {len(info.tiles)} tiles "
          f"({info.n_als_points / info.size_m**2:.1f} pts/m2)")
    print(f"  ground: {info.n_scans} scans on {len(info.trajectories)} trajectories, "
          f"{info.n_ground_points:,} points")
    print(f"  changes: {len(info.changes)}; rays cast: {info.rays:,}")
    print("  time: " + ", ".join(f"{k} {v:.1f}s" for k, v in info.timings_s.items()) + f"; total {dt:.1f}s")
    return 0
