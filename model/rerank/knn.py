"""Exact k-nearest-neighbour search over cosine similarity, with ties broken by the lower index.

Shared by Expanded Reciprocal (entries 1-3) and the baselines. Conventions:

- descriptors are L2-normalised (:func:`l2_normalize`); similarity ``s(i, j) = <f_i, f_j>``, distance
  ``d = 1 - s``; "nearest" means largest similarity, ties broken by the lower index;
- exact duplicates (bitwise-equal normalised rows) must get bitwise-equal similarities so that ties
  are real ties: similarities are computed between *unique* rows and gathered
  (:func:`unique_rows`), so a duplicate's column is a copy, not a second GEMM result;
- every GEMM reads its inputs from memory torch allocated (:func:`aligned`), so the last bits of a
  similarity, and with them the order of near-ties, do not depend on where the heap put an array.
"""

from __future__ import annotations

import numpy as np
import torch

_EPS = 1e-12


def aligned(a: np.ndarray) -> torch.Tensor:
    """``a`` copied into a float32 C-contiguous tensor of torch's own (64-byte aligned) memory.

    MKL, torch's BLAS, documents bitwise-reproducible GEMM results only for inputs aligned to 16, 32 or 64
    bytes (SSE, AVX2, AVX-512 machines); numpy's arrays are 16-byte aligned, so on an AVX-512 machine the same
    product could round differently from one process to the next (on this project's 2-core AMD EPYC machine an
    offset of 4 bytes changes the bits of a ``(7, 33) x (33, 1000)`` product on 2 threads).
    """
    out = torch.empty(np.shape(a), dtype=torch.float32)
    out.numpy()[...] = a
    return out


