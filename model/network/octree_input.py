"""Points -> one batched ocnn :class:`~ocnn.octree.Octree`, input features, and a per-forward cache.

Input: preprocessed submaps ``(B, N, 3)`` float32 in ``[-1, 1]`` (``model.preprocess`` contract).
Input features per non-empty leaf node (6 channels, OctFormer's "P" feature plus position): the mean
point of the voxel in ``[-1, 1]`` (3) and its offset from the voxel centre in voxel units ``[-0.5, 0.5]`` (3).
"""

from __future__ import annotations

import numpy as np
import torch
from ocnn.octree import Octree, Points
from ocnn.octree.shuffled_key import key2xyz

from model.network.ops import children_index, nempty_neighbours, to_padded_index


def build_octree(points: torch.Tensor, depth: int, full_depth: int) -> Octree:
    """One batched octree from ``(B, N, 3)`` points in ``[-1, 1]`` (clamped just inside the cube)."""
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"points must be (B, N, 3), got {tuple(points.shape)}")
    b, n, _ = points.shape
    pts = points.reshape(-1, 3).float().clamp(-1.0, 1.0 - 1e-5)
    batch_id = torch.arange(b, device=pts.device).repeat_interleave(n)
    octree = Octree(depth, full_depth, batch_size=b, device=pts.device)
    octree.build_octree(Points(pts, batch_id=batch_id, batch_size=b))
    return octree


class OctreeBatch:
    """An octree plus lazily computed, cached index structures for one forward pass.

    Holds neighbours (only at depths that ask for them), children, batch ids/counts, integer node
    coordinates and the window layouts of :mod:`model.network.windows`.
    """

    def __init__(self, octree: Octree) -> None:
        self.octree = octree
        self.batch_size: int = octree.batch_size
        self.depth: int = octree.depth
        self._cache: dict[tuple, torch.Tensor | object] = {}

    @staticmethod
    def from_points(points: torch.Tensor, depth: int, full_depth: int) -> OctreeBatch:
        """Build from ``(B, N, 3)`` points in ``[-1, 1]``."""
        return OctreeBatch(build_octree(points, depth, full_depth))

    def cached(self, key: tuple, fn):  # noqa: ANN001, ANN201 - small memo helper
        """Memoise ``fn()`` under ``key`` for the lifetime of this batch."""
        if key not in self._cache:
            self._cache[key] = fn()
        return self._cache[key]

    def num_nodes(self, depth: int) -> int:
        """Number of non-empty nodes at ``depth`` (all batch items)."""
        return int(self.octree.nnum_nempty[depth])

    def input_features(self) -> torch.Tensor:
        """``(N_depth, 6)`` float32: mean point in ``[-1, 1]`` and its offset from the voxel centre."""
        d = self.depth
        p = self.octree.points[d]  # (N, 3) in [0, 2^d]
        return torch.cat([p * (2.0 ** (1 - d)) - 1.0, p.frac() - 0.5], dim=1)

    def neighbours(self, depth: int) -> torch.Tensor:
        """``(N, 27)`` int64 3x3x3 neighbours among non-empty nodes (``-1`` = none)."""
        return self.cached(("neigh", depth), lambda: nempty_neighbours(self.octree, depth))

    def neighbours_padded(self, depth: int) -> torch.Tensor:
        """``(N, 27)`` neighbours with ``-1`` replaced by ``N`` (for gather ops)."""
        return self.cached(
            ("neigh_p", depth), lambda: to_padded_index(self.neighbours(depth), self.num_nodes(depth))
        )

    def children_padded(self, depth: int) -> torch.Tensor:
        """``(N_{depth-1}, 8)`` children at ``depth`` of non-empty nodes at ``depth-1`` (missing = ``N_depth``)."""
        return self.cached(
            ("child_p", depth),
            lambda: to_padded_index(children_index(self.octree, depth), self.num_nodes(depth)),
        )

    def batch_id(self, depth: int) -> torch.Tensor:
        """``(N,)`` int64 batch item of each non-empty node at ``depth``."""
        return self.cached(("bid", depth), lambda: self.octree.batch_id(depth, nempty=True).long())

    def batch_counts(self, depth: int) -> torch.Tensor:
        """``(B,)`` int64 number of non-empty nodes of each batch item at ``depth``."""
        return self.cached(
            ("bcount", depth), lambda: torch.bincount(self.batch_id(depth), minlength=self.batch_size)
        )

    def xyz(self, depth: int) -> torch.Tensor:
        """``(N, 3)`` int64 integer node coordinates at ``depth`` (in ``[0, 2^depth)``)."""

        def _xyz() -> torch.Tensor:
            x, y, z, _ = key2xyz(self.octree.key(depth, nempty=True), depth)
            return torch.stack([x, y, z], dim=1)

        return self.cached(("xyz", depth), _xyz)


def synthetic_submaps(batch: int, n_points: int = 4096, seed: int = 0) -> np.ndarray:
    """Deterministic toy submaps ``(batch, n_points, 3)`` float32 in ``[-1, 1]`` for tests and benchmarks.

    Each submap has a few box "buildings" (points on walls and roofs) and blob "trees" on a flat
    ground-removed floor, roughly like a preprocessed 100 m ALS/ground submap.
    """
    rng = np.random.default_rng(seed)
    out = np.empty((batch, n_points, 3), np.float32)
    for b in range(batch):
        parts = []
        n_boxes = int(rng.integers(3, 8))
        per = n_points // (n_boxes + 2)
        for _ in range(n_boxes):
            c = rng.uniform(-0.8, 0.8, 2)
            half = rng.uniform(0.05, 0.25, 2)
            h = rng.uniform(0.05, 0.4)
            u = rng.uniform(-1, 1, (per, 3))
            face = rng.integers(0, 5, per)
            p = np.empty((per, 3))
            p[:, 0] = c[0] + half[0] * u[:, 0]
            p[:, 1] = c[1] + half[1] * u[:, 1]
            p[:, 2] = -0.9 + (u[:, 2] + 1) / 2 * h
            p[face == 0, 0] = c[0] - half[0]
            p[face == 1, 0] = c[0] + half[0]
            p[face == 2, 1] = c[1] - half[1]
            p[face == 3, 1] = c[1] + half[1]
            p[face == 4, 2] = -0.9 + h
            parts.append(p)
        rest = n_points - per * n_boxes
        centres = rng.uniform(-0.9, 0.9, (8, 2))
        which = rng.integers(0, 8, rest)
        trees = np.concatenate(
            [centres[which] + rng.normal(0, 0.03, (rest, 2)), -0.75 + rng.normal(0, 0.05, (rest, 1))], axis=1
        )
        parts.append(trees)
        out[b] = np.clip(np.concatenate(parts), -1, 1)
    return out
