"""Benchmark the synthetic city: simulation time per km² and Embree rays/s.

    .venv/bin/python bench/bench_synth.py [--size 1000] [--density 14] [--trajectory-km 3]
                                          [--scanner vlp16] [--style mixed] [--difficulty none]

With ``--size`` below 1000 the per-km² figure is scaled linearly from the measured city (ALS and
ground walk length both scale with area at a fixed ``--trajectory-km`` per km²); the output says so.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _raw_rays_per_s(n: int = 1_000_000) -> float:
    """Rays/s of one ``EmbreeScene.run`` call on a 300 m city's ALS scene (nadir-ish rays)."""
    import numpy as np

    from synth.city.layout import make_plan
    from synth.city.scene import RayCaster, build_scene

    plan = make_plan(0, 300.0, trajectory_km=0.1)
    rc = RayCaster(build_scene(plan, "als"))
    rng = np.random.default_rng(0)
    o = np.column_stack([rng.uniform(0, 300, n), np.sort(rng.uniform(0, 300, n)), np.full(n, 1000.0)])
    d = np.column_stack([rng.uniform(-0.3, 0.3, n), np.zeros(n), -np.ones(n)])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o32, d32 = o.astype(np.float32), d.astype(np.float32)
    t = time.perf_counter()
    rc._embree.run(o32, d32, output=1)
    return n / (time.perf_counter() - t)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=float, default=1000.0, help="city edge, metres")
    ap.add_argument("--density", type=float, default=14.0, help="ALS pulses per m²")
    ap.add_argument("--trajectory-km", type=float, default=3.0, help="ground walk length per km²")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scanner", default="vlp16", help="ground scanner profile (synth/city/config.py)")
    ap.add_argument("--style", default="mixed", help="town style")
    ap.add_argument("--difficulty", default="none", help="difficulty preset (none, hard)")
    args = ap.parse_args()

    from synth.city import CityConfig, difficulty_preset, generate_city, scanner_profile

    km2 = (args.size / 1000.0) ** 2
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        cfg = CityConfig(size_m=args.size, trajectory_km=args.trajectory_km * km2, style=args.style,
                         scanner=args.scanner, difficulty_preset=args.difficulty,
                         ground=scanner_profile(args.scanner), difficulty=difficulty_preset(args.difficulty))
        cfg.als.density = args.density
        info = generate_city(Path(tmp) / "city", seed=args.seed, config=cfg)
        total = time.perf_counter() - t
    sim = sum(v for k, v in info.timings_s.items() if k != "render")
    print(f"city {args.size:.0f} m ({km2:.3f} km²), density {args.density}/m², walks {args.trajectory_km * km2:.2f} km, "
          f"scanner {args.scanner}, style {args.style}, difficulty {args.difficulty}")
    print("stages: " + ", ".join(f"{k} {v:.1f} s" for k, v in info.timings_s.items()))
    print(f"ALS points {info.n_als_points:,}; ground scans {info.n_scans}; rays cast {info.rays:,}")
    scaled = "" if km2 >= 1.0 else f" (scaled from {km2:.3f} km², linear in area)"
    print(f"simulation time per km²: {sim / km2:.1f} s{scaled}; wall total {total:.1f} s")
    print(f"end-to-end rays/s (all stages' rays / total time): {info.rays / total / 1e6:.2f} M")
    print(f"raw EmbreeScene.run rays/s (1 M rays, one call): {_raw_rays_per_s() / 1e6:.2f} M")
    return 0


if __name__ == "__main__":
    sys.exit(main())
