"""Backbone h(.): points -> octree -> stem convs -> OctFormer stages with downsampling between them.

Returns the patch features ``f_o`` of the non-empty nodes at each feature depth ``o``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from model.network.attention import OctFormerBlock
from model.network.config import NetworkConfig
from model.network.octree_input import OctreeBatch
from model.network.ops import octree_conv, octree_downsample


class _OctreeKernelBN(nn.Module):
    """A learned octree kernel ``weight (K, Cin, Cout)`` (ocnn layout), then BN (and ReLU when ``relu``);
    subclasses say which nodes the kernel reads (:meth:`apply_kernel`)."""

    KERNEL: int

    def __init__(self, cin: int, cout: int, relu: bool) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(self.KERNEL, cin, cout))
        nn.init.xavier_uniform_(self.weight.view(self.KERNEL * cin, cout))
        self.bn = nn.BatchNorm1d(cout)
        self.relu = relu

    def apply_kernel(self, x: torch.Tensor, batch: OctreeBatch, depth: int) -> torch.Tensor:
        raise NotImplementedError

    def forward(self, x: torch.Tensor, batch: OctreeBatch, depth: int) -> torch.Tensor:
        x = self.bn(self.apply_kernel(x, batch, depth))
        return F.relu(x) if self.relu else x


class OctreeConvBN(_OctreeKernelBN):
    """3x3x3 octree conv on non-empty nodes + BN + ReLU: ``(N_depth, Cin) -> (N_depth, Cout)``."""

    KERNEL = 27

    def __init__(self, cin: int, cout: int, relu: bool = True) -> None:
        super().__init__(cin, cout, relu)

    def apply_kernel(self, x: torch.Tensor, batch: OctreeBatch, depth: int) -> torch.Tensor:
        return octree_conv(x, batch.neighbours_padded(depth), self.weight)


class Downsample(_OctreeKernelBN):
    """Kernel-2 stride-2 octree conv (depth d -> d-1, OctFormer's ``Downsample``) + BN (+ ReLU):
    ``(N_depth, Cin) -> (N_{depth-1}, Cout)``."""

    KERNEL = 8

    def __init__(self, cin: int, cout: int, relu: bool = False) -> None:
        super().__init__(cin, cout, relu)

    def apply_kernel(self, x: torch.Tensor, batch: OctreeBatch, depth: int) -> torch.Tensor:
        return octree_downsample(x, batch.children_padded(depth), self.weight)


class Stem(nn.Module):
    """OctFormer's patch embedding: input features at ``octree_depth`` -> stage-0 depth.

    ``[conv3 | linear] -> (down -> [conv3]) x m``, with BN + ReLU, m = octree_depth - stage-0 depth.
    """

    def __init__(self, config: NetworkConfig) -> None:
        super().__init__()
        self.depth = config.octree_depth
        m = config.octree_depth - config.stages[0].depth
        if len(config.stem_channels) != m or m < 0:
            raise ValueError(f"stem_channels needs {m} entries, got {config.stem_channels}")
        chans = [*config.stem_channels, config.stages[0].channels]
        cin = config.input_channels
        self.conv_in = config.stem_conv_at_input
        if m == 0:
            self.inp = OctreeConvBN(cin, chans[0]) if self.conv_in else nn.Linear(cin, chans[0])
        elif self.conv_in:
            self.inp = OctreeConvBN(cin, chans[0])
        else:
            self.inp = nn.Sequential(nn.Linear(cin, chans[0]), nn.BatchNorm1d(chans[0]), nn.ReLU())
        self.downs = nn.ModuleList(Downsample(chans[i], chans[i + 1], relu=True) for i in range(m))
        self.convs = nn.ModuleList(
            OctreeConvBN(chans[i + 1], chans[i + 1]) if config.stem_convs else nn.Identity() for i in range(m)
        )

    def forward(self, x: torch.Tensor, batch: OctreeBatch) -> torch.Tensor:
        """``(N_D, 6) -> (N_{stage0}, C_0)``."""
        d = self.depth
        x = self.inp(x, batch, d) if self.conv_in else self.inp(x)
        for down, conv in zip(self.downs, self.convs, strict=True):
            x = down(x, batch, d)
            d -= 1
            if not isinstance(conv, nn.Identity):
                x = conv(x, batch, d)
        return x


class Backbone(nn.Module):
    """h(.): OctFormer on the octree; returns ``{depth: (N_depth, C_depth)}`` for ``feature_depths``."""

    def __init__(self, config: NetworkConfig) -> None:
        super().__init__()
        self.config = config
        depths = [s.depth for s in config.stages]
        if depths != list(range(depths[0], depths[0] - len(depths), -1)):
            raise ValueError(f"stage depths must be consecutive and decreasing, got {depths}")
        if not set(config.feature_depths) <= set(depths):
            raise ValueError(f"feature_depths {config.feature_depths} not among stage depths {depths}")
        self.stem = Stem(config)
        total = sum(s.blocks for s in config.stages)
        rates = torch.linspace(0, config.drop_path, max(total, 1)).tolist()
        self.stages = nn.ModuleList()
        self.downs = nn.ModuleList()
        i = 0
        for j, s in enumerate(config.stages):
            blocks = []
            for b in range(s.blocks):
                dil = 1 if b % 2 == 0 else s.dilation
                blocks.append(OctFormerBlock(s.channels, s.heads, s.window, dil, config.mlp_ratio, rates[i]))
                i += 1
            self.stages.append(nn.ModuleList(blocks))
            if j + 1 < len(config.stages):
                self.downs.append(Downsample(s.channels, config.stages[j + 1].channels))
        self.norms = nn.ModuleDict(
            {str(s.depth): nn.LayerNorm(s.channels) for s in config.stages if s.depth in config.feature_depths}
        )

    def channels(self, depth: int) -> int:
        """Feature channels at ``depth``."""
        return next(s.channels for s in self.config.stages if s.depth == depth)

    def forward(self, batch: OctreeBatch) -> dict[int, torch.Tensor]:
        """Patch features ``{o: (N_o, C_o)}`` of the non-empty nodes at each feature depth."""
        x = self.stem(batch.input_features(), batch)
        out: dict[int, torch.Tensor] = {}
        for j, s in enumerate(self.config.stages):
            for blk in self.stages[j]:
                x = blk(x, batch, s.depth)
            if s.depth in self.config.feature_depths:
                out[s.depth] = self.norms[str(s.depth)](x)
            if j + 1 < len(self.config.stages):
                x = self.downs[j](x, batch, s.depth)
        return out
