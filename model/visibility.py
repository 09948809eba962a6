"""Partial views: a scan that saw only part of the circle around it, scored against its shortlist on what it saw.

A solid-state scanner sees a cone of 40-80 degrees, a rotating one beside a wall half a circle; the tile the scan
should match holds the whole disc, so its descriptor also describes everything the scan could not see. For a
query whose points fill fewer than ``QueryConfig.visibility_coverage`` of the polar grid's sectors
(:func:`visible_sectors`), :func:`masked_similarities` embeds the first rows of its shortlist again from their
polar occupancy (a store's ``occupancy.npy``, :func:`pack`) with only the sectors the query saw, turned by the
rotation under which the query's descriptor is closest to that row (:func:`tile_masks`), and scores it against
the query's descriptor under that rotation. The pipeline (:func:`model.pipeline.rescore_visible`) re-orders
those rows by these similarities; a query that fills more sectors keeps its cosine order.

It needs a network that reads the polar occupancy (``Embedder.grid``) and a query embedded under several
rotations (the default ensemble's 16), which say how each tile lies relative to the scan. Figures: data_plan.md,
tenth use.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

VISIBILITY_DILATE = 1
"""Sectors added on each side of the query's own when a tile is masked (a point near a sector edge, the rotation
known to a sixteenth of a turn)."""


def scores_partial_views(embedder: Any) -> bool:
    """Whether ``embedder`` can score partial views: it reads the polar occupancy (``grid``) and is not heading
    invariant (``query_rotations`` > 1), so its rotations say how each tile lies relative to the query."""
    return getattr(embedder, "grid", None) is not None and int(getattr(embedder, "query_rotations", 1)) > 1


def sector_of(points: np.ndarray, n_sectors: int) -> np.ndarray:
    """``(N, 3)`` -> ``(N,)`` int64: the sector of each point, counter-clockwise from +x, as
    :func:`model.network.polar.polar_occupancy` bins it."""
    azimuth = np.arctan2(points[:, 1], points[:, 0]) * (n_sectors / (2 * math.pi))
    return np.floor(azimuth).astype(np.int64) % n_sectors


def visible_sectors(points: np.ndarray, n_sectors: int) -> np.ndarray:
    """``(N, 3)`` preprocessed points in ``[-1, 1]`` -> ``(n_sectors,)`` bool: the sectors holding a point inside the
    unit disc (any height). Its mean is the query's coverage."""
    pts = np.asarray(points, np.float64)
    out = np.zeros(int(n_sectors), bool)
    out[sector_of(pts[np.hypot(pts[:, 0], pts[:, 1]) < 1.0], int(n_sectors))] = True
    return out


def dilated(masks: np.ndarray, by: int) -> np.ndarray:
    """``(..., S)`` bool, each mask grown by ``by`` sectors each way around the circle."""
    out = masks.copy()
    for k in range(1, int(by) + 1):
        out |= np.roll(masks, k, axis=-1) | np.roll(masks, -k, axis=-1)
    return out


