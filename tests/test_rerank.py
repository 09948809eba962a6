"""Expanded Reciprocal: the three fast entry points against the literal reference (tests/er_reference.py)."""

from __future__ import annotations

import numpy as np
import pytest
from er_reference import expanded_reciprocal_reference
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from model.rerank import (
    DatabaseGraph,
    build_database_graph,
    er_batch,
    er_single,
    expanded_reciprocal,
    knn_self,
)
from model.rerank.knn import l2_normalize, topk_exact_rows

TOL = 1e-5


def _clustered(rng: np.random.Generator, n: int, c: int, n_centres: int, noise: float) -> np.ndarray:
    centres = rng.normal(size=(n_centres, c))
    return (centres[rng.integers(0, n_centres, n)] + noise * rng.normal(size=(n, c))).astype(np.float32)


@st.composite
def er_case(draw):  # -> (query (Q, C), database (M, C), k)
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    q = draw(st.integers(1, 5))
    m = draw(st.integers(2, 22))
    c = draw(st.integers(2, 6))
    kind = draw(st.sampled_from(["random", "clustered", "duplicates"]))
    if kind == "random":
        x = rng.normal(size=(q + m, c)).astype(np.float32)
    else:
        x = _clustered(rng, q + m, c, draw(st.integers(1, 4)), 0.2)
    if kind == "duplicates":  # copies inside D, inside Q and across Q/D: exact ties everywhere
        src = rng.integers(0, q + m, size=(q + m) // 2)
        x[rng.integers(0, q + m, size=len(src))] = x[src]
    k = draw(st.integers(1, q + m + 1))  # includes k >= |S| - 1
    return x[:q], x[q:], k


SETTINGS = settings(max_examples=60, derandomize=True, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])


@SETTINGS
@given(er_case())
def test_entry1_matches_reference(case):
    q, d, k = case
    ref = expanded_reciprocal_reference(q, d, k)
    out = expanded_reciprocal(q, d, k, block=3)  # tiny blocks exercise the symmetric blocked kNN
    assert out.shape == ref.shape and out.dtype == np.float32
    np.testing.assert_allclose(out, ref, atol=TOL, rtol=0)


@SETTINGS
@given(er_case())
def test_entry2_batch_on_graph_matches_reference(case):
    q, d, k = case
    ref = expanded_reciprocal_reference(q, d, k)
    # default k precomputed, and a different k (recomputed from the graph prefix)
    for k_default in sorted({k, 1}):
        g = build_database_graph(d, k_max=k + 2, k_default=k_default, block=4)
        np.testing.assert_allclose(er_batch(g, d, q, k), ref, atol=TOL, rtol=0)


@SETTINGS
@given(er_case())
def test_entry3_single_query_matches_reference(case):
    q, d, k = case
    q1 = q[:1]
    ref = expanded_reciprocal_reference(q1, d, k)[0]
    g = build_database_graph(d, k_max=k + 1, k_default=k, block=5)
    short = np.arange(len(d))[::-1]
    np.testing.assert_allclose(er_single(g, d, q1[0], k, shortlist=short), ref[short], atol=TOL, rtol=0)


def test_entries_agree_clustered_mid_size(tmp_path):
    rng = np.random.default_rng(7)
    x = _clustered(rng, 190, 16, 8, 0.3)
    x[150:158] = x[100:108]  # duplicates inside D
    q, d = x[:30], x[30:]
    q[5] = d[17]  # a query equal to a database row
    k = 8
    ref = expanded_reciprocal_reference(q[:6], d, k)
    full = expanded_reciprocal(q, d, k, block=64)
    g = build_database_graph(d, k_max=16, k_default=k, block=64)
    g.save(tmp_path / "g")
    g2 = DatabaseGraph.load(tmp_path / "g")
    batch = er_batch(g2, d, q, k)
    np.testing.assert_allclose(batch, full, atol=TOL, rtol=0)
    for qi in range(6):  # S = {q} ∪ D for the single-query entry
        ref1 = expanded_reciprocal_reference(q[qi:qi + 1], d, k)[0]
        single = er_single(g2, d, q[qi], k, n_short=50)
        order = np.argsort(-(d / np.linalg.norm(d, axis=1, keepdims=True)) @ (q[qi] / np.linalg.norm(q[qi])),
                           kind="stable")[:50]
        np.testing.assert_allclose(single, ref1[order], atol=TOL, rtol=0)
    # Q = 6 batch: the reference with only those queries
    np.testing.assert_allclose(expanded_reciprocal(q[:6], d, k), ref, atol=TOL, rtol=0)


def test_empty_expanded_sets_and_q1():
    # k = 1 on spread points: most reciprocal sets are empty, d_final falls back to d'
    rng = np.random.default_rng(3)
    x = rng.normal(size=(9, 3)).astype(np.float32)
    ref = expanded_reciprocal_reference(x[:1], x[1:], 1)
    np.testing.assert_allclose(expanded_reciprocal(x[:1], x[1:], 1), ref, atol=TOL)


