"""Re-ranking baselines: k-reciprocal against torchreid 0.2.5's re_ranking, the others on hand-checked cases."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from model.rerank.baselines import alpha_qe, dba, ecn, k_reciprocal, superglobal

TORCHREID_RERANK = Path(__file__).resolve().parents[1] / ".cache" / "third_party" / "torchreid_rerank.py"


def _torchreid_re_ranking():
    if not TORCHREID_RERANK.is_file():
        pytest.fail(f"{TORCHREID_RERANK} missing: run `python tools/fetch_test_data.py` (make test does); "
                    "it extracts torchreid 0.2.5's torchreid/reid/utils/rerank.py")
    spec = importlib.util.spec_from_file_location("_torchreid_rerank", TORCHREID_RERANK)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.re_ranking


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=1, keepdims=True)


@pytest.mark.parametrize("seed", range(6))
def test_k_reciprocal_matches_torchreid(seed):
    re_ranking = _torchreid_re_ranking()
    rng = np.random.default_rng(seed)
    q, m = int(rng.integers(1, 8)), int(rng.integers(15, 45))
    k1, k2 = int(rng.integers(2, 9)), int(rng.integers(1, 5))
    x = rng.normal(size=(q + m, 8)).astype(np.float32)
    f = _unit(x.astype(np.float64))
    dist = np.maximum(1.0 - f @ f.T, 0.0)
    np.fill_diagonal(dist, 0.0)
    want = re_ranking(dist[:q, q:], dist[:q, :q], dist[q:, q:], k1=k1, k2=k2, lambda_value=0.3)
    got = k_reciprocal(x[:q], x[q:], k1=k1, k2=k2, lambda_value=0.3, block=7)
    assert got.shape == (q, m) and got.dtype == np.float32
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_alpha_qe_hand_case():
    # query e1; db rows at 0, 60, 90 degrees; k=1, alpha=1: q' = normalise(e1 + 1 * e1) = e1
    q = np.array([[1.0, 0.0]], np.float32)
    d = np.array([[1.0, 0.0], [0.5, np.sqrt(3) / 2], [0.0, 1.0]], np.float32)
    out = alpha_qe(q, d, k=1, alpha=1.0)
    np.testing.assert_allclose(out[0], [0.0, 0.5, 1.0], atol=1e-6)
    # k=2, alpha=1: q' ∝ e1 + 1*e1 + 0.5*(0.5, .866) = (2.25, 0.433)
    qp = np.array([2.25, np.sqrt(3) / 4])
    qp /= np.linalg.norm(qp)
    np.testing.assert_allclose(alpha_qe(q, d, k=2, alpha=1.0)[0], 1 - d @ qp, atol=1e-6)
    # alpha=3 weights the 60-degree neighbour by 0.5^3
    qp = np.array([2.0 + 0.125 * 0.5, 0.125 * np.sqrt(3) / 2])
    qp /= np.linalg.norm(qp)
    np.testing.assert_allclose(alpha_qe(q, d, k=2, alpha=3.0)[0], 1 - d @ qp, atol=1e-6)


def test_dba_hand_case():
    d = np.array([[1.0, 0.0], [0.0, 1.0], [0.6, 0.8]], np.float32)
    out = dba(d, k=1, alpha=1.0)
    # row 0's nearest other is row 2 (s=0.6): (1,0) + 0.6*(0.6,0.8) = (1.36, 0.48)
    want0 = np.array([1.36, 0.48]) / np.linalg.norm([1.36, 0.48])
    np.testing.assert_allclose(out[0], want0, atol=1e-6)
    # row 1's nearest is row 2 (s=0.8): (0,1) + 0.8*(0.6,0.8)
    v = np.array([0.48, 1.64])
    np.testing.assert_allclose(out[1], v / np.linalg.norm(v), atol=1e-6)
    assert alpha_qe(d[:1], d, k=1, use_dba=True).shape == (1, 3)


def test_superglobal_hand_case():
    # 1-d features make every step checkable by hand: all descriptors are +1 or -1
    q = np.array([[1.0]], np.float32)
    d = np.array([[1.0], [-1.0], [1.0]], np.float32)
    out = superglobal(q, d, m=3, k=1, beta=0.5)
    # candidates by s: rows 0, 2 (s=1), then 1 (s=-1). Each candidate's k+1=2 nearest among the
    # candidates incl. itself: 0 -> (0, 2), 2 -> (0, 2) [self first by value tie -> lower index is 0]
    # x'_0 = (1*1 + 0.5*1*1)/(1.5) = 1; x'_2 = 1; row 1: nearest = itself (s=1) and row 0 (s=-1):
    # x'_1 = (1*(-1) + 0.5*(-1)*1)/(1 + 0.5*(-1)) = (-1.5)/0.5 = -3
    # s1 = (1, -3, 1); q* = max over the 2 best (rows 0, 2) = 1; score = (s1 + x') / 2 = (1, -3, 1)
    np.testing.assert_allclose(out[0], [0.0, 4.0, 0.0], atol=1e-6)
    # rows outside the top-m keep their initial order after every shortlisted row
    d2 = np.array([[0.0, 1.0], [1.0, 0.1], [1.0, 0.0], [-1.0, 0.2]], np.float32)
    out2 = superglobal(np.array([[1.0, 0.0]], np.float32), d2, m=1, k=0)
    assert out2[0, 2] < out2[0, 1] < out2[0, 0] < out2[0, 3]  # row 2 shortlisted, rest by cosine


def test_superglobal_shortlist_order_2d():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(3, 6)).astype(np.float32)
    d = rng.normal(size=(50, 6)).astype(np.float32)
    out = superglobal(q, d, m=10, k=3)
    s = _unit(q) @ _unit(d).T
    for i in range(3):
        top = np.argsort(-s[i], kind="stable")[:10]
        rest = np.setdiff1d(np.arange(50), top)
        assert out[i, top].max() < out[i, rest].min()
        np.testing.assert_array_equal(rest[np.argsort(out[i, rest], kind="stable")],
                                      rest[np.argsort(-s[i, rest], kind="stable")])


def test_ecn_hand_case():
    # 1-d angles on the unit circle; S = [q, d0, d1, d2]
    ang = np.array([0.0, 0.1, 0.5, 1.5])
    x = np.stack([np.cos(ang), np.sin(ang)], 1).astype(np.float32)
    t, qq = 1, 1
    out = ecn(x[:1], x[1:], t=t, q=qq)
    dist = 1 - np.cos(ang[:, None] - ang[None, :])
    # nearest of each (self excluded): q->d0(1), d0->q(0), d1->d0(1), d2->d1(2)
    nn1 = {0: 1, 1: 0, 2: 1, 3: 2}
    n_set = {i: [nn1[i], nn1[nn1[i]]] for i in range(4)}
    want = [(sum(dist[x_, g] for x_ in n_set[0]) + sum(dist[0, y] for y in n_set[g])) / 4 for g in (1, 2, 3)]
    np.testing.assert_allclose(out[0], want, atol=1e-6)


def test_baseline_shapes():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(4, 5)).astype(np.float32)
    d = rng.normal(size=(30, 5)).astype(np.float32)
    for fn in (lambda: k_reciprocal(q, d, 5, 3), lambda: alpha_qe(q, d), lambda: superglobal(q, d),
               lambda: ecn(q, d)):
        out = fn()
        assert out.shape == (4, 30) and out.dtype == np.float32 and np.isfinite(out).all()
