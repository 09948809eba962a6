"""Named configurations of the retrieval network (paper Section 3.2) and helpers for ``agloc model info``.

Four presets: ``paper`` (the published size, about 34.5 M parameters, sized after HOTFormerLoc's
CS-Campus3D setup: octree depth 7, full depth 2, an OctFormer stage at depth 5, features at depths
4, 3, 2, 256-d descriptor), ``small`` (sized for 2-core CPU training and serving), ``tiny`` (tests), and
``polar``: not the paper's OctFormer but the plan-view network of :mod:`model.network.polar` (a config
whose ``polar`` field is set builds that network; its octree fields are unused).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

import torch

from model.contract import DESCRIPTOR_DIM
from model.network.polar import PolarConfig


@dataclass(frozen=True)
class StageConfig:
    """One OctFormer stage: ``blocks`` attention blocks on the non-empty nodes of octree ``depth``."""

    depth: int
    channels: int
    blocks: int
    heads: int
    window: int = 32
    """Window size K (tokens per attention window)."""
    dilation: int = 4
    """Dilation D used by every odd block (even blocks use D = 1), as OctFormer alternates."""


@dataclass(frozen=True)
class NetworkConfig:
    """Everything that determines the network's architecture and its SSL/loss hyper-parameters."""

    name: str
    octree_depth: int
    full_depth: int
    stem_channels: tuple[int, ...]
    """Channels after each stem level, from ``octree_depth`` down (one entry per stem downsampling)."""
    stages: tuple[StageConfig, ...]
    feature_depths: tuple[int, ...] = (4, 3, 2)
    """Octree depths whose patch features feed the aggregator and the patch-level SSL."""
    stem_conv_at_input: bool = True
    """Run a 3x3x3 octree conv at the input depth (costly at depth 7/6); else a per-node linear layer."""
    stem_convs: bool = True
    """Run a 3x3x3 octree conv after each stem downsampling (else the stem is linear + kernel-2 convs only)."""
    # Aggregator (SALSA-style, one per feature depth).
    agg_tokens: int = 16
    agg_dim: int = 64
    agg_fuser_blocks: int = 4
    agg_mlp_ratio: float = 2.0
    descriptor_dim: int = DESCRIPTOR_DIM
    # Attention blocks.
    mlp_ratio: float = 2.0
    drop_path: float = 0.0
    # Patch-level SSL (SelfPatch-style) at ``feature_depths``.
    ssl_positives: int = 4
    ssl_agg_blocks: int = 1
    ssl_agg_heads: int = 4
    ssl_head_hidden: int = 256
    ssl_head_bottleneck: int = 64
    ssl_out_dim: int = 1024
    teacher_temp: float = 0.04
    student_temp: float = 0.1
    center_momentum: float = 0.9
    ema_momentum: float = 0.996
    warmup_epochs: int = 20
    epochs: int = 300
    ssl_weight: float = 0.1
    """lambda in L_total = L_global + lambda * L_SSL."""
    triplet_margin: float = 0.3
    """Margin on squared L2 distances of L2-normalised descriptors (range [0, 4])."""
    lr: float = 5e-4
    """Learning rate (paper: 5e-4)."""
    optimizer: str = "adamw"
    """Not in the paper: AdamW (betas 0.9/0.999) with ``weight_decay``, cosine decay after a linear warm-up."""
    weight_decay: float = 1e-4
    batch_queries: int = 8
    """Not in the paper: ground queries per step, each with one aerial positive (plus the other pairs'
    aerial submaps as in-batch negatives), i.e. 2 * batch_queries clouds per step."""
    polar: PolarConfig | None = None
    """Set: the network is :class:`model.network.polar.PolarNetwork` with this grid (octree fields unused)."""
    members: tuple[NetworkConfig, ...] = ()
    """Set: the network is a :class:`model.network.ensemble.EnsembleNetwork` of these (octree and polar fields
    unused); built from trained members by ``agloc model ensemble``, never trained as a whole."""
    notes: dict[str, str] = field(default_factory=dict, compare=False)

    @property
    def query_rotations(self) -> int:
        """Test-time rotations a query at an unknown heading needs (``yaw_tta``): 1 for a heading-invariant network,
        a polar network's ``out_sectors`` when it keeps its sectors (``sector_pooling="none"``), an ensemble's
        largest member's."""
        if self.members:
            return max(m.query_rotations for m in self.members)
        if self.polar is not None and self.polar.sector_pooling == "none":
            return self.polar.out_sectors
        return 1

    @property
    def input_channels(self) -> int:
        """Per-node input features: global xyz in [-1, 1] (3) + offset of the mean point in its voxel (3)."""
        return 6

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict (the model card stores it)."""
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> NetworkConfig:
        """Inverse of :meth:`to_dict` (lists become tuples)."""
        d = dict(d)
        d["stages"] = tuple(StageConfig(**s) for s in d["stages"])
        d["stem_channels"] = tuple(d["stem_channels"])
        d["feature_depths"] = tuple(d["feature_depths"])
        if d.get("polar") is not None:
            d["polar"] = PolarConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d["polar"].items()})
        d["members"] = tuple(NetworkConfig.from_dict(m) for m in d.get("members", ()))
        known = {f.name for f in dataclasses.fields(NetworkConfig)}
        return NetworkConfig(**{k: v for k, v in d.items() if k in known})

    def to_json(self) -> str:
        """Canonical JSON (sorted keys), used in the model card and for config hashing."""
        return json.dumps(self.to_dict(), sort_keys=True)


PAPER = NetworkConfig(
    name="paper",
    octree_depth=7,
    full_depth=2,
    stem_channels=(64, 128),
    stages=(
        StageConfig(depth=5, channels=256, blocks=2, heads=8, window=48, dilation=4),
        StageConfig(depth=4, channels=384, blocks=6, heads=12, window=48, dilation=4),
        StageConfig(depth=3, channels=384, blocks=4, heads=12, window=48, dilation=2),
        StageConfig(depth=2, channels=384, blocks=2, heads=12, window=64, dilation=1),
    ),
    agg_tokens=16,
    agg_dim=216,
    agg_mlp_ratio=2.0,
    mlp_ratio=4.0,
    drop_path=0.1,
    ssl_head_hidden=1024,
    ssl_head_bottleneck=256,
    ssl_out_dim=4096,
    notes={
        "sizing": "OctFormer/HOTFormerLoc widths (256 at depth 5, 384 below, MLP ratio 4); blocks 2/6/4/2 and "
        "aggregator d=216 chosen so the retrieval network (without the training-only SSL heads) has "
        "34,505,216 parameters (paper: 34.5 M)"
    },
)

SMALL = NetworkConfig(
    name="small",
    octree_depth=6,
    full_depth=2,
    stem_channels=(32, 48),
    stem_conv_at_input=False,
    stem_convs=False,
    stages=(
        StageConfig(depth=4, channels=64, blocks=2, heads=4, window=32, dilation=4),
        StageConfig(depth=3, channels=96, blocks=2, heads=4, window=32, dilation=2),
        StageConfig(depth=2, channels=128, blocks=1, heads=4, window=64, dilation=1),
    ),
    agg_tokens=8,
    agg_dim=64,
    ssl_head_hidden=256,
    ssl_head_bottleneck=64,
    ssl_out_dim=1024,
    notes={
        "sizing": "depth 6 leaves -> per-node linear -> two kernel-2 stride-2 convs (no 3x3x3 conv and no "
        "attention at depths 6/5: they cost half the CPU time) -> OctFormer stages at depths 4, 3, 2; "
        "meets <= 30 ms batch-1 and >= 60 submaps/s at batch 32 on 2 CPU cores (bench/bench_model.py)"
    },
)

TINY = NetworkConfig(
    name="tiny",
    octree_depth=5,
    full_depth=2,
    stem_channels=(8,),
    stem_conv_at_input=False,
    stages=(
        StageConfig(depth=4, channels=16, blocks=2, heads=2, window=16, dilation=2),
        StageConfig(depth=3, channels=24, blocks=1, heads=2, window=16, dilation=1),
        StageConfig(depth=2, channels=32, blocks=1, heads=2, window=16, dilation=1),
    ),
    agg_tokens=4,
    agg_dim=16,
    agg_fuser_blocks=2,
    descriptor_dim=DESCRIPTOR_DIM,
    ssl_head_hidden=32,
    ssl_head_bottleneck=16,
    ssl_out_dim=64,
    warmup_epochs=1,
    epochs=4,
)

POLAR = NetworkConfig(
    name="polar",
    octree_depth=0,
    full_depth=0,
    stem_channels=(),
    stages=(),
    feature_depths=(),
    polar=PolarConfig(),
    notes={
        "sizing": "32 rings x 64 sectors over the 50 m disc, occupancy at 1 / 3 / 6 / 10 m above ground; circular "
        "convolutions 16-32-64-128(+128) channels; 0.51 M parameters (model.network.polar)"
    },
)


def _polar_variant(name: str, polar: PolarConfig, sizing: str) -> NetworkConfig:
    """``polar`` with another grid or pooling (``polar``), named ``name``; ``sizing`` its card note."""
    return dataclasses.replace(POLAR, name=name, polar=polar, notes={"sizing": sizing})


POLAR_SPECTRUM = _polar_variant(
    "polar_spectrum", PolarConfig(sector_pooling="spectrum"),
    "polar's grid and convolutions; the sectors pooled to their maximum and the magnitudes of their "
    "Fourier transform (16 sectors: frequencies 0-8), a head 5,120 -> 256 (model.network.polar)")

POLAR_RINGS8 = _polar_variant(
    "polar_rings8", PolarConfig(ring_pools=2),
    "polar's grid and convolutions; the rings halved by the first two poolings only, so 8 rings of "
    "6.25 m (not 4 of 12.5 m) reach the sector pooling, a head 2,048 -> 256; 0.77 M parameters "
    "(model.network.polar)")

POLAR_ORIENTED = _polar_variant(
    "polar_oriented", PolarConfig(sector_pooling="none"),
    "polar's grid and convolutions; the 16 sectors of the last stage kept (not heading invariant: "
    "train with --yaw-span; queried under its 16 rotations), a head 8,192 -> 256; 2.34 M parameters "
    "(model.network.polar)")

CONFIGS: dict[str, NetworkConfig] = {c.name: c for c in (PAPER, SMALL, TINY, POLAR, POLAR_SPECTRUM, POLAR_RINGS8,
                                                        POLAR_ORIENTED)}


def get_config(name: str) -> NetworkConfig:
    """The named preset (``paper``, ``small``, ``tiny``, ``polar``, ``polar_spectrum``, ``polar_rings8``,
    ``polar_oriented``); raises ``KeyError`` listing the names."""
    try:
        return CONFIGS[name]
    except KeyError:
        raise KeyError(f"unknown network config {name!r}; known: {sorted(CONFIGS)}") from None


def count_parameters(module: torch.nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters (elements) of ``module``."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


def describe(config: NetworkConfig, model: torch.nn.Module | None = None) -> str:
    """A human-readable summary for ``agloc model info`` (builds the model when ``model`` is None)."""
    if model is None:
        from model.network.model import build_network

        model = build_network(config)
    if config.members:
        return "\n".join([f"config {config.name}: ensemble of {len(config.members)} networks, descriptors concatenated "
                          f"and projected to {config.descriptor_dim}"]
                         + [f"  member {i}: " + describe(m, sub).splitlines()[0]
                            for i, (m, sub) in enumerate(zip(config.members, model.members, strict=True))]
                         + [f"  parameters (retrieval network): {count_parameters(model):,}"])
    if config.polar is not None:
        g = config.polar
        return "\n".join([
            f"config {config.name}: polar plan-view network, {g.rings} rings x {g.sectors} sectors, occupancy at "
            f"{list(g.heights_m)} m above ground",
            f"  circular convolutions {list(g.channels)} (+{g.head_convs}), sector pooling {g.sector_pooling}, descriptor "
            f"{config.descriptor_dim}",
            f"  parameters (retrieval network): {count_parameters(model):,}",
        ])
    lines = [
        f"config {config.name}: octree depth {config.octree_depth} (full depth {config.full_depth}), "
        f"input features {config.input_channels}",
        f"  stem channels {list(config.stem_channels)} (3x3x3 conv at input depth: {config.stem_conv_at_input}, "
        f"after each downsampling: {config.stem_convs})",
    ]
    for s in config.stages:
        lines.append(
            f"  stage @depth {s.depth}: {s.channels} ch, {s.blocks} blocks, {s.heads} heads, "
            f"window K={s.window}, dilation D=1/{s.dilation}"
        )
    lines.append(
        f"  aggregator @depths {list(config.feature_depths)}: {config.agg_tokens} tokens x {config.agg_dim} d, "
        f"descriptor {config.descriptor_dim}"
    )
    sub = getattr(model, "parameter_breakdown", None)
    if callable(sub):
        for k, v in sub().items():
            lines.append(f"  params {k}: {v:,}")
    lines.append(f"  parameters (retrieval network): {count_parameters(model):,}")
    return "\n".join(lines)
