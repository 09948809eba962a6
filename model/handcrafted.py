"""Hand-crafted, rotation-invariant baseline descriptor (Scan-Context style), with the Embedder interface.

For a preprocessed submap ``(4096, 3)`` in ``[-1, 1]`` (xy centred on the submap centre, z up):
a polar grid of ``rings x sectors`` cells inside the inscribed circle (radius 1; the square's corners
are not rotation invariant and are ignored) holds two channels per cell: the maximum height
``(z + 1) / 2`` (0 for empty cells) and the occupancy ``log1p(count)``. A rotation about z shifts the
grid circularly along the sectors, so the magnitudes of the FFT over sectors are invariant; the
first ``n_freq`` magnitudes (frequency 0 is Scan Context's "ring key") of both channels of every ring
form the descriptor: ``rings * n_freq * 2 = 16 * 8 * 2 = 256``, each channel block scaled to unit
norm, then L2-normalised.
"""

from __future__ import annotations

import hashlib
import json

import numpy as np
import torch

from model.contract import DESCRIPTOR_DIM
from model.errors import InvalidPointCloud


def validate_points(points: np.ndarray) -> np.ndarray:
    """Check ``(B, N, 3)`` finite points in ``[-1, 1]`` (1e-3 tolerance); returns float32 clipped to [-1, 1]."""
    pts = np.asarray(points)
    if pts.ndim != 3 or pts.shape[-1] != 3:
        raise InvalidPointCloud(f"expected points of shape (B, N, 3), got {pts.shape}")
    if pts.shape[0] and pts.shape[1] == 0:
        raise InvalidPointCloud("point clouds are empty (N = 0)")
    pts = pts.astype(np.float32, copy=False)
    if not np.isfinite(pts).all():
        raise InvalidPointCloud("point cloud contains NaN or infinite coordinates")
    if pts.size and np.abs(pts).max() > 1.0 + 1e-3:
        raise InvalidPointCloud(
            f"points must be preprocessed into [-1, 1] (max |coordinate| is {np.abs(pts).max():.3g})"
        )
    return np.clip(pts, -1.0, 1.0)


class HandcraftedEmbedder:
    """Scan-Context-style polar height/occupancy descriptor made rotation invariant by FFT magnitudes."""

    def __init__(self, rings: int = 16, sectors: int = 32, n_freq: int = 8) -> None:
        if 2 * rings * n_freq != DESCRIPTOR_DIM:
            raise ValueError(f"2 * rings * n_freq must be {DESCRIPTOR_DIM}")
        if n_freq > sectors // 2 + 1:
            raise ValueError("n_freq must be <= sectors // 2 + 1")
        self.rings = rings
        self.sectors = sectors
        self.n_freq = n_freq
        self.name = "scancontext"
        self.config = {"kind": "handcrafted", "name": self.name, "rings": rings, "sectors": sectors, "n_freq": n_freq}
        self.model_hash = hashlib.sha256(json.dumps(self.config, sort_keys=True).encode()).hexdigest()
        self.descriptor_dim = DESCRIPTOR_DIM
        self.dim = DESCRIPTOR_DIM

    def check_compatible(self, store_model_hash: str) -> None:
        """Raise ``ValueError`` when a store was built by a different embedder."""
        if store_model_hash != self.model_hash:
            raise ValueError(f"store was built by model {store_model_hash[:12]}, not by {self.name}")

    def polar_grid(self, points: np.ndarray) -> np.ndarray:
        """``(B, N, 3) -> (B, 2, rings, sectors)`` float32: max height in [0, 1] and log1p(count)."""
        pts = torch.from_numpy(validate_points(points))
        b, n, _ = pts.shape
        x, y, z = pts[..., 0], pts[..., 1], pts[..., 2]
        r = torch.sqrt(x * x + y * y)
        theta = torch.atan2(y, x)  # [-pi, pi]
        ring = (r * self.rings).long()
        sector = ((theta + torch.pi) / (2 * torch.pi) * self.sectors).long().clamp_(0, self.sectors - 1)
        keep = ring < self.rings
        cells = self.rings * self.sectors
        cell = torch.arange(b).unsqueeze(1) * cells + ring.clamp(max=self.rings - 1) * self.sectors + sector
        cell = cell[keep]
        h = ((z + 1.0) * 0.5)[keep]
        height = torch.zeros(b * cells).scatter_reduce_(0, cell, h, reduce="amax", include_self=True)
        count = torch.zeros(b * cells).scatter_add_(0, cell, torch.ones_like(h))
        grid = torch.stack([height, torch.log1p(count)], dim=0).view(2, b, self.rings, self.sectors)
        return grid.permute(1, 0, 2, 3).contiguous().numpy()

    def embed(self, points: np.ndarray, batch_size: int = 32) -> np.ndarray:
        """``(B, N, 3)`` float32 in ``[-1, 1]`` -> ``(B, 256)`` float32 L2-normalised (``batch_size`` unused)."""
        grid = self.polar_grid(points)  # (B, 2, R, S)
        mag = np.abs(np.fft.rfft(grid, axis=-1))[..., : self.n_freq] / self.sectors  # (B, 2, R, F)
        mag = mag.reshape(grid.shape[0], 2, -1)
        mag /= np.linalg.norm(mag, axis=-1, keepdims=True) + 1e-12
        d = mag.reshape(grid.shape[0], -1)
        d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-12
        return d.astype(np.float32)
