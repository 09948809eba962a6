"""Map tiles rendered from the store's own rasters, the map page and the scan overlay it draws.

Tiles: ``GET /maps/{z}/{x}/{y}.png`` are 256 px XYZ tiles in Web Mercator (``WebMercatorQuad``, y from the
north) cut by ``rio-tiler`` from the store's COGs (``STORE/rasters/``, :mod:`indexer.raster`): a hillshade of
the surface (the DSM, the DTM where the DSM has no return; smoothed by :data:`SHADE_SIGMA_M` so that the
heights' storage quantum does not draw a line at every step), tinted by the height above ground (the DSM minus
the DTM: grey ground, yellow → red → purple up to 30 m). Cells without data, and tiles outside the rasters,
are transparent. Nothing comes from outside the store: there is no basemap. Rendered tiles are kept in a
bounded LRU cache (:data:`CACHE_TILES` per store). ``GET /maps/tilejson.json`` describes the layer
(TileJSON 3.0.0: bounds, zooms, centre). A store without rasters answers 404 on both.

Page: ``GET /`` is one HTML page (``service/static/index.html`` + ``map.js``) on Leaflet from the
``xstatic-leaflet`` package, served by the app under ``/static/`` (no CDN, no build step); it and its files
need no API key (they hold no data). Only the files listed in :data:`STATIC_FILES` are served.

Overlay: :func:`pose_points` places the scan's structure points (the cells the registration aligns,
:func:`model.registration.scan_structure`) at the answered pose, in WGS84, for ``/localize?scan_points=N``.
"""

from __future__ import annotations

import functools
import math
import threading
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi import Path as PathParam
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response

from service.errors import MapTileError
from service.routes import COMMON_ERRORS, SECURED, ErrorResponse, get_resources

TILE_PX = 256
"""Edge of a map tile, pixels."""
MAX_ZOOM = 24
"""Largest zoom the tile endpoint accepts (0.009 m pixels at the equator)."""
OVERZOOM = 3
"""Zooms past the rasters' native one that the TileJSON advertises (cells drawn as blocks)."""
CACHE_TILES = 512
"""Rendered PNG tiles kept per store (LRU; 20–130 KiB each on the tests' synthetic store, so ≤ ~65 MiB)."""
EARTH_RADIUS_M = 6_378_137.0
"""Web Mercator sphere radius, metres."""
SUN_AZIMUTH_DEG = 315.0
"""Hillshade light from the north-west (degrees clockwise from north) ..."""
SUN_ALTITUDE_DEG = 45.0
"""... 45° above the horizon."""
SHADE_SIGMA_M = 1.0
"""Gaussian spread (metres on the ground) of the smoothing applied to the surface before it is shaded: the
rasters store heights rounded to a quantum (1/8 m by default, :mod:`indexer.raster`), so a gentle slope is a
staircase whose every step would be shaded as a line; at 1 m a step spreads to a ramp of ~2.5 m."""
SHADE_MAX_BUFFER_PX = 48
"""Most pixels read around a tile for that smoothing (at deep overzoom the spread is cut to a third of it)."""
HEIGHT_STOPS_M = (0.0, 2.0, 10.0, 30.0)
"""Heights above ground (metres) of the tint colours :data:`HEIGHT_COLOURS`, interpolated linearly."""
HEIGHT_COLOURS = ((236, 232, 222), (250, 215, 140), (232, 120, 70), (130, 40, 90))

STATIC_DIR = Path(__file__).parent / "static"


def _leaflet_files() -> dict[str, Path]:
    """Leaflet's files from the ``xstatic-leaflet`` package: ``leaflet/<name>`` → path."""
    import xstatic.pkg.leaflet as leaflet

    base = Path(leaflet.BASE_DIR)
    names = ["leaflet.js", "leaflet.css", *(f"images/{p.name}" for p in sorted((base / "images").glob("*.png")))]
    return {f"leaflet/{n}": base / n for n in names if (base / n).is_file()}


STATIC_FILES: dict[str, Path] = {"agloc/map.js": STATIC_DIR / "map.js", **_leaflet_files()}
"""Every file ``/static/{name}`` serves (a request never names a filesystem path)."""
MEDIA_TYPES = {".js": "text/javascript", ".css": "text/css", ".png": "image/png"}


