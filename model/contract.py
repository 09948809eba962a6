"""The model's input contract: the numbers every stage (synthetic data, tiler, indexer, service) shares.

Written down once here; tests pin them. Units are metres.
"""

from __future__ import annotations

N_POINTS: int = 4096
"""Points per submap after downsampling (padded by repetition when fewer)."""

TILE_SIZE_M: float = 100.0
"""Edge of an ALS submap (square, axis-aligned in UTM), metres."""

STRIDE_M: float = 19.0
"""Grid stride of ALS submap centres, metres; centres lie at integer multiples of the stride in UTM."""

MIN_POINTS: int = 1000
"""Minimum number of non-ground points for a submap or a query to be usable."""

DESCRIPTOR_DIM: int = 256
"""Size of the global descriptor."""

NOISE_CLASSES: tuple[int, ...] = (7, 18)
"""ASPRS classes dropped at read time: 7 low noise, 18 high noise."""

GROUND_CLASS: int = 2
"""ASPRS ground class."""

POSITIVE_RADIUS_M: float = 100.0
"""A database submap is a true match of a query when their centres are closer than this."""

DEFAULT_MODEL: str = "polar_ensemble_oriented"
"""The shipped model (``model/weights/<name>.safetensors``) that ``agloc index`` and the demo embed tiles with
unless told otherwise."""

MAX_YAW_TTA: int = 16
"""Most heading rotations one query may be embedded under (``QueryConfig.yaw_tta``, ``/localize?yaw_tta``)."""
