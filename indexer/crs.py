"""CRS handling: choose the CRS of an ALS file and convert its coordinates to UTM metres.

Policy
    * The CRS comes from the file (WKT VLR or GeoTIFF keys, read by :mod:`indexer.io`) or is given
      explicitly (``--crs``); an explicit CRS always overrides the file's. A file with neither is
      refused by :func:`resolve_crs` with :class:`model.errors.MissingCRS` naming the file and
      telling the user to pass ``--crs``.
    * A store uses one UTM zone (WGS 84, EPSG:326xx north / 327xx south):
      :func:`utm_epsg_for_crs_bounds` returns the zone of the data's centroid (pyproj
      ``query_utm_crs_info``); an explicit zone override is the caller's business.
    * Horizontal coordinates are reprojected with pyproj (``always_xy=True``; transformers are cached
      with :func:`functools.lru_cache`; pyproj >= 3.1 transformers are thread-safe). Output is always
      metres, so feet-based CRSs (international foot 0.3048 m, US survey foot 1200/3937 m) come out
      in metres.
    * Heights: z is multiplied by the vertical unit's factor to metres — the unit of the vertical
      part of a compound CRS, else the third axis of a 3D CRS, else the horizontal unit (a projected
      CRS in feet has heights in feet); geographic 2D CRSs are taken to have heights in metres.
      No datum change is applied to heights (an ALS map only needs them locally consistent).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pyproj
from pyproj.aoi import AreaOfInterest
from pyproj.database import query_utm_crs_info

from model.errors import InvalidPointCloud, MissingCRS

__all__ = [
    "horizontal_crs",
    "horizontal_unit_factor",
    "lonlat_to_utm",
    "parse_utm_zone",
    "resolve_crs",
    "to_utm",
    "utm_epsg_for_crs_bounds",
    "utm_epsg_for_lonlat",
    "utm_to_lonlat",
    "utm_to_utm",
    "utm_zone_label",
    "vertical_unit_factor",
]


def _as_crs(crs: pyproj.CRS | str | int) -> pyproj.CRS:
    return crs if isinstance(crs, pyproj.CRS) else pyproj.CRS.from_user_input(crs)


def resolve_crs(
    file_crs: pyproj.CRS | None, explicit: pyproj.CRS | str | int | None, source: str
) -> pyproj.CRS:
    """The CRS to use for ``source``: ``explicit`` if given (overrides the file), else ``file_crs``.

    Raises MissingCRS when neither is available, InvalidPointCloud when ``explicit`` is not a CRS.
    """
    if explicit is not None:
        try:
            return _as_crs(explicit)
        except pyproj.exceptions.CRSError as exc:
            raise InvalidPointCloud(
                f"{source}: the CRS given with --crs ({explicit!r}) is not understood by PROJ: {exc}"
            ) from exc
    if file_crs is not None:
        return file_crs
    raise MissingCRS(
        f"{source}: the file carries no coordinate reference system (no WKT or GeoTIFF CRS record), "
        "so its coordinates cannot be placed on the map; pass the CRS explicitly with --crs, "
        "e.g. --crs EPSG:32611"
    )


# ----------------------------------------------------------------------------------------------------
# units


def horizontal_crs(crs: pyproj.CRS) -> pyproj.CRS:
    """The horizontal part of ``crs`` (the first component of a compound CRS, else ``crs`` itself)."""
    if crs.is_compound:
        return crs.sub_crs_list[0]
    if crs.is_bound and crs.source_crs is not None and crs.source_crs.is_compound:
        return crs.source_crs.sub_crs_list[0]
    return crs


def horizontal_unit_factor(crs: pyproj.CRS) -> float:
    """Metres per horizontal unit of a projected CRS (e.g. 0.3048 for international feet); 1.0 if geographic."""
    h = horizontal_crs(crs)
    if h.is_geographic:
        return 1.0
    axes = h.axis_info
    if not axes:
        raise InvalidPointCloud(f"CRS {crs.name!r} has no axis information; cannot tell its units")
    return float(axes[0].unit_conversion_factor)


def vertical_unit_factor(crs: pyproj.CRS) -> float:
    """Metres per height unit: compound vertical part, else 3rd axis, else the horizontal unit."""
    base = crs.source_crs if (crs.is_bound and crs.source_crs is not None) else crs
    if base.is_compound:
        for sub in base.sub_crs_list[1:]:
            if sub.is_vertical and sub.axis_info:
                return float(sub.axis_info[0].unit_conversion_factor)
    axes = base.axis_info
    if len(axes) >= 3:
        return float(axes[2].unit_conversion_factor)
    if base.is_geographic:
        return 1.0
    return horizontal_unit_factor(base)


# ----------------------------------------------------------------------------------------------------
# UTM zones


@lru_cache(maxsize=256)
def _transformer(src_wkt: str, dst_wkt: str) -> pyproj.Transformer:
    return pyproj.Transformer.from_crs(
        pyproj.CRS.from_wkt(src_wkt), pyproj.CRS.from_wkt(dst_wkt), always_xy=True
    )


@lru_cache(maxsize=64)
def _crs_from_epsg(epsg: int) -> pyproj.CRS:
    return pyproj.CRS.from_epsg(epsg)


def _get_transformer(src: pyproj.CRS, dst: pyproj.CRS) -> pyproj.Transformer:
    return _transformer(src.to_wkt(), dst.to_wkt())


def _check_utm_epsg(epsg: int) -> None:
    if not (32601 <= epsg <= 32660 or 32701 <= epsg <= 32760):
        raise ValueError(f"not a WGS 84 / UTM EPSG code (32601-32660, 32701-32760): {epsg}")


@lru_cache(maxsize=1024)
def utm_epsg_for_lonlat(lon: float, lat: float) -> int:
    """EPSG code of the WGS 84 UTM zone holding (lon, lat) in degrees, e.g. 32611 for Calgary."""
    lon, lat = float(lon), float(lat)
    if not (np.isfinite(lon) and np.isfinite(lat)) or not (-180.0 <= lon <= 180.0 and -80.0 <= lat <= 84.0):
        raise InvalidPointCloud(
            f"position lon={lon:.6f}, lat={lat:.6f} is outside the UTM coverage (80°S to 84°N); "
            "check the CRS of the data"
        )
    infos = query_utm_crs_info(
        datum_name="WGS 84", area_of_interest=AreaOfInterest(lon, lat, lon, lat), contains=False
    )
    codes = []
    for info in infos:
        if info.auth_name == "EPSG" and info.code.isdigit():
            code = int(info.code)
            if 32601 <= code <= 32660 or 32701 <= code <= 32760:
                codes.append(code)
    want_south = lat < 0
    same_hemi = [c for c in codes if (c >= 32701) == want_south]
    codes = same_hemi or codes
    # on a zone boundary (or a rounding hair off it) the usual convention assigns the eastern zone
    usual = (32700 if want_south else 32600) + int((lon + 180.0) // 6.0) % 60 + 1
    if usual in codes or not codes:
        return usual

    def cm_distance(code: int) -> float:
        zone = code % 100
        return abs(((lon - (-183.0 + 6.0 * zone)) + 180.0) % 360.0 - 180.0)

    return min(codes, key=lambda c: (cm_distance(c), c))


def parse_utm_zone(zone: str | int | None) -> int | None:
    """``"11N"``, ``"31s"``, ``"EPSG:32611"`` or ``32611`` → the WGS 84 / UTM EPSG code; None passes through.
    Raises ``ValueError`` for anything else."""
    if zone is None:
        return None
    s = str(zone).strip().upper()
    if s.startswith("EPSG:"):
        s = s[5:]
    if s.isdigit() and len(s) == 5:
        return int(s)
    hemi = s[-1:]
    num = s[:-1] if hemi in ("N", "S") else s
    if not num.isdigit() or not 1 <= int(num) <= 60:
        raise ValueError(f"UTM zone {zone!r}: expected e.g. 11N, 31N, 55S or EPSG:32611")
    return (32700 if hemi == "S" else 32600) + int(num)


def utm_zone_label(epsg: int) -> str:
    """'11N' for EPSG:32611, '33S' for EPSG:32733."""
    epsg = int(epsg)
    _check_utm_epsg(epsg)
    return f"{epsg % 100}{'N' if epsg < 32700 else 'S'}"


def utm_epsg_for_crs_bounds(crs: pyproj.CRS, xmin: float, ymin: float, xmax: float, ymax: float) -> int:
    """UTM zone (EPSG code) of the centre of the bounds (xmin, ymin, xmax, ymax), given in ``crs`` units."""
    cx, cy = 0.5 * (float(xmin) + float(xmax)), 0.5 * (float(ymin) + float(ymax))
    t = _get_transformer(horizontal_crs(crs), _crs_from_epsg(4326))
    lon, lat = t.transform(cx, cy)
    return utm_epsg_for_lonlat(round(float(lon), 9), round(float(lat), 9))


# ----------------------------------------------------------------------------------------------------
# conversions


def to_utm(xyz: np.ndarray, crs: pyproj.CRS, utm_epsg: int) -> np.ndarray:
    """(N, 3) coordinates in ``crs`` units → (N, 3) float64 metres in EPSG:``utm_epsg`` (z in metres).

    Horizontal: pyproj transform of the horizontal CRS; z: times :func:`vertical_unit_factor`.
    Raises InvalidPointCloud when the conversion yields non-finite values.
    """
    _check_utm_epsg(int(utm_epsg))
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"xyz must have shape (N, 3), got {xyz.shape}")
    src = horizontal_crs(crs)
    dst = _crs_from_epsg(int(utm_epsg))
    out = np.empty_like(xyz)
    if len(xyz):
        try:
            t = _get_transformer(src, dst)
            e, n = t.transform(xyz[:, 0], xyz[:, 1])
        except pyproj.exceptions.ProjError as exc:
            raise InvalidPointCloud(f"cannot convert from {crs.name!r} to EPSG:{utm_epsg}: {exc}") from exc
        out[:, 0] = e
        out[:, 1] = n
    out[:, 2] = xyz[:, 2] * vertical_unit_factor(crs)
    if len(out) and not np.isfinite(out).all():
        bad = int((~np.isfinite(out).all(axis=1)).sum())
        raise InvalidPointCloud(
            f"{bad} of {len(out)} points could not be converted from {crs.name!r} to "
            f"UTM {utm_zone_label(utm_epsg)} (outside the CRS's valid area?)"
        )
    return out


def utm_to_lonlat(
    easting: np.ndarray | float, northing: np.ndarray | float, utm_epsg: int
) -> tuple[np.ndarray, np.ndarray]:
    """UTM metres in EPSG:``utm_epsg`` → (lon, lat) degrees WGS 84, as float64 arrays."""
    _check_utm_epsg(int(utm_epsg))
    t = _get_transformer(_crs_from_epsg(int(utm_epsg)), _crs_from_epsg(4326))
    lon, lat = t.transform(np.asarray(easting, np.float64), np.asarray(northing, np.float64))
    return np.asarray(lon, np.float64), np.asarray(lat, np.float64)


def lonlat_to_utm(
    lon: np.ndarray | float, lat: np.ndarray | float, utm_epsg: int
) -> tuple[np.ndarray, np.ndarray]:
    """(lon, lat) degrees WGS 84 → (easting, northing) metres in EPSG:``utm_epsg``, float64 arrays."""
    _check_utm_epsg(int(utm_epsg))
    t = _get_transformer(_crs_from_epsg(4326), _crs_from_epsg(int(utm_epsg)))
    e, n = t.transform(np.asarray(lon, np.float64), np.asarray(lat, np.float64))
    return np.asarray(e, np.float64), np.asarray(n, np.float64)


def utm_to_utm(
    easting: np.ndarray | float, northing: np.ndarray | float, src_epsg: int, dst_epsg: int
) -> tuple[np.ndarray, np.ndarray]:
    """UTM metres in EPSG:``src_epsg`` → the same places in EPSG:``dst_epsg`` (another zone, extended beyond its
    six degrees where the place lies outside it), float64 arrays; unchanged when the zones are equal."""
    _check_utm_epsg(int(src_epsg))
    _check_utm_epsg(int(dst_epsg))
    e, n = np.asarray(easting, np.float64), np.asarray(northing, np.float64)
    if int(src_epsg) == int(dst_epsg):
        return e.copy(), n.copy()
    t = _get_transformer(_crs_from_epsg(int(src_epsg)), _crs_from_epsg(int(dst_epsg)))
    x, y = t.transform(e, n)
    return np.asarray(x, np.float64), np.asarray(y, np.float64)