def test_knn_ties_lower_index_first():
    x = np.array([[1, 0], [1, 0], [0, 1], [1, 0], [0.6, 0.8]], np.float32)
    idx, sims = knn_self(x, 3, block=2)
    assert idx[0].tolist() == [1, 3, 4]
    assert idx[1].tolist() == [0, 3, 4]
    assert idx[3].tolist() == [0, 1, 4]
    assert sims.dtype == np.float32


def _knn_brute(f: np.ndarray, k: int) -> np.ndarray:
    s = (f @ f.T).astype(np.float32)
    np.fill_diagonal(s, -np.inf)
    return np.stack([np.lexsort((np.arange(len(f)), -r.astype(np.float64)))[:k] for r in s])


@settings(max_examples=40, derandomize=True, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(3, 160), st.integers(1, 40),
       st.sampled_from(["random", "sorted", "ties"]), st.sampled_from([4, 16, 64]))
@example(seed=1, n=129, k=5, kind="random", block=64)  # a 1-row last block: the dense fallback
def test_knn_self_thresholded_blocks_exact(seed, n, k, kind, block):
    # many blocks per row: the diagonal pass, threshold filtering, sparse merges and the dense
    # fallback all run; "sorted" puts similar rows next to each other, "ties" quantises values
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 4)).astype(np.float32)
    if kind == "sorted":
        x = x[np.argsort(np.arctan2(x[:, 1], x[:, 0]))]
    elif kind == "ties":
        x = np.round(x).astype(np.float32)
    k = min(k, n - 1)
    f = l2_normalize(x)
    idx, sims = knn_self(f, k, block=block)
    ref = _knn_brute(f, k)
    ref_s = np.take_along_axis((f @ f.T).astype(np.float32), ref, 1)
    # same similarity at every rank; same indices wherever the similarities are not tied
    np.testing.assert_allclose(sims, ref_s, atol=1e-6)
    if kind != "ties":
        assert (idx == ref).all()


def test_topk_exact_rows_blocks_equal_concatenation():
    rng = np.random.default_rng(5)
    a = np.round(rng.normal(size=(7, 5)), 1).astype(np.float32)
    b = np.round(rng.normal(size=(7, 40)), 1).astype(np.float32)  # rounding: ties across blocks
    ex = np.array([0, 3, 4, -1, 10, 44, 2])
    whole = topk_exact_rows(np.concatenate([a, b], 1), 6, exclude=ex)
    parts = topk_exact_rows([a, b], 6, exclude=ex)
    assert (whole[0] == parts[0]).all() and (whole[1] == parts[1]).all()


def test_graph_format_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    d = rng.normal(size=(40, 8)).astype(np.float32)
    g = build_database_graph(d, k_max=6, k_default=4)
    g.save(tmp_path)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == sorted(["graph.json", "neighbors.npy", "sims.npy", "dup_rep.npy", "recip.npy",
                            "e_indptr.npy", "e_indices.npy", "e_count.npy", "g.npy", "h.npy"])
    g2 = DatabaseGraph.load(tmp_path)
    assert g2.neighbors.dtype == np.int32 and g2.neighbors.shape == (40, 6)
    assert isinstance(g2.neighbors, np.memmap)
    np.testing.assert_array_equal(np.asarray(g2.neighbors), g.neighbors)
    with pytest.raises(ValueError):
        er_batch(g2, d, d[:2], 7)  # k above k_max


def test_input_validation():
    with pytest.raises(ValueError):
        expanded_reciprocal(np.zeros((2, 3), np.float32), np.zeros((4, 5), np.float32), 2)
    with pytest.raises(ValueError):
        expanded_reciprocal(np.ones((2, 3), np.float32), np.ones((4, 3), np.float32), 0)


def _at_offset(a: np.ndarray, offset: int) -> np.ndarray:
    """A copy of float32 ``a`` starting ``offset`` bytes past a 64-byte boundary."""
    buf = np.zeros(a.nbytes + 128, np.uint8)
    start = (-buf.ctypes.data) % 64 + offset
    out = np.frombuffer(buf[start:start + a.nbytes].data, np.float32).reshape(a.shape)
    out[...] = a
    return out


@pytest.mark.parametrize("shape", [(7, 1000, 33), (20, 49, 256), (69, 69, 256)])
def test_similarities_do_not_depend_on_memory_alignment(shape: tuple[int, int, int]) -> None:
    """The GEMMs of the re-rankers read torch-allocated copies: the same inputs placed anywhere give the same
    bits (raw MKL products on numpy memory need not; see model.rerank.knn.aligned)."""
    from model.rerank.knn import gemm_nt, knn_self
    from model.runtime import threads

    n_a, n_b, c = shape
    rng = np.random.default_rng(5)
    a, b = rng.standard_normal((n_a, c)).astype(np.float32), rng.standard_normal((n_b, c)).astype(np.float32)
    with threads(2):
        ref, (ref_i, ref_v) = gemm_nt(a, b), knn_self(b, 5)
        for offset in (4, 8, 12, 16, 32):
            aa, bb = _at_offset(a, offset), _at_offset(b, offset)
            assert aa.ctypes.data % 64 == offset % 64
            np.testing.assert_array_equal(gemm_nt(aa, bb), ref)
            i, v = knn_self(bb, 5)
            np.testing.assert_array_equal(i, ref_i)
            np.testing.assert_array_equal(v, ref_v)