def gemm_nt(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a (A, C) x b (B, C) -> (A, B) float32`` products ``a @ b.T`` of :func:`aligned` copies."""
    return (aligned(a) @ aligned(b).T).numpy()


def l2_normalize(x: np.ndarray) -> np.ndarray:
    """Row-wise L2 normalisation. ``x (N, C)`` -> ``(N, C) float32``; zero rows stay zero."""
    x = np.asarray(x, dtype=np.float32)
    if x.ndim != 2:
        raise ValueError(f"expected a (N, C) array, got shape {x.shape}")
    n = np.sqrt(np.einsum("ij,ij->i", x, x, dtype=np.float64))
    return (x / np.maximum(n, _EPS)[:, None]).astype(np.float32)


def unique_rows(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Group bitwise-equal rows. ``x (N, C)`` -> ``(first (U,) int64, inverse (N,) int64)``.

    ``first[u]`` is the lowest row index of group ``u`` (groups ordered by that index) and
    ``x[first[inverse]] == x`` bitwise.
    """
    x = np.ascontiguousarray(x)
    if len(x) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    keys = x.view(np.dtype((np.void, x.dtype.itemsize * x.shape[1]))).ravel()
    _, first, inv = np.unique(keys, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return first[order].astype(np.int64), rank[inv.ravel()].astype(np.int64)


def sort_by_sim_then_index(vals: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Row-wise order of ``(B, T)`` candidates by descending similarity then ascending index."""
    return np.lexsort((idx, -vals.astype(np.float64)), axis=-1)


def topk_exact_rows(vals: np.ndarray | list[np.ndarray], k: int, exclude: np.ndarray | None = None,
                    inplace: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Exact top-``k`` of each row of ``vals (B, N)`` by (similarity desc, column index asc).

    ``vals`` may also be a list of column blocks ``[(B, N_0), (B, N_1), ...]`` standing for their
    concatenation along columns (never materialised; column ``j`` of block ``b`` is
    ``N_0 + ... + N_{b-1} + j``). ``exclude (B,)``: a column per row to leave out (self), or
    ``None``; ``-1`` means none. ``inplace``: the blocks are float32 and may be overwritten.
    Returns ``(idx (B, k) int64, sims (B, k) float32)``; needs ``k <= N - 1`` when excluding.

    Each block gives its top-``(k+1)`` candidates; rows whose k-th value ties with a truncated
    block's boundary (where ``torch.topk`` may have picked any of the tied columns) are redone by
    an exact sort over the whole row (rare: duplicates, genuine ties).
    """
    blocks = [vals] if isinstance(vals, np.ndarray) else list(vals)
    blocks = [v if (inplace and v.dtype == np.float32 and v.flags.c_contiguous)
              else np.array(v, dtype=np.float32, copy=True) for v in blocks]
    b = blocks[0].shape[0]
    offsets = np.cumsum([0] + [v.shape[1] for v in blocks])
    if exclude is not None:
        for v, o0, o1 in zip(blocks, offsets[:-1], offsets[1:], strict=True):
            rows = np.nonzero((exclude >= o0) & (exclude < o1))[0]
            v[rows, exclude[rows] - o0] = -np.inf
    if k == 0 or b == 0:
        return np.zeros((b, k), np.int64), np.zeros((b, k), np.float32)
    cand_v, cand_i, bounds = [], [], []
    for v, o0 in zip(blocks, offsets[:-1], strict=True):
        t = min(k + 1, v.shape[1])
        if t == 0:
            continue
        tv, ti = torch.topk(torch.from_numpy(v), t, dim=1, largest=True, sorted=True)
        cand_v.append(tv.numpy())
        cand_i.append(ti.numpy().astype(np.int64) + o0)
        if t < v.shape[1]:
            bounds.append(cand_v[-1][:, -1])
    cv = np.concatenate(cand_v, 1)
    ci = np.concatenate(cand_i, 1)
    order = sort_by_sim_then_index(cv, ci)[:, :k]
    out_i = np.take_along_axis(ci, order, 1)
    out_v = np.take_along_axis(cv, order, 1)
    if bounds:
        bad = np.nonzero(out_v[:, k - 1] <= np.max(bounds, axis=0))[0]
        for r in bad:
            row = np.concatenate([v[r] for v in blocks])
            o = np.lexsort((np.arange(len(row)), -row.astype(np.float64)))[:k]
            out_i[r], out_v[r] = o, row[o]
    return out_i, out_v


def sims_dedup(a: np.ndarray, b: np.ndarray, dedup_a: bool = True, dedup_b: bool = True) -> np.ndarray:
    """Similarities ``a (A, C) x b (B, C) -> (A, B) float32``, bitwise equal for duplicate rows.

    With ``dedup_a``/``dedup_b`` the product is computed on the unique rows of that side and
    gathered, so bitwise-equal rows give bitwise-equal rows/columns of the result.
    """
    if dedup_a:
        fa, ia = unique_rows(a)
        a_u = a[fa] if len(fa) != len(a) else a
    else:
        fa, ia, a_u = None, None, a
    if dedup_b:
        fb, ib = unique_rows(b)
        b_u = b[fb] if len(fb) != len(b) else b
    else:
        fb, ib, b_u = None, None, b
    s = gemm_nt(a_u, b_u)
    if fa is not None and len(fa) != len(a):
        s = s[ia]
    if fb is not None and len(fb) != len(b):
        s = s[:, ib]
    return s


class _RunningTopK:
    """Per-row running top-``t`` candidate columns by similarity, fed block by block.

    ``values (R, t) float32`` descending (``-inf`` until ``t`` candidates were seen) and
    ``indices (R, t) int64``. Among equal similarities the kept ones are arbitrary: the caller
    detects ties at the boundary. Every column dropped (filtered out or merged away) has a
    similarity at most the row's final ``values[:, -1]``.
    """

    def __init__(self, n_rows: int, t: int) -> None:
        self.t = t
        self.values = torch.full((n_rows, t), -np.inf, dtype=torch.float32)
        self.indices = torch.zeros((n_rows, t), dtype=torch.int64)

    def merge_dense(self, rows: slice | torch.Tensor, v: torch.Tensor, i: torch.Tensor) -> None:
        """Merge ``v, i (len(rows), T)`` candidate similarities/columns into ``rows``."""
        cv = torch.cat([self.values[rows], v], dim=1)
        ci = torch.cat([self.indices[rows], i], dim=1)
        mv, mi = torch.topk(cv, self.t, dim=1)
        self.values[rows] = mv
        self.indices[rows] = torch.gather(ci, 1, mi)

    def merge_sparse(self, rows: torch.Tensor, cols: torch.Tensor, vals: torch.Tensor) -> None:
        """Merge candidate triples ``(rows, cols, vals) (P,)`` (each (row, col) at most once)."""
        t = self.t
        aff, grp = torch.unique(rows, return_inverse=True)  # affected rows, sorted
        na = len(aff)
        g = torch.cat([torch.arange(na).repeat_interleave(t), grp])
        v = torch.cat([self.values[aff].reshape(-1), vals])
        i = torch.cat([self.indices[aff].reshape(-1), cols])
        o = torch.argsort(v, descending=True, stable=True)
        o = o[torch.argsort(g[o], stable=True)]  # grouped by row, similarity descending within
        g, v, i = g[o], v[o], i[o]
        counts = torch.bincount(g, minlength=na)
        rank = torch.arange(len(g)) - (torch.cumsum(counts, 0) - counts)[g]
        keep = rank < t
        nv = torch.empty((na, t), dtype=torch.float32)
        ni = torch.empty((na, t), dtype=torch.int64)
        nv[g[keep], rank[keep]] = v[keep]
        ni[g[keep], rank[keep]] = i[keep]
        self.values[aff] = nv
        self.indices[aff] = ni

    def offer(self, rows: slice, s: torch.Tensor, col_offset: int) -> None:
        """Offer block ``s (len(rows), B)`` (columns ``col_offset + arange(B)``) to ``rows``.

        Only entries reaching their row's current ``t``-th similarity can enter, so the rows
        whose maximum is below it are skipped and the rest are compacted to those entries.
        """
        thr = self.values[rows, -1]
        hit = torch.nonzero(s.amax(dim=1) >= thr).squeeze(1)
        if len(hit) == 0:
            return
        sub = s[hit]
        ri, ci = torch.nonzero(sub >= thr[hit, None], as_tuple=True)
        if len(ri) > 4 * self.t * len(hit):  # thresholds too loose here: a plain top-t is cheaper
            v, i = torch.topk(sub, min(self.t, sub.shape[1]), dim=1)
            self.merge_dense(hit + rows.start, v, i + col_offset)
            return
        self.merge_sparse(hit[ri] + rows.start, ci + col_offset, sub[ri, ci])


def knn_self(x: np.ndarray, k: int, block: int = 2048) -> tuple[np.ndarray, np.ndarray]:
    """Exact kNN of every row of ``x (N, C)`` (L2-normalised) among the other rows.

    Neighbours exclude the row itself (but include its duplicates), sorted by similarity
    descending then index ascending. ``k`` is clipped to ``N - 1``.
    Returns ``(idx (N, k') int64, sims (N, k') float32)`` with ``k' = min(k, N - 1)``.

    Blocked GEMM over the unique rows, each symmetric block computed once and used for both its
    rows and its columns (half of the ``U x U`` similarity), with a running top-``(k+2)`` per row;
    memory ``O(block^2 + N k)``, never ``N x N``. The diagonal blocks go first (with a full top-k
    each), so every row starts with a threshold, its running ``(k+2)``-th similarity; later blocks
    only pass on the entries that reach their row's threshold (:class:`_RunningTopK`), which is
    what makes selection cheap. Rows whose k-th neighbour ties with the boundary of the kept
    candidates are redone exactly over all columns.
    """
    x = np.ascontiguousarray(x, dtype=np.float32)
    n = len(x)
    k = max(0, min(int(k), n - 1))
    if k == 0:
        return np.zeros((n, 0), np.int64), np.zeros((n, 0), np.float32)
    first, inv = unique_rows(x)
    u = len(first)
    ux = aligned(x[first])
    t = min(k + 2, u)
    starts = list(range(0, u, block))
    top = _RunningTopK(u, t)
    for a0 in starts:  # diagonal blocks: a full top-t per row sets the first thresholds
        ra = slice(a0, min(a0 + block, u))
        s = ux[ra] @ ux[ra].T
        v, i = torch.topk(s, min(t, s.shape[1]), dim=1)
        top.merge_dense(ra, v, i + a0)
    for ai, a0 in enumerate(starts):
        ra = slice(a0, min(a0 + block, u))
        for b0 in starts[ai + 1:]:
            rb = slice(b0, min(b0 + block, u))
            s = ux[ra] @ ux[rb].T
            top.offer(ra, s, b0)
            top.offer(rb, s.T, a0)
    bv, bi = top.values.numpy(), top.indices.numpy()

    out_i = np.empty((n, k), np.int64)
    out_v = np.empty((n, k), np.float32)
    if u == n:  # no duplicates: vectorised candidate ordering
        order = sort_by_sim_then_index(bv, bi)
        ci = np.take_along_axis(bi, order, 1)
        cv = np.take_along_axis(bv, order, 1)
        is_self = ci == np.arange(n)[:, None]
        o2 = np.argsort(is_self, axis=1, kind="stable")
        ci = np.take_along_axis(ci, o2, 1)[:, :k]
        cv = np.take_along_axis(cv, o2, 1)[:, :k]
        out_i[:], out_v[:] = ci, cv
        bad = np.nonzero(cv[:, k - 1] <= bv.min(axis=1))[0] if t < u else np.zeros(0, np.int64)
        check_rows = bad
    else:
        members: list[np.ndarray] = [np.zeros(0, np.int64)] * u
        order_inv = np.argsort(inv, kind="stable")
        bounds = np.searchsorted(inv[order_inv], np.arange(u + 1))
        members = [order_inv[bounds[g]:bounds[g + 1]] for g in range(u)]
        bad_l = []
        for r in range(n):
            g = inv[r]
            cols = np.concatenate([members[c] for c in bi[g]])
            vals = np.concatenate([np.full(len(members[c]), bv[g, j], np.float32) for j, c in enumerate(bi[g])])
            keep = cols != r
            cols, vals = cols[keep], vals[keep]
            o = np.lexsort((cols, -vals.astype(np.float64)))[:k]
            out_i[r], out_v[r] = cols[o], vals[o]
            if t < u and vals[o[-1]] <= bv[g].min():
                bad_l.append(r)
        check_rows = np.asarray(bad_l, np.int64)
    for r in check_rows:  # boundary ties: redo the row exactly over all columns
        row = (ux[inv[r]] @ ux.T).numpy()[inv]
        row[r] = -np.inf
        o = np.lexsort((np.arange(n), -row.astype(np.float64)))[:k]
        out_i[r], out_v[r] = o, row[o]
    return out_i, out_v
