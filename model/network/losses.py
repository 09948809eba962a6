"""Scene-level metric loss (paper Eq. L_global) with batch-hard mining, and the total loss.

Distances are squared L2 between L2-normalised descriptors (range ``[0, 4]``). For each query the
hardest positive (largest distance among its positives) and hardest negative (smallest distance among
its negatives) in the batch form the triplet (Hermans et al. 2017, "batch hard"; MinkLoc3D/HOTFormerLoc
use it too).
"""

from __future__ import annotations

import torch


def squared_distances(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``(Q, D), (M, D) -> (Q, M)`` squared L2 distances (clamped at 0)."""
    d = (a * a).sum(1, keepdim=True) - 2.0 * a @ b.T + (b * b).sum(1).unsqueeze(0)
    return d.clamp_min(0.0)


def batch_hard_triplet(
    query: torch.Tensor,
    database: torch.Tensor,
    positives: torch.Tensor,
    negatives: torch.Tensor | None = None,
    margin: float = 0.3,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Batch-hard triplet margin loss ``max(d(q, p*) - d(q, n*) + m, 0)``, mean over valid queries.

    Args:
      query: ``(Q, D)`` descriptors (e.g. ground queries).
      database: ``(M, D)`` descriptors (e.g. aerial submaps).
      positives: ``(Q, M)`` bool, geographically close (true matches).
      negatives: ``(Q, M)`` bool; default ``~positives`` (pass it to exclude an ambiguous band).
      margin: m, on squared distances.
    Returns: ``(loss, stats)``; stats: ``triplet/active`` (fraction of queries with a non-zero loss),
    ``triplet/pos_dist``, ``triplet/neg_dist`` (means of the mined squared distances), ``triplet/valid``.
    """
    if negatives is None:
        negatives = ~positives
    d = squared_distances(query, database)
    hp = d.masked_fill(~positives, -1.0).max(dim=1).values
    hn = d.masked_fill(~negatives, 1e9).min(dim=1).values
    ok = positives.any(1) & negatives.any(1)
    if not bool(ok.any()):
        zero = query.sum() * 0.0
        return zero, {"triplet/active": 0.0, "triplet/pos_dist": 0.0, "triplet/neg_dist": 0.0, "triplet/valid": 0}
    per = torch.relu(hp[ok] - hn[ok] + margin)
    stats = {
        "triplet/active": float((per > 0).float().mean()),
        "triplet/pos_dist": float(hp[ok].mean().detach()),
        "triplet/neg_dist": float(hn[ok].mean().detach()),
        "triplet/valid": int(ok.sum()),
    }
    return per.mean(), stats


def total_loss(global_loss: torch.Tensor, ssl_loss: torch.Tensor, ssl_weight: float = 0.1) -> torch.Tensor:
    """``L_total = L_global + lambda * L_SSL`` (paper: lambda = 0.1)."""
    return global_loss + ssl_weight * ssl_loss
