"""Aggregator a(.) (SALSA-style, paper Eqs. for T_o, U_o, M_o), one per feature depth, fused to 256-d.

Per depth o: learnable queries ``Q (k, d)`` cross-attend to the patch features (keys = values =
``LN(Linear(f_o))``, one head, as in the equation) -> tokens ``T_o (k, d)``; a token fuser of residual
two-layer MLP blocks -> ``H_o``; one MLP-Mixer layer (token mixing then channel mixing, pre-LN) ->
``M_o``; flatten + L2-normalise. Multi-scale: the per-depth vectors are concatenated, linearly
projected to ``descriptor_dim`` and L2-normalised again.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from model.network.attention import Mlp
from model.network.windows import MASK_VALUE


def to_padded_batch(x: torch.Tensor, batch_id: torch.Tensor, counts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(N, C)`` rows grouped by batch item -> ``(B, N_max, C)`` zero-padded and ``(B, N_max)`` valid mask."""
    b = counts.numel()
    n_max = max(int(counts.max()), 1) if b else 1
    start = torch.cumsum(counts, 0) - counts
    local = torch.arange(x.shape[0], device=x.device) - start[batch_id]
    out = x.new_zeros(b, n_max, x.shape[1])
    out[batch_id, local] = x
    valid = torch.zeros(b, n_max, dtype=torch.bool, device=x.device)
    valid[batch_id, local] = True
    return out, valid


class ResidualMlp(nn.Module):
    """``x + W2 GELU(W1 LN(x))``."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, hidden)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., d) -> (..., d)``."""
        return x + self.mlp(self.norm(x))


class MixerLayer(nn.Module):
    """``U = H + W2 s(W1 LN(H)^T)^T`` (token mixing), ``M = U + W4 s(W3 LN(U))`` (channel mixing)."""

    def __init__(self, tokens: int, dim: int, ratio: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.token_mlp = Mlp(tokens, int(tokens * ratio))
        self.norm2 = nn.LayerNorm(dim)
        self.channel_mlp = Mlp(dim, int(dim * ratio))

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        """``(B, k, d) -> (B, k, d)``."""
        u = h + self.token_mlp(self.norm1(h).transpose(1, 2)).transpose(1, 2)
        return u + self.channel_mlp(self.norm2(u))


class DepthAggregator(nn.Module):
    """Adaptive cross-attention pooling + token fuser + mixer for one depth: ``(N, C) -> (B, k*d)``."""

    def __init__(self, in_dim: int, tokens: int, dim: int, fuser_blocks: int, ratio: float) -> None:
        super().__init__()
        self.inp = nn.Sequential(nn.Linear(in_dim, dim), nn.LayerNorm(dim))
        self.queries = nn.Parameter(torch.randn(tokens, dim) * 0.02)
        self.fuser = nn.Sequential(*[ResidualMlp(dim, int(dim * ratio)) for _ in range(fuser_blocks)])
        self.mixer = MixerLayer(tokens, dim, ratio)

    def forward(self, x: torch.Tensor, batch_id: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
        """Patch features ``(N, C)`` of B clouds -> L2-normalised ``(B, k*d)``."""
        kv, valid = to_padded_batch(self.inp(x), batch_id, counts)  # (B, Nm, d)
        scores = self.queries @ kv.transpose(1, 2) / math.sqrt(kv.shape[-1])  # (B, k, Nm)
        scores = scores.masked_fill(~valid[:, None, :], MASK_VALUE)
        t = torch.softmax(scores, dim=-1) @ kv  # (B, k, d)
        m = self.mixer(self.fuser(t))
        return F.normalize(m.flatten(1), dim=1)


class MultiScaleAggregator(nn.Module):
    """a(.): per-depth aggregators, concatenated, projected to ``descriptor_dim``, L2-normalised."""

    def __init__(
        self,
        in_dims: dict[int, int],
        tokens: int,
        dim: int,
        fuser_blocks: int,
        ratio: float,
        descriptor_dim: int,
    ) -> None:
        super().__init__()
        self.depths = sorted(in_dims, reverse=True)
        self.aggs = nn.ModuleDict(
            {str(d): DepthAggregator(in_dims[d], tokens, dim, fuser_blocks, ratio) for d in self.depths}
        )
        self.proj = nn.Linear(len(self.depths) * tokens * dim, descriptor_dim)

    def forward(
        self, feats: dict[int, torch.Tensor], batch_ids: dict[int, torch.Tensor], counts: dict[int, torch.Tensor]
    ) -> torch.Tensor:
        """``{o: (N_o, C_o)}`` -> ``(B, descriptor_dim)`` L2-normalised."""
        parts = [self.aggs[str(d)](feats[d], batch_ids[d], counts[d]) for d in self.depths]
        return F.normalize(self.proj(torch.cat(parts, dim=1)), dim=1)
