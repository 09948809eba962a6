"""The hand-crafted Scan-Context-style baseline: shape, normalisation, rotation invariance, errors."""

from __future__ import annotations

import numpy as np
import pytest

from model.handcrafted import HandcraftedEmbedder
from model.network.octree_input import synthetic_submaps


def _rotate(p: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    q = p.copy()
    q[..., 0] = c * p[..., 0] - s * p[..., 1]
    q[..., 1] = s * p[..., 0] + c * p[..., 1]
    return np.clip(q, -1.0, 1.0)  # corners (r > 1) are ignored by the descriptor anyway


def test_shape_norm_and_determinism() -> None:
    emb = HandcraftedEmbedder()
    pts = synthetic_submaps(3, 2048, seed=0)
    d = emb.embed(pts)
    assert d.shape == (3, 256) and d.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=1e-5)
    np.testing.assert_array_equal(d, emb.embed(pts))
    assert emb.name == "scancontext" and len(emb.model_hash) == 64


@pytest.mark.parametrize("angle", [2 * np.pi * 5 / 32, 0.37, 2.9])
def test_rotation_invariant(angle: float) -> None:
    emb = HandcraftedEmbedder()
    pts = synthetic_submaps(3, 2048, seed=1)
    cos = (emb.embed(pts) * emb.embed(_rotate(pts, angle))).sum(1)
    assert (cos > 0.98).all(), cos


def test_distinguishes_places() -> None:
    emb = HandcraftedEmbedder()
    d = emb.embed(synthetic_submaps(4, 2048, seed=2))
    sim = d @ d.T
    assert (sim[~np.eye(4, dtype=bool)] < 0.97).all()

