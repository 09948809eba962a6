"""The retrieval network of paper Section 3.2 on ocnn octrees: OctFormer backbone, SALSA-style
aggregator, multi-scale patch-level SSL, losses. See :mod:`.config` for the named presets."""

from model.network.config import CONFIGS, NetworkConfig, StageConfig, count_parameters, describe, get_config
from model.network.model import RetrievalModel, RetrievalOutput

__all__ = [
    "CONFIGS",
    "NetworkConfig",
    "RetrievalModel",
    "RetrievalOutput",
    "StageConfig",
    "count_parameters",
    "describe",
    "get_config",
]
