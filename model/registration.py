"""Registration of a ground scan to the ALS height rasters: the sensor's easting, northing and heading.

A ground scanner sees façades, walls, poles and tree trunks from the street; from the air those are
the **edges** of everything that stands above the ground. Registration aligns the two in plan view:

1. **Scan structure** (:func:`scan_structure`): the scan's own ground surface
   (:func:`model.preprocess.fast_ground_surface`); points ``structure_min_m`` … ``structure_max_m``
   above it and within ``scan_radius_m`` of the sensor are structure; their occupied cells on the
   ``fine_res_m`` grid are kept as (K, 2) sensor-frame xy (metres). Occupancy, not point counts, so
   the score does not depend on the scanner's density or accumulation.
2. **Map structure** (:func:`map_band`): cells of the nDSM (height above ground) window above
   ``map_structure_m`` that touch a cell below it — the outline of buildings, crowns and walls —
   widened by ``band_m`` outwards and ``inward_band_m`` inwards (façades stand under eaves and
   overhangs, inside the outline seen from the air); max-pooled to the coarse grid so no edge is lost.
   Cells without ALS points count as ground (the shadows beside walls), but a no-data cell with at
   least ``roof_hole_neighbours`` of its 8 neighbours tall is roof (sparse ALS leaves such holes, and
   each would otherwise be an edge). Farther than ``unknown_m`` from any point — outside the survey —
   the map is *unknown*, neither edge nor background.
3. **Coarse search** (:func:`correlate`): for every yaw on a ``coarse_yaw_step_deg`` grid over the
   full circle the structure cells are rotated (exactly, as points) and rasterised into a square
   template of side ``2 * scan_radius_m`` centred on the sensor; the template's zero-normalised
   cross-correlation (ZNCC) with the band at every translation comes from one FFT of the window and
   one per yaw. On binary images ZNCC is the phi coefficient of "scan cell is structure" and "map
   cell is edge" over the template's square, so it lies in [-1, 1], 0 meaning no better than a
   random placement, whatever the city's density or the scanner. Where the template's square reaches
   unknown cells the ZNCC is taken over the known cells only (both means and variances), and a
   placement with less than ``min_coverage`` of its square known is not considered: a scan placed
   half outside the map would otherwise be matched on its empty half.
4. **Fine search**: the best coarse peak is searched again on the ``fine_res_m`` grid,
   ``±fine_yaw_span_deg`` in ``fine_yaw_step_deg`` steps and ``±fine_shift_m``, then refined to
   sub-cell precision by a parabola through its neighbours in x, y and yaw. When the coarse search is
   ambiguous (the best place under ``rescore_below_ratio`` times the next), the first ``rescore_top``
   coarse places are each searched the same way on a ``rescore_res_m`` grid in ``rescore_yaw_step_deg``
   steps, and the best of those ZNCCs chooses the place that is refined (see :meth:`Registrar.best`).

Scores (:class:`Registration`): ``score`` is the coarse ZNCC of the chosen place; ``peak_ratio`` is
that over the coarse ZNCC of the best other place at least ``exclusion_m`` away (any yaw) within the
same search, and, when the places were searched again on the ``rescore_res_m`` grid, no more than the same
ratio there — 1 means an equally good second place (ambiguous), larger is more distinctive.
Whether a pose is trusted (``verified``) is a threshold on both, calibrated on held-out data by the
eval; this module only measures.

Frames: scan xyz in the sensor frame (metres, z up, origin at the sensor); a pose maps it to UTM
as ``p_utm = R(yaw) p + (easting, northing)``, yaw counter-clockwise from east (radians). The
compass heading of the sensor's +x axis is ``(90 - degrees(yaw)) mod 360``.
Raster windows are :class:`MapWindow` (north-up, row 0 at the north edge), read through a
``read_window(bounds, res) -> MapWindow`` callable, so any raster source (the store's COGs, an
in-memory array in tests) serves.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy import fft as sfft
from scipy import ndimage

Bounds = tuple[float, float, float, float]
"""(x_min, y_min, x_max, y_max), metres, UTM."""


@dataclass(frozen=True)
class MapWindow:
    """A north-up raster window in UTM metres.

    values: (H, W) float32, NaN where there is no data; ``values[r, c]`` covers easting
    ``[x_min + c * res, x_min + (c + 1) * res)`` and northing ``(y_max - (r + 1) * res, y_max - r * res]``.
    res: cell size, metres.
    """

    values: np.ndarray
    x_min: float
    y_max: float
    res: float

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.values.shape[0]), int(self.values.shape[1]))

    @property
    def bounds(self) -> Bounds:
        """(x_min, y_min, x_max, y_max), metres UTM."""
        h, w = self.shape
        return (self.x_min, self.y_max - h * self.res, self.x_min + w * self.res, self.y_max)


def compass_heading_deg(yaw_rad: float) -> float:
    """Compass heading (degrees clockwise from north, [0, 360)) of a yaw counter-clockwise from east (radians)."""
    return float((90.0 - math.degrees(yaw_rad)) % 360.0)


ReadWindow = Callable[[Bounds, float], MapWindow]
"""``read_window(bounds, res)``: the nDSM (metres above ground) covering ``bounds`` at cell ``res``."""


@dataclass(frozen=True)
class RegistrationConfig:
    """Parameters of :func:`register` (metres and degrees); the module doc says how each step uses them."""

    structure_min_m: float = 1.5
    """Scan points at least this high above the scan's own ground are structure."""
    structure_max_m: float = 40.0
    """... and at most this high above it."""
    map_structure_m: float = 2.5
    """nDSM cells above this height stand; their outline is the map's band."""
    unknown_m: float = 8.0
    """Map cells farther than this from any ALS cell with data are unknown (outside the survey)."""
    roof_hole_neighbours: int = 5
    """A no-data map cell with at least this many of its 8 neighbours standing is roof."""
    inward_band_m: float = 3.0
    """Width of the band inside a standing outline (façades under eaves and overhangs)."""
    min_coverage: float = 0.5
    """Fraction of a placement's square that must be known for it to be scored."""
    scan_radius_m: float = 60.0
    """Scan structure within this distance of the sensor is used (the template's half side)."""
    min_structure_cells: int = 40
    """Fewer structure cells than this: too little to register."""
    band_m: float = 0.5
    """Width of the band outside a standing outline."""
    coarse_res_m: float = 3.0
    """Cell of the coarse search over the whole region."""
    coarse_yaw_step_deg: float = 7.5
    """Yaw step of the coarse search (full circle)."""
    fine_res_m: float = 0.5
    """Cell of the fine search, of the map band and of the scan's structure cells."""
    fine_yaw_step_deg: float = 1.0
    """Yaw step of the fine search."""
    fine_yaw_span_deg: float = 4.0
    """The fine (and the rescore) search covers the coarse yaw ± this."""
    fine_shift_m: float = 4.0
    """The fine (and the rescore) search covers the coarse position ± this, east and north."""
    exclusion_m: float = 10.0
    """Distinct places are at least this far apart (peak ratios compare distinct places)."""
    rescore_top: int = 60
    """How many coarse places an ambiguous search looks at again on the ``rescore_res_m`` grid."""
    rescore_below_ratio: float = 1.2
    """The coarse search is ambiguous when its best place scores under this times the next."""
    rescore_res_m: float = 1.0
    """Cell of the rescore search."""
    rescore_yaw_step_deg: float = 2.0
    """Yaw step of the rescore search."""


