"""A seed ensemble of trained retrieval networks, one descriptor of the usual size.

Retrieval networks trained with different seeds (or close architectures) on the same data disagree on
many of their mistakes: over the plan-3 runs of ``polar`` the seed alone moves AR@1 by 3-5 points on
every evaluation set. An ensemble embeds the submap with each member and combines the descriptors:

1. ``x = [f_1, ..., f_n] / sqrt(n)``: the members' L2-normalised descriptors concatenated, so that
   ``<x, x'>`` is the mean of the members' cosine similarities (``(n * D,)``, unit norm);
2. ``y = P x``, ``P (descriptor_dim, n * D)`` a fixed projection with orthonormal rows: the leading
   principal directions of ``x`` over training submaps (:func:`fit_projection`, fitted once when the
   ensemble is built, ``model.ensemble``), so the descriptor keeps the contract's size
   (:data:`model.contract.DESCRIPTOR_DIM`) and the store its layout;
3. ``y / |y|``.

Members are any networks :func:`model.network.model.build_network` builds (not ensembles); a polar
member keeps its heading invariance, and so does an ensemble of polar members. A member that is not heading
invariant (a polar network that keeps its sectors) is queried under test-time rotations: shifts of its own
last features where the rotations are whole sectors (:meth:`EnsembleNetwork.embed_turns`, one pass of every
member), else rotated copies that go to it alone while the invariant members embed the cloud once
(:meth:`EnsembleNetwork.embed_copies`). Member weights are folded into the projection (``model.ensemble``): for weights ``w``, ``P`` is
fitted on ``[sqrt(w_1 n / W) f_1, ...] / sqrt(n)`` (``W = sum(w)``, inner product ``sum(w_i cos_i) / W``) and
stored multiplied by those block scales, so the forward pass above is unchanged.

Without gradients, batches of up to :data:`model.network.stacked.STACK_BATCH` submaps go through the polar
members with the same layers as one :class:`model.network.stacked.PolarStack` (grouped convolutions, the same
descriptors up to float rounding): at batch 1 the per-call overhead of a dozen small kernels per member is
what costs, not the arithmetic.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from model.network.polar import PolarNetwork, polar_occupancy
from model.network.stacked import STACK_BATCH, PolarStack, feature_key


class EnsembleNetwork(nn.Module):
    """Members -> concatenated unit descriptors / sqrt(n) -> fixed projection -> L2 (module docstring)."""

    def __init__(self, members: list[nn.Module], member_dims: list[int], descriptor_dim: int) -> None:
        super().__init__()
        if len(members) < 2:
            raise ValueError(f"an ensemble needs at least 2 members, got {len(members)}")
        width = int(sum(member_dims))
        if descriptor_dim > width:
            raise ValueError(f"descriptor_dim {descriptor_dim} exceeds the members' {width} concatenated values")
        self.members = nn.ModuleList(members)
        self.register_buffer("projection", torch.zeros(descriptor_dim, width))
        self._stacks: dict[tuple[int, ...], PolarStack] = {}
        self._stacks_version: tuple = ()

    def _member_parts(self, inputs: list[torch.Tensor], turns: list[int] | None = None,
                      given: torch.Tensor | None = None) -> list[torch.Tensor]:
        """Each member's L2-normalised descriptors of its own input ``(K, N, 3)`` (``inputs[i]`` for member ``i``):
        ``(K, D)``, or ``(K, turns[i], D)`` where ``turns[i] > 1`` (:meth:`PolarNetwork.embed_turns`). Polar members
        on the same grid given the same tensor share one occupancy (the same values as each computing its own); at
        small batches without gradients those with the same layers run as one :class:`PolarStack`. ``given``: the
        ``(K, C, rings, sectors)`` occupancy of every member instead of one computed from the inputs (then
        ``inputs`` only key the stacks)."""
        turns = turns or [1] * len(self.members)
        occupancy: dict[tuple[int, tuple[int, int, tuple[float, ...]]], torch.Tensor] = {}

        def occupancy_of(i: int) -> torch.Tensor:
            if given is not None:
                return given
            key = (id(inputs[i]), self.members[i].cfg.grid)
            if key not in occupancy:
                occupancy[key] = polar_occupancy(inputs[i], self.members[i].cfg)
            return occupancy[key]

        parts: list[torch.Tensor | None] = [None] * len(self.members)
        for idx, stack in self._stacks_for(inputs):
            for i, part in zip(idx, stack.embed(occupancy_of(idx[0]), [turns[i] for i in idx]), strict=True):
                parts[i] = part
        for i, (m, pts, n_rot) in enumerate(zip(self.members, inputs, turns, strict=True)):
            if parts[i] is not None:
                continue
            if isinstance(m, PolarNetwork):
                parts[i] = m.embed_turns(occupancy_of(i), n_rot) if n_rot > 1 else m.embed_occupancy(occupancy_of(i))
            else:
                parts[i] = m(pts)
        return [F.normalize(p, dim=-1) for p in parts]

    def _stacks_for(self, inputs: list[torch.Tensor]) -> list[tuple[tuple[int, ...], PolarStack]]:
        """The :class:`PolarStack` of each set of two or more polar members with the same layers and the same input,
        where that input holds at most :data:`STACK_BATCH` submaps and no gradient is wanted; built once from the
        weights as they are (again whenever any member's tensors change: storage or version)."""
        if torch.is_grad_enabled() or self.training:
            return []
        sets: dict[tuple, list[int]] = {}
        for i, (m, pts) in enumerate(zip(self.members, inputs, strict=True)):
            if isinstance(m, PolarNetwork) and len(pts) <= STACK_BATCH:
                sets.setdefault((id(pts), feature_key(m.cfg)), []).append(i)
        version = tuple((t.data_ptr(), t._version) for t in (*self.members.parameters(), *self.members.buffers()))
        if self._stacks_version != version:
            self._stacks, self._stacks_version = {}, version
        stacks = self._stacks  # this call's cache, whatever a concurrent call with other weights puts in its place
        out = []
        for idx in (tuple(v) for v in sets.values() if len(v) > 1):
            stack = stacks.get(idx)
            if stack is None:
                stack = stacks[idx] = PolarStack([self.members[i] for i in idx])
            out.append((idx, stack))
        return out

    @property
    def grid(self) -> tuple[int, int, tuple[float, ...]] | None:
        """The polar grid (:attr:`PolarConfig.grid`) every member reads, or None when a member is not polar or
        the members' grids differ."""
        grids = {m.cfg.grid if isinstance(m, PolarNetwork) else None for m in self.members}
        return grids.pop() if len(grids) == 1 else None

    def embed_occupancy(self, occupancy: torch.Tensor) -> torch.Tensor:
        """``(B, C, rings, sectors)`` occupancy on :attr:`grid` -> ``(B, descriptor_dim)``: :meth:`forward` of points
        with that occupancy (each member's :meth:`PolarNetwork.embed_occupancy`), e.g. of a submap with some sectors
        emptied."""
        if self.grid is None:
            raise ValueError("embed_occupancy needs every member polar on one grid")
        parts = self._member_parts([occupancy] * len(self.members), given=occupancy)
        x = torch.cat(parts, dim=1) / math.sqrt(len(parts))
        return F.normalize(x @ self.projection.to(x.dtype).T, dim=1)

    def concatenated(self, points: torch.Tensor) -> torch.Tensor:
        """``(B, N, 3)`` in ``[-1, 1]`` -> ``(B, n * D)``: the members' descriptors side by side, divided by ``sqrt(n)``."""
        parts = self._member_parts([points] * len(self.members))
        return torch.cat(parts, dim=1) / math.sqrt(len(parts))

    def _project_turns(self, parts: list[torch.Tensor], n_rot: int) -> torch.Tensor:
        """Members' ``(B, R, D)`` turned descriptors or ``(B, D)`` invariant ones -> ``(B, R, descriptor_dim)``."""
        parts = [p if p.dim() == 3 else p[:, None].expand(p.shape[0], n_rot, p.shape[1]) for p in parts]
        x = torch.cat(parts, dim=2) / math.sqrt(len(parts))
        return F.normalize(x @ self.projection.to(x.dtype).T, dim=2)

    def embed_copies(self, copies: torch.Tensor, oriented: list[bool]) -> torch.Tensor:
        """``(B, R, N, 3)`` rotated copies of each cloud (copy 0 the cloud itself) -> ``(B, R, descriptor_dim)``:
        members flagged in ``oriented`` embed every copy, the others copy 0 only (their descriptor does not turn
        with the heading), so a batch costs the invariant members one pass and the oriented ones R."""
        b, r = copies.shape[:2]
        flat, first = copies.reshape(b * r, *copies.shape[2:]), copies[:, 0]
        parts = self._member_parts([flat if turns else first for turns in oriented])
        return self._project_turns([p.view(b, r, -1) if turns else p for p, turns in zip(parts, oriented, strict=True)], r)

    def turns_by_shift(self, n_rot: int, oriented: list[bool]) -> bool:
        """Whether :meth:`embed_turns` gives ``n_rot`` rotations: every member flagged in ``oriented`` is a polar
        network whose features turn by a shift (:meth:`PolarNetwork.turns_by_shift`)."""
        return all(isinstance(m, PolarNetwork) and m.turns_by_shift(n_rot)
                   for m, turns in zip(self.members, oriented, strict=True) if turns)

    def embed_turns(self, points: torch.Tensor, n_rot: int, oriented: list[bool]) -> torch.Tensor:
        """``(B, N, 3)`` -> ``(B, n_rot, descriptor_dim)``: :meth:`embed_copies` of the cloud turned by ``2 pi r /
        n_rot`` without turning it (one pass of every member; the oriented ones shift their last features,
        :meth:`PolarNetwork.embed_turns`), the same but for points on a sector edge."""
        parts = self._member_parts([points] * len(self.members), [n_rot if turns else 1 for turns in oriented])
        return self._project_turns(parts, n_rot)

    def forward(self, points: torch.Tensor, return_patches: bool = False) -> torch.Tensor:
        """``(B, N, 3)`` float in ``[-1, 1]`` -> ``(B, descriptor_dim)`` L2-normalised descriptors."""
        if return_patches:
            raise ValueError("an ensemble has no patch features; train its members, then build it")
        x = self.concatenated(points)
        return F.normalize(x @ self.projection.to(x.dtype).T, dim=1)


def fit_projection(concatenated: np.ndarray, descriptor_dim: int) -> tuple[np.ndarray, float]:
    """The projection of an ensemble from ``(K, W)`` concatenated training descriptors: its ``descriptor_dim``
    leading principal directions (rows, orthonormal, ``(descriptor_dim, W)`` float32; each signed so that its
    largest entry is positive, for a deterministic result), and the share of the centred variance they hold."""
    x = np.asarray(concatenated, np.float64)
    if x.ndim != 2 or len(x) < descriptor_dim:
        raise ValueError(f"need at least {descriptor_dim} training descriptors (K, W) to fit the projection, got {x.shape}")
    if descriptor_dim > x.shape[1]:
        raise ValueError(f"descriptor_dim {descriptor_dim} exceeds the {x.shape[1]} concatenated values")
    _, s, vt = np.linalg.svd(x - x.mean(0), full_matrices=False)
    p = vt[:descriptor_dim]
    p *= np.sign(p[np.arange(len(p)), np.abs(p).argmax(1)])[:, None]
    share = float((s[:descriptor_dim] ** 2).sum() / max((s**2).sum(), 1e-30))
    return p.astype(np.float32), share
