"""Polar networks that share a feature stack, run as one network: how an ensemble embeds small batches.

The members of an ensemble are mostly seeds of one architecture: the shipped ``polar_ensemble_oriented`` has
eleven members with the same layers (six ``polar``, five ``polar_oriented``: they differ only after the last
features) and two more (``polar_rings8``). One after the other, each costs a dozen small kernel calls, which at
batch 1 is mostly per-call overhead. :class:`PolarStack` runs ``n`` such members at once:

- every convolution's BatchNorm (its running statistics: inference only) is folded into the convolution's
  weights and a bias;
- the first convolution reads the occupancy that all members share: one convolution with ``n x C`` outputs,
  the members' weights side by side; every later one is grouped (``groups = n``), member ``i``'s channels
  ``[i C, (i + 1) C)`` in and out; ReLU and the pairwise max-pooling act per channel as they are;
- member ``i``'s last features are ``h[:, i]`` of the ``(B, n, C, R, S)`` result, and its own head
  (:meth:`PolarNetwork.describe`, :meth:`PolarNetwork.describe_turns`) makes its descriptor.

The descriptors equal each member's own up to float rounding (the folded BatchNorm and the grouped kernels sum
in another order: 6e-8 at most on the shipped ensembles). At batch 1 on the 2 cores here the eleven-plus-two
stacks embed in about half the time of the members in turn (13-18 against 26-50 ms); from about 16 submaps on,
the grouped kernels are no faster than the members one by one (oneDNN), so the ensemble stacks only small
batches (:data:`STACK_BATCH`).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

from model.network.polar import CircularConv, PairMaxPool, PolarConfig, PolarNetwork

STACK_BATCH = 8
"""Largest batch an ensemble embeds through :class:`PolarStack` (larger ones go member by member): at 2 threads the
shipped option took 24 / 42 / 63 / 101 ms stacked against 61 / 78 / 87 / 105 ms for batches of 2 / 4 / 8 / 16."""


def feature_key(cfg: PolarConfig) -> tuple:
    """What decides the shapes of every layer of a polar network's features: networks with equal keys stack."""
    return cfg.grid, tuple(cfg.channels), cfg.head_convs, cfg.halved_rings


def folded(layer: CircularConv) -> tuple[torch.Tensor, torch.Tensor]:
    """A convolution and its BatchNorm (running statistics) as one convolution: ``(weight, bias)``."""
    norm = layer.norm
    scale = norm.weight / torch.sqrt(norm.running_var + norm.eps)
    return layer.conv.weight * scale[:, None, None, None], norm.bias - norm.running_mean * scale


class PolarStack:
    """``n`` polar networks with equal :func:`feature_key` run as one network of stacked and grouped convolutions
    (module docstring); a snapshot of their weights, for inference (eval mode) only."""

    def __init__(self, members: Sequence[PolarNetwork]) -> None:
        keys = {feature_key(m.cfg) for m in members}
        if len(keys) != 1:
            raise ValueError(f"members stack only when their features have the same layers, got {len(keys)} kinds")
        if any(m.training for m in members):
            raise ValueError("a stack folds BatchNorm's running statistics: put the members in eval mode first")
        self.members = list(members)
        self.layers: list[PairMaxPool | tuple[torch.Tensor, torch.Tensor, int]] = []
        with torch.no_grad():
            for i, layers in enumerate(zip(*(m.features for m in members), strict=True)):
                if isinstance(layers[0], PairMaxPool):
                    self.layers.append(layers[0])
                    continue
                weights, biases = zip(*(folded(layer) for layer in layers), strict=True)
                self.layers.append((torch.cat(weights).contiguous(), torch.cat(biases), 1 if i == 0 else len(members)))

    def features(self, occupancy: torch.Tensor) -> torch.Tensor:
        """``(B, C_in, rings, sectors)`` occupancy -> ``(B, n, C, out_rings, out_sectors)``: each member's last features."""
        h = occupancy
        for layer in self.layers:
            if isinstance(layer, PairMaxPool):
                h = layer(h)
                continue
            weight, bias, groups = layer
            h = F.conv2d(F.pad(h, (1, 1, 0, 0), mode="circular"), weight, bias, padding=(1, 0), groups=groups).relu_()
        return h.view(h.shape[0], len(self.members), -1, *h.shape[2:])

    def embed(self, occupancy: torch.Tensor, turns: Sequence[int]) -> list[torch.Tensor]:
        """Each member's L2-normalised descriptors of ``occupancy``: ``(B, D)``, or ``(B, turns[i], D)`` where ``turns[i]
        > 1`` (:meth:`PolarNetwork.describe_turns`)."""
        h = self.features(occupancy)
        return [m.describe_turns(h[:, i], n_rot) if n_rot > 1 else m.describe(h[:, i])
                for i, (m, n_rot) in enumerate(zip(self.members, turns, strict=True))]
