"""Re-ranking baselines the paper compares ER with; same shapes as ER: ``(Q, C), (M, C) -> (Q, M)``.

All take raw descriptors (L2-normalised here), use cosine similarity ``s`` / distance ``1 - s``, and
return float32 distances (lower is better). Neighbour lists break ties by the lower index
(:mod:`model.rerank.knn`).

==================  ===========================================  ==============================
function            method                                       where it can run
==================  ===========================================  ==============================
:func:`k_reciprocal`  Zhong et al. 2017 (k1, k2, lambda)          evaluation only: needs every
                                                                 row of S's kNN, S-row maxima
                                                                 and Jaccard over all of S
:func:`alpha_qe`     alpha-QE, Radenovic et al. 2018 (k, alpha),   per request (top-k of the
                     optional DBA on the database side            query; DBA is offline on D)
:func:`dba`          database-side augmentation (k, alpha)        offline, once per database
:func:`superglobal`  SuperGlobal MDA + max-aggregation re-rank     per request on the top-M
                     (M=400, K=9, beta=0.15), Shao et al. 2023    shortlist (M x M GEMM)
:func:`ecn`          Expanded Cross Neighbourhood distance         evaluation only as written
                     (t, q), Sarfraz et al. 2018, on the           (kNN over S); per request it
                     original distance                            would need the db graph
==================  ===========================================  ==============================

Chebyshev graph re-ranking (Cheb-GR) is not implemented: it has no public reference
implementation and its paper does not pin it down precisely enough to test.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch

from .knn import aligned, gemm_nt, knn_self, l2_normalize, topk_exact_rows


def _prep(query: np.ndarray, database: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    q = np.asarray(query, np.float32)
    d = np.asarray(database, np.float32)
    if q.ndim == 1:
        q = q[None]
    if q.ndim != 2 or d.ndim != 2 or q.shape[1] != d.shape[1]:
        raise ValueError(f"query (Q, C) and database (M, C) expected, got {q.shape}, {d.shape}")
    return l2_normalize(q), l2_normalize(d)


def _lists_csr(lists: np.ndarray, n: int) -> sp.csr_matrix:
    rows = np.repeat(np.arange(len(lists)), lists.shape[1])
    m = sp.csr_matrix((np.ones(lists.size, np.float32), (rows, lists.ravel())), shape=(len(lists), n))
    m.sum_duplicates()
    m.data[:] = 1.0
    return m


# ---------------------------------------------------------------------------------------------
# k-reciprocal (Zhong et al. 2017)
# ---------------------------------------------------------------------------------------------
def k_reciprocal(query: np.ndarray, database: np.ndarray, k1: int = 20, k2: int = 6,
                 lambda_value: float = 0.3, block: int = 2048) -> np.ndarray:
    """k-reciprocal encoding re-ranking. ``(Q, C), (M, C) -> (Q, M) float32``.

    Same definition as the widely used ``re_ranking(q_g, q_q, g_g, k1, k2, lambda_value)`` fed with
    cosine distances: the distance is squared and divided by its row maximum over S; ranks include
    the row itself first; expansion by the ``round(k1/2)``-reciprocal sets that overlap more than
    2/3; Gaussian-weighted sparse vectors ``V``; query expansion over the ``k2`` first ranks; Jaccard
    distance ``1 - Σmin/(2 - Σmin)`` mixed with ``lambda_value`` of the original distance.
    Sparse throughout (memory ``O(|S| (k1² + C))``, no ``|S| x |S|`` matrix).
    """
    fq, fd = _prep(query, database)
    f = np.concatenate([fq, fd], 0)
    n, nq = len(f), len(fq)
    kmax = max(k1, k2, 1)
    nb, _ = knn_self(f, kmax, block=block)
    ranks = np.concatenate([np.arange(n)[:, None], nb], 1)  # self first, as argsort of d (d(i,i)=0)
    # row maxima of d^2 over S, blocked (never S x S)
    tf = aligned(f)
    smin = np.empty(n, np.float32)
    for a0 in range(0, n, block):
        smin[a0:a0 + block] = (tf[a0:a0 + block] @ tf.T).min(1).values.numpy()
    rowmax = np.maximum((1.0 - smin.astype(np.float64)) ** 2, 1e-30)

    def recip(width: int) -> sp.csr_matrix:
        lst = _lists_csr(ranks[:, :width + 1], n)
        r = lst.multiply(lst.T).tocsr()
        r.sort_indices()
        return r

    r1 = recip(k1)
    kh = int(np.around(k1 / 2.0))
    rh = recip(kh)
    size_h = np.diff(rh.indptr)
    overlap = r1.multiply(r1 @ rh.T).tocsr()  # (i, c): |R1(i) ∩ Rh(c)| for c in R1(i)
    overlap.sort_indices()
    cols = overlap.indices
    acc = overlap.copy()
    acc.data = (overlap.data > (2.0 / 3.0) * size_h[cols]).astype(np.float32)
    acc.eliminate_zeros()
    exp_set = (r1 + acc @ rh).tocsr()
    exp_set.data[:] = 1.0
    exp_set.sort_indices()
    # Gaussian weights on the original (squared, row-normalised) distance
    rows = np.repeat(np.arange(n), np.diff(exp_set.indptr))
    cidx = exp_set.indices
    d = np.empty(len(cidx), np.float64)
    for a0 in range(0, len(cidx), 1 << 20):
        r_, c_ = rows[a0:a0 + (1 << 20)], cidx[a0:a0 + (1 << 20)]
        d[a0:a0 + (1 << 20)] = 1.0 - np.einsum("ij,ij->i", f[r_], f[c_], dtype=np.float64)
    d = np.maximum(d, 0.0)
    orig = (d ** 2 / rowmax[rows]).astype(np.float32)
    w = np.exp(-orig.astype(np.float64))
    wsum = np.bincount(rows, weights=w, minlength=n)
    v = sp.csr_matrix(((w / wsum[rows]).astype(np.float32), cidx, exp_set.indptr), shape=(n, n))
    if k2 != 1:
        p = _lists_csr(ranks[:, :k2], n)
        p = sp.csr_matrix((np.full(p.nnz, 1.0 / k2, np.float32), p.indices, p.indptr), shape=(n, n))
        v = (p @ v).tocsr()
    v.sort_indices()
    vc = v.tocsc()
    jac = np.empty((nq, n - nq), np.float32)
    for i in range(nq):
        lo, hi = v.indptr[i], v.indptr[i + 1]
        ls, a = v.indices[lo:hi], v.data[lo:hi]
        segs = [np.arange(vc.indptr[l_], vc.indptr[l_ + 1]) for l_ in ls]
        if segs:
            pos = np.concatenate(segs)
            lens = np.diff(vc.indptr)[ls]
            mins = np.minimum(vc.data[pos], np.repeat(a, lens))
            tm = np.bincount(vc.indices[pos], weights=mins, minlength=n)[nq:]
        else:
            tm = np.zeros(n - nq)
        jac[i] = 1.0 - tm / (2.0 - tm)
    dqd = np.maximum(1.0 - gemm_nt(fq, fd).astype(np.float64), 0.0)
    orig_qd = dqd ** 2 / rowmax[:nq, None]
    return (jac * (1.0 - lambda_value) + orig_qd * lambda_value).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# alpha-QE and DBA (Radenovic et al. 2018)
# ---------------------------------------------------------------------------------------------
def _weighted_expand(f: np.ndarray, nbr: np.ndarray, sims: np.ndarray, alpha: float) -> np.ndarray:
    """``normalise(f_i + Σ_j max(s_ij, 0)^alpha f_j)`` over the neighbour lists ``nbr (N, k)``."""
    w = np.maximum(sims.astype(np.float64), 0.0) ** alpha
    out = f.astype(np.float64) + np.einsum("nk,nkc->nc", w, _gather(f, nbr))
    return l2_normalize(out)


def _gather(f: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """``f[idx]`` as float64: ``(N, C), (A, k) -> (A, k, C)``."""
    return f[idx].astype(np.float64)


def dba(database: np.ndarray, k: int = 2, alpha: float = 3.0) -> np.ndarray:
    """Database-side augmentation: each row -> ``normalise(f_m + Σ_{j∈N_D(m,k)} s^alpha f_j)``.

    ``database (M, C) -> (M, C) float32``; ``N_D`` the k nearest other database rows.
    """
    fd = l2_normalize(database)
    nb, s = knn_self(fd, k)
    return _weighted_expand(fd, nb, s, alpha)


def alpha_qe(query: np.ndarray, database: np.ndarray, k: int = 2, alpha: float = 3.0,
             use_dba: bool = False) -> np.ndarray:
    """alpha-weighted query expansion. ``(Q, C), (M, C) -> (Q, M) float32`` distances.

    ``q' = normalise(f_q + Σ_{i ≤ k} max(s(q, d_i), 0)^alpha f_{d_i})`` over the query's ``k`` nearest
    database rows; distance ``1 - <q', d>``. With ``use_dba`` the database is first replaced by
    :func:`dba` (same ``k``, ``alpha``) and the query expands over the augmented rows.
    """
    fq, fd = _prep(query, database)
    if use_dba:
        fd = dba(fd, k, alpha)
    s = gemm_nt(fq, fd)
    kk = min(k, len(fd))
    nb, sv = topk_exact_rows(s, kk)
    w = np.maximum(sv.astype(np.float64), 0.0) ** alpha
    qe = l2_normalize(fq.astype(np.float64) + np.einsum("nk,nkc->nc", w, _gather(fd, nb)))
    return (1.0 - gemm_nt(qe, fd)).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# SuperGlobal (Shao et al. 2023)
# ---------------------------------------------------------------------------------------------
def superglobal(query: np.ndarray, database: np.ndarray, m: int = 400, k: int = 9,
                beta: float = 0.15, batch: int = 16) -> np.ndarray:
    """SuperGlobal re-ranking: top-M descriptor augmentation + max-descriptor aggregation.

    For each query: its top-``m`` database rows by cosine; each candidate ``x`` becomes
    ``x' = (x + beta Σ s(x, y) y) / (1 + beta Σ s(x, y))`` over its ``k`` nearest other candidates
    (its ``k + 1`` nearest including itself, self weight 1); ``s1 = <q, x'>``; the ``k + 1`` best
    ``x'`` by ``s1`` are max-pooled element-wise into ``q*``; score ``(s1 + <q*, x'>) / 2``.
    Returns ``(Q, M) float32`` distances ``1 - score`` on the shortlist and, for the rows outside it,
    ``OFFSET + initial distance`` (they keep their initial order after every shortlisted row).
    """
    fq, fd = _prep(query, database)
    mm = min(m, len(fd))
    kk = min(k + 1, mm)
    s = gemm_nt(fq, fd)
    top, _ = topk_exact_rows(s, mm)
    offset = 4.0 + np.sqrt(kk)
    out = (offset + 1.0 - s).astype(np.float32)
    tfd = aligned(fd)
    tfq = aligned(fq)
    for b0 in range(0, len(fq), batch):
        tb = torch.from_numpy(top[b0:b0 + batch])
        x = tfd[tb]  # (B, mm, C)
        ie = x @ x.transpose(1, 2)  # (B, mm, mm)
        val, nb = torch.topk(ie, kk, dim=2)  # self first (similarity 1) up to ties
        val = val.clone()
        val[:, :, 1:] *= beta
        val[:, :, 0] = 1.0
        bidx = torch.arange(len(tb))[:, None, None]
        xd = (val.unsqueeze(-1) * x[bidx, nb]).sum(2) / val.sum(2, keepdim=True)  # (B, mm, C)
        tq = tfq[b0:b0 + batch]
        s1 = torch.einsum("bmc,bc->bm", xd, tq)
        _, o = torch.sort(s1, dim=1, descending=True, stable=True)
        qstar = torch.gather(xd, 1, o[:, :kk, None].expand(-1, -1, xd.shape[-1])).max(1).values
        score = (s1 + torch.einsum("bmc,bc->bm", xd, qstar)) / 2.0
        rows = np.arange(b0, b0 + len(tb))[:, None]
        out[rows, top[b0:b0 + batch]] = (1.0 - score).numpy().astype(np.float32)
    return out


# ---------------------------------------------------------------------------------------------
# ECN (Sarfraz et al. 2018)
# ---------------------------------------------------------------------------------------------
def ecn(query: np.ndarray, database: np.ndarray, t: int = 3, q: int = 8, block: int = 2048) -> np.ndarray:
    """Expanded Cross Neighbourhood distance on the original (cosine) distance.

    ``N(p)`` = the ``t`` nearest of ``p`` in S (self excluded) followed by the ``q`` nearest of each
    of them (a multiset of ``t + t q`` rows; may contain ``p``). Then
    ``d_ECN(p, g) = 1/(2|N|) [Σ_{x ∈ N(p)} d(x, g) + Σ_{y ∈ N(g)} d(p, y)]``.
    ``(Q, C), (M, C) -> (Q, M) float32``. (The rank-list base distance of the paper is not
    implemented.)
    """
    fq, fd = _prep(query, database)
    f = np.concatenate([fq, fd], 0)
    n, nq = len(f), len(fq)
    nb, _ = knn_self(f, max(t, q), block=block)
    first = nb[:, :t]
    second = nb[first][:, :, :q].reshape(n, -1)
    expn = np.concatenate([first, second], 1)  # (n, t + t q)
    size = expn.shape[1]
    cnt = sp.csr_matrix((np.ones(expn.size), (np.repeat(np.arange(n), size), expn.ravel())), shape=(n, n))
    sumf = np.asarray(cnt @ f.astype(np.float64))  # Σ_{x∈N(i)} f_x with multiplicity, (n, C)
    # Σ_x d(x, g) = |N| - <Σ_x f_x, f_g>
    term1 = size - gemm_nt(sumf[:nq], fd)
    term2 = size - gemm_nt(fq, sumf[nq:])
    return ((term1 + term2) / (2.0 * size)).astype(np.float32)
