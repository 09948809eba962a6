"""Z-order window machinery of OctFormer (paper Eq. for X~_o): padding, dilation, reverse, mask.

The non-empty nodes of one depth are already serialised in z-order (sorted shuffled keys, batch item
in the high bits). For window size K and dilation D, each batch item's node sequence is padded to a
multiple of K*D (so windows never mix two clouds), then

    X^  = pad(X)                                  (N_pad, C)
    X~  = Flatten(Transpose(Reshape(X^)))         Reshape -> (N_pad/(K*D), K, D, C),
                                                  Transpose -> (.., D, K, C), Flatten -> (W, K, C)

so window ``(block, d)`` holds tokens ``block*K*D + d + D*k, k = 0..K-1`` (D = 1: consecutive nodes).
After attention, ``Reverse`` undoes the reshape/transpose and ``Mask`` drops the padding.

These steps are applied once to node *indices* (:func:`build_layout`), so that at run time
``to_windows`` is a single gather and ``from_windows`` (Reverse + Mask) a single gather as well; the
layout (and the relative-position index of the bias B) is cached per (depth, K, D) for the forward pass.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from model.network.octree_input import OctreeBatch
from model.network.ops import gather_rows, pad_zero_row

MASK_VALUE: float = -1e4
"""Additive attention bias for padding keys (finite, so all-padding windows stay NaN-free; fp16 safe)."""


def pad_sequence(x: torch.Tensor, counts: torch.Tensor, multiple: int, value: float = 0.0) -> torch.Tensor:
    """Pad each batch item's run of rows in ``x`` (``(N, C)``, items contiguous, sizes ``counts``)
    to a multiple of ``multiple`` rows. Returns ``(N_pad, C)``."""
    pos = padded_positions(counts, multiple)
    n_pad = int(padded_counts(counts, multiple).sum())
    out = x.new_full((n_pad, x.shape[1]), value)
    out[pos] = x
    return out


def padded_counts(counts: torch.Tensor, multiple: int) -> torch.Tensor:
    """``(B,)`` sizes after padding each item to a multiple of ``multiple`` (empty items stay empty)."""
    return (counts + multiple - 1) // multiple * multiple


def padded_positions(counts: torch.Tensor, multiple: int) -> torch.Tensor:
    """``(N,)`` row of each real node in the padded sequence."""
    pc = padded_counts(counts, multiple)
    start = torch.cumsum(counts, 0) - counts
    start_p = torch.cumsum(pc, 0) - pc
    bid = torch.repeat_interleave(torch.arange(counts.numel(), device=counts.device), counts)
    return torch.arange(int(counts.sum()), device=counts.device) - start[bid] + start_p[bid]


def dilate(xp: torch.Tensor, window: int, dilation: int) -> torch.Tensor:
    """``(N_pad, ...) -> (W, K, ...)``: Reshape to ``(-1, K, D, ...)``, swap K and D, flatten to windows."""
    rest = xp.shape[1:]
    return xp.reshape(-1, window, dilation, *rest).transpose(1, 2).reshape(-1, window, *rest)


def undilate(xw: torch.Tensor, window: int, dilation: int) -> torch.Tensor:
    """Reverse of :func:`dilate`: ``(W, K, ...) -> (N_pad, ...)``."""
    rest = xw.shape[2:]
    return xw.reshape(-1, dilation, window, *rest).transpose(1, 2).reshape(-1, *rest)


@dataclass
class WindowLayout:
    """Precomputed gather indices for the windows of one depth.

    Attributes:
      window, dilation: K and D.
      node: ``(W, K)`` int64 node index of each window slot (``N`` = padding).
      slot: ``(N,)`` int64 flat slot (in ``W*K``) of each real node (Reverse + Mask).
      valid: ``(W, K)`` bool, slot holds a real node.
      rel_index: ``(3, W*K*K)`` int32: per axis, the clamped offset ``+ b`` (in ``[0, 2b]``) of key
        relative to query, or ``2b + 1`` (a constant :data:`MASK_VALUE` row) where the key is padding.
      bound: b, the clamp of relative positions (node units).
    """

    window: int
    dilation: int
    node: torch.Tensor
    slot: torch.Tensor
    valid: torch.Tensor
    rel_index: torch.Tensor
    bound: int

    @property
    def num_windows(self) -> int:
        """W."""
        return self.node.shape[0]

    def to_windows(self, x: torch.Tensor) -> torch.Tensor:
        """``(N, C) -> (W, K, C)`` (pad + dilate), padding rows are zero."""
        return gather_rows(pad_zero_row(x), self.node)

    def from_windows(self, xw: torch.Tensor) -> torch.Tensor:
        """``(W, K, C) -> (N, C)`` (reverse + mask)."""
        return xw.reshape(-1, xw.shape[-1]).index_select(0, self.slot)


def position_bound(window: int, dilation: int) -> int:
    """Clamp of relative positions in the bias table (OctFormer's rule ``0.8 * K * D^(1/3)``)."""
    return max(1, int(0.8 * window * dilation ** (1.0 / 3.0)))


def build_layout(counts: torch.Tensor, xyz: torch.Tensor, window: int, dilation: int) -> WindowLayout:
    """Window layout for nodes with per-item ``counts`` ``(B,)`` and integer coordinates ``xyz`` ``(N, 3)``."""
    n = int(counts.sum())
    device = xyz.device
    multiple = window * dilation
    pos = padded_positions(counts, multiple)
    n_pad = int(padded_counts(counts, multiple).sum())
    ids = torch.full((n_pad,), n, dtype=torch.long, device=device)
    ids[pos] = torch.arange(n, device=device)  # pad(arange(N))
    node = dilate(ids, window, dilation)  # (W, K)
    valid = node < n
    flat_valid = valid.reshape(-1)
    slot = torch.empty(n, dtype=torch.long, device=device)
    slot[node.reshape(-1)[flat_valid]] = torch.arange(node.numel(), device=device)[flat_valid]
    bound = position_bound(window, dilation)
    xyz_w = torch.cat([xyz, xyz.new_zeros(1, 3)], 0).int()[node]  # (W, K, 3)
    rel = (xyz_w[:, :, None, :] - xyz_w[:, None, :, :]).clamp_(-bound, bound).add_(bound)  # (W, K, K, 3)
    rel.masked_fill_(~valid[:, None, :, None], 2 * bound + 1)  # padding keys -> the mask row of each table
    rel = rel.permute(3, 0, 1, 2).reshape(3, -1).contiguous()  # (3, W*K*K) int32
    return WindowLayout(window, dilation, node, slot, valid, rel, bound)


def get_layout(batch: OctreeBatch, depth: int, window: int, dilation: int) -> WindowLayout:
    """The (cached) layout of the non-empty nodes of ``depth`` in ``batch``."""
    return batch.cached(
        ("win", depth, window, dilation),
        lambda: build_layout(batch.batch_counts(depth), batch.xyz(depth), window, dilation),
    )