def _ignore_png_georeference_warning() -> None:
    """Ignore rasterio's ``NotGeoreferencedWarning`` process-wide: every PNG tile raises it (a PNG holds no
    georeference). ``warnings.catch_warnings`` around each render, as ``rio_tiler.utils.render`` also does, is
    not thread-safe: one render thread restoring the filters while another writes lets the warning through.
    A filter installed once, before any render thread starts, is in every filter list such a restore brings
    back."""
    from rasterio.errors import NotGeoreferencedWarning

    warnings.filterwarnings("ignore", category=NotGeoreferencedWarning, module="rasterio")


_ignore_png_georeference_warning()


def _png(rgb: np.ndarray, alpha: np.ndarray) -> bytes:
    """PNG bytes of ``rgb`` (3, H, W) uint8 with ``alpha`` (H, W) uint8."""
    from rio_tiler.utils import render

    return render(rgb, alpha, img_format="PNG")


def _transparent_png() -> bytes:
    return _png(np.zeros((3, TILE_PX, TILE_PX), np.uint8), np.zeros((TILE_PX, TILE_PX), np.uint8))


def tile_latitude(y: float, z: int) -> float:
    """Latitude (degrees) of Web Mercator tile row ``y`` (fractional: 0.5 = the centre of row 0) at zoom ``z``."""
    return math.degrees(math.atan(math.sinh(math.pi * (1.0 - 2.0 * y / 2**z))))


def ground_pixel_m(y: int, z: int) -> float:
    """Ground size of a pixel of tile row ``y`` at zoom ``z`` (metres, at the tile's centre latitude)."""
    lat = math.radians(tile_latitude(y + 0.5, z))
    return 2.0 * math.pi * EARTH_RADIUS_M * math.cos(lat) / (TILE_PX * 2**z)


def hillshade(surface: np.ndarray, pixel_m: float) -> np.ndarray:
    """Lambertian shade in [0, 1] of ``surface`` ((H + 2, W + 2) float32 metres, row 0 north, NaN = none; a
    one-cell border around the (H, W) result) lit from :data:`SUN_AZIMUTH_DEG` / :data:`SUN_ALTITUDE_DEG`;
    ``pixel_m`` the cell edge in metres. Flat ground gets sin(altitude), as do cells next to a NaN."""
    dzdx = (surface[1:-1, 2:] - surface[1:-1, :-2]) / (2.0 * pixel_m)  # eastward slope
    dzdy = (surface[:-2, 1:-1] - surface[2:, 1:-1]) / (2.0 * pixel_m)  # northward slope (row 0 north)
    az, alt = math.radians(SUN_AZIMUTH_DEG), math.radians(SUN_ALTITUDE_DEG)
    light = (math.sin(az) * math.cos(alt), math.cos(az) * math.cos(alt), math.sin(alt))
    with np.errstate(invalid="ignore"):
        shade = (-dzdx * light[0] - dzdy * light[1] + light[2]) / np.sqrt(dzdx**2 + dzdy**2 + 1.0)
    return np.where(np.isfinite(shade), np.clip(shade, 0.0, 1.0), light[2]).astype(np.float32)


def shade_buffer_px(pixel_m: float) -> int:
    """Pixels read around a tile: one for the slope, three spreads of :data:`SHADE_SIGMA_M` for the smoothing."""
    return int(min(SHADE_MAX_BUFFER_PX, 1 + math.ceil(3.0 * SHADE_SIGMA_M / pixel_m)))