DEFAULT_REGISTRATION = RegistrationConfig()


@dataclass(frozen=True)
class Registration:
    """One registration result: the sensor's pose in UTM and how well it fits."""

    easting: float
    """Sensor easting, metres UTM."""
    northing: float
    """Sensor northing, metres UTM."""
    yaw_rad: float
    """Heading of the sensor's +x axis, radians counter-clockwise from east."""
    score: float
    """The coarse ZNCC of the chosen place, in [-1, 1]."""
    peak_ratio: float
    """``score`` over the coarse ZNCC of the best other place ≥ ``exclusion_m`` away; when the places were
    searched again on the ``rescore_res_m`` grid, the smaller of that and the same ratio on that grid, and
    below 1 when that search chose a place other than the coarse best (see :meth:`Registrar.best`)."""
    fine_score: float
    """The fine ZNCC at the refined pose."""
    n_structure: int
    """Structure cells of the scan used."""

    @property
    def heading_deg(self) -> float:
        """Compass heading of the sensor's +x axis, degrees clockwise from north, in [0, 360)."""
        return compass_heading_deg(self.yaw_rad)


@dataclass(frozen=True)
class ScanStructure:
    """The scan's structure cells: xy (K, 2) float64, metres, sensor frame (cell centres on the fine grid)."""

    xy: np.ndarray

    def __len__(self) -> int:
        return len(self.xy)


# ------------------------------------------------------------------------------------------ features
def scan_structure(xyz: np.ndarray, cfg: RegistrationConfig = DEFAULT_REGISTRATION) -> ScanStructure:
    """Structure cells of a scan (``xyz`` (N, 3) float64, metres, sensor frame), see the module doc."""
    from model.preprocess import fast_ground_surface

    xyz = np.asarray(xyz, dtype=np.float64)
    r2 = xyz[:, 0] * xyz[:, 0]
    r2 += xyz[:, 1] * xyz[:, 1]
    near = r2 <= cfg.scan_radius_m**2
    near &= r2 >= 1.0
    pts = xyz[near]
    if len(pts) == 0:
        return ScanStructure(np.zeros((0, 2)))
    hag = pts[:, 2] - fast_ground_surface(pts)
    s = pts[(hag >= cfg.structure_min_m) & (hag <= cfg.structure_max_m), :2]
    return ScanStructure((_occupied_cells(s, cfg.fine_res_m, cfg.scan_radius_m) + 0.5) * cfg.fine_res_m)


