"""Expanded Reciprocal (ER) re-ranking (paper Section 3.3, Algorithm 1), three exact entry points.

Notation (``S = Q ∪ D``, queries first, so query ``q`` is row ``q`` of S and database row ``m`` is
row ``Q + m``): descriptors are L2-normalised (``f``); ``d(i, j) = 1 - <f_i, f_j>``;
``N(i, k)`` the k nearest of ``i`` in S without ``i`` (ties: lower index); ``R(i) = {j ∈ N(i, k) :
i ∈ N(j, k)}``; ``E(i) = R(i) ∪ ⋃_{j ∈ R(i)} R(j)``; ``f'(i)`` the mean of ``f`` over ``E(i)``
(``f(i)`` when empty); ``g = f' / |f'|``; and

    d_final(q, m) = [Σ_{x ∈ E(q)} d'(x, m) + Σ_{y ∈ E(m)} d'(q, y)] / (|E(q)| + |E(m)|)
                  = [|E(q)| + |E(m)| - <H(q), g(m)> - <g(q), H(m)>] / (|E(q)| + |E(m)|),

with ``H(i) = Σ_{x ∈ E(i)} g(x)``; when ``|E(q)| + |E(m)| = 0`` it is ``d'(q, m) = 1 - <g(q), g(m)>``.
``R`` and ``E`` are symmetric relations (``E`` = R-paths of length 1 or 2), which the incremental
entries use.

Entry points
------------
1. :func:`expanded_reciprocal` — from scratch: kNN over S by blocked symmetric GEMM + top-k, then
   sparse ``R``, ``E = R ∨ R·R``, ``F' = E·f``, ``H = E·g`` and one ``(Q, 2C) x (2C, M)`` GEMM.
2. :func:`er_batch` — a precomputed :class:`DatabaseGraph` plus a batch of queries: only the rows
   whose ``N``, ``R``, ``E``, ``g`` or ``H`` change are recomputed (see :func:`er_batch`).
3. :func:`er_single` — one query on the graph, ``d_final`` for its shortlist of ``L`` rows only,
   touching the few-hop neighbourhood of the rows the query enters.

Database graph format (a directory, written by :meth:`DatabaseGraph.save`, memory-mappable)
---------------------------------------------------------------------------------------------
``graph.json``   ``{"format": "agloc-er-graph", "version": 1, "n_rows": M, "dim": C, "k_max": K,
                 "k_default": k, "dup_groups": bool}``
``neighbors.npy`` ``(M, K) int32``  K nearest *database* rows of each row (self excluded, duplicates
                 of self included), sorted by similarity descending then index ascending;
                 ``K = min(k_max, M - 1)``.
``sims.npy``     ``(M, K) float32`` their cosine similarities; the distance is ``1 - sims``
                 (similarities are stored so that equal distances stay bitwise equal).
``dup_rep.npy``  ``(M,) int32``     lowest row index of each row's group of bitwise-equal normalised
                 descriptors (``arange(M)`` when there are none).
Per-row sums for the default ``k`` (database-only S, i.e. ``Q = 0``), used by entries 2 and 3:
``recip.npy``    ``(M, k') bool``   ``recip[m, a]``: ``neighbors[m, a] ∈ R(m)`` (``k' = min(k, M-1)``)
``e_indptr.npy`` ``(M + 1,) int64``, ``e_indices.npy`` ``(nnz,) int32``: ``E(m)`` as CSR rows
``e_count.npy``  ``(M,) int32``     ``|E(m)|``
``g.npy``        ``(M, C) float32`` normalised refined features ``g(m)``
``h.npy``        ``(M, C) float32`` ``H(m) = Σ_{y ∈ E(m)} g(y)``
Other ``k <= K`` are served by recomputing these database-only sums in memory (cached per k).
The graph does not hold the descriptors: the store keeps the raw ``(M, C)`` descriptors (rows in
the same order) and passes them to entries 2 and 3.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import torch

from .knn import aligned, knn_self, l2_normalize, sims_dedup, topk_exact_rows, unique_rows

GRAPH_FORMAT = "agloc-er-graph"
GRAPH_VERSION = 1
DEFAULT_K = 30
"""Default ER neighbourhood size ``k`` (the paper's best AR@1 on the urban data set is at k = 35, mAP at 50;
30 is the value its tables report for CS-Urban-Scenes)."""

DEFAULT_K_MAX = 64
"""Neighbours per row kept in the database kNN graph (upper bound for ``k``)."""


# ---------------------------------------------------------------------------------------------
# shared sparse pipeline
# ---------------------------------------------------------------------------------------------
def _csr_from_lists(nb: np.ndarray, mask: np.ndarray | None, n_cols: int) -> sp.csr_matrix:
    """``nb (N, k)`` column lists (optionally masked ``(N, k) bool``) -> boolean CSR ``(N, n_cols)``."""
    n, k = nb.shape
    if mask is None:
        mask = np.ones((n, k), bool)
    counts = mask.sum(1)
    indptr = np.zeros(n + 1, np.int64)
    np.cumsum(counts, out=indptr[1:])
    m = sp.csr_matrix((np.ones(int(indptr[-1]), np.float32), nb[mask].astype(np.int32), indptr),
                      shape=(n, n_cols))
    m.sort_indices()
    return m


def _reciprocal_mask(nb: np.ndarray, rows: np.ndarray | None = None, chunk: int = 4096) -> np.ndarray:
    """``recip[r, a] = rows[r] ∈ nb[nb[rows[r], a]]`` for square neighbour lists ``nb (N, k)``."""
    if rows is None:
        rows = np.arange(len(nb))
    out = np.zeros((len(rows), nb.shape[1]), bool)
    for c0 in range(0, len(rows), chunk):
        r = rows[c0:c0 + chunk]
        lists = nb[r]
        out[c0:c0 + chunk] = (nb[lists] == r[:, None, None]).any(-1)
    return out


def _expand(r_rows: sp.csr_matrix, r_full: sp.csr_matrix) -> sp.csr_matrix:
    """``E`` rows = ``R`` rows ∨ ``R`` rows · ``R`` (boolean, values 1)."""
    e = r_rows + r_rows @ r_full
    e.data[:] = 1.0
    e.sort_indices()
    return e


def _refine(e: sp.csr_matrix, f: np.ndarray, f_self: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``g`` rows (normalised mean of ``f`` over E, ``f_self`` when E is empty) and ``|E|``."""
    cnt = np.diff(e.indptr).astype(np.int64)
    s = np.asarray(e @ f.astype(np.float64), dtype=np.float64)
    empty = cnt == 0
    s[empty] = f_self[empty]
    return l2_normalize(s), cnt


