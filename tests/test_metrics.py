"""Recall@N, Recall@1% and mAP (model.metrics) on hand-checked cases and against scikit-learn."""

from __future__ import annotations

import numpy as np
import pytest

from model.metrics import (
    average_precision,
    first_hit_ranks,
    mean_average_precision,
    positives_within,
    ranking_from_distances,
    recall_at_n,
)


def test_positives_within_radius():
    q = np.array([[0.0, 0.0], [1000.0, 0.0]])
    d = np.array([[0.0, 99.9], [100.0, 0.0], [50.0, 50.0], [5000.0, 0.0]])
    pos = positives_within(q, d, radius=100.0)
    assert pos[0].tolist() == [0, 2]  # 100.0 exactly is not closer than 100
    assert pos[1].tolist() == []


def test_recall_hand_case():
    # 3 queries, M = 200 -> Recall@1% uses N = 2; query 2 has no positive and is skipped
    ranking = np.tile(np.arange(200), (3, 1))
    positives = [np.array([0]), np.array([2, 7]), np.array([], np.int64)]
    rec, r1p = recall_at_n(ranking, positives, n_max=5, n_database=200)
    np.testing.assert_allclose(rec, [0.5, 0.5, 1.0, 1.0, 1.0])
    assert r1p == 0.5
    assert first_hit_ranks(ranking, positives).tolist() == [1, 3, -1]


def test_recall_from_distances_and_truncated_ranking():
    d = np.array([[0.3, 0.1, 0.2, 0.9], [0.5, 0.5, 0.1, 0.0]], np.float32)
    pos = [np.array([0]), np.array([1])]
    rec, r1p = recall_at_n(d, pos, n_max=4)
    # query 0 ranks 1,2,0,3 -> first hit at 3; query 1 ranks 3,2,0,1 (tie 0.5: lower index first) -> 4
    np.testing.assert_allclose(rec, [0, 0, 0.5, 1.0])
    assert r1p == 0.0  # N = max(round(4/100), 1) = 1
    assert ranking_from_distances(d)[1].tolist() == [3, 2, 0, 1]
    rec2, _ = recall_at_n(ranking_from_distances(d, top=3), pos, n_max=3, n_database=4)
    np.testing.assert_allclose(rec2, [0, 0, 0.5])


def _ap_simple(scores: np.ndarray, rel: np.ndarray) -> float:
    """Independent AP: precision at each relevant item's position, averaged."""
    order = sorted(range(len(scores)), key=lambda i: -scores[i])
    hits, total = 0, 0.0
    for pos, i in enumerate(order, start=1):
        if rel[i]:
            hits += 1
            total += hits / pos
    return total / max(hits, 1)


def test_average_precision_hand_case():
    # relevant at ranks 1, 3, 4 -> (1/1 + 2/3 + 3/4) / 3
    assert average_precision(np.array([5, 1, 2, 3, 9]), np.array([5, 2, 3])) == pytest.approx((1 + 2 / 3 + 3 / 4) / 3)
    assert average_precision(np.array([0, 1]), np.array([], np.int64)) == 0.0


def test_map_matches_simple_and_sklearn():
    rng = np.random.default_rng(0)
    q, m = 12, 60
    dist = rng.random((q, m)).astype(np.float32)
    positives = [np.sort(rng.choice(m, size=int(rng.integers(0, 6)), replace=False)) for _ in range(q)]
    got = mean_average_precision(dist, positives)
    simple = [_ap_simple(-dist[i], np.isin(np.arange(m), p)) for i, p in enumerate(positives) if len(p)]
    assert got == pytest.approx(np.mean(simple), abs=1e-12)
    sklearn_metrics = pytest.importorskip("sklearn.metrics")  # optional cross-check
    sk = [sklearn_metrics.average_precision_score(np.isin(np.arange(m), p), -dist[i])
          for i, p in enumerate(positives) if len(p)]
    assert got == pytest.approx(np.mean(sk), abs=1e-12)
