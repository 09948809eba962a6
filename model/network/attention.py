"""OctFormer blocks: windowed multi-head self-attention with relative position bias and a
conditional positional encoding (depthwise octree conv + BN), on the non-empty nodes of one depth."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from model.network.octree_input import OctreeBatch
from model.network.ops import octree_dwconv
from model.network.windows import MASK_VALUE, WindowLayout, get_layout, position_bound


class Mlp(nn.Module):
    """Two-layer MLP ``(..., C) -> (..., C_out)`` with GELU."""

    def __init__(self, dim: int, hidden: int, out: int | None = None) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, out or dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., C) -> (..., C_out)``."""
        return self.fc2(F.gelu(self.fc1(x)))


class OctreeDWConvBN(nn.Module):
    """Conditional positional encoding: 3x3x3 depthwise octree conv (ocnn weight layout) + BatchNorm."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(27, channels))
        nn.init.xavier_uniform_(self.weight.view(27, 1, channels))
        self.bn = nn.BatchNorm1d(channels)

    def forward(self, x: torch.Tensor, batch: OctreeBatch, depth: int) -> torch.Tensor:
        """``(N, C) -> (N, C)`` for the non-empty nodes of ``depth``."""
        return self.bn(octree_dwconv(x, batch.neighbours_padded(depth), self.weight))


class WindowAttention(nn.Module):
    """Multi-head self-attention inside z-order windows, ``softmax(QK^T/sqrt(d) + B) V``.

    B is a learned relative position bias: one table per axis (``2b+1`` entries x heads) indexed by the
    clamped integer offset between the two nodes, summed over the three axes (OctFormer's RPE).
    """

    def __init__(self, dim: int, heads: int, window: int, dilation: int) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} not divisible by heads {heads}")
        self.heads = heads
        self.window = window
        self.dilation = dilation
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        bound = position_bound(window, dilation)
        self.rpe = nn.Parameter(torch.zeros(3, 2 * bound + 1, heads))  # per-axis tables
        nn.init.trunc_normal_(self.rpe, std=0.02)

    def bias(self, layout: WindowLayout) -> torch.Tensor:
        """``(W, H, K, K)`` relative position bias ``B`` with the padding mask folded in."""
        h = self.heads
        mask_row = self.rpe.new_full((1, h), MASK_VALUE / 3.0)
        w, k = layout.node.shape
        b = None
        for axis in range(3):  # B = T_x[dx] + T_y[dy] + T_z[dz]
            table = torch.cat([self.rpe[axis], mask_row], dim=0)  # (2b+2, H)
            t = table.index_select(0, layout.rel_index[axis])
            b = t if b is None else b.add_(t)
        return b.view(w, k, k, h).permute(0, 3, 1, 2)

    def forward(self, x: torch.Tensor, batch: OctreeBatch, depth: int) -> torch.Tensor:
        """``(N, C) -> (N, C)``."""
        layout = get_layout(batch, depth, self.window, self.dilation)
        n, c = x.shape
        h = self.heads
        qkv = layout.to_windows(self.qkv(x))  # (W, K, 3C)
        w, k, _ = qkv.shape
        q, kk, v = qkv.view(w, k, 3, h, c // h).permute(2, 0, 3, 1, 4)  # each (W, H, K, C/H)
        out = F.scaled_dot_product_attention(q, kk, v, attn_mask=self.bias(layout).to(q.dtype))
        out = out.transpose(1, 2).reshape(w, k, c)
        return self.proj(layout.from_windows(out))


class DropPath(nn.Module):
    """Stochastic depth per batch item (a cloud's nodes are dropped together)."""

    def __init__(self, p: float) -> None:
        super().__init__()
        self.p = p

    def forward(self, x: torch.Tensor, batch: OctreeBatch, depth: int) -> torch.Tensor:
        """``(N, C) -> (N, C)``; identity in eval mode or when p = 0."""
        if not self.training or self.p == 0.0:
            return x
        keep = torch.rand(batch.batch_size, device=x.device) >= self.p
        scale = keep.to(x.dtype) / (1.0 - self.p)
        return x * scale[batch.batch_id(depth)].unsqueeze(1)


class OctFormerBlock(nn.Module):
    """``x += CPE(x); x += DropPath(Attn(LN(x))); x += DropPath(MLP(LN(x)))``."""

    def __init__(
        self, dim: int, heads: int, window: int, dilation: int, mlp_ratio: float, drop_path: float
    ) -> None:
        super().__init__()
        self.cpe = OctreeDWConvBN(dim)
        self.norm1 = nn.LayerNorm(dim)
        self.attn = WindowAttention(dim, heads, window, dilation)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.drop = DropPath(drop_path)

    def forward(self, x: torch.Tensor, batch: OctreeBatch, depth: int) -> torch.Tensor:
        """``(N, C) -> (N, C)`` on the non-empty nodes of ``depth``."""
        x = x + self.cpe(x, batch, depth)
        x = x + self.drop(self.attn(self.norm1(x), batch, depth), batch, depth)
        return x + self.drop(self.mlp(self.norm2(x)), batch, depth)
