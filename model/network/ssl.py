"""Multi-scale patch-level self-supervised learning (paper Section 3.2; SelfPatch-style, DINO-style heads).

For every non-empty node (patch) at each SSL depth o:

1. Neighbours ``N_o(i)``: the 26 spatial neighbours in the octree (3x3x3 minus the centre), among
   non-empty nodes of the same cloud (:func:`patch_neighbours`).
2. Positives ``P_o(i)``: the ``k`` (default 4) neighbours with the highest cosine similarity of the
   *teacher's* patch features (no gradient), :func:`select_positives`.
3. The teacher aggregates anchor + positives by cross-attention with the anchor as the query
   (:class:`NeighbourAggregator`) into ``y~_o(i)``.
4. Projection heads ``g`` (MLP -> L2-norm -> cosine prototypes; DINO's head) give logits; the loss is
   the cross-entropy ``-sum softmax((g~(y~) - c)/tau_t) * log_softmax(g(f)/tau_s)``, mean over patches,
   summed over depths, with teacher centering ``c`` (DINO, momentum 0.9) against collapse.

The paper gives the aggregation module to the teacher only; as SelfPatch does, the student has the
module too (the teacher holds its EMA) and a symmetric term trains it: the student's aggregate of its
own anchor + the same positives is matched to the teacher's anchor distribution. Each depth's loss is
the mean of the two terms (``symmetric=False`` keeps only the paper's term).
"""

from __future__ import annotations

import copy
import math

import torch
import torch.nn.functional as F
from torch import nn

from model.network.attention import Mlp
from model.network.config import NetworkConfig
from model.network.octree_input import OctreeBatch
from model.network.windows import MASK_VALUE


def patch_neighbours(batch: OctreeBatch, depth: int) -> torch.Tensor:
    """``(N, 26)`` int64 octree 26-neighbourhood of each non-empty node at ``depth`` (``-1`` = none)."""
    neigh = batch.neighbours(depth)
    return torch.cat([neigh[:, :13], neigh[:, 14:]], dim=1)