def _occupied_cells(xy: np.ndarray, res: float, radius_m: float) -> np.ndarray:
    """Distinct grid cells (K, 2) int64 of ``xy`` (N, 2) metres within ``radius_m`` of the origin, on the
    ``res`` grid, in lexicographic order (what ``np.unique(..., axis=0)`` gives, without its sort)."""
    off = int(math.ceil(radius_m / res)) + 1
    side = 2 * off
    ij = np.floor(xy / res).astype(np.int64) + off
    occ = np.zeros(side * side, dtype=bool)
    occ[ij[:, 0] * side + ij[:, 1]] = True
    lin = np.flatnonzero(occ)
    return np.stack([lin // side, lin % side], axis=1) - off


def map_band(ndsm: np.ndarray, res: float, cfg: RegistrationConfig = DEFAULT_REGISTRATION
             ) -> tuple[np.ndarray, np.ndarray]:
    """The map side of ``ndsm`` (H, W) metres, NaN = no data, cell ``res`` m: (band, known), both (H, W)
    float32 in {0, 1}, see the module doc. band: the outline of the cells above ``map_structure_m``,
    ``band_m`` outwards and ``inward_band_m`` inwards; known: cells within ``unknown_m`` of data."""
    a = np.asarray(ndsm, dtype=np.float32)
    nan = np.isnan(a)
    tall = _close_roof_holes(np.nan_to_num(a, nan=0.0) > cfg.map_structure_m, nan, cfg.roof_hole_neighbours)
    edge = tall & ~_erode_cross(tall, 1)
    edge = _dilate_cross(edge, int(round(cfg.band_m / res)))
    k_in = int(round(cfg.inward_band_m / res))
    if k_in > 0:
        edge |= tall & ~_erode_cross(tall, k_in)
    return edge.astype(np.float32), _known(nan, cfg.unknown_m / res).astype(np.float32)


def band_margin_cells(cfg: RegistrationConfig, res: float) -> int:
    """How far (cells of ``res``) a cell's :func:`map_band` values depend on the nDSM around it, plus one:
    two roof-hole passes, the outline (one erosion) widened by ``band_m``, the inward band, and the
    known radius ``unknown_m``."""
    outline = 2 + 1 + int(round(cfg.band_m / res))
    inward = 2 + int(round(cfg.inward_band_m / res))
    return max(outline, inward, int(math.ceil(cfg.unknown_m / res))) + 1


def _shifted(a: np.ndarray, fill: bool) -> tuple[np.ndarray, list[np.ndarray]]:
    """``a`` (H, W) bool and its four edge neighbours (north, south, west, east) as views of a copy padded
    with ``fill``."""
    p = np.pad(a, 1, constant_values=fill)
    return p[1:-1, 1:-1], [p[:-2, 1:-1], p[2:, 1:-1], p[1:-1, :-2], p[1:-1, 2:]]


def _erode_cross(a: np.ndarray, iterations: int) -> np.ndarray:
    """Binary erosion of ``a`` (H, W) bool by the 3 × 3 cross, ``iterations`` times, outside counted as set
    (``scipy.ndimage.binary_erosion(a, iterations=n, border_value=1)``, by slices)."""
    for _ in range(iterations):
        a, nb = _shifted(a, True)
        a = a & nb[0] & nb[1] & nb[2] & nb[3]
    return a


def _dilate_cross(a: np.ndarray, iterations: int) -> np.ndarray:
    """Binary dilation of ``a`` (H, W) bool by the 3 × 3 cross, ``iterations`` times
    (``scipy.ndimage.binary_dilation(a, iterations=n)``, by slices)."""
    for _ in range(iterations):
        a, nb = _shifted(a, False)
        a = a | nb[0] | nb[1] | nb[2] | nb[3]
    return a


def _neighbour_count(a: np.ndarray) -> np.ndarray:
    """(H, W) uint8: how many of each cell's 8 neighbours are set in ``a`` (H, W) bool; outside counts unset."""
    p = np.pad(a, 1).view(np.uint8)
    c = p[:-2, :-2] + p[:-2, 1:-1]
    for di, dj in ((0, 2), (1, 0), (1, 2), (2, 0), (2, 1), (2, 2)):
        c += p[di : di + a.shape[0], dj : dj + a.shape[1]]
    return c


def _known(nan: np.ndarray, radius_cells: float) -> np.ndarray:
    """(H, W) bool: cells within ``radius_cells`` (Euclidean, cell centres) of a cell with data (``~nan``).
    When every cell has data within the square inscribed in that circle — the usual case away from the
    survey's edge, where the holes are roof gaps and wall shadows — the answer is all True without the
    distance transform."""
    if not nan.any():
        return np.ones(nan.shape, bool)
    if nan.all():
        return np.zeros(nan.shape, bool)
    half = int(math.floor(radius_cells / math.sqrt(2.0)))
    if half >= 1 and ndimage.maximum_filter(~nan, size=2 * half + 1, mode="constant", cval=False).all():
        return np.ones(nan.shape, bool)
    return ndimage.distance_transform_edt(nan) <= radius_cells


def _close_roof_holes(tall: np.ndarray, nan: np.ndarray, neighbours: int, passes: int = 2) -> np.ndarray:
    """``tall`` (H, W) bool with each no-data cell (``nan``) that has at least ``neighbours`` of its 8
    neighbours tall made tall, twice (holes of up to two cells)."""
    for _ in range(passes):
        add = nan & ~tall & (_neighbour_count(tall) >= neighbours)
        if not add.any():
            break
        tall = tall | add
    return tall


def _block_max(a: np.ndarray, f: int) -> np.ndarray:
    """Max-pool (H, W) by an integer factor ``f`` (trailing partial blocks padded with 0)."""
    if f == 1:
        return a
    h, w = a.shape
    hp, wp = -(-h // f) * f, -(-w // f) * f
    pad = np.zeros((hp, wp), dtype=a.dtype)
    pad[:h, :w] = a
    rows = pad[0::f].copy()  # strided maxima, row phase then column phase: a 4-D reduction is far slower
    for i in range(1, f):
        np.maximum(rows, pad[i::f], out=rows)
    out = rows[:, 0::f].copy()
    for j in range(1, f):
        np.maximum(out, rows[:, j::f], out=out)
    return out


# ------------------------------------------------------------------------------------------ templates
def _template_stack(xy: np.ndarray, yaws: np.ndarray, res: float, half: int) -> np.ndarray:
    """(Y, 2 half + 1, 2 half + 1) float32 binary templates: ``xy`` (K, 2) rotated by each yaw (radians)
    and rasterised north-up with the sensor at the centre cell ``(half, half)``."""
    n = 2 * half + 1
    c, s = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
    ex = c * xy[None, :, 0] - s * xy[None, :, 1]
    ny = s * xy[None, :, 0] + c * xy[None, :, 1]
    col = np.floor(half + 0.5 + ex / res).astype(np.int64)
    row = np.floor(half + 0.5 - ny / res).astype(np.int64)
    ok = (col >= 0) & (col < n) & (row >= 0) & (row < n)
    t = np.zeros((len(yaws), n * n), dtype=np.float32)
    yi = np.broadcast_to(np.arange(len(yaws))[:, None], col.shape)
    t[yi[ok], (row * n + col)[ok]] = 1.0
    return t.reshape(len(yaws), n, n)


@dataclass(frozen=True)
class CorrelationMap:
    """ZNCC of a template stack over a window: zncc (Y, P, Q) at template top-left offsets (p, q), the
    sensor at window cell (p + half, q + half)."""

    zncc: np.ndarray
    yaws: np.ndarray
    half: int
    window: MapWindow

    def position(self, p: float, q: float) -> tuple[float, float]:
        """UTM (easting, northing) of the sensor for (possibly fractional) offset (p, q)."""
        w = self.window
        return (w.x_min + (q + self.half + 0.5) * w.res, w.y_max - (p + self.half + 0.5) * w.res)

    def offset(self, easting: float, northing: float) -> tuple[float, float]:
        """Inverse of :meth:`position`."""
        w = self.window
        return ((w.y_max - northing) / w.res - self.half - 0.5, (easting - w.x_min) / w.res - self.half - 0.5)


# ------------------------------------------------------------------------------------------ search
@dataclass(frozen=True)
class BandWindow:
    """The map side over a window: ``band`` (:class:`MapWindow` of {0, 1} edge cells) and ``known``
    ((H, W) float32 {0, 1}, see :func:`map_band`; None when every cell is known)."""

    band: MapWindow
    known: np.ndarray | None


def _band_window(read_window: ReadWindow, bounds: Bounds, res: float, cfg: RegistrationConfig) -> BandWindow:
    """The map side covering ``bounds`` on the ``res`` grid (computed at ``fine_res_m``, max-pooled: a
    coarse cell is edge, or known, when any of its fine cells is)."""
    fine = read_window(bounds, cfg.fine_res_m)
    band, known = map_band(fine.values, fine.res, cfg)
    f = max(1, int(round(res / fine.res)))
    known = _block_max(known, f)
    return BandWindow(MapWindow(_block_max(band, f), fine.x_min, fine.y_max, fine.res * f),
                      None if known.all() else known)


def _box_sum(a: np.ndarray, n: int) -> np.ndarray:
    """Sums of ``a`` (H, W) over every n x n box, (H - n + 1, W - n + 1) float64; [p, q] is the box whose
    top-left cell is (p, q)."""
    ii = np.pad(a.astype(np.float64), ((1, 0), (1, 0))).cumsum(0).cumsum(1)
    return ii[n:, n:] - ii[:-n, n:] - ii[n:, :-n] + ii[:-n, :-n]


def _inverse_corner(spectra: np.ndarray, shape: tuple[int, int], corner: tuple[int, int]) -> np.ndarray:
    """The top-left ``corner`` (P, Q) of the inverse real 2-D FFTs of ``spectra`` (Y, H, W // 2 + 1) of
    images of ``shape`` (H, W): (Y, P, Q). The row transform runs first and only the P rows kept go
    through the real column transform (what ``irfft2(...)[:, :P, :Q]`` gives, with less work)."""
    rows = sfft.ifft(spectra, axis=1, workers=-1)[:, : corner[0]]
    return sfft.irfft(rows, n=shape[1], axis=2, workers=-1)[:, :, : corner[1]]


def _zncc(hits: np.ndarray, t_known: np.ndarray, n_known: np.ndarray, b_known: np.ndarray, box_cells: int,
          min_coverage: float) -> np.ndarray:
    """ZNCC of binary template and band over the known cells of each placement (see the module doc),
    times the square root of the known share of the box: a correlation over fewer cells varies more by
    chance, and this keeps its spread under chance that of a fully known box.

    hits (Y, P, Q): template cells on edge cells; t_known (Y, P, Q) or (Y, 1, 1): template cells on known
    cells; n_known (P, Q): known cells under the box of ``box_cells`` cells; b_known (P, Q): edge cells under
    it. A placement with less than ``min_coverage`` of its box known, or without contrast in either image,
    scores 0. (Y, P, Q) float32.
    """
    inv = (1.0 / np.maximum(n_known, 1.0)).astype(np.float32)
    mb = np.rint(b_known).astype(np.float32) * inv
    vb = np.maximum(mb - mb * mb, 0.0)
    mt = np.rint(t_known).astype(np.float32) * inv[None]  # counts: rounding removes the FFT's noise
    z = np.rint(hits).astype(np.float32) * inv[None]
    z -= mt * mb[None]
    mt -= mt * mt
    np.maximum(mt, 0.0, out=mt)
    mt *= vb[None]
    den = np.sqrt(mt, out=mt)
    share = (n_known / float(box_cells)).astype(np.float32)
    ok = (den > 1e-9) & (share >= min_coverage)[None]
    np.divide(z, den, out=z, where=ok)
    z[~ok] = 0.0
    np.clip(z, -1.0, 1.0, out=z)
    if share.min() < 1.0:
        z *= np.sqrt(np.minimum(share, 1.0))[None]
    return z


def _peaks(zmax: np.ndarray, allowed: np.ndarray, count: int, radius_cells: float) -> list[tuple[int, int]]:
    """Up to ``count`` (p, q) maxima of ``zmax`` (H, W) inside ``allowed`` (H, W) bool, at least
    ``radius_cells`` apart (greedy non-maximum suppression)."""
    score = np.where(allowed, zmax, -np.inf)
    h, w = score.shape
    r = int(math.floor(radius_cells))  # no cell further than this along an axis is within the radius
    pp, qq = np.ogrid[0:h, 0:w]
    out: list[tuple[int, int]] = []
    for _ in range(count):
        p, q = divmod(int(np.argmax(score)), w)
        if not np.isfinite(score[p, q]):
            break
        out.append((p, q))
        rows, cols = slice(max(0, p - r), p + r + 1), slice(max(0, q - r), q + r + 1)
        score[rows, cols][(pp[rows] - p) ** 2 + (qq[:, cols] - q) ** 2 <= radius_cells**2] = -np.inf
    return out


def _vertex(a: float, b: float, c: float) -> float:
    """Offset in [-0.5, 0.5] of the vertex of the parabola through (-1, a), (0, b), (1, c)."""
    d = a - 2 * b + c
    return 0.0 if d >= 0 else float(np.clip(0.5 * (a - c) / d, -0.5, 0.5))


def _subcell(z: np.ndarray, p: int, q: int) -> tuple[float, float]:
    """Parabolic sub-cell peak of the 2-D map ``z`` around integer (p, q)."""
    dp = _vertex(z[p - 1, q], z[p, q], z[p + 1, q]) if 0 < p < z.shape[0] - 1 else 0.0
    dq = _vertex(z[p, q - 1], z[p, q], z[p, q + 1]) if 0 < q < z.shape[1] - 1 else 0.0
    return p + dp, q + dq


@dataclass(frozen=True)
class Peak:
    """A coarse hypothesis: sensor at (easting, northing) UTM metres, ``yaw`` radians, coarse ZNCC."""

    easting: float
    northing: float
    yaw: float
    zncc: float


@dataclass(frozen=True)
class CoarseBlock:
    """One coarse block of the map side: rfft2 of its band and known images (L, L // 2 + 1) complex64
    (``known_ft`` None when all its cells are known), and per sensor cell (B, B) float32 the known and
    edge cell counts under the template's box."""

    band_ft: np.ndarray
    known_ft: np.ndarray | None
    n_known: np.ndarray
    b_known: np.ndarray


def _padded(a: np.ndarray, size: int) -> np.ndarray:
    """``a`` cut or zero-padded to (size, size) float32."""
    out = np.zeros((size, size), np.float32)
    part = a[:size, :size]
    out[: part.shape[0], : part.shape[1]] = part
    return out


class _BuildCache:
    """A thread-safe LRU of at most ``max_items`` values computed by ``build(key)``: callers asking for a key
    being built wait for that one computation."""

    def __init__(self, build: Callable[..., object], max_items: int) -> None:
        from collections import OrderedDict

        self.build, self.max_items = build, int(max_items)
        self._items: OrderedDict[tuple[int, int], object] = OrderedDict()
        self._building: dict[tuple[int, int], threading.Lock] = {}
        self._lock = threading.Lock()

    def get(self, key: tuple[int, int]) -> object:
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
            building = self._building.setdefault(key, threading.Lock())
        with building:
            with self._lock:
                if key in self._items:
                    return self._items[key]
            out = self.build(*key)
            with self._lock:
                self._items[key] = out
                self._building.pop(key, None)
                while len(self._items) > self.max_items:
                    self._items.popitem(last=False)
        return out


@dataclass(frozen=True)
class BandChunk:
    """One chunk of the map side on the ``fine_res_m`` grid, bit-packed (:func:`numpy.packbits`) band and known
    cells of its ``CHUNK × CHUNK`` square (``known`` None when all are known)."""

    band: np.ndarray
    known: np.ndarray | None


class EdgeMap:
    """The map side of the registration, read through ``read_window`` and cached (it does not depend on the
    scan); thread-safe, one per raster source, shared by all queries.

    - Coarse blocks (:meth:`coarse_block`): their band's FFTs and box counts, at most ``max_blocks`` (LRU),
      each about ``BLOCK_FFT² × 8`` bytes (130 KB; twice that at the survey's edge; 256 blocks, 33 MB, cover
      17 km² at the default 3 m).
    - Fine chunks (:meth:`band`): the band and known cells on the ``fine_res_m`` grid in squares of ``CHUNK``
      cells aligned to UTM multiples, each computed from a window ``chunk_margin`` cells wider on every side
      — farther than any cell's band or known value depends on — so a window assembled from chunks equals
      :func:`map_band` of the whole raster, without the artefacts of a window's own edges. At most
      ``max_chunks`` (LRU), 4 KB each bit-packed (4,096 chunks, 16 MB, cover 17 km² at 0.5 m).
    """

    BLOCK_FFT: int = 128
    """FFT edge (cells) of a coarse block: its sensor positions plus the template's margins."""
    CHUNK: int = 128
    """Edge (cells of ``fine_res_m``) of a fine chunk: 64 m at 0.5 m."""

    def __init__(self, read_window: ReadWindow, cfg: RegistrationConfig = DEFAULT_REGISTRATION,
                 max_blocks: int = 256, max_chunks: int = 4096) -> None:
        self.read_window, self.cfg = read_window, cfg
        self.half = int(math.ceil(cfg.scan_radius_m / cfg.coarse_res_m))
        self.block = self.BLOCK_FFT - 2 * self.half
        self.chunk_margin = band_margin_cells(cfg, cfg.fine_res_m)
        self._blocks = _BuildCache(self._compute_block, max_blocks)
        self._chunks = _BuildCache(self._compute_chunk, max_chunks)

    def band(self, bounds: Bounds, res: float) -> BandWindow:
        """The map side covering ``bounds`` (snapped outward to multiples of ``fine_res_m``) on the ``res``
        grid (a multiple of ``fine_res_m``, max-pooled: a cell is edge, or known, when any of its fine
        cells is), assembled from cached fine chunks."""
        fr, c = self.cfg.fine_res_m, self.CHUNK
        u0, u1 = math.floor(bounds[0] / fr + 1e-9), math.ceil(bounds[2] / fr - 1e-9)
        v0, v1 = math.floor(bounds[1] / fr + 1e-9), math.ceil(bounds[3] / fr - 1e-9)
        cu, cv = range(u0 // c, (u1 - 1) // c + 1), range((v1 - 1) // c, v0 // c - 1, -1)  # rows north first
        band = np.zeros((len(cv) * c, len(cu) * c), bool)
        known = np.ones(band.shape, bool)
        for i, bi in enumerate(cv):
            for j, bj in enumerate(cu):
                ch = self._chunks.get((bi, bj))
                band[i * c:(i + 1) * c, j * c:(j + 1) * c] = _unpacked(ch.band, c)
                if ch.known is not None:
                    known[i * c:(i + 1) * c, j * c:(j + 1) * c] = _unpacked(ch.known, c)
        r0, c0 = (cv[0] + 1) * c - v1, u0 - cu[0] * c  # mosaic row 0 holds fine row v = (cv[0] + 1) c - 1
        window = np.s_[r0:r0 + v1 - v0, c0:c0 + u1 - u0]
        f = max(1, int(round(res / fr)))
        known = _block_max(known[window].astype(np.float32), f)
        return BandWindow(MapWindow(_block_max(band[window].astype(np.float32), f), u0 * fr, v1 * fr, fr * f),
                          None if known.all() else known)

    def _compute_chunk(self, bi: int, bj: int) -> BandChunk:
        """Fine chunk (bi, bj): the cells u in [bj C, (bj + 1) C), v in [bi C, (bi + 1) C) of the global
        ``fine_res_m`` grid whose cell (u, v) covers [u res, (u + 1) res) × [v res, (v + 1) res) UTM."""
        fr, c, m = self.cfg.fine_res_m, self.CHUNK, self.chunk_margin
        win = self.read_window(((bj * c - m) * fr, (bi * c - m) * fr, ((bj + 1) * c + m) * fr,
                                ((bi + 1) * c + m) * fr), fr)
        if win.shape != (c + 2 * m, c + 2 * m) or abs(win.x_min / fr - (bj * c - m)) > 1e-6:
            raise ValueError(f"read_window gave a {win.shape} window at x {win.x_min}, not the "
                             f"{c + 2 * m}-cell square at {(bj * c - m) * fr} asked for")
        band, known = map_band(win.values, fr, self.cfg)
        inner = np.s_[m:m + c, m:m + c]
        k = known[inner] > 0
        return BandChunk(np.packbits(band[inner] > 0), None if k.all() else np.packbits(k))

    def coarse_block(self, bi: int, bj: int) -> CoarseBlock:
        """Block (bi, bj) of the coarse grid (row 0 north). Block (bi, bj) holds the sensor cells u in
        [bj B, (bj + 1) B), v in [bi B, (bi + 1) B) of the global grid whose cell (u, v) is centred at
        ((u + 0.5) res, (v + 0.5) res) UTM."""
        return self._blocks.get((bi, bj))

    def _compute_block(self, bi: int, bj: int) -> CoarseBlock:
        """Block (bi, bj) of :meth:`coarse_block`, computed."""
        res, b, h, n, size = self.cfg.coarse_res_m, self.block, self.half, 2 * self.half + 1, self.BLOCK_FFT
        x_min, y_max = (bj * b - h) * res, ((bi + 1) * b + h) * res
        win = _band_window(self.read_window, (x_min, y_max - size * res, x_min + size * res, y_max), res, self.cfg)
        v = _padded(win.band.values, size)
        k = None if win.known is None else _padded(win.known, size)
        if k is not None and k[: b + n - 1, : b + n - 1].all():
            k = None
        return CoarseBlock(
            band_ft=sfft.rfft2(v, workers=-1).astype(np.complex64),
            known_ft=None if k is None else sfft.rfft2(k, workers=-1).astype(np.complex64),
            n_known=(np.full((b, b), float(n * n)) if k is None else _box_sum(k, n)[:b, :b]).astype(np.float32),
            b_known=_box_sum(v, n)[:b, :b].astype(np.float32))


def _unpacked(bits: np.ndarray, c: int) -> np.ndarray:
    """(c, c) bool from :func:`numpy.packbits` of a (c, c) bool."""
    return np.unpackbits(bits, count=c * c).reshape(c, c).view(bool)


class Registrar:
    """Registration of one scan (its :class:`ScanStructure`) against the map, reusable across regions.

    The coarse search runs on a global grid of square blocks of sensor positions (``block`` cells of
    ``coarse_res_m`` per side, aligned to UTM multiples), so that the FFTs of the rotated templates are
    computed once per scan and a block shared by several candidate regions is searched once.
    """

    def __init__(self, structure: ScanStructure, edges: EdgeMap) -> None:
        self.structure, self.edges, self.cfg = structure, edges, edges.cfg
        self.half, self.block = edges.half, edges.block
        self.yaws = np.radians(np.arange(0.0, 360.0, self.cfg.coarse_yaw_step_deg))
        self._ft: np.ndarray | None = None
        self._t_count: np.ndarray | None = None
        self._blocks: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}

    @property
    def usable(self) -> bool:
        """Enough structure to register at all."""
        return len(self.structure) >= self.cfg.min_structure_cells

    # -- coarse ---------------------------------------------------------------------------------
    def _templates(self) -> tuple[np.ndarray, np.ndarray]:
        """Conjugate FFTs (Y, L, L // 2 + 1) of the rotated templates and their cell counts (Y, 1, 1)."""
        if self._ft is None:
            t = _template_stack(self.structure.xy, self.yaws, self.cfg.coarse_res_m, self.half)
            size = self.edges.BLOCK_FFT
            self._ft = np.conj(sfft.rfft2(t, s=(size, size), axes=(1, 2), workers=-1)).astype(np.complex64)
            self._t_count = t.sum(axis=(1, 2), keepdims=True).astype(np.float32)
        assert self._t_count is not None
        return self._ft, self._t_count

    def _block(self, bi: int, bj: int) -> tuple[np.ndarray, np.ndarray]:
        """(yaw-max ZNCC (B, B) float32, argmax yaw index (B, B) int16) of block (bi, bj); row 0 north."""
        key = (bi, bj)
        if key not in self._blocks:
            blk = self.edges.coarse_block(bi, bj)
            b, size, n = self.block, self.edges.BLOCK_FFT, 2 * self.half + 1
            if blk.n_known.max() < self.cfg.min_coverage * n * n:  # off the survey: nothing to place here
                self._blocks[key] = (np.zeros((b, b), np.float32), np.zeros((b, b), np.int16))
                return self._blocks[key]
            ft, t_count = self._templates()
            corr = lambda f: _inverse_corner(f[None] * ft, (size, size), (b, b))  # noqa: E731
            t_known = t_count if blk.known_ft is None else corr(blk.known_ft)
            z = _zncc(corr(blk.band_ft), t_known, blk.n_known, blk.b_known, n * n, self.cfg.min_coverage)
            arg = z.argmax(axis=0)
            zmax = np.take_along_axis(z, arg[None], axis=0)[0]
            self._blocks[key] = (zmax, arg.astype(np.int16))
        return self._blocks[key]

    def _cells(self, region: Bounds) -> tuple[int, int, int, int]:
        """Global coarse sensor-cell index range (u0, u1, v0, v1), inclusive, of a UTM region."""
        res = self.cfg.coarse_res_m
        return (int(math.floor(region[0] / res)), int(math.ceil(region[2] / res)) - 1,
                int(math.floor(region[1] / res)), int(math.ceil(region[3] / res)) - 1)

    def blocks_of(self, region: Bounds) -> list[Bounds]:
        """UTM bounds of the sensor cells of every coarse block that ``region`` touches."""
        u0, u1, v0, v1 = self._cells(region)
        b, res = self.block, self.cfg.coarse_res_m
        return [(bj * b * res, bi * b * res, (bj + 1) * b * res, (bi + 1) * b * res)
                for bi in range(v0 // b, v1 // b + 1) for bj in range(u0 // b, u1 // b + 1)]

    def coarse_map(self, region: Bounds) -> tuple[np.ndarray, np.ndarray, float, float]:
        """Yaw-max coarse ZNCC over the sensor cells of ``region``: (zmax (H, W), yaw index (H, W),
        x of column 0's cell centre, y of row 0's cell centre); row 0 is the northernmost."""
        res, b = self.cfg.coarse_res_m, self.block
        u0, u1, v0, v1 = self._cells(region)
        zmax = np.full((v1 - v0 + 1, u1 - u0 + 1), -np.inf, dtype=np.float32)
        yarg = np.zeros(zmax.shape, dtype=np.int16)
        for bi in range(v0 // b, v1 // b + 1):
            for bj in range(u0 // b, u1 // b + 1):
                zb, yb = self._block(bi, bj)
                bv0, bu0 = bi * b, bj * b  # block's southernmost row, westernmost column (global)
                ua, ub = max(u0, bu0), min(u1, bu0 + b - 1)
                va, vb = max(v0, bv0), min(v1, bv0 + b - 1)
                # block row p holds v = bv0 + b - 1 - p; region row r holds v = v1 - r
                zmax[v1 - vb : v1 - va + 1, ua - u0 : ub - u0 + 1] = zb[bv0 + b - 1 - vb : bv0 + b - va, ua - bu0 : ub - bu0 + 1]
                yarg[v1 - vb : v1 - va + 1, ua - u0 : ub - u0 + 1] = yb[bv0 + b - 1 - vb : bv0 + b - va, ua - bu0 : ub - bu0 + 1]
        return zmax, yarg, (u0 + 0.5) * res, (v1 + 0.5) * res

    def coarse_peaks(self, region: Bounds, count: int, mask: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None
                     ) -> list[Peak]:
        """Up to ``count`` coarse peaks with the sensor in ``region`` (and ``mask(x, y)`` true, if given),
        at least ``exclusion_m`` apart, best first."""
        zmax, yarg, x0, y0 = self.coarse_map(region)
        res = self.cfg.coarse_res_m
        xs = x0 + np.arange(zmax.shape[1]) * res
        ys = y0 - np.arange(zmax.shape[0]) * res
        allowed = np.ones(zmax.shape, bool) if mask is None else mask(xs[None, :], ys[:, None])
        peaks = _peaks(zmax, allowed & np.isfinite(zmax), count, self.cfg.exclusion_m / res)
        return [Peak(float(xs[q]), float(ys[p]), float(self.yaws[yarg[p, q]]), float(zmax[p, q])) for p, q in peaks]

    # -- fine -----------------------------------------------------------------------------------
    def _search(self, peak: Peak, res: float, yaw_step_deg: float) -> tuple[CorrelationMap, int, int]:
        """ZNCC around a coarse peak on the ``res`` grid, ``±fine_yaw_span_deg`` in ``yaw_step_deg`` steps
        and ``±fine_shift_m``: the correlation map and its best cell (p, q) within the shift."""
        cfg = self.cfg
        half = int(math.ceil(cfg.scan_radius_m / res))
        m = cfg.fine_shift_m + cfg.scan_radius_m + res
        e0, n0 = round(peak.easting / res) * res, round(peak.northing / res) * res
        band = self.edges.band((e0 - m, n0 - m, e0 + m, n0 + m), res)
        span = np.arange(-cfg.fine_yaw_span_deg, cfg.fine_yaw_span_deg + 1e-9, yaw_step_deg)
        yaws = peak.yaw + np.radians(span)
        cmap = correlate(band, _template_stack(self.structure.xy, yaws, res, half), yaws, cfg.min_coverage)
        zmax = cmap.zncc.max(axis=0)
        p0, q0 = cmap.offset(e0, n0)
        r = cfg.fine_shift_m / res
        pp, qq = np.ogrid[0 : zmax.shape[0], 0 : zmax.shape[1]]
        allowed = (np.abs(pp - p0) <= r + 1e-6) & (np.abs(qq - q0) <= r + 1e-6)
        (p, q), = _peaks(zmax, allowed, 1, 0.0)
        return cmap, p, q

    def rescore(self, peak: Peak) -> float:
        """The best ZNCC near a coarse peak on the ``rescore_res_m`` grid (see :meth:`best`)."""
        cmap, p, q = self._search(peak, self.cfg.rescore_res_m, self.cfg.rescore_yaw_step_deg)
        return float(cmap.zncc[:, p, q].max())

    def refine(self, peak: Peak) -> tuple[float, float, float, float]:
        """Fine search around a coarse peak; returns (easting, northing, yaw radians, fine ZNCC)."""
        cfg = self.cfg
        cmap, p, q = self._search(peak, cfg.fine_res_m, cfg.fine_yaw_step_deg)
        yaws = cmap.yaws
        yi = int(cmap.zncc[:, p, q].argmax())
        ps, qs = _subcell(cmap.zncc[yi], p, q)
        e, n = cmap.position(ps, qs)
        yaw = float(yaws[yi])
        if 0 < yi < len(yaws) - 1:
            a, b, c = (float(cmap.zncc[j, p, q]) for j in (yi - 1, yi, yi + 1))
            yaw += _vertex(a, b, c) * math.radians(cfg.fine_yaw_step_deg)
        return e, n, float(np.angle(np.exp(1j * yaw))), float(cmap.zncc[yi, p, q])

    def best(self, peaks: list[Peak]) -> Registration | None:
        """The best place among ``peaks`` (best coarse ZNCC first, distinct places), refined by the fine
        search. ``score``: the chosen place's coarse ZNCC; ``peak_ratio``: that over the best other
        peak's (1.0 when there is none: nothing shows the place is distinct).

        The coarse best is chosen unless it is ambiguous (ratio under ``rescore_below_ratio``); then the
        first ``rescore_top`` places are searched on the ``rescore_res_m`` grid (:meth:`rescore`) and the
        highest ZNCC wins, its ratio below 1 (so never verified) when it is not the coarse best; when it is,
        its ratio is the smaller of the coarse one and its 1 m ZNCC over the best other's. In towns of
        repeated blocks the true place often lies far down the coarse list behind look-alikes that score up
        to about 1.2 times higher at 3 m; the 1 m fit tells them apart. Measured by ``agloc eval-pose``
        (150-200 scans per city, same stores; see the README's *Metric pose*): within 2 m and 3° on the
        hard city of seed 77 97.0 -> 100 %, on the repeated-block bench city 56.7 -> 74.0 -> 82.0 %, on the
        solid-state industrial town 22.0 -> 31.3 -> 32.0 % with the first 6 places under 1.1, the first 30
        and the first 60 under 1.2; verified answers only ever lose (a rescored coarse best that loses is
        unverified), and did not here.
        """
        if not peaks:
            return None
        cfg = self.cfg
        second = peaks[1].zncc if len(peaks) > 1 else 0.0
        ratio = peaks[0].zncc / second if second > 1e-6 else (math.inf if len(peaks) > 1 else 1.0)
        i = 0
        if ratio < cfg.rescore_below_ratio and len(peaks) > 1:
            scores = [self.rescore(p) for p in peaks[: cfg.rescore_top]]
            i = max(range(len(scores)), key=lambda j: (scores[j], -j))
            second_fine = max(scores[1:]) if i == 0 else 0.0
            if second_fine > 1e-6:  # the coarse best kept: as distinct as it is on both grids
                ratio = min(ratio, scores[0] / second_fine)
        if i > 0:
            ratio = peaks[i].zncc / peaks[0].zncc
        e, n, yaw, fine = self.refine(peaks[i])
        return Registration(e, n, yaw, peaks[i].zncc, float(ratio), fine, len(self.structure))


def correlate(window: BandWindow, templates: np.ndarray, yaws: np.ndarray, min_coverage: float = 0.5
              ) -> CorrelationMap:
    """ZNCC of each binary template (Y, n, n) at every offset where it lies inside the window (H, W), over
    its known cells, by FFT (see the module doc and :func:`_zncc`)."""
    b = window.band.values.astype(np.float32)
    h, w = b.shape
    n = templates.shape[1]
    ph, pw = h - n + 1, w - n + 1
    if ph <= 0 or pw <= 0:
        raise ValueError(f"window {h}x{w} smaller than the template {n}x{n}")
    shape = (sfft.next_fast_len(h, True), sfft.next_fast_len(w, True))
    ft = np.conj(sfft.rfft2(templates.astype(np.float32), s=shape, axes=(1, 2), workers=-1))
    corr = lambda a: _inverse_corner(sfft.rfft2(a, s=shape, workers=-1)[None] * ft, shape, (ph, pw))  # noqa: E731
    if window.known is None:
        t_known = templates.sum(axis=(1, 2), keepdims=True).astype(np.float64)
        n_known = np.full((ph, pw), float(n * n))
    else:
        t_known, n_known = corr(window.known), _box_sum(window.known, n)
    zncc = _zncc(corr(b), t_known, n_known, _box_sum(b, n), n * n, min_coverage)
    return CorrelationMap(zncc, yaws, (n - 1) // 2, window.band)


def register(structure: ScanStructure, region: Bounds, read_window: ReadWindow,
             cfg: RegistrationConfig = DEFAULT_REGISTRATION) -> Registration | None:
    """Register a scan's structure with the sensor anywhere in ``region`` (UTM bounds, metres), full
    circle of yaw. None when the scan has fewer than ``min_structure_cells`` structure cells."""
    reg = Registrar(structure, EdgeMap(read_window, cfg))
    if not reg.usable:
        return None
    return reg.best(reg.coarse_peaks(region, cfg.rescore_top))


def array_reader(values: np.ndarray, x_min: float, y_max: float, res: float) -> ReadWindow:
    """A :data:`ReadWindow` over an in-memory north-up raster (``values`` (H, W) metres, NaN = no data,
    cell ``res``): windows at integer multiples of ``res``, max-pooled, NaN outside (tests, in-memory
    evaluation sets)."""
    src = np.asarray(values, dtype=np.float32)

    def read(bounds: Bounds, out_res: float) -> MapWindow:
        f = max(1, int(round(out_res / res)))
        r_out = res * f
        c0, c1 = math.floor((bounds[0] - x_min) / r_out), math.ceil((bounds[2] - x_min) / r_out)
        r0, r1 = math.floor((y_max - bounds[3]) / r_out), math.ceil((y_max - bounds[1]) / r_out)
        a = np.full(((r1 - r0) * f, (c1 - c0) * f), np.nan, np.float32)
        h, w = src.shape
        sr0, sr1, sc0, sc1 = max(r0 * f, 0), min(r1 * f, h), max(c0 * f, 0), min(c1 * f, w)
        if sr1 > sr0 and sc1 > sc0:
            a[sr0 - r0 * f : sr1 - r0 * f, sc0 - c0 * f : sc1 - c0 * f] = src[sr0:sr1, sc0:sc1]
        if f > 1:
            blocks = a.reshape(r1 - r0, f, c1 - c0, f)
            a = np.where(np.isnan(blocks).all(axis=(1, 3)), np.nan, np.nan_to_num(blocks, nan=-np.inf).max(axis=(1, 3)))
        return MapWindow(a.astype(np.float32), x_min + c0 * r_out, y_max - r0 * r_out, r_out)

    return read


def _merge_peaks(lists: list[list[Peak]], exclusion_m: float, limit: int) -> list[Peak]:
    """The best ``limit`` peaks of all lists, best first, dropping any within ``exclusion_m`` of a better one
    (the first ``limit`` of the whole greedy merge: :meth:`Registrar.best` looks at no more)."""
    out: list[Peak] = []
    for pk in sorted((p for ps in lists for p in ps), key=lambda p: -p.zncc):
        if all(math.hypot(pk.easting - o.easting, pk.northing - o.northing) >= exclusion_m for o in out):
            out.append(pk)
            if len(out) == limit:
                break
    return out


def candidate_fits(reg: Registrar, centers: np.ndarray, half_size: float) -> list[Peak | None]:
    """Each candidate place's best coarse peak with the sensor within ``half_size`` metres (a square) of
    its centre (``centers`` (K, 2) UTM metres); None for all when the scan has too little structure."""
    if not reg.usable:
        return [None] * len(centers)
    return [next(iter(reg.coarse_peaks(sq, 1)), None) for sq in _squares(centers, half_size)]


def _squares(centers: np.ndarray, half_size: float) -> list[Bounds]:
    return [(x - half_size, y - half_size, x + half_size, y + half_size) for x, y in np.asarray(centers, np.float64)]


def register_candidates(reg: Registrar, centers: np.ndarray, half_size: float, *, extent: Bounds | None = None,
                        max_blocks: int = 100) -> tuple[list[Peak | None], Registration | None, bool]:
    """Register a scan (its :class:`Registrar`) against candidate places: :func:`candidate_fits`, the
    refined best pose, and whether that pose was searched over the whole map. The pose is searched over
    every coarse block of ``extent`` (the map's bounds) when it spans at most ``max_blocks`` blocks, else
    over the blocks the candidates' squares touch (their correlation is computed anyway), at most
    ``max_blocks`` in candidate order. Its ``peak_ratio`` compares the best place with the best other
    place (≥ ``exclusion_m`` away) found — on a partial search it cannot know the places not searched,
    which is why a pose is only verified after a whole-map search (``model.pipeline.make_pose``).
    """
    fits = candidate_fits(reg, centers, half_size)
    if not reg.usable or len(centers) == 0:
        return fits, None, False
    blocks = reg.blocks_of(extent) if extent is not None else []
    whole = 0 < len(blocks) <= max_blocks
    if not whole:
        blocks = list(dict.fromkeys(b for sq in _squares(centers, half_size) for b in reg.blocks_of(sq)))[:max_blocks]
    top = max(2, reg.cfg.rescore_top)  # the ratio needs a second place
    peaks = _merge_peaks([reg.coarse_peaks(b, top) for b in blocks], reg.cfg.exclusion_m, top)
    return fits, reg.best(peaks), whole


def register_prior(reg: Registrar, center: tuple[float, float], radius_m: float) -> Registration | None:
    """Register a scan with the sensor anywhere within ``radius_m`` of ``center`` (UTM metres)."""
    if not reg.usable:
        return None
    cx, cy = center
    r2 = radius_m * radius_m
    peaks = reg.coarse_peaks((cx - radius_m, cy - radius_m, cx + radius_m, cy + radius_m),
                             reg.cfg.rescore_top, mask=lambda x, y: (x - cx) ** 2 + (y - cy) ** 2 <= r2)
    return reg.best(peaks)
