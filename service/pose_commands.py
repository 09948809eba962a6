"""``agloc eval-pose STORE --city CITY``: the metric-pose figures of the service's pipeline on a synthetic
city's ground scans (:mod:`indexer.pose_eval`), and the calibration of the pose's verification."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any


def configure_eval_pose(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``agloc eval-pose``."""
    parser.add_argument("store", type=Path, metavar="STORE", help="store indexed from the city's ALS files")
    parser.add_argument("--city", type=Path, required=True, help="synthetic city folder (ground/poses.csv)")
    parser.add_argument("--outside-city", type=Path, help="another city whose scans lie outside the store")
    parser.add_argument("--limit", type=int, default=200, help="scans drawn from the city (seeded; default 200)")
    parser.add_argument("--outside-limit", type=int, default=100, help="scans drawn from --outside-city")
    parser.add_argument("--seed", type=int, default=0, help="seed of the scan draw")
    parser.add_argument("--verify-top", type=int, default=20, help="matches registered per scan (default 20)")
    parser.add_argument("--prior-radius", type=float, help="prior mode: a prior circle of this radius (m) around a"
                        " point drawn uniformly within it from the true position")
    parser.add_argument("--model", help="model name or weights path (default: the store's)")
    parser.add_argument("--out", type=Path, help="write the figures and per-scan rows as JSON here")
    parser.add_argument("--write-calibration", type=Path, metavar="CARD",
                        help="fit calibration.pose on these scans (needs --outside-city) and write it into CARD")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _prior(case: Any, radius: float | None, seed: int, epsg: int) -> Any:
    """A prior circle containing the true position (uniform offset within the radius), or None."""
    if radius is None:
        return None
    import numpy as np

    from indexer.crs import utm_to_lonlat
    from model.pipeline import GeoPrior

    rng = np.random.default_rng([seed, abs(hash(case.scan_id)) % (1 << 31)])
    r, a = radius * np.sqrt(rng.uniform()), rng.uniform(0, 2 * np.pi)
    lon, lat = utm_to_lonlat(case.easting + r * np.cos(a), case.northing + r * np.sin(a), epsg)
    return GeoPrior(lat=float(lat), lon=float(lon), radius_m=float(radius))


def _run_all(res: Any, cases: list[Any], args: argparse.Namespace, desc: str) -> list[dict[str, Any]]:
    from tqdm import tqdm

    from indexer.pose_eval import run_case

    rows = []
    for case in tqdm(cases, desc=desc, disable=args.no_progress, leave=False):
        prior = _prior(case, args.prior_radius, args.seed, int(res.store.utm_epsg))
        rows.append(run_case(res.localizer, case, verify_top=args.verify_top, prior=prior))
    return rows


def run_eval_pose(args: argparse.Namespace) -> int:
    """Localize the city's scans through the service's pipeline and print the pose figures."""
    import numpy as np

    from indexer.pose_eval import format_report, load_cases, summarize, write_json
    from service.app import ResourceError, load_resources
    from service.settings import ServiceSettings

    try:
        res = load_resources(ServiceSettings(store=args.store, model=args.model))
    except ResourceError as exc:
        print(f"agloc eval-pose: error: {exc}", file=sys.stderr)
        return 2
    if res.store.rasters is None:
        print("agloc eval-pose: error: the store has no rasters to register against", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    rows = _run_all(res, load_cases(args.city, args.limit, args.seed), args, "in-area scans")
    outside = None
    if args.outside_city is not None:
        outside = _run_all(res, load_cases(args.outside_city, args.outside_limit, args.seed + 1), args, "outside scans")
    report = summarize(rows, outside)
    print(format_report(report))
    print(f"calibration in use: {res.localizer.calibration.pose}; wall {time.perf_counter() - t0:.0f} s")
    if args.out:
        write_json(args.out, {"figures": report, "rows": rows, "outside_rows": outside or []})
    if args.write_calibration:
        if not outside:
            print("agloc eval-pose: error: --write-calibration needs --outside-city", file=sys.stderr)
            return 2
        from model.estimate import calibrate_pose

        col = lambda rs, k: np.array([r[k] for r in rs], np.float64)  # noqa: E731
        cal = calibrate_pose(col(rows, "score"), col(rows, "peak_ratio"), col(rows, "pos_err_m"),
                             col(rows, "heading_err_deg"), col(outside, "score"), col(outside, "peak_ratio"),
                             cells=col(rows, "cells"), outside_cells=col(outside, "cells"))
        card = json.loads(args.write_calibration.read_text())
        card.setdefault("calibration", {})["pose"] = {**cal.to_mapping(), "city": str(args.city.name),
                                                     "outside_city": str(args.outside_city.name), "scans": len(rows)}
        args.write_calibration.write_text(json.dumps(card, indent=1) + "\n")
        print(f"wrote calibration.pose {cal.to_mapping()} to {args.write_calibration}")
    res.close()
    return 0
