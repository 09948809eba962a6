"""``agloc eval-pose``'s rows and figures: a scan the pipeline refuses is a failure, not an abort."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from service_fixtures import ply_bytes

from indexer.pose_eval import ScanCase, format_report, run_case, summarize
from model.errors import TooSparse
from model.metrics import pose_figures


class _RefusingLocalizer:
    """Refuses every scan the way the pipeline refuses a scan with too little above its ground."""

    def localize(self, cloud: Any, **params: Any) -> Any:
        raise TooSparse(f"{params['name']}: 881 non-ground points (of {len(cloud.xyz)} input); at least 1000 needed")


def test_a_refused_scan_is_a_failed_row(tmp_path: Path) -> None:
    scan = tmp_path / "s1.ply"
    scan.write_bytes(ply_bytes(np.random.default_rng(0).uniform(-5, 5, (50, 3))))
    case = ScanCase("s1", scan, 500000.0, 5000000.0, 0.3, "all")
    row = run_case(_RefusingLocalizer(), case, verify_top=20, prior=None)
    assert row["refused"] is not None and "881 non-ground points" in row["refused"]
    assert row["pos_err_m"] == math.inf and not row["verified"] and not row["ar1_after"]
    good = dict(row, scan_id="s2", refused=None, pos_err_m=0.2, heading_err_deg=0.4, verified=True, ar1_before=True,
                ar1_after=True)
    figures = summarize([row, good], outside=[dict(row, scan_id="o1")])
    assert figures["all"]["n"] == 2 and figures["all"]["refused"] == 1
    assert figures["all"]["within_2m_3deg"] == 0.5 and figures["all"]["verified"] == 0.5
    assert figures["all"]["p90_m"] == math.inf and figures["all"]["median_m"] == math.inf  # no NaN from inf - inf
    assert figures["outside"] == {"n": 1, "verified": 0.0}
    report = format_report(figures)
    assert "refused" in report.splitlines()[0] and report.splitlines()[1].split()[-2] == "1"


def test_pose_percentiles_over_answers_without_a_pose() -> None:
    """Percentiles that touch an inf (no pose), however little, are inf; the others are numpy's."""
    e = np.array([0.3, 1.0, math.inf])
    f = pose_figures(e, np.zeros(3), np.zeros(3, bool))
    assert f["median_m"] == 1.0 and f["p90_m"] == math.inf
    big = np.array([0.1 * i for i in range(100)] + [math.inf])  # p90 at rank 90 exactly: finite
    assert pose_figures(big, np.zeros(101), np.zeros(101, bool))["p90_m"] == pytest.approx(9.0)
    assert pose_figures(np.full(4, math.inf), np.zeros(4), np.zeros(4, bool))["median_m"] == math.inf