@torch.no_grad()
def select_positives(feats: torch.Tensor, neigh: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` most cosine-similar neighbours of each patch.

    Args:
      feats: ``(N, C)`` patch features; neigh: ``(N, M)`` neighbour indices (``-1`` = none).
    Returns: ``(idx (N, k) int64, valid (N, k) bool)``; invalid slots (fewer than k neighbours) hold 0.
    """
    f = F.normalize(feats.float(), dim=1)
    ok = neigh >= 0
    safe = neigh.clamp(min=0)
    sim = (f.unsqueeze(1) * f[safe]).sum(-1).masked_fill(~ok, -math.inf)  # (N, M)
    k = min(k, neigh.shape[1])
    val, j = sim.topk(k, dim=1)
    valid = torch.isfinite(val)
    idx = torch.gather(safe, 1, j).masked_fill(~valid, 0)
    return idx, valid


class CrossAttentionBlock(nn.Module):
    """Class-attention block: the query token attends to key/value tokens; ``q += Attn(LN q, LN kv); q += MLP``."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float = 2.0) -> None:
        super().__init__()
        self.heads = heads
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, q: torch.Tensor, kv: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        """q ``(N, 1, C)``, kv ``(N, T, C)``, bias ``(N, 1, 1, T)`` -> ``(N, 1, C)``."""
        n, t, c = kv.shape
        h = self.heads
        qq = self.q(self.norm_q(q)).view(n, 1, h, c // h).transpose(1, 2)
        k, v = self.kv(self.norm_kv(kv)).view(n, t, 2, h, c // h).permute(2, 0, 3, 1, 4)
        a = F.scaled_dot_product_attention(qq, k, v, attn_mask=bias.to(qq.dtype))
        q = q + self.proj(a.transpose(1, 2).reshape(n, 1, c))
        return q + self.mlp(self.norm2(q))


class NeighbourAggregator(nn.Module):
    """Aggregates anchor + positives with the anchor as query: ``(N, C) -> (N, C)``."""

    def __init__(self, dim: int, heads: int, blocks: int) -> None:
        super().__init__()
        while dim % heads:
            heads -= 1
        self.blocks = nn.ModuleList(CrossAttentionBlock(dim, heads) for _ in range(blocks))
        self.norm = nn.LayerNorm(dim)

    def forward(self, feats: torch.Tensor, pos_idx: torch.Tensor, pos_valid: torch.Tensor) -> torch.Tensor:
        """feats ``(N, C)``, pos_idx/pos_valid ``(N, k)`` -> aggregated ``(N, C)``."""
        q = feats.unsqueeze(1)
        kv = torch.cat([q, feats[pos_idx]], dim=1)  # (N, 1+k, C)
        valid = torch.cat([pos_valid.new_ones(pos_valid.shape[0], 1), pos_valid], dim=1)
        bias = torch.zeros(valid.shape, device=feats.device).masked_fill(~valid, MASK_VALUE)[:, None, None, :]
        for blk in self.blocks:
            q = blk(q, kv, bias)
        return self.norm(q.squeeze(1))


class ProjectionHead(nn.Module):
    """g: 3-layer MLP -> L2-normalise -> cosine similarity to ``out_dim`` prototypes (DINO head).
    Returns logits; the softmax (with temperature) is applied in the loss."""

    def __init__(self, dim: int, hidden: int, bottleneck: int, out_dim: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(), nn.Linear(hidden, bottleneck)
        )
        self.prototypes = nn.Parameter(torch.randn(out_dim, bottleneck) * 0.02)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(N, C) -> (N, out_dim)`` logits in ``[-1, 1]``."""
        z = F.normalize(self.mlp(x), dim=-1)
        return F.linear(z, F.normalize(self.prototypes, dim=1))


class PatchSSLHeads(nn.Module):
    """Per-depth aggregation module and projection head (the student's; the teacher holds an EMA copy)."""

    def __init__(self, config: NetworkConfig, channels: dict[int, int]) -> None:
        super().__init__()
        self.depths = list(config.feature_depths)
        self.agg = nn.ModuleDict(
            {str(d): NeighbourAggregator(channels[d], config.ssl_agg_heads, config.ssl_agg_blocks) for d in self.depths}
        )
        self.head = nn.ModuleDict(
            {
                str(d): ProjectionHead(
                    channels[d], config.ssl_head_hidden, config.ssl_head_bottleneck, config.ssl_out_dim
                )
                for d in self.depths
            }
        )


def _entropy(p: torch.Tensor) -> torch.Tensor:
    """Mean entropy (nats) of the rows of a probability matrix ``(N, K)``."""
    return -(p * torch.log(p.clamp_min(1e-12))).sum(-1).mean()


class PatchSSLLoss(nn.Module):
    """L_SSL over depths with DINO teacher centering; returns ``(loss, stats)``.

    stats (floats): ``ssl/loss@o``, ``ssl/teacher_entropy@o`` (nats; ``log(out_dim)`` = uniform,
    0 = one-hot: both extremes mean collapse), ``ssl/student_entropy@o``, ``ssl/positives@o`` (mean
    number of valid positives).
    """

    def __init__(self, config: NetworkConfig, symmetric: bool = True) -> None:
        super().__init__()
        self.depths = list(config.feature_depths)
        self.k = config.ssl_positives
        self.tt = config.teacher_temp
        self.ts = config.student_temp
        self.cm = config.center_momentum
        self.symmetric = symmetric
        for d in self.depths:
            self.register_buffer(f"center{d}", torch.zeros(1, config.ssl_out_dim))

    def forward(
        self,
        batch: OctreeBatch,
        student_feats: dict[int, torch.Tensor],
        teacher_feats: dict[int, torch.Tensor],
        student: PatchSSLHeads,
        teacher: PatchSSLHeads,
        update_center: bool = True,
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """Feats ``{o: (N_o, C_o)}`` of the same octree batch from student and teacher."""
        total = student_feats[self.depths[0]].new_zeros(())
        stats: dict[str, float] = {}
        for d in self.depths:
            fs, key = student_feats[d], str(d)
            with torch.no_grad():
                ft = teacher_feats[d].detach()
                idx, valid = select_positives(ft, patch_neighbours(batch, d), self.k)
                center = getattr(self, f"center{d}")
                t_agg = teacher.head[key](teacher.agg[key](ft, idx, valid))  # target for the student anchor
                p_t = torch.softmax((t_agg - center) / self.tt, dim=-1)
                t_logits = [t_agg]
            log_s = torch.log_softmax(student.head[key](fs) / self.ts, dim=-1)
            loss = -(p_t * log_s).sum(-1).mean()
            if self.symmetric:
                with torch.no_grad():
                    t_anchor = teacher.head[key](ft)
                    p_t2 = torch.softmax((t_anchor - center) / self.tt, dim=-1)
                    t_logits.append(t_anchor)
                log_s2 = torch.log_softmax(student.head[key](student.agg[key](fs, idx, valid)) / self.ts, dim=-1)
                loss = 0.5 * (loss - (p_t2 * log_s2).sum(-1).mean())
            total = total + loss
            if update_center and self.training:
                with torch.no_grad():
                    mean = torch.cat(t_logits).mean(0, keepdim=True)
                    center.mul_(self.cm).add_(mean, alpha=1 - self.cm)
            stats[f"ssl/loss@{d}"] = float(loss.detach())
            stats[f"ssl/teacher_entropy@{d}"] = float(_entropy(p_t))
            stats[f"ssl/student_entropy@{d}"] = float(_entropy(log_s.detach().exp()))
            stats[f"ssl/positives@{d}"] = float(valid.sum(1).float().mean())
        stats["ssl/loss"] = float(total.detach())
        return total, stats


@torch.no_grad()
def ema_update(student: nn.Module, teacher: nn.Module, momentum: float) -> None:
    """``theta~ <- m theta~ + (1 - m) theta`` for parameters; buffers (BN statistics) are copied.

    Only ``teacher`` is modified. ``momentum = 0`` copies the student.
    """
    for ps, pt in zip(student.parameters(), teacher.parameters(), strict=True):
        pt.mul_(momentum).add_(ps.detach(), alpha=1.0 - momentum)
    for bs, bt in zip(student.buffers(), teacher.buffers(), strict=True):
        bt.copy_(bs)


def teacher_momentum(epoch: int, config: NetworkConfig) -> float:
    """EMA momentum for ``epoch`` (0-based): 0 (teacher = copy of the student) during the
    ``warmup_epochs`` warm-up, ``ema_momentum`` (0.996) afterwards."""
    return 0.0 if epoch < config.warmup_epochs else config.ema_momentum


class Teacher(nn.Module):
    """A frozen EMA copy of the student's modules (e.g. a :class:`RetrievalModel` and :class:`PatchSSLHeads`)."""

    def __init__(self, *students: nn.Module) -> None:
        super().__init__()
        self.parts = nn.ModuleList(copy.deepcopy(s) for s in students)
        for p in self.parts.parameters():
            p.requires_grad_(False)
        self.eval()

    def train(self, mode: bool = True) -> Teacher:
        """The teacher always stays in eval mode (BN uses the EMA'd running statistics)."""
        return super().train(False)

    def update(self, *students: nn.Module, momentum: float) -> None:
        """EMA-update each part from the matching student module."""
        for s, t in zip(students, self.parts, strict=True):
            ema_update(s, t, momentum)
