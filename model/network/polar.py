"""The polar network: a plan-view retrieval network that is invariant to the query's heading by construction.

A ground scanner and an airborne one agree on *where* things stand (façades, walls, trunks and crowns seen
from the street; roofs, walls and crowns seen from the air) far better than on how each looks, and the
heading of a ground scan is unknown. So this network looks at the submap in plan view, on a polar grid
around its centre:

1. **Occupancy** (:func:`polar_occupancy`): ``rings x sectors`` cells of the inscribed disc (radius 1 of
   the ``[-1, 1]`` submap, 50 m); channel ``c`` is 1 where some point stands at least ``heights_m[c]`` above
   the submap's ground (occupancy, not counts, so the scanner's density does not matter).
2. **Features**: 3 x 3 convolutions, circular along the sectors and zero-padded along the rings, each with
   BatchNorm and ReLU; max-pooling (:class:`PairMaxPool`) halves the rings after every stage but the last (or
   the first ``ring_pools`` of them) and, from the second stage on, the sectors too. A rotation of the submap about
   its centre by ``k`` sectors shifts the features circularly along the sectors (exactly for ``k`` a
   multiple of the total sector pooling, about so in between).
3. **Heading invariance** (:func:`pool_sectors`): per ring and channel, the maximum and the mean over the
   sectors, or the maximum and the magnitudes of the Fourier transform along them (``sector_pooling``), which
   a circular shift does not change; a linear layer maps them to the descriptor, L2-normalised. The one
   exception, ``sector_pooling="none"`` (preset ``polar_oriented``), keeps the sectors: that descriptor turns
   with the heading and is queried under test-time rotations (``yaw_tta``), which for whole sectors of the
   last stage are shifts of its last features (:meth:`PolarNetwork.embed_turns`: one pass for all of them).

Input contract as the OctFormer network's (:mod:`model.preprocess`): ``(B, N, 3)`` in ``[-1, 1]``, x, y
from the centre, z above the centre's ground, all divided by 50 m. It has no patch features, so it trains
without the patch-level SSL term.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from model.contract import TILE_SIZE_M


@dataclass(frozen=True)
class PolarConfig:
    """The polar grid and the convolution widths of :class:`PolarNetwork`."""

    rings: int = 32
    """Rings of the polar grid over radius 0..1 (50 m): 1.56 m each for 32."""
    sectors: int = 64
    """Sectors over the full circle (5.6 degrees each for 64)."""
    heights_m: tuple[float, ...] = (1.0, 3.0, 6.0, 10.0)
    """Occupancy channels: points at least this many metres above the submap's ground."""
    channels: tuple[int, ...] = (16, 32, 64, 128)
    """Output channels of the convolution stages."""
    head_convs: int = 1
    """Extra convolutions of the last stage's width after the last stage."""
    ring_pools: int | None = None
    """How many of the poolings between stages halve the rings (the first ones); None: all of them. Fewer keep
    more rings, a finer radial layout, to the sector pooling (``out_rings``)."""
    sector_pooling: str = "max_mean"
    """How the last features become invariant to a circular shift along the sectors: ``max_mean`` (the maximum
    and the mean over the sectors) or ``spectrum`` (the maximum and the magnitudes of the discrete Fourier
    transform along the sectors, every frequency from 0 to ``out_sectors // 2``; frequency 0 is the mean); or
    ``none``: the sectors kept, so the descriptor is *not* heading invariant (it keeps where things stand
    around the centre, not only how far) and a query at an unknown heading needs test-time rotations
    (``yaw_tta`` with ``out_sectors`` rotations turns the query onto the sector grid within half a sector)."""

    def __post_init__(self) -> None:
        pools = len(self.channels) - 1
        if self.ring_pools is not None and not 0 <= self.ring_pools <= pools:
            raise ValueError(f"ring_pools ({self.ring_pools}) must lie in 0..{pools} for {len(self.channels)} stages")
        if self.rings % (2**self.halved_rings) or self.sectors % (2 ** max(0, pools - 1)):
            raise ValueError(f"rings ({self.rings}) must divide by {2**self.halved_rings} and sectors "
                             f"({self.sectors}) by {2 ** max(0, pools - 1)} for {len(self.channels)} stages")
        if list(self.heights_m) != sorted(self.heights_m) or not self.heights_m:
            raise ValueError("heights_m must be a non-empty increasing sequence")
        if self.sector_pooling not in SECTOR_POOLINGS:
            raise ValueError(f"sector_pooling must be one of {SECTOR_POOLINGS}, not {self.sector_pooling!r}")

    @property
    def grid(self) -> tuple[int, int, tuple[float, ...]]:
        """``(rings, sectors, heights_m)``: what :func:`polar_occupancy` depends on (networks that share it can share
        the occupancy)."""
        return self.rings, self.sectors, tuple(self.heights_m)

    @property
    def halved_rings(self) -> int:
        """Poolings that halve the rings: ``ring_pools``, else every one between the stages."""
        return len(self.channels) - 1 if self.ring_pools is None else self.ring_pools

    def pool_size(self, stage: int) -> tuple[int, int]:
        """``(rings, sectors)`` factor of the max-pooling before ``stage`` (1 ..): the rings halve for the first
        :attr:`halved_rings`, the sectors from the second on."""
        return (2 if stage <= self.halved_rings else 1), (1 if stage == 1 else 2)

    @property
    def out_rings(self) -> int:
        """Rings left after pooling."""
        return self.rings // 2**self.halved_rings

    @property
    def out_sectors(self) -> int:
        """Sectors left after pooling."""
        return self.sectors // 2 ** max(0, len(self.channels) - 2)

    @property
    def pooled_per_ring(self) -> int:
        """Values per ring and channel that :func:`pool_sectors` gives."""
        if self.sector_pooling == "none":
            return self.out_sectors
        return 2 if self.sector_pooling == "max_mean" else 2 + self.out_sectors // 2


