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

:func:`fuse_and_explain` is what the query pipeline (:func:`model.pipeline.estimate`, used by the service
and the eval alike) runs: :func:`fuse_position` under a :class:`Calibration`, with the radius and a note. :func:`calibrate_radius` is the ``coverage``
quantile of the estimate errors on held-out queries (the model card's ``calibration.radius_m_90``);
:func:`coverage_quantile` gives ``max_density_ratio`` the same way.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from model.contract import POSITIVE_RADIUS_M, TILE_SIZE_M

DEFAULT_TOP_N: int = 5
"""Candidates fused (``model.pipeline.QueryConfig.estimate_top_n``)."""

DEFAULT_SEPARATION_REF: float = 0.5
"""Separation that counts as fully distinct (:attr:`Calibration.separation_ref`)."""

DEFAULT_LOW_CONFIDENCE: float = 0.3
"""Confidence below which an answer is flagged as probably outside the indexed area / matching nothing
(:attr:`Calibration.low_confidence`)."""

DEFAULT_DENSITY_K: int = 20
"""Neighbours of the out-of-area density ratio (:func:`density_ratio`)."""

AREA_TEST_KEEP: float = 0.8
"""Share of the held-out city's rank-1-correct queries that pass the out-of-area test (the quantile that
calibrates ``max_density_ratio``)."""


@dataclass(frozen=True)
class Estimate:
    """The one position estimate: ``xy (2,)`` metres (the candidates' frame, e.g. UTM easting/northing),
    ``confidence`` in ``[0, 1]``, ``n_support`` candidates fused, ``consistency``, ``separation``,
    ``density_ratio`` (None: not given), ``out_of_area`` (the ratio exceeded the threshold; see the
    module), ``radius_m`` (the calibrated 90 % radius, metres; None from :func:`fuse_position` alone)
    and ``note`` (the confidence in words; set by :func:`fuse_and_explain`)."""

    xy: np.ndarray
    confidence: float
    n_support: int
    consistency: float
    separation: float
    density_ratio: float | None = None
    out_of_area: bool = False
    radius_m: float | None = None
    note: str = ""


MIN_VERIFY_CELLS = 1000
"""Structure cells a scan needs for its pose to be verified (see :class:`PoseCalibration`)."""


@dataclass(frozen=True)
class PoseCalibration:
    """Thresholds and error quantiles of the registration's pose, measured by ``agloc eval-pose`` on a held-out
    synthetic city (model card ``calibration.pose``; :func:`calibrate_pose`).

    min_score / min_ratio: a pose is ``verified`` when its ZNCC ``score`` and ``peak_ratio`` (see
    :mod:`model.registration`) both reach them and the scan has at least ``min_cells`` structure cells.
    radius_m_90 / heading_deg_90: 90 % of the verified held-out poses lie within them of the truth
    (metres, degrees). source: where these came from.

    ``min_cells`` is a bound, not a fit: a scan showing less structure than about 250 m of wall
    (:data:`MIN_VERIFY_CELLS` cells of 0.5 m) matches some place by chance about as well as its own, and a
    calibration city of spinning scanners has too few such scans to fit it on.
    """

    min_score: float = 0.15
    min_ratio: float = 1.3
    radius_m_90: float = 2.0
    heading_deg_90: float = 3.0
    min_cells: int = 1000
    source: str = "default"

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any] | None, source: str) -> PoseCalibration:
        """Read the ``calibration.pose`` mapping; the defaults when absent."""
        if not data:
            return cls()
        return cls(min_score=float(data["min_score"]), min_ratio=float(data["min_ratio"]),
                   radius_m_90=float(data["radius_m_90"]), heading_deg_90=float(data["heading_deg_90"]),
                   min_cells=int(data.get("min_cells", MIN_VERIFY_CELLS)), source=source)

    def to_mapping(self) -> dict[str, float]:
        """The ``calibration.pose`` mapping of a model card."""
        return {"min_score": round(self.min_score, 4), "min_ratio": round(self.min_ratio, 4),
                "radius_m_90": round(self.radius_m_90, 3), "heading_deg_90": round(self.heading_deg_90, 3),
                "min_cells": int(self.min_cells)}


