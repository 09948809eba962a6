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


def multi_similarity(
    query: torch.Tensor,
    database: torch.Tensor,
    positives: torch.Tensor,
    negatives: torch.Tensor | None = None,
    alpha: float = 2.0,
    beta: float = 50.0,
    base: float = 0.5,
    mining_eps: float = 0.1,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Multi-similarity loss (Wang et al., CVPR 2019) with its pair mining, on cosine similarities.

    ``s = q . d`` (L2-normalised descriptors, ``[-1, 1]``). Mining per query: a negative is kept when
    ``s_n > min_p s_p - eps``, a positive when ``s_p < max_n s_n + eps``. Per query::

        L = 1/alpha log(1 + sum_p exp(-alpha (s_p - base))) + 1/beta log(1 + sum_n exp(beta (s_n - base)))

    mean over queries with a positive and a negative. At collapse (all ``s = 1``) every negative is
    mined and pushed with weight ~ ``exp(beta (1 - base))``, so, unlike the batch-hard triplet, the
    loss cannot settle there.

    Args:
      query ``(Q, D)``, database ``(M, D)``; positives / negatives ``(Q, M)`` bool (negatives default
      ``~positives``). Returns ``(loss, stats)``; stats ``ms/pos_sim``, ``ms/neg_sim`` (mean mined
      similarity), ``ms/mined_neg`` (fraction of negatives mined), ``ms/valid``.
    """
    if negatives is None:
        negatives = ~positives
    negatives = negatives & ~positives
    s = query @ database.T
    ok = positives.any(1) & negatives.any(1)
    if not bool(ok.any()):
        return query.sum() * 0.0, {"ms/pos_sim": 0.0, "ms/neg_sim": 0.0, "ms/mined_neg": 0.0, "ms/valid": 0}
    s, pos, neg = s[ok], positives[ok], negatives[ok]
    sd = s.detach()
    min_pos = sd.masked_fill(~pos, float("inf")).min(1, keepdim=True).values
    max_neg = sd.masked_fill(~neg, float("-inf")).max(1, keepdim=True).values
    neg_k = neg & (sd > min_pos - mining_eps)
    pos_k = pos & (sd < max_neg + mining_eps)
    zero = torch.zeros(s.shape[0], 1, dtype=s.dtype, device=s.device)
    lp = torch.logsumexp(torch.cat([zero, (-alpha * (s - base)).masked_fill(~pos_k, float("-inf"))], 1), 1) / alpha
    ln = torch.logsumexp(torch.cat([zero, (beta * (s - base)).masked_fill(~neg_k, float("-inf"))], 1), 1) / beta
    stats = {
        "ms/pos_sim": float(sd[pos].mean()),
        "ms/neg_sim": float(sd[neg].mean()),
        "ms/mined_neg": float(neg_k.sum() / neg.sum().clamp_min(1)),
        "ms/valid": int(ok.sum()),
    }
    return (lp + ln).mean(), stats


def effective_rank(descriptors: torch.Tensor) -> float:
    """``exp(H(p))`` of the normalised singular values ``p = sigma / sum sigma`` of the centred
    ``(K, D)`` descriptors (Roy & Vetterli 2007): 1 when they lie on a line, ``min(K, D)`` at most."""
    x = descriptors.detach().double()
    x = x - x.mean(0, keepdim=True)
    sv = torch.linalg.svdvals(x)
    if float(sv.sum()) <= 0:
        return 0.0
    p = sv / sv.sum()
    p = p[p > 0]
    return float(torch.exp(-(p * p.log()).sum()))
