"""Metric-pose evaluation (``agloc eval-pose``): a synthetic city's ground scans localized against a store
through the service's own pipeline (:class:`indexer.localizer.Localizer`), scored against the true poses.

Figures (:func:`summarize`), overall and per difficulty category (``ground/scan_info.csv`` of the
city, see :mod:`synth.city.categories`; ``all`` when the city has none): AR@1 before verification
(the retrieval's rank-1 tile centre within :data:`model.contract.POSITIVE_RADIUS_M` of the truth)
and after it (the re-ranked rank 1), position error median / p90, heading error, success within
1/2/5 m and 2 m with 2°/3°/5°, the verified share and the verified-but-wrong rate
(:func:`model.metrics.pose_figures`), the scans the service would refuse with a 422 (``refused``; counted
as failures, not left out), and — with ``--outside-city``, scans of another city that the
store does not cover — the out-of-area false-verify rate.

``--write-calibration CARD`` fits the verification thresholds and the 90 % radius / heading
quantiles on these scans (:func:`model.estimate.calibrate_pose`) and writes them into the model
card's ``calibration.pose``; evaluate on a different city afterwards, so the coverage is measured on
scans the calibration did not see.
"""

from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from model.contract import POSITIVE_RADIUS_M
from model.errors import InvalidPointCloud


@dataclass(frozen=True)
class ScanCase:
    """One ground scan with its true pose (UTM metres, yaw radians counter-clockwise from east)."""

    scan_id: str
    path: Path
    easting: float
    northing: float
    yaw_rad: float
    category: str


def load_cases(city: str | Path, limit: int | None = None, seed: int = 0) -> list[ScanCase]:
    """The scans of a city (``ground/poses.csv`` and, if present, ``ground/scan_info.csv``); ``limit``:
    a seeded random subset of that many, in file order."""
    root = Path(city)
    poses = list(csv.DictReader((root / "ground" / "poses.csv").open()))
    info_path = root / "ground" / "scan_info.csv"
    cats = {r["scan_id"]: r["category"] for r in csv.DictReader(info_path.open())} if info_path.exists() else {}
    if limit is not None and limit < len(poses):
        keep = np.sort(np.random.default_rng(seed).choice(len(poses), limit, replace=False))
        poses = [poses[i] for i in keep]
    return [ScanCase(r["scan_id"], root / r["file"], float(r["easting"]), float(r["northing"]),
                     float(r["yaw_rad"]), cats.get(r["scan_id"], "all")) for r in poses]


def run_case(localizer: Any, case: ScanCase, **params: Any) -> dict[str, Any]:
    """Localize one scan; returns its row of figures (errors in metres / degrees, inf without a pose). A scan
    the pipeline refuses (:class:`model.errors.InvalidPointCloud`, e.g. too few points above the ground) is a
    row without a pose whose ``refused`` holds the message; it counts as a failure."""
    from indexer.io import read_point_cloud
    from model.metrics import heading_error_deg
    from model.registration import compass_heading_deg

    cloud = read_point_cloud(case.path)
    row: dict[str, Any] = {
        "scan_id": case.scan_id, "category": case.category, "ms": 0.0, "ar1_before": False, "ar1_after": False,
        "pos_err_m": math.inf, "heading_err_deg": 180.0, "verified": False, "score": -1.0, "peak_ratio": 0.0,
        "cells": 0, "refused": None,
    }
    t0 = time.perf_counter()
    try:
        res = localizer.localize(cloud, name=case.scan_id, **params)
    except InvalidPointCloud as exc:  # what the service answers with a 422: no pose for this scan
        row.update(ms=(time.perf_counter() - t0) * 1000.0, refused=str(exc))
        return row
    row["ms"] = (time.perf_counter() - t0) * 1000.0
    true_heading = compass_heading_deg(case.yaw_rad)
    first_retrieved = min(res.matches, key=lambda m: m.initial_rank) if res.matches else None
    row.update(ar1_before=_near(first_retrieved, case), ar1_after=_near(res.matches[0] if res.matches else None, case))
    pose = res.pose
    if pose is not None:
        row.update(pos_err_m=math.hypot(pose.easting - case.easting, pose.northing - case.northing),
                   heading_err_deg=float(heading_error_deg(pose.heading_deg, true_heading)),
                   verified=bool(pose.verified), score=pose.score, peak_ratio=pose.peak_ratio,
                   cells=pose.structure_cells)
    return row


def _near(match: Any, case: ScanCase) -> bool:
    return match is not None and math.hypot(match.easting - case.easting, match.northing - case.northing) < POSITIVE_RADIUS_M


def summarize(rows: list[dict[str, Any]], outside: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    """Figures of the in-area ``rows`` overall and per category, and the out-of-area false-verify rate."""
    from model.metrics import pose_figures

    def figs(rs: list[dict[str, Any]]) -> dict[str, Any]:
        out: dict[str, Any] = pose_figures(np.array([r["pos_err_m"] for r in rs]),
                                           np.array([r["heading_err_deg"] for r in rs]),
                                           np.array([r["verified"] for r in rs]))
        out["ar1_before"] = float(np.mean([r["ar1_before"] for r in rs]))
        out["ar1_after"] = float(np.mean([r["ar1_after"] for r in rs]))
        out["ms_p50"] = float(np.median([r["ms"] for r in rs]))
        out["refused"] = sum(r.get("refused") is not None for r in rs)
        return out

    report: dict[str, Any] = {"all": figs(rows)} if rows else {}
    for cat in sorted({r["category"] for r in rows} - {"all"}):
        report[cat] = figs([r for r in rows if r["category"] == cat])
    if outside:
        report["outside"] = {"n": len(outside), "verified": float(np.mean([r["verified"] for r in outside]))}
    return report


def format_report(report: dict[str, Any]) -> str:
    """A plain-text table of :func:`summarize`'s figures."""
    cols = [("n", "{:d}"), ("ar1_before", "{:.1%}"), ("ar1_after", "{:.1%}"), ("median_m", "{:.2f}"),
            ("p90_m", "{:.1f}"), ("median_heading_deg", "{:.2f}"), ("within_1m", "{:.1%}"), ("within_2m", "{:.1%}"),
            ("within_5m", "{:.1%}"), ("within_2m_3deg", "{:.1%}"), ("verified", "{:.1%}"),
            ("verified_wrong", "{:.1%}"), ("refused", "{:d}"), ("ms_p50", "{:.0f}")]
    lines = ["set        " + " ".join(f"{c:>10.10}" for c, _ in cols)]
    for name, f in report.items():
        if name == "outside":
            continue
        lines.append(f"{name:<10} " + " ".join(f"{(fmt.format(f[c]) if c in f else '-'):>10}" for c, fmt in cols))
    if "outside" in report:
        o = report["outside"]
        lines.append(f"out-of-area scans: {o['n']}, verified {o['verified']:.1%}")
    return "\n".join(lines)


def write_json(path: str | Path, data: dict[str, Any]) -> None:
    """Write ``data`` as indented JSON (non-finite numbers as null)."""
    def clean(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, list):
            return [clean(x) for x in v]
        return v

    Path(path).write_text(json.dumps(clean(data), indent=1))
