"""The retrieval network of paper Section 3.2 on ocnn octrees: OctFormer backbone, SALSA-style
aggregator, multi-scale patch-level SSL, losses; beside it the plan-view polar network (:mod:`.polar`).
See :mod:`.config` for the named presets and :func:`build_network` for the network of a config."""

from model.network.config import CONFIGS, NetworkConfig, StageConfig, count_parameters, describe, get_config
from model.network.model import RetrievalModel, RetrievalOutput, build_network
from model.network.polar import PolarConfig, PolarNetwork

__all__ = [
    "CONFIGS",
    "NetworkConfig",
    "PolarConfig",
    "PolarNetwork",
    "RetrievalModel",
    "RetrievalOutput",
    "StageConfig",
    "build_network",
    "count_parameters",
    "describe",
    "get_config",
]