def smooth_surface(surface: np.ndarray, pixel_m: float, buffer_px: int) -> np.ndarray:
    """``surface`` ((H + 2B, W + 2B) float32 metres, NaN = none) smoothed by a Gaussian of :data:`SHADE_SIGMA_M`
    (at most a third of the buffer ``B``), over known cells only (normalised convolution), and cut to the
    (H + 2, W + 2) that :func:`hillshade` takes. NaN cells stay NaN."""
    from scipy.ndimage import gaussian_filter

    sigma = min(SHADE_SIGMA_M / pixel_m, max(buffer_px - 1, 0) / 3.0)
    known = np.isfinite(surface)
    num = gaussian_filter(np.where(known, surface, 0.0).astype(np.float32), sigma, mode="nearest", truncate=3.0)
    den = gaussian_filter(known.astype(np.float32), sigma, mode="nearest", truncate=3.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        smooth = np.where(known, num / den, np.nan).astype(np.float32)
    cut = buffer_px - 1
    return smooth[cut : smooth.shape[0] - cut, cut : smooth.shape[1] - cut]


def tint(height_m: np.ndarray) -> np.ndarray:
    """(H, W) heights above ground (metres, NaN = 0) → (3, H, W) float32 RGB in 0..255 (:data:`HEIGHT_COLOURS`)."""
    h = np.nan_to_num(height_m, nan=0.0)
    return np.stack([np.interp(h, HEIGHT_STOPS_M, [c[i] for c in HEIGHT_COLOURS]) for i in range(3)]).astype(np.float32)


class MapRenderer:
    """PNG tiles and the TileJSON of one store's rasters (``STORE/rasters/{dsm,dtm}.tif``). Thread-safe: each
    render opens its own readers; the LRU cache (``cache_tiles`` tiles) is shared."""

    def __init__(self, raster_dir: Path, *, city: str, cache_tiles: int = CACHE_TILES) -> None:
        from rio_tiler.io import Reader

        self.dsm_path = Path(raster_dir) / "dsm.tif"
        self.dtm_path = Path(raster_dir) / "dtm.tif"
        self.city = city
        with Reader(self.dsm_path) as src:
            self.bounds = tuple(float(v) for v in src.get_geographic_bounds("epsg:4326"))
            self.native_zoom = int(src.maxzoom)
        self.maxzoom = min(MAX_ZOOM, self.native_zoom + OVERZOOM)
        self.empty_png = _transparent_png()
        self._cached = functools.lru_cache(maxsize=cache_tiles)(self._render)

    def tilejson(self, tiles_url: str) -> dict[str, Any]:
        """TileJSON 3.0.0 of the layer; ``tiles_url`` the ``…/maps/{z}/{x}/{y}.png`` template."""
        w, s, e, n = self.bounds
        zoom = min(self.native_zoom, self.maxzoom)
        return {
            "tilejson": "3.0.0", "name": f"agloc {self.city}", "version": "1.0.0", "scheme": "xyz",
            "tiles": [tiles_url], "minzoom": 0, "maxzoom": self.maxzoom, "bounds": [w, s, e, n],
            "center": [(w + e) / 2.0, (s + n) / 2.0, zoom],
            "description": "hillshade of the store's DSM tinted by height above ground (nDSM); transparent "
                           "where there is no data",
            "attribution": f"agloc store {self.city} (ALS rasters)",
        }

    def tile_png(self, z: int, x: int, y: int) -> bytes:
        """The PNG of tile (z, x, y); :class:`MapTileError` when x or y lies outside the 2^z grid."""
        n = 2**z
        if not (0 <= x < n and 0 <= y < n):
            raise MapTileError(f"tile {z}/{x}/{y} does not exist: x and y must be in 0 .. {n - 1} at zoom {z}")
        return self._cached(z, x, y)

    def cache_info(self) -> Any:
        """The LRU cache's hits, misses, size (``functools`` cache info)."""
        return self._cached.cache_info()

    def _render(self, z: int, x: int, y: int) -> bytes:
        from rio_tiler.io import Reader

        pixel_m = ground_pixel_m(y, z)
        buf = shade_buffer_px(pixel_m)
        with Reader(self.dsm_path) as dsm_src, Reader(self.dtm_path) as dtm_src:
            if not dsm_src.tile_exists(x, y, z):
                return self.empty_png
            dsm = dsm_src.tile(x, y, z, tilesize=TILE_PX, buffer=buf).data[0].astype(np.float32)
            dtm = dtm_src.tile(x, y, z, tilesize=TILE_PX, buffer=buf).data[0].astype(np.float32)
        inner = (slice(buf, buf + TILE_PX), slice(buf, buf + TILE_PX))
        surface = np.where(np.isfinite(dsm), dsm, dtm)
        if not np.isfinite(surface[inner]).any():
            return self.empty_png
        with np.errstate(invalid="ignore"):
            height = np.maximum(dsm - dtm, 0.0)[inner]
        flat = math.sin(math.radians(SUN_ALTITUDE_DEG))
        shade = hillshade(smooth_surface(surface, pixel_m, buf), pixel_m)
        light = 0.35 + 0.65 * shade / flat  # 1 on flat ground
        rgb = tint(height) * light
        alpha = np.where(np.isfinite(surface[inner]), 255, 0).astype(np.uint8)
        return _png(np.clip(rgb, 0, 255).astype(np.uint8), alpha)


def pose_points(xyz: np.ndarray, pose: dict[str, Any], n_max: int, *, seed: int = 0) -> list[list[float]]:
    """The scan's structure points placed at ``pose`` (a ``/localize`` pose: easting, northing metres UTM,
    ``epsg``, ``heading_deg`` compass heading of the scan's +x axis): at most ``n_max`` ``[lon, lat]`` pairs,
    WGS84 degrees (7 decimals, ~1 cm), drawn without replacement with ``seed`` when there are more. ``xyz``:
    (N, 3) float64, metres, sensor frame."""
    from indexer.crs import utm_to_lonlat
    from model.registration import scan_structure

    xy = scan_structure(np.asarray(xyz, dtype=np.float64)).xy
    if len(xy) > n_max:
        xy = xy[np.sort(np.random.default_rng(seed).choice(len(xy), n_max, replace=False))]
    if len(xy) == 0:
        return []
    yaw = math.radians(90.0 - float(pose["heading_deg"]))
    c, s = math.cos(yaw), math.sin(yaw)
    e = float(pose["easting"]) + c * xy[:, 0] - s * xy[:, 1]
    n = float(pose["northing"]) + s * xy[:, 0] + c * xy[:, 1]
    lon, lat = utm_to_lonlat(e, n, int(pose["epsg"]))
    return np.round(np.column_stack([lon, lat]), 7).tolist()


# -- routes ---------------------------------------------------------------------------------------------
router = APIRouter()
_renderer_lock = threading.Lock()


def get_renderer(request: Request) -> MapRenderer:
    """The :class:`MapRenderer` of the loaded store (made on first use, kept on ``app.state``);
    :class:`MapTileError` when the store has no raster layer, NotReady (503) before the store is loaded."""
    res = get_resources(request)
    rasters = getattr(res.store, "rasters", None)
    if rasters is None:
        raise MapTileError("this store has no raster layer (rebuild it with agloc index --raster-res > 0)")
    if getattr(rasters, "root", None) is None:
        raise MapTileError("map tiles are served from a single store; this service holds a catalog of shards")
    with _renderer_lock:
        cur = getattr(request.app.state, "map_renderer", None)
        if cur is None or cur[0] is not res:
            cur = (res, MapRenderer(Path(rasters.root), city=str(res.store.city)))
            request.app.state.map_renderer = cur
    return cur[1]


MAP_ERRORS: dict[int | str, dict[str, Any]] = {
    **COMMON_ERRORS,
    404: {"model": ErrorResponse, "description": "no such tile (x or y outside 0 .. 2^z - 1), or the store has no"
          " raster layer"},
}


@router.get("/maps/tilejson.json", summary="TileJSON of the map layer", responses=MAP_ERRORS, dependencies=SECURED,
            tags=["maps"])
def map_tilejson(request: Request, renderer: MapRenderer = Depends(get_renderer)) -> JSONResponse:
    """TileJSON 3.0.0: the tile URL template, zooms, WGS84 bounds and centre of the store's raster rendering."""
    base = str(request.base_url).rstrip("/")
    return JSONResponse(renderer.tilejson(f"{base}/maps/{{z}}/{{x}}/{{y}}.png"))


@router.get(
    "/maps/{z}/{x}/{y}.png", response_class=Response, summary="A map tile (PNG, Web Mercator XYZ)",
    responses={**MAP_ERRORS, 200: {"content": {"image/png": {"schema": {"type": "string", "format": "binary"}}},
                                   "description": "256 × 256 RGBA PNG"}},
    dependencies=SECURED, tags=["maps"],
)
def map_tile(
    z: int = PathParam(..., ge=0, le=MAX_ZOOM, description="zoom"),
    x: int = PathParam(..., ge=0, lt=2**MAX_ZOOM, description="column, 0 at 180° W"),
    y: int = PathParam(..., ge=0, lt=2**MAX_ZOOM, description="row, 0 at the north edge (XYZ)"),
    renderer: MapRenderer = Depends(get_renderer),
) -> Response:
    """Hillshaded DSM tinted by height above ground; transparent outside the rasters and where they have no data."""
    return Response(renderer.tile_png(z, x, y), media_type="image/png", headers={"Cache-Control": "private, max-age=3600"})


@router.get("/", response_class=HTMLResponse, include_in_schema=False)
def map_page() -> FileResponse:
    """The map page (no API key needed to load it; it asks for one when the service wants one)."""
    return FileResponse(STATIC_DIR / "index.html", media_type="text/html")


@router.get("/static/{name:path}", include_in_schema=False)
def static_file(name: str) -> FileResponse:
    """One of :data:`STATIC_FILES`; 404 for any other name."""
    path = STATIC_FILES.get(name)
    if path is None:
        raise HTTPException(404, f"no static file {name!r}")
    return FileResponse(path, media_type=MEDIA_TYPES.get(path.suffix, "application/octet-stream"))
