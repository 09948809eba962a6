"""Tests of indexer.crs on the real ALS files, checked against independent pyproj computations."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyproj
import pytest

from indexer import crs as C
from indexer.io import read_point_cloud
from model.errors import InvalidPointCloud, MissingCRS

US_FT = 1200.0 / 3937.0
INTL_FT = 0.3048


def _centre(xyz: np.ndarray) -> tuple[float, float]:
    lo, hi = xyz.min(axis=0), xyz.max(axis=0)
    return 0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])


def _zone(pc) -> int:
    lo, hi = pc.xyz.min(axis=0), pc.xyz.max(axis=0)
    return C.utm_epsg_for_crs_bounds(pc.crs, lo[0], lo[1], hi[0], hi[1])


def _independent_lonlat(crs: pyproj.CRS, x: float, y: float) -> tuple[float, float]:
    return pyproj.Transformer.from_crs(crs, "EPSG:4326", always_xy=True).transform(x, y)


def _check_against_pyproj(pc, utm_epsg: int, z_factor: float, sample: int = 2000) -> None:
    xyz = pc.xyz[:: max(1, len(pc) // sample)]
    got = C.to_utm(xyz, pc.crs, utm_epsg)
    e, n = pyproj.Transformer.from_crs(pc.crs, f"EPSG:{utm_epsg}", always_xy=True).transform(
        xyz[:, 0], xyz[:, 1]
    )
    np.testing.assert_allclose(got[:, 0], e, atol=1e-6)
    np.testing.assert_allclose(got[:, 1], n, atol=1e-6)
    np.testing.assert_allclose(got[:, 2], xyz[:, 2] * z_factor, rtol=1e-12)
    assert got.dtype == np.float64 and got.shape == xyz.shape


def test_autzen_feet_to_utm_10n(als_data: Path) -> None:
    pc = read_point_cloud(als_data / "autzen_trim.laz")
    assert pc.crs.to_epsg() is None  # user-defined Lambert in international feet
    lon, lat = _independent_lonlat(pc.crs, *_centre(pc.xyz))
    assert lon == pytest.approx(-123.07, abs=0.03) and lat == pytest.approx(44.06, abs=0.03)  # Eugene, OR
    utm = _zone(pc)
    assert utm == 32610 and C.utm_zone_label(utm) == "10N"
    assert C.horizontal_unit_factor(pc.crs) == pytest.approx(INTL_FT)
    assert C.vertical_unit_factor(pc.crs) == pytest.approx(INTL_FT)
    _check_against_pyproj(pc, utm, INTL_FT)
    out = C.to_utm(pc.xyz, pc.crs, utm)
    i, j = int(np.argmin(pc.xyz[:, 0])), int(np.argmax(pc.xyz[:, 0]))
    d_utm = np.hypot(*(out[i, :2] - out[j, :2]))
    d_ft = np.hypot(*(pc.xyz[i, :2] - pc.xyz[j, :2]))
    assert d_utm == pytest.approx(d_ft * INTL_FT, rel=2e-3)  # metres, not feet (map scale factors < 0.2 %)
    np.testing.assert_allclose(out[:, 2], pc.xyz[:, 2] * INTL_FT, rtol=1e-12)  # heights in metres too
    # and back: the UTM centre is in the same place
    clon, clat = C.utm_to_lonlat(out[:, 0].mean(), out[:, 1].mean(), utm)
    assert float(clon) == pytest.approx(lon, abs=0.01) and float(clat) == pytest.approx(lat, abs=0.01)


def test_lambert93_to_utm_31n(als_data: Path) -> None:
    pc = read_point_cloud(als_data / "append-bug.laz")
    assert pc.crs.to_epsg() == 2154
    lon, lat = _independent_lonlat(pc.crs, *_centre(pc.xyz))
    assert -5.0 < lon < 10.0 and 41.0 < lat < 51.5  # metropolitan France
    utm = _zone(pc)
    assert utm == 32631 and C.utm_zone_label(utm) == "31N"
    _check_against_pyproj(pc, utm, 1.0)


def test_new_mexico_us_survey_feet(als_data: Path) -> None:
    pc = read_point_cloud(als_data / "1_4_w_evlr.laz")
    lon, lat = _independent_lonlat(pc.crs, *_centre(pc.xyz))
    assert -109.1 < lon < -103.0 and 31.3 < lat < 37.0  # New Mexico
    utm = _zone(pc)
    assert utm == 32613
    assert C.vertical_unit_factor(pc.crs) == pytest.approx(US_FT, rel=1e-12)
    _check_against_pyproj(pc, utm, US_FT)


def test_copc_compound_crs_vertical_unit(als_data: Path) -> None:
    pc = read_point_cloud(als_data / "simple.copc.laz", bounds=(635_000.0, 848_000.0, 637_500.0, 851_000.0))
    assert 0 < len(pc) < 1065
    assert pc.crs.is_compound
    assert C.horizontal_unit_factor(pc.crs) == 1.0  # the WKT says metres (the coordinates look like feet)
    assert C.vertical_unit_factor(pc.crs) == pytest.approx(US_FT, rel=1e-12)  # NAVD88 height (ftUS)
    horiz = C.horizontal_crs(pc.crs)
    assert not horiz.is_compound and horiz.is_projected
    lo, hi = pc.xyz.min(axis=0), pc.xyz.max(axis=0)
    utm = C.utm_epsg_for_crs_bounds(pc.crs, lo[0], lo[1], hi[0], hi[1])
    out = C.to_utm(pc.xyz, pc.crs, utm)
    e, n = pyproj.Transformer.from_crs(horiz, f"EPSG:{utm}", always_xy=True).transform(
        pc.xyz[:, 0], pc.xyz[:, 1]
    )
    np.testing.assert_allclose(out[:, :2], np.c_[e, n], atol=1e-6)
    np.testing.assert_allclose(out[:, 2], pc.xyz[:, 2] * US_FT)


@pytest.mark.parametrize("name", ["simple.las", "simple.laz", "extrabytes.las"])
def test_missing_crs_refused_unless_given(als_data: Path, name: str) -> None:
    pc = read_point_cloud(als_data / name)
    assert pc.crs is None
    with pytest.raises(MissingCRS) as ei:
        C.resolve_crs(pc.crs, None, str(als_data / name))
    msg = str(ei.value)
    assert name in msg and "--crs" in msg and "no coordinate reference system" in msg
    assert isinstance(ei.value, InvalidPointCloud)
    crs = C.resolve_crs(pc.crs, "EPSG:2992", name)  # NAD83 / Oregon GIC Lambert (ft)
    assert crs.to_epsg() == 2992
    assert _zone(read_point_cloud(als_data / name, crs=crs)) == 32610


def test_resolve_crs_explicit_wins_and_bad_explicit() -> None:
    file_crs = pyproj.CRS.from_epsg(2154)
    assert C.resolve_crs(file_crs, None, "f").to_epsg() == 2154
    assert C.resolve_crs(file_crs, 32611, "f").to_epsg() == 32611
    assert C.resolve_crs(None, pyproj.CRS.from_epsg(32633), "f").to_epsg() == 32633
    with pytest.raises(InvalidPointCloud, match="f: the CRS given with --crs"):
        C.resolve_crs(None, "EPSG:bogus", "f")


@pytest.mark.parametrize(
    "lon,lat,epsg",
    [
        (-114.07, 51.05, 32611),  # Calgary
        (-123.07, 44.06, 32610),  # Eugene
        (2.35, 48.86, 32631),  # Paris
        (151.21, -33.87, 32756),  # Sydney
        (-114.0, 51.0, 32612),  # on the 11/12 boundary: the eastern zone, as the usual formula says
        (0.5, 0.5, 32631),
        (-0.5, -0.5, 32730),
    ],
)
def test_utm_epsg_for_lonlat(lon: float, lat: float, epsg: int) -> None:
    assert C.utm_epsg_for_lonlat(lon, lat) == epsg


def test_utm_epsg_out_of_range() -> None:
    with pytest.raises(InvalidPointCloud, match="outside the UTM coverage"):
        C.utm_epsg_for_lonlat(10.0, 86.0)
    with pytest.raises(InvalidPointCloud):
        C.utm_epsg_for_lonlat(float("nan"), 10.0)


def test_zone_labels() -> None:
    assert C.utm_zone_label(32611) == "11N"
    assert C.utm_zone_label(32733) == "33S"
    assert C.utm_zone_label(32601) == "1N"
    with pytest.raises(ValueError):
        C.utm_zone_label(4326)


def test_lonlat_utm_roundtrip() -> None:
    lon = np.array([-114.2, -114.0, -113.9])
    lat = np.array([51.0, 51.05, 51.1])
    e, n = C.lonlat_to_utm(lon, lat, 32611)
    ref_e, ref_n = pyproj.Transformer.from_crs(4326, 32611, always_xy=True).transform(lon, lat)
    np.testing.assert_allclose(e, ref_e, atol=1e-6)
    np.testing.assert_allclose(n, ref_n, atol=1e-6)
    lon2, lat2 = C.utm_to_lonlat(e, n, 32611)
    np.testing.assert_allclose(lon2, lon, atol=1e-9)
    np.testing.assert_allclose(lat2, lat, atol=1e-9)


def test_to_utm_units_and_identity() -> None:
    xyz = np.array([[700_000.0, 5_650_000.0, 1_100.0], [700_010.0, 5_650_020.0, 1_101.5]])
    np.testing.assert_allclose(C.to_utm(xyz, pyproj.CRS.from_epsg(32611), 32611), xyz, atol=1e-6)
    geo = np.array([[-114.07, 51.05, 1045.0]])
    out = C.to_utm(geo, pyproj.CRS.from_epsg(4326), 32611)
    assert out[0, 2] == 1045.0  # geographic 2D: heights taken as metres
    ft = pyproj.CRS.from_epsg(2992)  # NAD83 / Oregon GIC Lambert (ft), international feet
    assert C.vertical_unit_factor(ft) == pytest.approx(INTL_FT)
    compound = pyproj.CRS.from_user_input("EPSG:2992+8228")  # + NAVD88 height (ft)
    assert C.vertical_unit_factor(compound) == pytest.approx(INTL_FT)
    mixed = pyproj.CRS.from_user_input("EPSG:32610+6360")  # UTM metres + NAVD88 height (ftUS)
    assert C.horizontal_unit_factor(mixed) == 1.0
    assert C.vertical_unit_factor(mixed) == pytest.approx(US_FT)
    assert C.to_utm(np.zeros((0, 3)), ft, 32610).shape == (0, 3)
    with pytest.raises(ValueError):
        C.to_utm(xyz, ft, 4326)


def test_transformers_reused_per_crs_pair() -> None:
    """One pyproj Transformer per (source, target) pair, not one per call (they cost milliseconds)."""
    a, b = pyproj.CRS.from_epsg(2154), pyproj.CRS.from_epsg(32631)
    assert C._get_transformer(a, b) is C._get_transformer(pyproj.CRS.from_epsg(2154), b)
    assert C._get_transformer(a, b) is not C._get_transformer(b, a)