def tile_masks(seen: np.ndarray, rotations: np.ndarray, n_rot: int, dilate: int = VISIBILITY_DILATE) -> np.ndarray:
    """``seen (S,)`` the query's sectors, ``rotations (L,)`` each row's r (the query turned by ``2 pi r / n_rot``
    matches it) -> ``(L, S)`` bool: the sectors of each tile the query saw (``seen`` turned by r, dilated)."""
    s = len(seen)
    if s % int(n_rot):
        raise ValueError(f"{n_rot} rotations do not turn {s} sectors by whole sectors")
    shift = np.asarray(rotations, np.int64) * (s // int(n_rot))
    idx = (np.arange(s)[None, :] - shift[:, None]) % s  # np.roll(seen, shift) for each row
    return dilated(seen[idx], dilate)


def masked_similarities(embedder: Any, occupancy: np.ndarray, turns: np.ndarray, rows_desc: np.ndarray,
                        seen: np.ndarray) -> np.ndarray:
    """Each row scored on the sectors the query saw.

    occupancy: ``(L, C, rings, sectors)`` bool, the rows' polar occupancy on ``embedder.grid``. turns: ``(R, D)``
    the query's descriptors under R rotations. rows_desc: ``(L, D)`` the rows' L2-normalised descriptors (which
    rotation is closest to each). seen: ``(sectors,)`` bool, :func:`visible_sectors` of the query. Returns ``(L,)``
    float32 cosine similarities of each row, masked by :func:`tile_masks` and embedded again
    (``embedder.embed_occupancy``), to the query under that row's rotation."""
    turns = np.asarray(turns, np.float32)
    rotation = np.argmax(np.asarray(rows_desc, np.float32) @ turns.T, axis=1)
    masks = tile_masks(seen, rotation, len(turns))
    desc = embedder.embed_occupancy(np.asarray(occupancy, bool) & masks[:, None, None, :])
    return np.einsum("lc,lc->l", turns[rotation], desc).astype(np.float32)


def pack(occupancy: np.ndarray) -> np.ndarray:
    """``(B, C, rings, sectors)`` bool -> ``(B, C * rings * sectors / 8)`` uint8, bits in C order (``np.packbits``;
    the layout of a store's ``occupancy.npy``)."""
    occ = np.asarray(occupancy, bool)
    return np.packbits(occ.reshape(len(occ), -1), axis=1)


def packed_bytes(grid: tuple[int, int, tuple[float, ...]]) -> int:
    """Bytes of one tile's :func:`pack` ed occupancy on ``grid`` ``(rings, sectors, heights_m)``."""
    return -(-len(grid[2]) * int(grid[0]) * int(grid[1]) // 8)


def unpack(bits: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """:func:`pack`'s ``(B, K)`` uint8 -> ``(B, *shape)`` bool, ``shape = (C, rings, sectors)``."""
    b = np.asarray(bits, np.uint8)
    n = int(np.prod(shape))
    return np.unpackbits(b, axis=1, count=n).astype(bool).reshape(len(b), *shape)


@dataclass(frozen=True)
class PackedOccupancy:
    """Tiles' polar occupancy, bit-packed: ``bits (M, K)`` uint8 (:func:`pack`, row ``r`` tile ``r``) on ``grid``
    ``(rings, sectors, heights_m)`` (``Embedder.grid``); a store's ``occupancy.npy``."""

    bits: np.ndarray
    grid: tuple[int, int, tuple[float, ...]]

    @classmethod
    def of(cls, embedder: Any, points: np.ndarray) -> PackedOccupancy:
        """The occupancy of ``points (B, N, 3)`` (in ``[-1, 1]``) on ``embedder.grid``."""
        return cls(pack(embedder.occupancy(points)), embedder.grid)

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(C, rings, sectors)`` of one tile."""
        return len(self.grid[2]), self.grid[0], self.grid[1]

    def __len__(self) -> int:
        return len(self.bits)

    def take(self, rows: np.ndarray) -> PackedOccupancy:
        """The given rows, in that order."""
        return PackedOccupancy(np.ascontiguousarray(self.bits[np.asarray(rows, np.int64)]), self.grid)

    def unpacked(self, rows: np.ndarray) -> np.ndarray:
        """``(L, C, rings, sectors)`` bool of the given rows."""
        return unpack(self.bits[np.asarray(rows, np.int64)], self.shape)

    @staticmethod
    def common_grid(parts: list[PackedOccupancy | None]) -> tuple[int, int, tuple[float, ...]] | None:
        """The one grid of ``parts``; None when there are none, or one is None (tiles without occupancy), or their
        grids differ."""
        grids = {None if p is None else p.grid for p in parts}
        return grids.pop() if len(grids) == 1 else None

    @staticmethod
    def joined(parts: list[PackedOccupancy | None]) -> PackedOccupancy | None:
        """The rows of ``parts`` one after another; None without a :meth:`common_grid`."""
        grid = PackedOccupancy.common_grid(parts)
        return None if grid is None else PackedOccupancy(np.concatenate([p.bits for p in parts if p is not None]), grid)
