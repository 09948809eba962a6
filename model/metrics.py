"""Place-recognition metrics (Average Recall@N, Recall@1%, mAP) and metric-pose figures.

Pose figures (:func:`pose_figures`): position error (m) and heading error (degrees) of each answer
against the true pose; success within 1/2/5 m and within 2 m and 2°/5°; the verified share and
the verified-but-wrong rate (verified with an error over ``wrong_m``, 10 m, over all answers).

Conventions (as CrossLoc3D / HOTFormerLoc evaluate):
- a database item is a positive of a query when their centres are closer than ``radius`` metres
  (default :data:`model.contract.POSITIVE_RADIUS_M`);
- queries without any positive are skipped (not counted as failures);
- Recall@N: fraction of (kept) queries whose first true hit is at rank ≤ N (1-based);
  Recall@1%: the same at ``N = max(round(M / 100), 1)``;
- mAP: non-interpolated average precision over the full ranking (mean of precision@rank at every
  positive's rank), averaged over queries with at least one positive. Equal to scikit-learn's
  ``average_precision_score(is_positive, -distance)`` per query when there are no distance ties.
Rankings order by ascending distance, ties by the lower database index.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from .contract import POSITIVE_RADIUS_M


def positives_within(query_xy: np.ndarray, db_xy: np.ndarray, radius: float = POSITIVE_RADIUS_M) -> list[np.ndarray]:
    """Database positives of each query. ``query_xy (Q, 2)``, ``db_xy (M, 2)`` metres.

    Returns Q sorted ``int64`` arrays of database rows with centre distance ``< radius``.
    """
    q = np.asarray(query_xy, np.float64).reshape(-1, 2)
    d = np.asarray(db_xy, np.float64).reshape(-1, 2)
    tree = cKDTree(d)
    out = []
    for i, idx in enumerate(tree.query_ball_point(q, r=radius)):
        idx = np.asarray(sorted(idx), np.int64)
        if len(idx):
            dist = np.linalg.norm(d[idx] - q[i], axis=1)
            idx = idx[dist < radius]
        out.append(idx)
    return out


def ranking_from_distances(distances: np.ndarray, top: int | None = None) -> np.ndarray:
    """``distances (Q, M)`` -> ``(Q, top or M) int64`` database rows by ascending distance, ties by index."""
    d = np.asarray(distances, np.float64)
    order = np.argsort(d, axis=1, kind="stable")
    return order if top is None else order[:, :top]


def _ranking(ranking_or_distances: np.ndarray, is_distance: bool | None) -> np.ndarray:
    a = np.asarray(ranking_or_distances)
    if is_distance is None:
        is_distance = np.issubdtype(a.dtype, np.floating)
    return ranking_from_distances(a) if is_distance else a.astype(np.int64)


def first_hit_ranks(ranking: np.ndarray, positives: list[np.ndarray]) -> np.ndarray:
    """1-based rank of the first true positive per query in ``ranking (Q, L)``; 0 if none within L,
    -1 if the query has no positive at all."""
    r = np.asarray(ranking, np.int64)
    out = np.zeros(len(r), np.int64)
    for i, pos in enumerate(positives):
        if len(pos) == 0:
            out[i] = -1
            continue
        hit = np.nonzero(np.isin(r[i], pos))[0]
        out[i] = hit[0] + 1 if len(hit) else 0
    return out


def recall_at_n(ranking_or_distances: np.ndarray, positives: list[np.ndarray], n_max: int = 25,
                n_database: int | None = None, is_distance: bool | None = None) -> tuple[np.ndarray, float]:
    """Average Recall@N for N = 1..n_max and Recall@1%.

    ``ranking_or_distances``: ``(Q, L)`` int database rows in rank order, or ``(Q, M)`` float
    distances (auto-detected by dtype unless ``is_distance``). ``n_database``: M (needed with a
    truncated ranking; defaults to the width). Returns ``(recall (n_max,) float64, recall_1pct)``
    as fractions in [0, 1] over the queries that have at least one positive.
    """
    r = _ranking(ranking_or_distances, is_distance)
    m = int(n_database if n_database is not None else r.shape[1])
    n1 = max(int(round(m / 100.0)), 1)
    first = first_hit_ranks(r, positives)
    keep = first >= 0
    if not keep.any():
        return np.zeros(n_max), 0.0
    f = first[keep]
    hit = f > 0
    rec = np.array([np.mean(hit & (f <= n)) for n in range(1, n_max + 1)])
    if n1 > r.shape[1]:
        raise ValueError(f"ranking has {r.shape[1]} columns, Recall@1% needs {n1}")
    return rec, float(np.mean(hit & (f <= n1)))


def average_precision(ranking: np.ndarray, positives: np.ndarray) -> float:
    """Non-interpolated AP of one full ranking ``(M,)`` with positive rows ``positives``."""
    rel = np.isin(np.asarray(ranking), positives)
    npos = int(rel.sum())
    if npos == 0:
        return 0.0
    ranks = np.nonzero(rel)[0] + 1
    return float(np.mean(np.arange(1, npos + 1) / ranks))


def mean_average_precision(distances: np.ndarray, positives: list[np.ndarray]) -> float:
    """mAP over queries with at least one positive. ``distances (Q, M)``; full ranking per query."""
    r = ranking_from_distances(distances)
    aps = [average_precision(r[i], p) for i, p in enumerate(positives) if len(p)]
    return float(np.mean(aps)) if aps else 0.0


WRONG_M: float = 10.0
"""A pose farther than this from the truth (metres) is a wrong answer."""


def heading_error_deg(a_deg: np.ndarray, b_deg: np.ndarray) -> np.ndarray:
    """Absolute angular difference in [0, 180] degrees, elementwise."""
    d = (np.asarray(a_deg, np.float64) - np.asarray(b_deg, np.float64) + 180.0) % 360.0 - 180.0
    return np.abs(d)


def _percentile(x: np.ndarray, q: float) -> float:
    """``np.percentile(x, q)`` of values that may be inf (no answer): inf wherever the interpolation touches
    one, instead of numpy's inf - inf = NaN."""
    finite = np.isfinite(x)
    if not finite.any():
        return math.inf
    v = float(np.percentile(np.where(finite, x, np.finfo(np.float64).max), q))
    return math.inf if v > float(x[finite].max()) else v  # past every finite value: it touched an inf