@dataclass(frozen=True)
class Pose:
    """The sensor's metric pose from registration: ``easting`` / ``northing`` metres (the database's frame,
    UTM), ``yaw_rad`` counter-clockwise from east, ``score`` / ``peak_ratio`` as in
    :class:`model.registration.Registration`, ``verified`` against a :class:`PoseCalibration`,
    ``radius_m`` / ``heading_sigma_deg`` its calibrated 90 % bounds (for an unverified pose: the
    retrieval's radius and 180), ``mode`` ``"candidates"``, ``"shortlist"`` (never verified) or ``"prior"`` (see
    ``model.pipeline.make_pose``), ``structure_cells`` the scan's
    structure cells registered."""

    easting: float
    northing: float
    yaw_rad: float
    score: float
    peak_ratio: float
    verified: bool
    radius_m: float
    heading_sigma_deg: float
    mode: str
    structure_cells: int

    @property
    def heading_deg(self) -> float:
        """Compass heading of the sensor's +x axis, degrees clockwise from north, in [0, 360)."""
        from model.registration import compass_heading_deg

        return compass_heading_deg(self.yaw_rad)


def calibrate_pose(score: np.ndarray, ratio: np.ndarray, err_m: np.ndarray, heading_err_deg: np.ndarray,
                   outside_score: np.ndarray, outside_ratio: np.ndarray, *, cells: np.ndarray | None = None,
                   outside_cells: np.ndarray | None = None, min_cells: int = MIN_VERIFY_CELLS,
                   wrong_m: float = 10.0, max_wrong: float = 0.005, max_outside: float = 0.0, coverage: float = 0.9,
                   ratios: tuple[float, ...] = (1.1, 1.2, 1.3, 1.4, 1.5, 1.6, 1.8, 2.0)) -> PoseCalibration:
    """Fit :class:`PoseCalibration` on held-out answers.

    score, ratio, err_m, heading_err_deg: ``(Q,)`` of in-area poses (err inf / score -inf when none);
    outside_score, outside_ratio: ``(R,)`` of scans from outside the indexed area; cells / outside_cells:
    their structure cells (when given, scans below ``min_cells`` are never verified). Among the
    (min_score, min_ratio) pairs — scores on a grid of the observed values, ratios from ``ratios`` — the
    one verifying the most in-area poses while verified-but-wrong (error > ``wrong_m``) stays ≤
    ``max_wrong`` of the in-area scans and verified outside scans ≤ ``max_outside`` of the outside
    scans (of those that verify as many, the strictest); then the ``coverage`` quantiles of the verified
    poses' errors. The ratio grid starts above 1:
    a place hardly better than another one is never trusted, however well it fits (repeated buildings).
    Raises ValueError when no pair meets the bounds.
    """
    s, r, e = (np.asarray(a, np.float64) for a in (score, ratio, err_m))
    os_, or_ = np.asarray(outside_score, np.float64), np.asarray(outside_ratio, np.float64)
    s = np.where(np.asarray(cells) >= min_cells, s, -np.inf) if cells is not None else s
    os_ = np.where(np.asarray(outside_cells) >= min_cells, os_, -np.inf) if outside_cells is not None else os_
    best: tuple[int, float, float] | None = None
    for ts in np.unique(np.round(np.concatenate([s[np.isfinite(s)], os_[np.isfinite(os_)]]), 3)):
        for tr in ratios:
            v = (s >= ts) & (r >= tr)
            wrong = float(np.mean(v & (e > wrong_m))) if len(v) else 0.0
            out = float(np.mean((os_ >= ts) & (or_ >= tr))) if len(os_) else 0.0
            if wrong <= max_wrong and out <= max_outside and (best is None or v.sum() >= best[0]):
                best = (int(v.sum()), float(ts), float(tr))
    if best is None or best[0] == 0:
        raise ValueError("no verification threshold keeps wrong and outside answers within bounds")
    v = (s >= best[1]) & (r >= best[2])
    h = np.asarray(heading_err_deg, np.float64)[v]
    return PoseCalibration(min_score=best[1], min_ratio=best[2], radius_m_90=float(np.quantile(e[v], coverage)),
                           heading_deg_90=float(np.quantile(h, coverage)), min_cells=int(min_cells),
                           source="calibrate_pose")


