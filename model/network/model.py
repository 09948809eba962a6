"""RetrievalModel f(.) = a(h(.)): backbone + multi-scale aggregator, optionally returning patch features."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from model.network.aggregator import MultiScaleAggregator
from model.network.backbone import Backbone
from model.network.config import NetworkConfig, count_parameters
from model.network.ensemble import EnsembleNetwork
from model.network.octree_input import OctreeBatch
from model.network.polar import PolarNetwork


@dataclass
class RetrievalOutput:
    """Descriptor ``(B, D)`` plus, for SSL, patch features ``{o: (N_o, C_o)}`` and the octree batch
    (whose ``neighbours(o)`` gives the 3x3x3 octree neighbours of the patches)."""

    descriptor: torch.Tensor
    patches: dict[int, torch.Tensor]
    batch: OctreeBatch


class RetrievalModel(nn.Module):
    """The retrieval network of paper Section 3.2 (student side; SSL heads live in :mod:`.ssl`)."""

    def __init__(self, config: NetworkConfig) -> None:
        super().__init__()
        self.config = config
        self.backbone = Backbone(config)
        self.aggregator = MultiScaleAggregator(
            {d: self.backbone.channels(d) for d in config.feature_depths},
            config.agg_tokens,
            config.agg_dim,
            config.agg_fuser_blocks,
            config.agg_mlp_ratio,
            config.descriptor_dim,
        )

    def make_batch(self, points: torch.Tensor) -> OctreeBatch:
        """``(B, N, 3)`` points in ``[-1, 1]`` -> octree batch at the config's depth."""
        return OctreeBatch.from_points(points, self.config.octree_depth, self.config.full_depth)

    def forward_batch(self, batch: OctreeBatch) -> RetrievalOutput:
        """Run on a prepared octree batch."""
        feats = self.backbone(batch)
        depths = self.config.feature_depths
        desc = self.aggregator(
            feats, {d: batch.batch_id(d) for d in depths}, {d: batch.batch_counts(d) for d in depths}
        )
        return RetrievalOutput(desc, feats, batch)

    def forward(self, points: torch.Tensor, return_patches: bool = False) -> torch.Tensor | RetrievalOutput:
        """``(B, N, 3)`` float in ``[-1, 1]`` -> ``(B, descriptor_dim)`` L2-normalised descriptors
        (or a :class:`RetrievalOutput` when ``return_patches``)."""
        out = self.forward_batch(self.make_batch(points))
        return out if return_patches else out.descriptor

    def parameter_breakdown(self) -> dict[str, int]:
        """Parameters per part (stem, each stage, aggregator)."""
        bb = self.backbone
        parts = {"stem": count_parameters(bb.stem)}
        for j, s in enumerate(self.config.stages):
            n = count_parameters(bb.stages[j])
            if j < len(bb.downs):
                n += count_parameters(bb.downs[j])
            parts[f"stage@{s.depth}"] = n
        parts["norms"] = count_parameters(bb.norms)
        parts["aggregator"] = count_parameters(self.aggregator)
        return parts


def build_network(config: NetworkConfig) -> RetrievalModel | PolarNetwork | EnsembleNetwork:
    """The retrieval network of ``config``: :class:`PolarNetwork` when ``config.polar`` is set, else the
    paper's :class:`RetrievalModel`; an :class:`EnsembleNetwork` of those when ``config.members`` is set."""
    if config.members:
        if any(m.members for m in config.members):
            raise ValueError(f"{config.name}: an ensemble's members cannot be ensembles")
        return EnsembleNetwork([build_network(m) for m in config.members],
                               [m.descriptor_dim for m in config.members], config.descriptor_dim)
    if config.polar is not None:
        return PolarNetwork(config.polar, config.descriptor_dim)
    return RetrievalModel(config)
