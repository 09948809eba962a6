"""Exact k-nearest-neighbour search over cosine similarity, with ties broken by the lower index.

Shared by Expanded Reciprocal (entries 1-3) and the baselines. Conventions:

- descriptors are L2-normalised (:func:`l2_normalize`); similarity ``s(i, j) = <f_i, f_j>``, distance
  ``d = 1 - s``; "nearest" means largest similarity, ties broken by the lower index;
- exact duplicates (bitwise-equal normalised rows) must get bitwise-equal similarities so that ties
  are real ties: similarities are computed between *unique* rows and gathered
  (:func:`unique_rows`), so a duplicate's column is a copy, not a second GEMM result.
"""

from __future__ import annotations

import numpy as np
import torch

_EPS = 1e-12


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


def topk_exact_rows(vals: np.ndarray, k: int, exclude: np.ndarray | None = None,
                    inplace: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Exact top-``k`` of each row of ``vals (B, N)`` by (similarity desc, column index asc).

    ``exclude (B,)``: a column per row to leave out (self), or ``None``; ``-1`` means none.
    ``inplace``: ``vals`` is float32 and may be overwritten (no copy).
    Returns ``(idx (B, k) int64, sims (B, k) float32)``; needs ``k <= N - 1`` when excluding.
    """
    if not (inplace and vals.dtype == np.float32 and vals.flags.c_contiguous):
        vals = np.array(vals, dtype=np.float32, copy=True)
    b, n = vals.shape
    if exclude is not None:
        rows = np.nonzero(exclude >= 0)[0]
        vals[rows, exclude[rows]] = -np.inf
    if k == 0 or b == 0:
        return np.zeros((b, k), np.int64), np.zeros((b, k), np.float32)
    t = min(k + 1, n)
    tv, ti = torch.topk(torch.from_numpy(vals), t, dim=1, largest=True, sorted=True)
    tv, ti = tv.numpy(), ti.numpy().astype(np.int64)
    order = sort_by_sim_then_index(tv, ti)
    ti = np.take_along_axis(ti, order, 1)
    tv = np.take_along_axis(tv, order, 1)
    out_i, out_v = ti[:, :k].copy(), tv[:, :k].copy()
    if t < n:
        # rows where the k-th value ties with the (k+1)-th: topk may have picked any of the tied
        # columns, so redo those rows with a full exact sort (rare: duplicates, genuine ties)
        bad = np.nonzero(tv[:, k - 1] <= tv[:, t - 1])[0]
        for r in bad:
            cols = np.arange(n)
            o = np.lexsort((cols, -vals[r].astype(np.float64)))[:k]
            out_i[r], out_v[r] = o, vals[r, o]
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
    s = (torch.from_numpy(np.ascontiguousarray(a_u, np.float32))
         @ torch.from_numpy(np.ascontiguousarray(b_u, np.float32)).T).numpy()
    if fa is not None and len(fa) != len(a):
        s = s[ia]
    if fb is not None and len(fb) != len(b):
        s = s[:, ib]
    return s


def knn_self(x: np.ndarray, k: int, block: int = 2048) -> tuple[np.ndarray, np.ndarray]:
    """Exact kNN of every row of ``x (N, C)`` (L2-normalised) among the other rows.

    Neighbours exclude the row itself (but include its duplicates), sorted by similarity
    descending then index ascending. ``k`` is clipped to ``N - 1``.
    Returns ``(idx (N, k') int64, sims (N, k') float32)`` with ``k' = min(k, N - 1)``.

    Blocked GEMM over the unique rows, each symmetric block computed once and used for both its
    rows and its columns (half of the ``U x U`` similarity), with a running top-``(k+2)`` per row
    merged block by block; memory ``O(block^2 + N k)``, never ``N x N``. Rows whose k-th neighbour
    ties with the boundary of the kept candidates are redone exactly over all columns.
    """
    x = np.ascontiguousarray(x, dtype=np.float32)
    n = len(x)
    k = max(0, min(int(k), n - 1))
    if k == 0:
        return np.zeros((n, 0), np.int64), np.zeros((n, 0), np.float32)
    first, inv = unique_rows(x)
    u = len(first)
    ux = torch.from_numpy(np.ascontiguousarray(x[first]))
    t = min(k + 2, u)
    starts = list(range(0, u, block))
    # running top-t per row over symmetric blocks: each block product is computed once and feeds
    # both its rows and (transposed) its columns; memory O(block^2 + U t)
    best_v = torch.full((u, t), -np.inf, dtype=torch.float32)
    best_i = torch.zeros((u, t), dtype=torch.int64)

    def merge(rs: slice, v: torch.Tensor, i: torch.Tensor) -> None:
        cv = torch.cat([best_v[rs], v], dim=1)
        ci = torch.cat([best_i[rs], i], dim=1)
        mv, mi = torch.topk(cv, t, dim=1)
        best_v[rs] = mv
        best_i[rs] = torch.gather(ci, 1, mi)

    for ai, a0 in enumerate(starts):
        ra = slice(a0, min(a0 + block, u))
        for b0 in starts[ai:]:
            rb = slice(b0, min(b0 + block, u))
            s = ux[ra] @ ux[rb].T
            v, i = torch.topk(s, min(t, s.shape[1]), dim=1)
            merge(ra, v, i + b0)
            if b0 != a0:
                v, i = torch.topk(s.T, min(t, s.shape[0]), dim=1)
                merge(rb, v, i + a0)
    bv, bi = best_v.numpy(), best_i.numpy()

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
