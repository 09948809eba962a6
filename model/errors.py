"""The one exception type for bad point-cloud input, shared by every layer.

Readers (``indexer.io``), preprocessing (``model.preprocess``) and the service all raise
:class:`InvalidPointCloud` (or a subclass) for input a user can fix; the service maps it to HTTP 422
and the CLI prints its message. The message is written for a user, e.g. ``"scan.laz: truncated LAZ
stream (header says 100000 points, only 6021 could be read)"``.
"""

from __future__ import annotations


class InvalidPointCloud(ValueError):
    """A point cloud that cannot be used: unreadable, empty, non-finite, missing fields, too sparse."""


class UnsupportedFormat(InvalidPointCloud):
    """The bytes are not one of the supported formats (PLY, PCD, LAS, LAZ, COPC)."""


class MissingCRS(InvalidPointCloud):
    """An ALS file carries no CRS and none was given explicitly (``--crs``)."""


class TooSparse(InvalidPointCloud):
    """Fewer non-ground points than the minimum-points threshold (see ``model.contract.MIN_POINTS``)."""
