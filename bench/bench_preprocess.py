"""Preprocessing time per submap: the ``fast`` ground method vs CSF (and ``classification``).

Runs :func:`model.preprocess.preprocess_submap` on the same synthetic scans with each ground method
and prints milliseconds per submap, the CSF/fast ratio and ground-detection quality against the
known truth. Two kinds of scans: ground scans seen from a sensor 2 m above rolling terrain (range
falloff of density, walls, trees, cars) and ALS-like 100 m tiles (uniform density, roofs).

    .venv/bin/python bench/bench_preprocess.py [--scans 5] [--points 100000] [--city CITY]

With ``--city`` (an ``agloc synth`` output folder) the ground scans are that city's PLY scans and
the ALS tiles the first tiles of its ALS files on the 19 m grid (the synthetic ALS is classified, so quality is
measured against class 2; for ground scans, without labels, only times and non-ground counts).

Timings are wall-clock on whatever CPU runs it; on a shared machine they are noisy.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from model.contract import GROUND_CLASS
from model.preprocess import ground_mask, preprocess_submap


def _terrain(x: np.ndarray, y: np.ndarray, rng_phase: float) -> np.ndarray:
    return 0.03 * x + 2.5 * np.sin(x / 60.0 + rng_phase) * np.cos(y / 80.0) + 0.3 * np.sin(y / 15.0)


def ground_scan(seed: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """A ground scan in the sensor frame (sensor at the origin, 2 m above ground): xyz (N, 3), classes."""
    rng = np.random.default_rng(seed)
    ph = rng.uniform(0, 6.28)
    z0 = _terrain(np.float64(0), np.float64(0), ph) + 2.0
    n_g = int(0.55 * n)
    r = np.exp(rng.uniform(np.log(2.0), np.log(70.0), n_g))  # density ~ 1/r^2 per area
    a = rng.uniform(0, 2 * np.pi, n_g)
    gx, gy = r * np.cos(a), r * np.sin(a)
    parts = [np.c_[gx, gy, _terrain(gx, gy, ph) - z0 + rng.normal(0, 0.02, n_g)]]
    cls = [np.full(n_g, GROUND_CLASS)]
    n_o = n - n_g
    k = 14
    per = n_o // k
    for _ in range(k):
        kind = rng.integers(0, 3)
        cx, cy = rng.uniform(-45, 45, 2)
        if np.hypot(cx, cy) < 6:
            cx += 10
        base = _terrain(np.float64(cx), np.float64(cy), ph) - z0
        if kind == 0:  # building facade facing the sensor
            w, h = rng.uniform(10, 30), rng.uniform(6, 20)
            t = rng.uniform(-w / 2, w / 2, per)
            nx, ny = -cx / np.hypot(cx, cy), -cy / np.hypot(cx, cy)
            p = np.c_[cx - ny * t, cy + nx * t, base + rng.uniform(0, h, per)]
        elif kind == 1:  # tree: trunk + crown
            crown = rng.normal(0, 2.0, (per, 3)) + [cx, cy, base + 6.0]
            p = crown
        else:  # car
            p = np.c_[rng.uniform(cx - 2, cx + 2, per), rng.uniform(cy - 1, cy + 1, per),
                      base + rng.uniform(0.3, 1.5, per)]
        parts.append(p)
        cls.append(np.full(per, 6))
    xyz = np.vstack(parts)
    return xyz, np.concatenate(cls).astype(np.uint8)


def als_tile(seed: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """An ALS-like 100 m tile around (0, 0): xyz (N, 3) with roofs and trees, classes."""
    rng = np.random.default_rng(seed)
    ph = rng.uniform(0, 6.28)
    xy = rng.uniform(-50, 50, (n, 2))
    z = _terrain(xy[:, 0], xy[:, 1], ph)
    cls = np.full(n, GROUND_CLASS, np.uint8)
    for _ in range(8):
        cx, cy = rng.uniform(-40, 40, 2)
        w, d, h = rng.uniform(8, 40), rng.uniform(8, 30), rng.uniform(4, 25)
        m = (np.abs(xy[:, 0] - cx) < w / 2) & (np.abs(xy[:, 1] - cy) < d / 2)
        z[m] = _terrain(np.float64(cx), np.float64(cy), ph) + h
        cls[m] = 6
    return np.c_[xy, z + rng.normal(0, 0.03, n)], cls


def city_scans(city: str, n: int) -> tuple[list, list]:
    """Up to ``n`` ground scans (sensor frame, no labels) and ``n`` ALS tiles (UTM, classified) of a city."""
    import csv
    from pathlib import Path

    from indexer.io import read_point_cloud
    from indexer.tiling import iter_tiles

    root = Path(city)
    with (root / "ground" / "poses.csv").open() as f:
        rows = list(csv.DictReader(f))
    step = max(1, len(rows) // n)
    ground = []
    for r in rows[::step][:n]:
        p = root / r["file"] if (root / r["file"]).exists() else root / "ground" / r["file"]
        ground.append((read_point_cloud(p).xyz, None, (0.0, 0.0)))
    als = []
    files = sorted((root / "als").glob("*.la[sz]"))
    for k, sm in enumerate(iter_tiles(files, utm_epsg=32611)):
        if k % 7 == 0:
            als.append((sm.points, sm.classification, tuple(sm.center)))
        if len(als) >= n:
            break
    return ground, als


def _quality(xyz: np.ndarray, cls: np.ndarray, method: str) -> tuple[float, float]:
    g = ground_mask(xyz, method, cls)
    truth = cls == GROUND_CLASS
    return float((g & truth).sum() / truth.sum()), float((g & ~truth).sum() / max(1, (~truth).sum()))


def _time(scans: list, method: str, kind: str, repeat: int) -> tuple[float, float]:
    times, n_ng = [], []
    for s, (xyz, cls, center) in enumerate(scans):
        best = np.inf
        for _ in range(repeat):
            t0 = time.perf_counter()
            sm = preprocess_submap(xyz, center, ground=method, classification=cls, submap_id=s,
                                   sensor_z=0.0 if kind == "ground scan" else None, min_points=100)
            best = min(best, time.perf_counter() - t0)
        times.append(best)
        n_ng.append(sm.n_nonground)
    return float(np.mean(times)), float(np.mean(n_ng))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scans", type=int, default=5, help="scans per kind")
    ap.add_argument("--points", type=int, default=100_000, help="points per synthetic scan")
    ap.add_argument("--repeat", type=int, default=3, help="timing repeats (best of)")
    ap.add_argument("--city", default=None, help="use an agloc synth city's scans and ALS instead")
    args = ap.parse_args()
    if args.city:
        ground, als = city_scans(args.city, args.scans)
        sets = [("ground scan", ground), ("ALS tile", als)]
        src = f"city {args.city}"
    else:
        sets = [("ground scan", [(*ground_scan(s, args.points), (0.0, 0.0)) for s in range(args.scans)]),
                ("ALS tile", [(*als_tile(s, args.points), (0.0, 0.0)) for s in range(args.scans)])]
        src = f"synthetic, {args.points} points each"
    print(f"{args.scans} scans per kind ({src}); best of {args.repeat}; wall-clock, CPU may be shared")
    for kind, scans in sets:
        npts = int(np.mean([len(x) for x, _, _ in scans]))
        res: dict[str, float] = {}
        labelled = all(c is not None for _, c, _ in scans)
        for method in (("classification", "fast", "csf") if labelled else ("fast", "csf")):
            res[method], n_ng = _time(scans, method, kind, args.repeat)
            line = f"{kind:12s} {method:15s} {1e3 * res[method]:8.1f} ms/submap  ({npts} pts, {n_ng:.0f} non-ground)"
            if labelled and method != "classification":
                q = np.mean([_quality(x, c, method) for x, c, _ in scans], axis=0)
                line += f"  ground recall {q[0]:.3f}, non-ground called ground {q[1]:.3f}"
            print(line)
        print(f"{kind:12s} csf / fast = {res['csf'] / res['fast']:.1f}x")


if __name__ == "__main__":
    main()