SECTOR_POOLINGS = ("max_mean", "spectrum", "none")


def pool_sectors(h: torch.Tensor, pooling: str) -> torch.Tensor:
    """``(B, C, R, S)`` features -> ``(B, C * R * P)`` values that a circular shift along ``S`` leaves as they
    are: the maximum, then the mean (``max_mean``, ``P = 2``) or the DFT magnitudes ``|X_f| / S`` for
    ``f = 0 .. S // 2`` (``spectrum``, ``P = 2 + S // 2``; ``X_0 / S`` is the mean); or, ``none``, the
    features as they are (``P = S``): a shift permutes them, the descriptor turns with the heading."""
    if pooling == "none":
        return h.permute(0, 3, 1, 2).flatten(1)
    peak = h.amax(dim=3, keepdim=True)
    if pooling == "max_mean":
        rest = h.mean(dim=3, keepdim=True)
    else:
        rest = torch.fft.rfft(h.float(), dim=3).abs() / h.shape[3]
    return torch.cat([peak, rest.to(h.dtype)], dim=3).permute(0, 3, 1, 2).flatten(1)  # (B, P, C, R) order


def polar_occupancy(points: torch.Tensor, cfg: PolarConfig) -> torch.Tensor:
    """``(B, N, 3)`` points in ``[-1, 1]`` -> ``(B, C, rings, sectors)`` float32 occupancy (1 or 0), ``C =
    len(cfg.heights_m)``; ring ``i`` covers radii ``[i, i + 1) / rings``, sector ``j`` azimuths ``[j, j + 1) *
    2 pi / sectors`` counter-clockwise from +x; points outside the unit disc are left out."""
    b, n, _ = points.shape
    c, rr, ss = len(cfg.heights_m), cfg.rings, cfg.sectors
    x, y, z = points.float().unbind(-1)
    r = torch.hypot(x, y)
    ring = (r * rr).long().clamp_max(rr - 1)
    sector = torch.floor(torch.atan2(y, x) * (ss / (2 * math.pi))).long() % ss
    thresholds = torch.tensor(cfg.heights_m, dtype=torch.float32, device=points.device) / (TILE_SIZE_M / 2)
    valid = (z[..., None] >= thresholds) & (r < 1.0)[..., None]  # (B, N, C)
    batch = torch.arange(b, device=points.device).view(b, 1, 1)
    chan = torch.arange(c, device=points.device).view(1, 1, c)
    cell = ((batch * c + chan) * rr + ring[..., None]) * ss + sector[..., None]
    out = torch.zeros(b * c * rr * ss, dtype=torch.float32, device=points.device)
    out[cell[valid]] = 1.0
    return out.view(b, c, rr, ss)


class CircularConv(nn.Module):
    """3 x 3 convolution, circular along the sectors (last axis), zero-padded along the rings; BN, ReLU."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, 3, padding=0, bias=False)
        self.norm = nn.BatchNorm2d(c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, C_in, R, S)`` -> ``(B, C_out, R, S)``."""
        x = F.pad(F.pad(x, (1, 1, 0, 0), mode="circular"), (0, 0, 1, 1))
        return F.relu(self.norm(self.conv(x)))