@dataclass(frozen=True)
class Calibration:
    """Numbers the eval measures on the held-out synthetic city; read from the store or the model card.

    radius_m_90: radius (m) around the estimate that holds the truth for 90 % of held-out queries
    (key ``calibration.radius_m_90``; default :data:`model.contract.POSITIVE_RADIUS_M`).
    separation_ref: the distance separation (see :func:`fuse_position`) that counts as fully distinct.
    low_confidence: confidence below which the estimate is flagged as probably outside the indexed area /
    matching nothing. max_density_ratio: when set (the eval's :data:`AREA_TEST_KEEP` quantile of the
    density ratio of held-out queries answered correctly), a :func:`density_ratio` above it caps the
    confidence at half of ``low_confidence`` (None: no out-of-area test). density_k: the ratio's k.
    source: where these came from. pose: the registration's :class:`PoseCalibration` (key ``calibration.pose``).
    rerank: the re-ranker these were measured with, which the pipeline runs when a query names none (key
    ``calibration.rerank``; None: Expanded Reciprocal). joint_er_k: ER's k of joint re-ranking over a batch, which
    the eval chooses apart from the single-query k (key ``calibration.joint_er_k``; None: the database's
    ``default_k``, as for one query).
    """

    radius_m_90: float = POSITIVE_RADIUS_M
    separation_ref: float = DEFAULT_SEPARATION_REF
    low_confidence: float = DEFAULT_LOW_CONFIDENCE
    max_density_ratio: float | None = None
    density_k: int = DEFAULT_DENSITY_K
    source: str = "default"
    pose: PoseCalibration = field(default_factory=PoseCalibration)
    rerank: str | None = None
    joint_er_k: int | None = None

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any] | None, source: str) -> Calibration | None:
        """Build from a ``calibration`` mapping; None when it holds no ``radius_m_90``."""
        if not data or data.get("radius_m_90") is None:
            return None
        return cls(
            radius_m_90=float(data["radius_m_90"]),
            separation_ref=float(data.get("separation_ref", cls.separation_ref)),
            low_confidence=float(data.get("low_confidence", cls.low_confidence)),
            max_density_ratio=None if data.get("max_density_ratio") is None else float(data["max_density_ratio"]),
            density_k=int(data.get("density_k", cls.density_k)),
            source=source,
            pose=PoseCalibration.from_mapping(data.get("pose"), source),
            rerank=None if data.get("rerank") is None else str(data["rerank"]),
            joint_er_k=None if data.get("joint_er_k") is None else int(data["joint_er_k"]),
        )

    @classmethod
    def resolve(cls, store: Any, embedder: Any = None) -> Calibration:
        """The store manifest's ``calibration`` (top level or under ``extra``), else the model card's
        (``embedder.card`` or a mapping ``embedder.config``), else the defaults."""
        manifest = getattr(store, "manifest", None) or {}
        found = cls.from_mapping(manifest.get("calibration"), "store manifest") or cls.from_mapping(
            (manifest.get("extra") or {}).get("calibration"), "store manifest"
        )
        for attr in ("card", "config"):
            card = getattr(embedder, attr, None)
            if found is None and isinstance(card, Mapping):
                found = cls.from_mapping(card.get("calibration"), "model card")
        return found or cls()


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


def fuse_and_explain(centers_xy: np.ndarray, distances: np.ndarray, area_ratio: float | None, *,
                     tile_size: float = TILE_SIZE_M, calibration: Calibration | None = None,
                     top_n: int = DEFAULT_TOP_N) -> Estimate:
    """:func:`fuse_position` under ``calibration`` (default :class:`Calibration`), with its ``radius_m_90``
    and a note for people.

    centers_xy: ``(L, 2)`` metres, the shortlist in final order (best first); distances: ``(L,)`` the
    re-ranker's distances in that order; area_ratio: the query's :func:`density_ratio` (None: no test).
    """
    cal = calibration or Calibration()
    est = fuse_position(centers_xy, distances, tile_size=tile_size, top_n=top_n, separation_ref=cal.separation_ref,
                        density_ratio=area_ratio, max_density_ratio=cal.max_density_ratio,
                        low_confidence=cal.low_confidence)
    n = min(int(top_n), len(np.asarray(distances).reshape(-1)))
    if est.out_of_area:
        note = (
            f"low confidence: the scan probably lies outside the indexed area (it lies {area_ratio:.1f}x farther "
            f"from its nearest tiles than they lie from their neighbours; correct answers on the held-out city "
            f"mostly stay below {cal.max_density_ratio:.1f}x)"
        )
    elif est.confidence < cal.low_confidence:
        note = (
            "low confidence: the scan probably lies outside the indexed area or matches nothing "
            f"(best match barely better than the other candidates: separation {est.separation:.2f}, "
            f"{est.n_support}/{n} top matches agree)"
        )
    else:
        note = f"{est.n_support}/{n} top matches agree within {tile_size:g} m; separation {est.separation:.2f}"
    return replace(est, radius_m=float(cal.radius_m_90), note=note)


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