def _final(hq: np.ndarray, gq: np.ndarray, cq: np.ndarray, gd: np.ndarray, hd: np.ndarray,
           cd: np.ndarray, chunk: int = 256) -> np.ndarray:
    """``d_final (Q, M)`` from the per-row terms (see module docstring).

    One ``(Q, 2C) x (2C, M)`` GEMM, then ``1 - dot / (|E(q)| + |E(m)|)`` in place, in row chunks
    (torch, so both the GEMM and the elementwise pass use every thread; no second ``(Q, M)``).
    """
    a, b = aligned(np.concatenate([hq, gq], 1)), aligned(np.concatenate([gd, hd], 1))
    out = a @ b.T
    cqf = torch.from_numpy(cq.astype(np.float32))
    cdf = torch.from_numpy(cd.astype(np.float32))
    for r0 in range(0, len(out), chunk):
        rows = out[r0:r0 + chunk]
        rows.div_(cqf[r0:r0 + chunk, None] + cdf[None, :]).neg_().add_(1.0)
    res = out.numpy()
    zq = np.nonzero(cq == 0)[0]
    zd = np.nonzero(cd == 0)[0]
    if len(zq) and len(zd):
        res[np.ix_(zq, zd)] = 1.0 - gq[zq] @ gd[zd].T
    return res


