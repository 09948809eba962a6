"""Fast CPU (and device-agnostic) replacements for the slow ocnn ops, on non-empty octree nodes.

Measured with ocnn 2.2.1 on CPU, ``Octree.construct_all_neigh`` and ``OctreeDWConv`` dominate a
forward pass (about 39 ms each on one 4096-point cloud at depth 6). Here:

* :func:`nempty_neighbours` finds the 3x3x3 neighbourhood of the non-empty nodes of one depth:
  decode each node's shuffled key to ``(x, y, z, batch)``, add the 27 offsets and look the cells up,
  in a dense cell table (small depths) or by re-encoding keys and ``torch.searchsorted`` in the sorted
  keys of that depth. Only depths that need neighbours pay for them.
* :func:`octree_conv` / :func:`octree_dwconv` are gather + matmul / gather + weighted sum over those
  neighbours; :func:`octree_downsample` is the kernel-2 stride-2 conv as a gather of the 8 children.

The neighbour order (27 offsets, ``(dx+1)*9 + (dy+1)*3 + (dz+1)``) and weight layouts are ocnn's, so
weights are interchangeable with ``ocnn.nn.OctreeConv``/``OctreeDWConv`` (checked in tests/test_ops.py).
Index tensors use "padded" form: a missing neighbour points at row ``N`` of an input padded with one
zero row, so no masking is needed in the hot loop.
"""

from __future__ import annotations

import torch
from ocnn.octree import Octree
from ocnn.octree.shuffled_key import key2xyz, xyz2key

_R = torch.arange(-1, 2)
NEIGH_OFFSETS: torch.Tensor = torch.stack(torch.meshgrid(_R, _R, _R, indexing="ij"), dim=-1).view(27, 3)
"""(27, 3) int64 offsets in ocnn's order; row 13 is the centre."""


DENSE_LOOKUP_MAX_CELLS: int = 1 << 23
"""Use a dense ``(B * 8^depth)`` int32 cell table (<= 32 MiB) for neighbour lookup below this size."""


def nempty_neighbours(octree: Octree, depth: int, method: str = "auto") -> torch.Tensor:
    """3x3x3 neighbours of the non-empty nodes at ``depth``.

    Returns ``(N, 27)`` int64 indices into the non-empty nodes of ``depth`` (``-1`` where the neighbour
    is empty or outside the volume); equal to ``octree.get_neigh(depth, '333', 1, nempty=True)``.
    Neighbours never cross batch items. ``method``: ``"dense"`` (scatter node ids into a dense cell
    table, then look up; fastest), ``"search"`` (re-encode the shuffled keys of the 27 offsets and
    ``searchsorted`` them in the sorted keys; no dense memory), ``"auto"`` (dense when the table has at
    most :data:`DENSE_LOOKUP_MAX_CELLS` cells).
    """
    key = octree.key(depth, nempty=True)
    x, y, z, b = key2xyz(key, depth)
    xyz = torch.stack([x, y, z], dim=1)  # (N, 3)
    offsets = NEIGH_OFFSETS.to(key.device)
    bound = 1 << depth
    nb = xyz.unsqueeze(1) + offsets  # (N, 27, 3)
    inside = ((nb >= 0) & (nb < bound)).all(dim=2)  # (N, 27)
    cells = octree.batch_size * bound**3
    if method == "dense" or (method == "auto" and cells <= DENSE_LOOKUP_MAX_CELLS):
        lin = ((b * bound + x) * bound + y) * bound + z  # (N,) linear cell id
        table = torch.full((cells,), -1, dtype=torch.int32, device=key.device)
        table[lin] = torch.arange(key.numel(), dtype=torch.int32, device=key.device)
        delta = (offsets[:, 0] * bound + offsets[:, 1]) * bound + offsets[:, 2]  # (27,)
        q = (lin.unsqueeze(1) + delta).clamp_(0, cells - 1)
        idx = table.take(q).long()
        return idx.masked_fill_(~inside, -1)
    if method not in ("auto", "search"):
        raise ValueError(f"unknown method {method!r}")
    nb = nb.clamp(0, bound - 1)
    nkey = xyz2key(nb[..., 0], nb[..., 1], nb[..., 2], b.unsqueeze(1).expand(-1, 27), depth)
    idx = torch.searchsorted(key, nkey).clamp_(max=key.numel() - 1)
    found = inside & (key.take(idx) == nkey)
    return torch.where(found, idx, torch.full_like(idx, -1))


def to_padded_index(index: torch.Tensor, n: int) -> torch.Tensor:
    """Replace ``-1`` in an index tensor by ``n`` (the zero row appended by :func:`pad_zero_row`)."""
    return torch.where(index < 0, torch.full_like(index, n), index)