def pose_figures(pos_err_m: np.ndarray, heading_err_deg: np.ndarray, verified: np.ndarray,
                 wrong_m: float = WRONG_M) -> dict[str, float | int]:
    """Figures of a set of pose answers: ``pos_err_m (Q,)`` metres (inf: no pose), ``heading_err_deg (Q,)``,
    ``verified (Q,)`` bool. Shares are fractions of all Q answers."""
    e = np.asarray(pos_err_m, np.float64)
    h = np.asarray(heading_err_deg, np.float64)
    v = np.asarray(verified, bool)
    q = len(e)
    if q == 0:
        return {"n": 0}
    finite = np.isfinite(e)
    share = lambda m: float(np.mean(m))  # noqa: E731
    return {
        "n": int(q),
        "median_m": _percentile(e, 50),
        "p90_m": _percentile(e, 90),
        "median_heading_deg": float(np.median(np.where(finite, h, 180.0))),
        "within_1m": share(e <= 1.0), "within_2m": share(e <= 2.0), "within_5m": share(e <= 5.0),
        "within_2m_2deg": share((e <= 2.0) & (h <= 2.0)), "within_2m_3deg": share((e <= 2.0) & (h <= 3.0)),
        "within_2m_5deg": share((e <= 2.0) & (h <= 5.0)),
        "verified": share(v),
        "verified_wrong": share(v & (e > wrong_m)),
        "verified_median_m": float(np.median(e[v])) if v.any() else float("nan"),
    }
