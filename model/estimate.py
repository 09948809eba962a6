"""Position estimate from a ranked candidate list, and the calibration of its radius (pure numpy).

:func:`fuse_position` — the rank-1 centre refined by the spatially consistent top candidates:

* ``top``: the ``top_n`` best candidates (ascending distance; ties keep the given order).
* support: those of ``top`` whose centres lie within ``support_radius`` (default ``tile_size``,
  i.e. the 100 m true-match radius) of the rank-1 centre; rank 1 always belongs to it.
* position: the ``1 / rank``-weighted mean of the support centres (rank 1 has the largest weight).
* consistency: the ``1 / rank`` weight of the support over the weight of all of ``top``, in
  ``(0, 1]``; a true match drags its neighbouring tiles into the top list (they overlap it), while
  a scan from outside the indexed area, or one that matches nothing, gets scattered candidates.
* separation: ``(d_ref - d_1) / d_ref`` with ``d_1`` the rank-1 distance and ``d_ref`` the median
  distance of every given candidate (the shortlist): how much better the best place fits than a
  typical candidate; 0 when it fits no better than anything else.
* confidence: ``consistency * min(1, separation / separation_ref)``, in ``[0, 1]``, then the
  out-of-area test below.

Out-of-area test (:func:`density_ratio`, a local density ratio in the spirit of LOF): with ``k`` =
:data:`DEFAULT_DENSITY_K`, ``d_q`` the query's cosine distance to its k-th nearest database row and
``d_j`` each of those k rows' distance to *its* k-th nearest database row (the database graph,
``DatabaseGraph.sims``), ``ratio = d_q / median(d_j)``: how much farther the query lies from its
nearest tiles than those tiles lie from their own neighbours. Dividing by the database's own local
spacing keeps the threshold from depending on the store's size or density (on the held-out city, half
and whole databases flag about the same share of in-area scans). A scan from outside the indexed area,
or one that matches nothing, lies farther from the database relative to that spacing than a scan of an
indexed place. When ``ratio > max_density_ratio`` (calibrated by the eval: the ``AREA_TEST_KEEP`` quantile of the ratio
of held-out queries whose rank-1 answer is correct) the confidence is capped at
``low_confidence / 2`` (:func:`area_capped`).

The same definitions as ``indexer.localizer.estimate_position`` (which the service uses), so a
radius and threshold calibrated here apply there. :func:`calibrate_radius` is the ``coverage``
quantile of the estimate errors on held-out queries (the model card's ``calibration.radius_m_90``);
:func:`coverage_quantile` gives ``max_density_ratio`` the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.contract import TILE_SIZE_M

DEFAULT_TOP_N: int = 5
"""Candidates fused (as the service's ``ESTIMATE_TOP_N``)."""

DEFAULT_SEPARATION_REF: float = 0.5
"""Separation that counts as fully distinct (as the service's ``Calibration.separation_ref``)."""

DEFAULT_LOW_CONFIDENCE: float = 0.3
"""Confidence below which an answer is flagged as probably outside the indexed area / matching nothing
(the service's ``Calibration.low_confidence``)."""

DEFAULT_DENSITY_K: int = 20
"""Neighbours of the out-of-area density ratio (:func:`density_ratio`)."""

AREA_TEST_KEEP: float = 0.8
"""Share of the held-out city's rank-1-correct queries that pass the out-of-area test (the quantile that
calibrates ``max_density_ratio``)."""


@dataclass(frozen=True)
class Estimate:
    """``xy (2,)`` metres (the candidates' frame, e.g. UTM easting/northing), ``confidence`` in
    ``[0, 1]``, ``n_support`` candidates fused, ``consistency``, ``separation``, ``density_ratio``
    (None: not given) and ``out_of_area`` (the ratio exceeded the threshold; see the module)."""

    xy: np.ndarray
    confidence: float
    n_support: int
    consistency: float
    separation: float
    density_ratio: float | None = None
    out_of_area: bool = False


def fuse_position(
    centers_xy: np.ndarray,
    distances: np.ndarray,
    *,
    tile_size: float = TILE_SIZE_M,
    support_radius: float | None = None,
    top_n: int = DEFAULT_TOP_N,
    separation_ref: float = DEFAULT_SEPARATION_REF,
    density_ratio: float | None = None,
    max_density_ratio: float | None = None,
    low_confidence: float = DEFAULT_LOW_CONFIDENCE,
) -> Estimate:
    """Fuse ranked candidates into one position with a confidence.

    Args:
      centers_xy: ``(L, 2)`` candidate centres, metres.
      distances: ``(L,)`` their distances (any "lower is better" score: cosine distance, ER d_final);
        need not be sorted.
      tile_size: submap edge (m); the default support radius.
      support_radius: candidates within this many metres of rank 1 are fused (default ``tile_size``).
      top_n: candidates considered.
      separation_ref: separation at which the separation factor saturates at 1.
      density_ratio: the query's :func:`density_ratio` (None: no out-of-area test).
      max_density_ratio: calibrated threshold; above it the confidence is capped (:func:`area_capped`).
      low_confidence: the "probably outside the indexed area" threshold.
    Raises ``ValueError`` on empty or mismatched input.
    """
    c = np.asarray(centers_xy, np.float64).reshape(-1, 2)
    d = np.asarray(distances, np.float64).reshape(-1)
    if len(c) == 0 or len(c) != len(d):
        raise ValueError(f"need L >= 1 centres and as many distances, got {len(c)} and {len(d)}")
    order = np.argsort(d, kind="stable")
    n = max(1, min(int(top_n), len(c)))
    top, dt = c[order[:n]], d[order[:n]]
    w = 1.0 / np.arange(1, n + 1, dtype=np.float64)
    radius = float(tile_size if support_radius is None else support_radius)
    near = np.linalg.norm(top - top[0], axis=1) <= radius
    xy = (top[near] * w[near, None]).sum(0) / w[near].sum()
    consistency = float(w[near].sum() / w.sum())
    d_ref = float(np.median(d))
    d1 = float(dt[0])
    separation = max(0.0, (d_ref - d1) / d_ref) if d_ref > 1e-9 else 0.0
    conf = float(np.clip(consistency * min(1.0, separation / separation_ref), 0.0, 1.0))
    outside = is_out_of_area(density_ratio, max_density_ratio)
    return Estimate(xy=xy, confidence=area_capped(conf, density_ratio, max_density_ratio, low_confidence),
                    n_support=int(near.sum()), consistency=consistency, separation=float(separation),
                    density_ratio=density_ratio, out_of_area=outside)


def density_ratio(query_dist: np.ndarray, rows: np.ndarray, db_sims: np.ndarray,
                  k: int = DEFAULT_DENSITY_K) -> float | None:
    """The out-of-area statistic of one query (dimensionless; see the module docstring).

    Args:
      query_dist: ``(L,)`` cosine distances ``1 - cos`` of the query to its ``L`` nearest database
        rows, ascending (the cosine shortlist).
      rows: ``(L,)`` those database rows.
      db_sims: ``(M, K)`` each database row's cosine similarities to its ``K`` nearest database rows,
        descending (``DatabaseGraph.sims``).
      k: neighbours; ``min(k, L, K)`` are used.
    Returns ``query_dist[k'-1] / median(1 - db_sims[rows[:k'], k'-1])``, or None when ``k' = 0`` or
    the reference distance is 0 (duplicate tiles).
    """
    d = np.asarray(query_dist, np.float64).reshape(-1)
    r = np.asarray(rows, np.int64).reshape(-1)
    kk = min(int(k), len(d), len(r), int(db_sims.shape[1]) if np.ndim(db_sims) == 2 else 0)
    if kk < 1:
        return None
    ref = float(np.median(1.0 - np.asarray(db_sims[r[:kk], kk - 1], np.float64)))
    if not ref > 0.0:
        return None
    return float(max(d[kk - 1], 0.0) / ref)


def is_out_of_area(density_ratio: float | None, max_density_ratio: float | None) -> bool:
    """True when both are set and ``density_ratio > max_density_ratio``."""
    return density_ratio is not None and max_density_ratio is not None and density_ratio > max_density_ratio


def area_capped(confidence: float, density_ratio: float | None, max_density_ratio: float | None,
                low_confidence: float = DEFAULT_LOW_CONFIDENCE) -> float:
    """``confidence`` after the out-of-area test: at most ``low_confidence / 2`` when
    :func:`is_out_of_area`, unchanged otherwise."""
    if is_out_of_area(density_ratio, max_density_ratio):
        return float(min(confidence, low_confidence / 2))
    return float(confidence)


def coverage_quantile(values: np.ndarray, coverage: float) -> float:
    """Smallest observed value ``v`` with ``mean(values <= v) >= coverage`` (``values (Q,)``, any unit)."""
    e = np.sort(np.asarray(values, np.float64).reshape(-1))
    if len(e) == 0:
        raise ValueError("no values to calibrate on")
    if not 0.0 < coverage <= 1.0:
        raise ValueError("coverage must be in (0, 1]")
    idx = int(np.ceil(coverage * len(e))) - 1
    return float(e[max(idx, 0)])


def calibrate_radius(errors_m: np.ndarray, coverage: float = 0.9) -> float:
    """Smallest observed error ``r`` with ``mean(errors <= r) >= coverage`` (metres).

    ``errors_m``: ``(Q,)`` distances between estimates and the truth on held-out queries.
    """
    return coverage_quantile(errors_m, coverage)


def coverage_of(errors_m: np.ndarray, radius_m: float) -> float:
    """Fraction of ``errors_m`` within ``radius_m`` (``<=``)."""
    e = np.asarray(errors_m, np.float64).reshape(-1)
    return float(np.mean(e <= radius_m)) if len(e) else 0.0
