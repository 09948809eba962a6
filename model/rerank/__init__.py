"""Re-ranking: Expanded Reciprocal (the paper's method) and the baselines it is compared with."""

from .er import (
    DEFAULT_K_MAX,
    DatabaseGraph,
    build_database_graph,
    er_batch,
    er_single,
    expanded_reciprocal,
)
from .knn import knn_self, l2_normalize

__all__ = [
    "DEFAULT_K_MAX",
    "DatabaseGraph",
    "build_database_graph",
    "er_batch",
    "er_single",
    "expanded_reciprocal",
    "knn_self",
    "l2_normalize",
]
