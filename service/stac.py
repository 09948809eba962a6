"""Tiles as STAC Items (GeoJSON Features, WGS84) with the projection extension v2.

An Item carries the tile's WGS84 footprint (``geometry``, ``bbox``), its UTM frame (``proj:code``,
``proj:bbox`` in metres, ``proj:centroid``), point counts, source files and acquisition date
(``datetime``; null when unknown). agloc-specific fields are prefixed ``agloc:``.
"""

from __future__ import annotations

from typing import Any

STAC_VERSION = "1.1.0"
PROJECTION_V2 = "https://stac-extensions.github.io/projection/v2.0.0/schema.json"
GEOJSON = "application/geo+json"


def _datetime(date: str | None) -> str | None:
    """An ISO date (``2024-05-01``) as an RFC 3339 instant at midnight UTC; None stays None."""
    if not date:
        return None
    return date if "T" in date else f"{date}T00:00:00Z"


def tile_item(tile: Any, *, epsg: int, utm_zone: str, city: str, base_url: str) -> dict[str, Any]:
    """One :class:`indexer.store.TileRecord` as a STAC Item dict. base_url: the service root (for links)."""
    ring = [[float(lon), float(lat)] for lon, lat in tile.polygon_wgs84]
    lons = [p[0] for p in ring]
    lats = [p[1] for p in ring]
    root = base_url.rstrip("/")
    return {
        "type": "Feature",
        "stac_version": STAC_VERSION,
        "stac_extensions": [PROJECTION_V2],
        "id": tile.tile_id,
        "geometry": {"type": "Polygon", "coordinates": [ring]},
        "bbox": [min(lons), min(lats), max(lons), max(lats)],
        "properties": {
            "datetime": _datetime(tile.acquisition_date),
            "proj:code": f"EPSG:{int(epsg)}",
            "proj:bbox": [float(v) for v in tile.footprint_utm],
            "proj:centroid": {"lat": float(tile.lat), "lon": float(tile.lon)},
            "agloc:city": city,
            "agloc:utm_zone": utm_zone,
            "agloc:easting": float(tile.easting),
            "agloc:northing": float(tile.northing),
            "agloc:n_points": int(tile.n_points),
            "agloc:n_nonground": int(tile.n_nonground),
            "agloc:source_files": list(tile.source_files),
            "agloc:acquisition_date": tile.acquisition_date,
            "agloc:date_source": tile.date_source,
        },
        "links": [
            {"rel": "self", "href": f"{root}/tiles/{tile.tile_id}", "type": GEOJSON},
            {"rel": "root", "href": f"{root}/coverage", "type": GEOJSON},
        ],
        "assets": {},
    }
