"""Literal, slow transcription of Expanded Reciprocal re-ranking (paper Alg. 1) in float64 loops.

The test oracle for model.rerank: written from the paper's equations and the issue's conventions
only, sharing no code with the fast version.
"""

from __future__ import annotations

import numpy as np


def expanded_reciprocal_reference(query: np.ndarray, database: np.ndarray, k: int) -> np.ndarray:
    """``query (Q, C)``, ``database (M, C)`` -> ``d_final (Q, M)`` float64, by the letter of Alg. 1."""
    feats = [np.asarray(v, np.float64) for v in np.concatenate([query, database], 0)]
    # descriptors are L2-normalised first (normalise in float32, as the fast code does, so that
    # bitwise duplicates stay duplicates; everything after is float64)
    f = []
    for v in np.concatenate([query, database], 0):
        v32 = np.asarray(v, np.float32)
        nrm = np.float32(np.sqrt(np.sum(v32.astype(np.float64) ** 2)))
        f.append((v32 / max(nrm, np.float32(1e-12))).astype(np.float64))
    del feats
    n = len(f)
    nq = len(query)

    def cos_dist(a: np.ndarray, b: np.ndarray) -> float:
        na, nb = np.sqrt(a @ a), np.sqrt(b @ b)
        return 1.0 - float(a @ b) / (max(na, 1e-12) * max(nb, 1e-12))

    # Step 1: d(i, j) for all i, j in S
    d = [[cos_dist(f[i], f[j]) for j in range(n)] for i in range(n)]
    # Step 2: N(i, k), self excluded, ties -> lower index
    kk = min(k, n - 1)
    N = []
    for i in range(n):
        others = sorted((j for j in range(n) if j != i), key=lambda j: (d[i][j], j))
        N.append(set(others[:kk]))
    # Step 3: R(i)
    R = [{j for j in N[i] if i in N[j]} for i in range(n)]
    # Step 4: E(i)
    E = []
    for i in range(n):
        e = set(R[i])
        for j in R[i]:
            e |= R[j]
        E.append(e)
    # Step 5: f'(i)
    fr = []
    for i in range(n):
        if len(E[i]) > 0:
            fr.append(sum(f[x] for x in E[i]) / len(E[i]))
        else:
            fr.append(f[i])
    # Steps 6-10
    out = np.zeros((nq, n - nq))
    for q in range(nq):
        for mi in range(n - nq):
            m = nq + mi
            den = len(E[q]) + len(E[m])
            if den == 0:
                out[q, mi] = cos_dist(fr[q], fr[m])
                continue
            d1 = sum(cos_dist(fr[x], fr[m]) for x in E[q])
            d2 = sum(cos_dist(fr[q], fr[y]) for y in E[m])
            out[q, mi] = (d1 + d2) / den
    return out