def _er_from_knn(nb: np.ndarray, f: np.ndarray, n_query: int) -> np.ndarray:
    """ER distances from S-level neighbour lists ``nb (|S|, k)`` and normalised ``f (|S|, C)``."""
    n = len(f)
    a = _csr_from_lists(nb, None, n)
    r = a.multiply(a.T).tocsr()
    r.sort_indices()
    e = _expand(r, r)
    g, cnt = _refine(e, f, f)
    h = np.asarray(e @ g, dtype=np.float32)
    q = n_query
    return _final(h[:q], g[:q], cnt[:q], g[q:], h[q:], cnt[q:])


def _check_inputs(query: np.ndarray, database: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    q = np.asarray(query)
    d = np.asarray(database)
    if q.ndim == 1:
        q = q[None]
    if q.ndim != 2 or d.ndim != 2 or q.shape[1] != d.shape[1]:
        raise ValueError(f"query (Q, C) and database (M, C) expected, got {q.shape} and {d.shape}")
    if len(d) == 0 or len(q) == 0:
        raise ValueError("empty query or database")
    if int(k) < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    return l2_normalize(q), l2_normalize(d)


# ---------------------------------------------------------------------------------------------
# entry 1
# ---------------------------------------------------------------------------------------------
def expanded_reciprocal(query: np.ndarray, database: np.ndarray, k: int, *, graph: DatabaseGraph | None = None,
                        block: int = 2048) -> np.ndarray:
    """Expanded Reciprocal re-ranking distances.

    ``query (Q, C)``, ``database (M, C)`` float32 descriptors (any scale: they are L2-normalised),
    ``k`` the neighbourhood size. Returns ``d_final (Q, M) float32`` (lower is better).
    With ``graph`` (a :class:`DatabaseGraph` of this database) the batch entry :func:`er_batch` is
    used; otherwise everything is computed from scratch (entry 1). Memory ``O(|S| k² + Q M)``.
    """
    if graph is not None:
        return er_batch(graph, database, query, k)
    fq, fd = _check_inputs(query, database, k)
    f = np.concatenate([fq, fd], 0)
    nb, _ = knn_self(f, k, block=block)
    return _er_from_knn(nb, f, len(fq))


# ---------------------------------------------------------------------------------------------
# database graph
# ---------------------------------------------------------------------------------------------
@dataclass
class DbState:
    """Database-only (``Q = 0``) ER terms for one ``k``; shapes as in the module docstring."""

    k: int
    nb: np.ndarray  # (M, k') int64
    thresh: np.ndarray  # (M,) float32: similarity of the k'-th neighbour, -inf when k' < k
    recip: np.ndarray  # (M, k') bool
    r: sp.csr_matrix  # (M, M)
    e: sp.csr_matrix  # (M, M)
    cnt: np.ndarray  # (M,) int64
    g: np.ndarray  # (M, C) float32
    h: np.ndarray  # (M, C) float32


@dataclass
class DatabaseGraph:
    """kNN graph of the database descriptors plus ER per-row sums for ``k_default``.

    ``neighbors (M, K) int32``, ``sims (M, K) float32``, ``dup_rep (M,) int32``; see the module
    docstring for the on-disk format.
    """

    neighbors: np.ndarray
    sims: np.ndarray
    dup_rep: np.ndarray
    k_max: int
    k_default: int
    dim: int
    _states: dict[int, DbState] = field(default_factory=dict, repr=False)

    @property
    def n_rows(self) -> int:
        return int(self.neighbors.shape[0])

    def state(self, k: int, fd: np.ndarray) -> DbState:
        """Database-only ER terms for ``k`` (computed from the graph and ``fd (M, C)`` normalised).

        Cached per ``k`` on this object: a graph belongs to one database, whose normalised
        descriptors ``fd`` must be the rows the graph was built from.
        """
        if k in self._states:
            return self._states[k]
        m = self.n_rows
        kk = min(k, m - 1)
        if kk > self.neighbors.shape[1]:
            raise ValueError(f"k={k} exceeds the graph's k_max={self.k_max}")
        nb = np.asarray(self.neighbors[:, :kk], dtype=np.int64)
        thresh = (np.asarray(self.sims[:, kk - 1], np.float32).copy() if kk == k and kk > 0
                  else np.full(m, -np.inf, np.float32))
        recip = _reciprocal_mask(nb) if kk > 0 else np.zeros((m, 0), bool)
        r = _csr_from_lists(nb, recip, m)
        e = _expand(r, r)
        g, cnt = _refine(e, fd, fd)
        h = np.asarray(e @ g, dtype=np.float32)
        st = DbState(k, nb, thresh, recip, r, e, cnt, g, h)
        self._states[k] = st
        return st

    def save(self, directory: str | Path) -> None:
        """Write the graph (and the default-k sums) as ``.npy`` files + ``graph.json``."""
        p = Path(directory)
        p.mkdir(parents=True, exist_ok=True)
        np.save(p / "neighbors.npy", np.asarray(self.neighbors, np.int32))
        np.save(p / "sims.npy", np.asarray(self.sims, np.float32))
        np.save(p / "dup_rep.npy", np.asarray(self.dup_rep, np.int32))
        st = self._states.get(self.k_default)
        if st is None:
            raise ValueError("default-k state missing; build with build_database_graph")
        np.save(p / "recip.npy", st.recip)
        np.save(p / "e_indptr.npy", st.e.indptr.astype(np.int64))
        np.save(p / "e_indices.npy", st.e.indices.astype(np.int32))
        np.save(p / "e_count.npy", st.cnt.astype(np.int32))
        np.save(p / "g.npy", st.g.astype(np.float32))
        np.save(p / "h.npy", st.h.astype(np.float32))
        meta = {"format": GRAPH_FORMAT, "version": GRAPH_VERSION, "n_rows": self.n_rows, "dim": self.dim,
                "k_max": self.k_max, "k_default": self.k_default,
                "dup_groups": bool((np.asarray(self.dup_rep) != np.arange(self.n_rows)).any())}
        (p / "graph.json").write_text(json.dumps(meta, indent=1))

    @classmethod
    def load(cls, directory: str | Path, mmap: bool = True) -> DatabaseGraph:
        """Read a graph written by :meth:`save` (arrays memory-mapped when ``mmap``)."""
        p = Path(directory)
        meta = json.loads((p / "graph.json").read_text())
        if meta.get("format") != GRAPH_FORMAT or meta.get("version") != GRAPH_VERSION:
            raise ValueError(f"{p} is not an {GRAPH_FORMAT} v{GRAPH_VERSION} directory")
        mode = "r" if mmap else None

        def ld(name: str) -> np.ndarray:
            return np.load(p / name, mmap_mode=mode, allow_pickle=False)

        g = cls(ld("neighbors.npy"), ld("sims.npy"), ld("dup_rep.npy"), int(meta["k_max"]),
                int(meta["k_default"]), int(meta["dim"]))
        k = g.k_default
        m = g.n_rows
        kk = min(k, m - 1)
        nb = np.asarray(g.neighbors[:, :kk], dtype=np.int64)
        recip = np.asarray(ld("recip.npy"))
        e_ind = np.asarray(ld("e_indices.npy"))
        e = sp.csr_matrix((np.ones(len(e_ind), np.float32), e_ind, np.asarray(ld("e_indptr.npy"))),
                          shape=(m, m))
        thresh = (np.asarray(g.sims[:, kk - 1], np.float32).copy() if kk == k and kk > 0
                  else np.full(m, -np.inf, np.float32))
        g._states[k] = DbState(k, nb, thresh, recip, _csr_from_lists(nb, recip, m), e,
                               np.asarray(ld("e_count.npy"), np.int64), ld("g.npy"), ld("h.npy"))
        return g


def build_database_graph(descriptors: np.ndarray, k_max: int = DEFAULT_K_MAX, k_default: int = DEFAULT_K,
                         block: int = 2048) -> DatabaseGraph:
    """Build the :class:`DatabaseGraph` of ``descriptors (M, C)`` (any scale; normalised here).

    ``k_max``: neighbours stored per row (the largest k entries 2-3 accept); ``k_default``: the k
    whose per-row sums are precomputed and saved.
    """
    fd = l2_normalize(descriptors)
    if k_default > k_max:
        raise ValueError("k_default must be <= k_max")
    nb, sims = knn_self(fd, k_max, block=block)
    first, inv = unique_rows(fd)
    g = DatabaseGraph(nb.astype(np.int32), sims.astype(np.float32), first[inv].astype(np.int32),
                      int(k_max), int(k_default), int(fd.shape[1]))
    g.state(k_default, fd)
    return g


def _db_sims(graph: DatabaseGraph, fq: np.ndarray, fd: np.ndarray,
             given: np.ndarray | None = None) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """``(Q, M)`` query-database similarities, bitwise consistent with the graph for duplicates.

    Duplicate database rows get copied columns; a query that equals a database row ``m'`` bitwise
    gets, in each column ``m`` whose stored list holds ``m'``, the stored ``sim(m, m')``.
    Also returns the ``(query, m')`` pairs of such equal rows (``m'`` the group's lowest row).
    """
    rep = np.asarray(graph.dup_rep)
    has_dup = bool((rep != np.arange(len(rep))).any())
    if given is not None:
        s = np.array(given, dtype=np.float32, copy=True).reshape(len(fq), len(fd))
        if has_dup:
            s = s[:, rep]
    elif has_dup:
        dfirst = np.unique(rep).astype(np.int64)
        pos = np.searchsorted(dfirst, rep)
        s = sims_dedup(fq, fd[dfirst], dedup_b=False)[:, pos]
    else:
        s = sims_dedup(fq, fd, dedup_b=False)
    # queries bitwise equal to database rows: only candidates with similarity ~1 are compared
    matches: list[tuple[int, int]] = []
    near = np.nonzero(torch.from_numpy(s).amax(dim=1).numpy() >= np.float32(1.0 - 1e-4))[0]
    qi_c, mi_c = np.nonzero(s[near] >= np.float32(1.0 - 1e-4))
    qi_c = near[qi_c]
    seen: set[int] = set()
    for qi, mi in zip(qi_c.tolist(), mi_c.tolist(), strict=True):
        if qi in seen or not np.array_equal(fq[qi], fd[mi]):
            continue
        seen.add(qi)
        mp = int(rep[mi])
        matches.append((qi, mp))
        nbr = np.asarray(graph.neighbors)
        rows, cols = np.nonzero(rep[nbr] == mp)
        s[qi, rows] = np.asarray(graph.sims)[rows, cols]
    return s, matches


def _entries(s_qd: np.ndarray, thresh: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(q, m)`` pairs, sorted, with ``s_qd[q, m] >= thresh[m]``: query ``q`` enters row ``m``'s list.

    ``s_qd (Q, M)``, ``thresh (M,)`` (each row's k-th similarity). Only the columns whose maximum
    over the queries reaches the threshold are scanned.
    """
    cols = np.nonzero(torch.from_numpy(s_qd).amax(dim=0).numpy() >= thresh)[0]
    qi, j = np.nonzero(s_qd[:, cols] >= thresh[cols][None, :])
    return qi, cols[j]


# ---------------------------------------------------------------------------------------------
# entry 2
# ---------------------------------------------------------------------------------------------
def er_batch(graph: DatabaseGraph, database: np.ndarray, query: np.ndarray, k: int) -> np.ndarray:
    """Entry 2: ``d_final (Q, M) float32`` for ``query (Q, C)`` against the graph's database.

    ``database (M, C)`` are the descriptors the graph was built from. Exact (same as
    :func:`expanded_reciprocal`). Changes spread as: query rows and the database rows a query enters
    (``N`` changes, set C1) plus the rows those displaced → ``R`` changes (CR) → ``E`` changes for
    CR and its old/new reciprocal neighbours (CE) → ``g`` changes on CE → ``H`` changes on CE and
    the rows whose ``E`` meets CE (E is symmetric, so those are the columns of ``E[CE]``). Only those
    rows are recomputed; the rest come from the graph's database-only sums.
    """
    fq, fd = _check_inputs(query, database, k)
    qn, m = len(fq), len(fd)
    n = qn + m
    ke = min(int(k), n - 1)
    st = graph.state(int(k), fd)
    kd = st.nb.shape[1]

    s_qd, matches = _db_sims(graph, fq, fd)  # (Q, M)
    s_qq = sims_dedup(fq, fq)
    # consistency for query columns equal to database rows: copy the database column
    for qi, mp in matches:
        s_qq[:, qi] = s_qd[:, mp]
        s_qq[qi, :] = s_qd[:, mp]

    # 1. query rows: exact top-k over S
    nb_q, _ = topk_exact_rows([s_qq, s_qd], ke, exclude=np.arange(qn), inplace=True)
    del s_qq

    # 2. database rows the queries enter (only the columns whose best query reaches the row's k-th)
    qi, mi = _entries(s_qd, st.thresh)
    c1 = np.unique(mi)
    nb_s = np.empty((n, ke), np.int64)
    nb_s[:qn] = nb_q
    if ke > 0:
        if kd == ke:
            nb_s[qn:] = st.nb + qn
        if len(c1):
            pos = np.searchsorted(c1, mi)
            row_db = np.repeat(np.arange(len(c1)), kd)
            col_db = st.nb[c1].ravel() + qn
            sim_db = np.asarray(graph.sims)[c1, :kd].ravel()
            rows = np.concatenate([pos, row_db])
            cols = np.concatenate([qi, col_db])
            sims = np.concatenate([s_qd[qi, mi], sim_db])
            o = np.lexsort((cols, -sims.astype(np.float64), rows))
            rows, cols = rows[o], cols[o]
            start = np.searchsorted(rows, np.arange(len(c1)))
            rank = np.arange(len(rows)) - start[rows]
            keep = rank < ke
            new = np.empty((len(c1), ke), np.int64)
            new[rows[keep], rank[keep]] = cols[keep]
            old = st.nb[c1] + qn
            nb_s[qn + c1] = new
            gone = np.ones(old.shape, bool)
            for c0 in range(0, len(c1), 4096):
                gone[c0:c0 + 4096] = ~(old[c0:c0 + 4096, :, None] == new[c0:c0 + 4096, None, :]).any(-1)
            displaced = np.unique(old[gone])
        else:
            displaced = np.zeros(0, np.int64)
    else:
        displaced = np.zeros(0, np.int64)
    if kd != ke and ke > 0 and len(c1) != m:  # pragma: no cover - kd < ke only when every row is entered
        raise AssertionError("internal: short database lists must all be entered")

    # 3. reciprocal sets on the rows whose N changed or who lost a neighbour
    cr = np.unique(np.concatenate([np.arange(qn), qn + c1, displaced]))
    recip_s = np.zeros((n, ke), bool)
    if kd == ke:
        recip_s[qn:] = st.recip
    recip_s[cr] = _reciprocal_mask(nb_s, cr)
    r_new = _csr_from_lists(nb_s, recip_s, n)
    r_old = sp.block_diag([sp.csr_matrix((qn, qn), dtype=np.float32), st.r], format="csr")

    # 4. rows whose E changes: CR and their old/new reciprocal neighbours
    ind = np.zeros(n, np.float32)
    ind[cr] = 1.0
    touched = (ind > 0) | (r_new @ ind > 0) | (r_old @ ind > 0)
    ce = np.nonzero(touched)[0]
    e_ce = _expand(r_new[ce], r_new)
    e_q_part, e_d_part = e_ce[:, :qn], e_ce[:, qn:]
    cnt_ce = np.diff(e_ce.indptr).astype(np.int64)
    fs = np.where((ce < qn)[:, None], fq[np.minimum(ce, qn - 1)], fd[np.maximum(ce - qn, 0)])
    ssum = np.asarray(e_q_part @ fq.astype(np.float64) + e_d_part @ fd.astype(np.float64))
    ssum[cnt_ce == 0] = fs[cnt_ce == 0]
    g_ce = l2_normalize(ssum)

    g_q = g_ce[:qn]  # ce starts with the queries (all in CR)
    cnt_q = cnt_ce[:qn]
    ce_d = ce[qn:] - qn
    g_d = np.array(st.g, dtype=np.float32, copy=True)
    g_d[ce_d] = g_ce[qn:]
    cnt_d = np.array(st.cnt, dtype=np.int64, copy=True)
    cnt_d[ce_d] = cnt_ce[qn:]

    # 5. H on CE (new E) and on the rows whose unchanged E meets CE
    ch_cols = np.unique(e_ce.indices)
    h_ce = np.asarray(e_q_part @ g_q + e_d_part @ g_d, dtype=np.float32)
    h_q = h_ce[:qn]
    h_d = np.array(st.h, dtype=np.float32, copy=True)
    h_d[ce_d] = h_ce[qn:]
    only = np.setdiff1d(ch_cols[ch_cols >= qn] - qn, ce_d)
    if len(only):
        h_d[only] = np.asarray(st.e[only] @ g_d, dtype=np.float32)
    return _final(h_q, g_q, cnt_q, g_d, h_d, cnt_d)


# ---------------------------------------------------------------------------------------------
# entry 3
# ---------------------------------------------------------------------------------------------
def er_single(graph: DatabaseGraph, database: np.ndarray, query: np.ndarray, k: int,
              shortlist: np.ndarray | None = None, n_short: int = 100,
              fd: np.ndarray | None = None, sims: np.ndarray | None = None) -> np.ndarray:
    """Entry 3: ER distances of one query to its shortlist rows, exact, local.

    ``query (C,)`` (or ``(1, C)``); ``shortlist (L,)`` database rows to re-rank (default: the
    ``n_short`` nearest by cosine). ``fd``: the normalised database (pass it to skip normalising
    the ``(M, C)`` descriptors per call). ``sims (M,)``: the cosine similarities of the query to
    every database row if the first search already computed them (a flat inner-product search on
    the normalised descriptors); otherwise one ``(M, C)`` GEMV computes them here. The query enters a
    row's neighbour list iff its similarity reaches that row's k-th, which needs all M of them.
    Returns ``d_final (L,) float32`` in shortlist order,
    equal to ``expanded_reciprocal(query[None], database, k)[0, shortlist]``.
    """
    q = np.asarray(query, dtype=np.float32).reshape(1, -1)
    fq = l2_normalize(q)
    if fd is None:
        fd = l2_normalize(database)
    m = len(fd)
    qid = m  # the query's local id; its S index is 0, lower than every database row
    ke = min(int(k), m)
    st = graph.state(int(k), fd)
    kd = st.nb.shape[1]
    s = _db_sims(graph, fq, fd, sims)[0][0]
    first = topk_exact_rows(s[None], max(ke, min(n_short, m) if shortlist is None else 0))[0][0]
    nq = first[:ke]  # N(q), database rows (a prefix of the exact ranking)
    if shortlist is None:
        shortlist = first[:min(n_short, m)]
    shortlist = np.asarray(shortlist, dtype=np.int64)
    sims_all = graph.sims

    # rows the query enters and their new lists (the query wins ties: lowest S index)
    c1 = np.nonzero(s >= st.thresh)[0]
    new_nb: dict[int, list[int]] = {}
    displaced: list[int] = []
    ins = (np.asarray(sims_all[c1, :kd]) > s[c1, None]).sum(1) if len(c1) else np.zeros(0, np.int64)
    for mm, p in zip(c1.tolist(), ins.tolist(), strict=True):
        lst = st.nb[mm].tolist()
        lst.insert(p, qid)
        if len(lst) > ke:
            displaced.append(lst.pop())
        new_nb[int(mm)] = lst
    nset_cache: dict[int, set[int]] = {}

    def nset(i: int) -> set[int]:
        if i not in nset_cache:
            if i == qid:
                nset_cache[i] = set(nq.tolist())
            elif i in new_nb:
                nset_cache[i] = set(new_nb[i])
            else:
                nset_cache[i] = set(st.nb[i].tolist())
        return nset_cache[i]

    def nlist(i: int) -> list[int]:
        if i == qid:
            return nq.tolist()
        if i in new_nb:
            return new_nb[i]
        return st.nb[i].tolist()

    r_ind, r_ptr = st.r.indices, st.r.indptr

    def r_old(i: int) -> list[int]:
        return [] if i == qid else r_ind[r_ptr[i]:r_ptr[i + 1]].tolist()

    cr = {qid, *new_nb.keys(), *displaced}
    r_new: dict[int, list[int]] = {i: [j for j in nlist(i) if i in nset(j)] for i in cr}

    def rn(i: int) -> list[int]:
        return r_new[i] if i in r_new else r_old(i)

    ce = set(cr)
    for i in cr:
        ce.update(r_old(i))
        ce.update(r_new[i])
    e_new: dict[int, np.ndarray] = {}
    g_new: dict[int, np.ndarray] = {}
    fdq = fq[0]
    for i in ce:
        ri = rn(i)
        es = set(ri)
        for j in ri:
            es.update(rn(j))
        arr = np.fromiter(es, dtype=np.int64, count=len(es))
        e_new[i] = arr
        if len(arr):
            dbm = arr[arr != qid]
            v = fd[dbm].astype(np.float64).sum(0)
            if len(dbm) != len(arr):
                v = v + fdq
            v = v / len(arr)
        else:
            v = (fdq if i == qid else fd[i]).astype(np.float64)
        g_new[i] = v / max(np.linalg.norm(v), 1e-12)

    def g_of(idx: np.ndarray) -> np.ndarray:
        out = np.empty((len(idx), fd.shape[1]), np.float64)
        for a, x in enumerate(idx):
            x = int(x)
            out[a] = g_new[x] if x in g_new else st.g[x]
        return out

    e_q = e_new[qid]
    c_q = len(e_q)
    h_q = g_of(e_q).sum(0) if c_q else np.zeros(fd.shape[1])
    g_q = g_new[qid]
    ce_arr = np.fromiter(ce, dtype=np.int64, count=len(ce))
    ce_sorted = np.sort(ce_arr)
    sub = st.e[shortlist]
    meets = np.isin(sub.indices, ce_sorted)
    hit_rows = np.zeros(len(shortlist), bool)
    if len(meets):
        hit_rows = np.add.reduceat(np.concatenate([meets, [False]]).astype(np.int64),
                                   np.minimum(sub.indptr[:-1], len(meets))) > 0
        hit_rows &= np.diff(sub.indptr) > 0
    g_t = np.asarray(st.g[shortlist], dtype=np.float64)
    h_t = np.asarray(st.h[shortlist], dtype=np.float64)
    c_t = np.asarray(st.cnt[shortlist], dtype=np.int64).copy()
    for a, t in enumerate(shortlist.tolist()):
        if t in ce:
            et = e_new[t]
            g_t[a] = g_new[t]
            c_t[a] = len(et)
            h_t[a] = g_of(et).sum(0) if len(et) else 0.0
        elif hit_rows[a]:
            et = st.e.indices[st.e.indptr[t]:st.e.indptr[t + 1]]
            h_t[a] = g_of(et).sum(0)
    den = c_q + c_t
    num = den - h_t @ g_q - (g_t @ h_q if c_q else 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = num / den
    z = den == 0
    out[z] = 1.0 - g_t[z] @ g_q
    return out.astype(np.float32)