def pad_zero_row(x: torch.Tensor) -> torch.Tensor:
    """``(N, C) -> (N + 1, C)`` with a zero last row."""
    return torch.cat([x, x.new_zeros(1, x.shape[1])], dim=0)


def gather_rows(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``x[index]`` for ``x (N, C)`` and an integer ``index`` of any shape, via ``index_select``
    (several times faster than advanced indexing on CPU). Returns ``(*index.shape, C)``."""
    return x.index_select(0, index.reshape(-1)).view(*index.shape, x.shape[1])


def octree_conv(x: torch.Tensor, neigh_p: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Octree convolution on non-empty nodes.

    Args:
      x: ``(N, Cin)`` features of the non-empty nodes of one depth.
      neigh_p: ``(N, K)`` padded neighbour indices (missing = ``N``), K = 27 for a 3x3x3 kernel.
      weight: ``(K, Cin, Cout)`` (ocnn's layout).
    Returns: ``(N, Cout)``.
    """
    k, cin, cout = weight.shape
    cols = gather_rows(pad_zero_row(x), neigh_p)  # (N, K, Cin)
    return cols.reshape(-1, k * cin) @ weight.reshape(k * cin, cout)


class _DWConv(torch.autograd.Function):
    """Depthwise conv with a hand-written backward (one gradient buffer, K ``index_add_``)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, idx: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:  # noqa: ANN001
        xp = pad_zero_row(x)
        out = x.new_zeros(x.shape)
        for k in range(idx.shape[0]):  # K small gathers + fused multiply-adds beat one (N, K, C) gather
            out.addcmul_(xp.index_select(0, idx[k]), weight[k])
        ctx.save_for_backward(x, idx, weight)
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple:  # noqa: ANN001
        x, idx, weight = ctx.saved_tensors
        grad = grad.contiguous()
        gx = gw = None
        if ctx.needs_input_grad[0]:
            gxp = x.new_zeros(x.shape[0] + 1, x.shape[1])
            for k in range(idx.shape[0]):
                gxp.index_add_(0, idx[k], grad * weight[k])
            gx = gxp[:-1]
        if ctx.needs_input_grad[2]:
            xp = pad_zero_row(x)
            gw = torch.stack([(xp.index_select(0, idx[k]) * grad).sum(0) for k in range(idx.shape[0])])
        return gx, None, gw


DWCONV_GATHER_MAX: int = 1 << 20
"""Below this many gathered elements (N*K*C) :func:`octree_dwconv` does one gather + weighted sum
(few ops: cheapest for small inputs); above it, K row gathers with fused multiply-adds (less memory)."""


def octree_dwconv(
    x: torch.Tensor, neigh_p: torch.Tensor, weight: torch.Tensor, method: str = "auto"
) -> torch.Tensor:
    """Depthwise octree convolution on non-empty nodes: ``out[i] = sum_k w[k] * x[neigh[i, k]]``.

    Args:
      x: ``(N, C)``; neigh_p: ``(N, K)`` padded indices (missing = ``N``); weight: ``(K, C)``
        (ocnn's ``(K, 1, C)`` squeezed); method: ``"gather"``, ``"loop"`` or ``"auto"`` (by size).
    Returns: ``(N, C)``.
    """
    if method == "gather" or (method == "auto" and neigh_p.numel() * x.shape[1] <= DWCONV_GATHER_MAX):
        return (gather_rows(pad_zero_row(x), neigh_p) * weight).sum(1)
    return _DWConv.apply(x, neigh_p.T.contiguous(), weight)


def children_index(octree: Octree, depth: int) -> torch.Tensor:
    """The 8 children (at ``depth``) of every non-empty node at ``depth - 1``.

    Returns ``(N_{depth-1}, 8)`` int64 indices into the non-empty nodes of ``depth`` (``-1`` = empty
    child), children in key order ``x*4 + y*2 + z`` (ocnn's kernel-2 order).
    """
    return octree.children[depth].long().view(-1, 8)


def octree_downsample(x: torch.Tensor, child_p: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Kernel-2, stride-2 octree conv from depth d to d-1 (``ocnn.nn.OctreeConv([2], stride=2, nempty=True)``).

    Args:
      x: ``(N_d, Cin)``; child_p: ``(N_{d-1}, 8)`` padded child indices; weight: ``(8, Cin, Cout)``.
    Returns: ``(N_{d-1}, Cout)``.
    """
    return octree_conv(x, child_p, weight)


def octree_upsample_index(octree: Octree, depth: int) -> torch.Tensor:
    """For each non-empty node at ``depth``, the index of its parent among non-empty nodes at ``depth - 1``.

    Returns ``(N_depth,)`` int64.
    """
    child = octree.children[depth].long()
    parent = torch.arange(child.numel(), device=child.device) // 8
    return parent[child >= 0]