class PairMaxPool(nn.Module):
    """Max-pooling by ``size`` = ``(rings, sectors)`` factors of 1 or 2. Without gradients (embedding) the maximum of
    neighbouring pairs: the same values as ``nn.MaxPool2d(size)``, bitwise, at a tenth to a fortieth of its time on
    this CPU (no indices); with gradients ``F.max_pool2d`` itself, whose gradient goes to one of tied inputs where
    ``torch.maximum``'s splits it, so training is what it was."""

    def __init__(self, size: tuple[int, int]) -> None:
        super().__init__()
        if not set(size) <= {1, 2}:
            raise ValueError(f"pool factors must be 1 or 2, got {size}")
        self.size = size

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, C, R, S)`` -> ``(B, C, R / size[0], S / size[1])`` (R, S even where halved)."""
        if torch.is_grad_enabled() and x.requires_grad:
            return F.max_pool2d(x, self.size)
        if self.size[0] == 2:
            x = torch.maximum(x[:, :, 0::2], x[:, :, 1::2])
        if self.size[1] == 2:
            x = torch.maximum(x[..., 0::2], x[..., 1::2])
        return x


class PolarNetwork(nn.Module):
    """Points -> polar occupancy -> circular convolutions -> sector max and mean -> linear -> L2 (module docstring)."""

    def __init__(self, cfg: PolarConfig, descriptor_dim: int) -> None:
        super().__init__()
        self.cfg = cfg
        layers: list[nn.Module] = []
        c_in = len(cfg.heights_m)
        for i, c_out in enumerate(cfg.channels):
            if i:
                layers.append(PairMaxPool(cfg.pool_size(i)))
            layers.append(CircularConv(c_in, c_out))
            c_in = c_out
        layers.extend(CircularConv(c_in, c_in) for _ in range(cfg.head_convs))
        self.features = nn.Sequential(*layers)
        self.head = nn.Linear(cfg.pooled_per_ring * c_in * cfg.out_rings, descriptor_dim)

    def forward(self, points: torch.Tensor, return_patches: bool = False) -> torch.Tensor:
        """``(B, N, 3)`` float in ``[-1, 1]`` -> ``(B, descriptor_dim)`` L2-normalised descriptors."""
        if return_patches:
            raise ValueError("the polar network has no patch features (train it without SSL)")
        return self.embed_occupancy(polar_occupancy(points, self.cfg))

    def embed_occupancy(self, occupancy: torch.Tensor) -> torch.Tensor:
        """``(B, C, rings, sectors)`` :func:`polar_occupancy` -> ``(B, descriptor_dim)`` L2-normalised descriptors."""
        return self.describe(self.features(occupancy))

    def describe(self, h: torch.Tensor) -> torch.Tensor:
        """``(B, C, out_rings, out_sectors)`` last features -> ``(B, descriptor_dim)`` L2-normalised descriptors."""
        return F.normalize(self.head(pool_sectors(h, self.cfg.sector_pooling)), dim=1)

    def turns_by_shift(self, n_rot: int) -> bool:
        """Whether :meth:`embed_turns` gives ``n_rot`` rotations: a network that keeps its sectors, ``out_sectors``
        a multiple of ``n_rot``."""
        return self.cfg.sector_pooling == "none" and n_rot >= 1 and self.cfg.out_sectors % n_rot == 0

    def embed_turns(self, occupancy: torch.Tensor, n_rot: int) -> torch.Tensor:
        """``(B, C, rings, sectors)`` occupancy -> ``(B, n_rot, descriptor_dim)``: rotation ``r`` is the submap turned
        by ``2 pi r / n_rot`` counter-clockwise, computed from one pass as the last features shifted by ``r *
        out_sectors / n_rot`` sectors (:meth:`describe_turns`). Every layer commutes with a circular shift along the
        sectors that is a multiple of the pooling still to come, so this equals :meth:`embed_occupancy` of the
        occupancy shifted by ``r * sectors / n_rot`` (the cloud itself turned gives that occupancy but for points on
        a sector edge)."""
        return self.describe_turns(self.features(occupancy), n_rot)

    def describe_turns(self, h: torch.Tensor, n_rot: int) -> torch.Tensor:
        """``(B, C, out_rings, out_sectors)`` last features -> ``(B, n_rot, descriptor_dim)``: rotation ``r`` describes
        them shifted by ``r * out_sectors / n_rot`` sectors (needs :meth:`turns_by_shift`)."""
        if not self.turns_by_shift(n_rot):
            raise ValueError(f"{n_rot} rotations are not a shift of this network's {self.cfg.out_sectors} sectors "
                             f"(sector_pooling {self.cfg.sector_pooling!r})")
        b, s = h.shape[0], h.shape[3]
        sectors = pool_sectors(h, "none").view(b, s, -1)  # (B, S, C * Ro): each sector's values, contiguous
        r, j = torch.arange(n_rot, device=h.device)[:, None], torch.arange(s, device=h.device)
        order = ((j - r * (s // n_rot)) % s).flatten()  # rotation r puts sector j - r * S / n_rot at j: torch.roll
        turned = sectors.index_select(1, order).view(b, n_rot, -1)  # (B, R, S * C * Ro)
        return F.normalize(self.head(turned), dim=2)
