"""ALS tiling: the UTM-anchored tile grid and a streaming tiler across ALS files (LAS/LAZ).

Grid. Tile centres lie at integer multiples of the stride (19 m) in UTM easting and northing —
anchored in UTM, not in the data's extent, so files added later land on the same grid. A tile is
the axis-aligned square of edge ``tile_size`` (100 m) around its centre (closed on all sides, so a
point on a shared edge belongs to both tiles).

Edge policy (:func:`tile_centers`), ``policy=``:

* ``"center"`` (default): every grid centre inside the data extent (inclusive). The square then
  covers at least a quarter of data at a corner, half along an edge. For a 1 km × 1 km extent
  aligned on the grid this gives 53 × 53 = 2,809 tiles; ``(1000/19)² ≈ 2,770`` on average over
  unaligned extents (52 or 53 centres per axis).
* ``"contained"``: only squares fully inside the extent: 48 × 48 = 2,304 for 1 km² aligned
  (``≈ (900/19)² ≈ 2,244`` on average).
* ``"intersects"``: every square that touches the extent: 58 × 58 = 3,364 for 1 km² aligned.

Identifiers. ``grid_index(center) -> (i, j)`` with ``i = round(e / stride)``, ``j = round(n / stride)``;
:func:`tile_id` gives a human string ``"<city>-<zone>-<e>-<n>"``; :func:`faiss_id` packs
``(utm_epsg, i, j)`` into a non-negative int64 (bit layout in its docstring, reversible by
:func:`faiss_id_to_grid`).

Streaming (:func:`iter_tiles`). Files are sorted by their header bounds (``indexer.io.las_info``)
and read in chunks (``indexer.io.iter_las_chunks``) only when the sweep line (rows of tiles in
increasing northing) reaches them; points outside every tile square of the extent (west, east or
north of it, or south of the current band) are dropped as they are read. In memory at any time: the
points of the files that intersect the current band of ``tile_size`` metres, trimmed to the extent's
width (plus ``tile_size``) and to the band and north of it — bounded by one row of input files times
the extent's width, whatever the number of rows. A tile straddling several files gets points from
all of them. With ``adjusted_gps_time=True`` each tile also carries its points' GPS time.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from model.contract import MIN_POINTS, NOISE_CLASSES, STRIDE_M, TILE_SIZE_M

EDGE_POLICIES: tuple[str, ...] = ("center", "contained", "intersects")

# int64 FAISS id layout: bit 63 = 0 | bits 52..58 zone code (7 bits) | bits 28..51 i (24 bits) | bits 0..27 j (28 bits)
_J_BITS = 28
_I_BITS = 24
_ZONE_SHIFT = _J_BITS + _I_BITS


def tile_centers(
    xmin: float,
    ymin: float,
    xmax: float,
    ymax: float,
    stride: float = STRIDE_M,
    tile_size: float = TILE_SIZE_M,
    *,
    policy: str = "center",
) -> np.ndarray:
    """(K, 2) float64 tile centres (easting, northing; metres, UTM) on the stride grid for an extent.

    Ordered by northing, then easting (row-major, south to north). ``policy`` picks the edge policy
    (see the module docstring).
    """
    if policy not in EDGE_POLICIES:
        raise ValueError(f"unknown edge policy {policy!r}; expected one of {', '.join(EDGE_POLICIES)}")
    if stride <= 0 or tile_size <= 0:
        raise ValueError("stride and tile_size must be positive")
    if xmax < xmin or ymax < ymin:
        return np.zeros((0, 2))
    margin = edge_margin(policy, tile_size)
    ii = _grid_range(xmin - margin, xmax + margin, stride)
    jj = _grid_range(ymin - margin, ymax + margin, stride)
    if len(ii) == 0 or len(jj) == 0:
        return np.zeros((0, 2))
    jg, ig = np.meshgrid(jj, ii, indexing="ij")
    return np.column_stack([ig.ravel() * stride, jg.ravel() * stride]).astype(np.float64)


def edge_margin(policy: str, tile_size: float = TILE_SIZE_M) -> float:
    """How far (metres) outside an extent the grid centres of an edge policy reach: 0 for ``"center"``, minus half
    a tile for ``"contained"``, plus half a tile for ``"intersects"`` (a negative margin lies inside)."""
    if policy not in EDGE_POLICIES:
        raise ValueError(f"unknown edge policy {policy!r}; expected one of {', '.join(EDGE_POLICIES)}")
    h = tile_size / 2.0
    return {"center": 0.0, "contained": -h, "intersects": h}[policy]


def _grid_range(lo: float, hi: float, stride: float, eps: float = 1e-9) -> np.ndarray:
    """Integers k with lo <= k * stride <= hi (inclusive, tolerant to float rounding)."""
    k0 = math.ceil(lo / stride - eps)
    k1 = math.floor(hi / stride + eps)
    return np.arange(k0, k1 + 1, dtype=np.int64)


def grid_index(center: Sequence[float] | np.ndarray, stride: float = STRIDE_M) -> tuple[int, int]:
    """Grid indices ``(i, j)`` of a centre (easting, northing; metres): ``round(coord / stride)``."""
    e, n = float(center[0]), float(center[1])
    return int(round(e / stride)), int(round(n / stride))


def grid_center(i: int, j: int, stride: float = STRIDE_M) -> tuple[float, float]:
    """Centre (easting, northing; metres) of grid indices ``(i, j)``; inverse of :func:`grid_index`."""
    return float(i * stride), float(j * stride)


def tile_id(city: str, zone_label: str, e: float, n: float) -> str:
    """Human-readable tile id, e.g. ``tile_id("calgary", "11N", 702150, 5662311)`` →
    ``"calgary-11N-702150-5662311"`` (easting/northing of the centre rounded to whole metres)."""
    return f"{city}-{zone_label}-{int(round(e))}-{int(round(n))}"


def _zone_code(utm_epsg: int | None) -> int:
    if utm_epsg is None:
        return 0
    if 32601 <= utm_epsg <= 32660:
        return utm_epsg - 32600
    if 32701 <= utm_epsg <= 32760:
        return utm_epsg - 32700 + 60
    raise ValueError(f"EPSG:{utm_epsg} is not a WGS 84 / UTM zone (326xx or 327xx)")


def faiss_id(i: int, j: int, utm_epsg: int | None = None) -> int:
    """Pack grid indices into a non-negative int64 FAISS id.

    Bit layout (most significant first): bit 63 = 0; bits 52–58: zone code (0 none, 1–60 UTM north
    zones EPSG:326zz, 61–120 south zones EPSG:327zz); bits 28–51: ``i`` (easting index, 24 bits);
    bits 0–27: ``j`` (northing index, 28 bits). UTM coordinates are positive, so ``i, j >= 0``.
    """
    if not (0 <= i < (1 << _I_BITS)) or not (0 <= j < (1 << _J_BITS)):
        raise ValueError(f"grid index ({i}, {j}) out of range for a FAISS id")
    return (_zone_code(utm_epsg) << _ZONE_SHIFT) | (int(i) << _J_BITS) | int(j)


def faiss_id_to_grid(fid: int) -> tuple[int | None, int, int]:
    """Inverse of :func:`faiss_id`: ``(utm_epsg or None, i, j)``."""
    fid = int(fid)
    if fid < 0:
        raise ValueError("FAISS ids are non-negative")
    code = fid >> _ZONE_SHIFT
    i = (fid >> _J_BITS) & ((1 << _I_BITS) - 1)
    j = fid & ((1 << _J_BITS) - 1)
    if code == 0:
        epsg = None
    elif code <= 60:
        epsg = 32600 + code
    else:
        epsg = 32700 + code - 60
    return epsg, i, j


# ------------------------------------------------------------------------------------------ streaming


class TilePoints(NamedTuple):
    """One tile's points as the tiler cuts them (before preprocessing; its stored metadata is
    ``indexer.store.TileRecord``): center (2,) float64 metres UTM; points (N, 3) float64 metres UTM;
    classification (N,) uint8 or None; gps_time (N,) float64 seconds (NaN where a point's source has
    none) or None when no source gives GPS time."""

    center: np.ndarray
    points: np.ndarray
    classification: np.ndarray | None
    gps_time: np.ndarray | None = None


@dataclass
class SkippedTile:
    """A grid centre not yielded: center (e, n) metres; n_points in its square; reason."""

    center: tuple[float, float]
    n_points: int
    reason: str


@dataclass
class TilingReport:
    """What a tiling run did: counts, skipped tiles with reasons, peak buffered points."""

    n_centers: int = 0
    n_yielded: int = 0
    skipped: list[SkippedTile] = field(default_factory=list)
    peak_buffer_points: int = 0
    n_files: int = 0


@dataclass
class ChunkSource:
    """A point source for the sweep: UTM bounds ``(xmin, ymin, xmax, ymax)`` and a function that
    yields chunks ``(xyz (N, 3) float64 metres UTM, classification (N,) uint8 or None)``, optionally
    with a third item ``gps_time (N,) float64 seconds or None``."""

    bounds: tuple[float, float, float, float]
    read: Callable[[], Iterator[tuple[np.ndarray | None, ...]]]
    name: str = ""


class _Points(NamedTuple):
    """The sweep's per-point columns: xyz (N, 3) float64 metres; classification (N,) uint8 or None;
    gps_time (N,) float64 seconds or None."""

    xyz: np.ndarray
    classification: np.ndarray | None
    gps_time: np.ndarray | None

    def take(self, sel: np.ndarray) -> _Points:
        """The points selected by a boolean mask or an index array."""
        return _Points(*(None if a is None else a[sel] for a in self))  # type: ignore[arg-type]

    @staticmethod
    def concat(parts: Sequence[_Points]) -> _Points:
        """All parts in order. Classification is None unless every part has it; GPS time is None unless some
        part has it (the points of parts without it get NaN)."""
        cls = None if any(p.classification is None for p in parts) else np.concatenate(
            [p.classification for p in parts])  # type: ignore[misc]
        gps = None
        if any(p.gps_time is not None for p in parts):
            gps = np.concatenate([p.gps_time if p.gps_time is not None else np.full(len(p.xyz), np.nan) for p in parts])
        return _Points(np.concatenate([p.xyz for p in parts]), cls, gps)


def sweep_tiles(
    sources: Sequence[ChunkSource],
    *,
    stride: float = STRIDE_M,
    tile_size: float = TILE_SIZE_M,
    min_points: int = MIN_POINTS,
    policy: str = "center",
    extent: tuple[float, float, float, float] | None = None,
    report: TilingReport | None = None,
) -> Iterator[TilePoints]:
    """Sweep-line tiler over generic chunk sources (the core of :func:`iter_tiles`).

    Yields tiles row by row (increasing northing, then easting). ``extent`` (xmin, ymin, xmax,
    ymax; metres) defaults to the union of the sources' bounds; points outside every tile square of
    the extent are dropped as they are read, so the buffer is bounded by the extent's width (not the
    files'). Tiles with fewer than ``min_points`` points (all classes) are skipped and recorded in
    ``report``; the finer non-ground threshold is applied by preprocessing (``TooSparse``).
    """
    report = report if report is not None else TilingReport()
    report.n_files = len(sources)
    if not sources:
        return
    if extent is None:
        b = np.array([s.bounds for s in sources], dtype=np.float64)
        extent = (b[:, 0].min(), b[:, 1].min(), b[:, 2].max(), b[:, 3].max())
    centers = tile_centers(*extent, stride=stride, tile_size=tile_size, policy=policy)
    report.n_centers = len(centers)
    if len(centers) == 0:
        return
    h = tile_size / 2.0
    x_lo, x_hi = float(centers[:, 0].min()) - h, float(centers[:, 0].max()) + h
    y_hi = float(centers[:, 1].max()) + h
    pending = sorted(sources, key=lambda s: (s.bounds[1], s.bounds[0]))
    buf = _Points(np.zeros((0, 3)), np.zeros(0, dtype=np.uint8), None)
    for n_c in np.unique(centers[:, 1]):
        lo, hi = n_c - h, n_c + h
        # Load every file that reaches the band (only its points inside some square of the extent, north of the
        # band's south edge); skip files entirely south of the band or outside the extent.
        parts = [buf]
        while pending and pending[0].bounds[1] <= hi:
            src = pending.pop(0)
            if src.bounds[3] < lo or src.bounds[2] < x_lo or src.bounds[0] > x_hi:
                continue
            for chunk in src.read():
                xyz = np.asarray(chunk[0])
                keep = (xyz[:, 1] >= lo) & (xyz[:, 1] <= y_hi) & (xyz[:, 0] >= x_lo) & (xyz[:, 0] <= x_hi)
                cls = None if chunk[1] is None else np.asarray(chunk[1])
                gps = None if len(chunk) < 3 or chunk[2] is None else np.asarray(chunk[2], dtype=np.float64)
                parts.append(_Points(xyz, cls, gps).take(keep))
        if len(parts) > 1:
            buf = _Points.concat(parts)
        del parts
        # Drop points south of the band (never needed again: rows only move north).
        keep = buf.xyz[:, 1] >= lo
        if not keep.all():
            buf = buf.take(keep)
        report.peak_buffer_points = max(report.peak_buffer_points, len(buf.xyz))
        band = buf.take(buf.xyz[:, 1] <= hi)
        bxyz, bcls, bgps = band.take(np.argsort(band.xyz[:, 0], kind="stable"))
        del band
        xs = bxyz[:, 0]
        row = centers[centers[:, 1] == n_c]
        left = np.searchsorted(xs, row[:, 0] - h, side="left")
        right = np.searchsorted(xs, row[:, 0] + h, side="right")
        for c, a, z in zip(row, left, right, strict=True):
            n = int(z - a)
            if n < min_points:
                report.skipped.append(
                    SkippedTile((float(c[0]), float(c[1])), n, f"{n} points < min_points {min_points}")
                )
                continue
            report.n_yielded += 1
            yield TilePoints(c.copy(), bxyz[a:z].copy(), None if bcls is None else bcls[a:z].copy(),
                              None if bgps is None else bgps[a:z].copy())


def tiles_in_memory(
    xyz: np.ndarray,
    classification: np.ndarray | None,
    centers: np.ndarray,
    tile_size: float = TILE_SIZE_M,
) -> list[tuple[np.ndarray, np.ndarray | None]]:
    """Reference (non-streaming) cut: for each centre, the points in its closed square (same order
    as :func:`sweep_tiles` would give after sorting by x). Meant for tests and small data."""
    h = tile_size / 2.0
    out = []
    for c in centers:
        m = (np.abs(xyz[:, 0] - c[0]) <= h) & (np.abs(xyz[:, 1] - c[1]) <= h)
        out.append((xyz[m], None if classification is None else classification[m]))
    return out


def iter_tiles(
    files: Iterable[str | Path],
    *,
    utm_epsg: int,
    crs: object | None = None,
    stride: float = STRIDE_M,
    tile_size: float = TILE_SIZE_M,
    min_points: int = MIN_POINTS,
    policy: str = "center",
    extent: tuple[float, float, float, float] | None = None,
    chunk_size: int = 1_000_000,
    drop_classes: Iterable[int] = NOISE_CLASSES,
    report: TilingReport | None = None,
    adjusted_gps_time: bool = False,
) -> Iterator[TilePoints]:
    """Stream 100 m tiles on the UTM grid out of ALS ``files`` (LAS/LAZ, any CRS; reprojected to
    ``utm_epsg``). ``crs`` is used for files whose header carries none (``MissingCRS`` otherwise).

    Yields :class:`TilePoints` ``(center, points, classification, gps_time)`` in metres UTM; skipped
    centres (too few points) are recorded in ``report``. ``extent`` (UTM metres) restricts the grid.
    With ``adjusted_gps_time`` each tile carries its points' adjusted standard GPS time (GPS seconds
    − 1e9; NaN for points of files whose header says GPS week time, or without GPS time), else None.
    """
    from indexer.crs import resolve_crs, to_utm
    from indexer.io import iter_las_chunks, las_info

    drop = tuple(drop_classes)
    sources: list[ChunkSource] = []
    data_bounds: list[tuple[float, float, float, float]] = []
    for f in files:
        path = Path(f)
        info = las_info(path)
        file_crs = resolve_crs(info.crs, crs, str(path))
        xmin, ymin, _, xmax, ymax, _ = info.bounds
        corners = np.array(
            [[xmin, ymin, 0.0], [xmin, ymax, 0.0], [xmax, ymin, 0.0], [xmax, ymax, 0.0],
             [(xmin + xmax) / 2, ymin, 0.0], [(xmin + xmax) / 2, ymax, 0.0],
             [xmin, (ymin + ymax) / 2, 0.0], [xmax, (ymin + ymax) / 2, 0.0]]
        )
        u = to_utm(corners, file_crs, utm_epsg)
        data_bounds.append((u[:, 0].min(), u[:, 1].min(), u[:, 0].max(), u[:, 1].max()))
        pad = 1.0  # metres, for loading only: reprojection curvature between the sampled edge points
        bounds = (u[:, 0].min() - pad, u[:, 1].min() - pad, u[:, 0].max() + pad, u[:, 1].max() + pad)

        with_gps = adjusted_gps_time and info.gps_time_type == "adjusted_standard"

        def read(path: Path = path, file_crs: object = file_crs, with_gps: bool = with_gps
                 ) -> Iterator[tuple[np.ndarray, np.ndarray | None, np.ndarray | None]]:
            for pc in iter_las_chunks(path, chunk_size=chunk_size, drop_classes=drop):
                yield to_utm(pc.xyz, file_crs, utm_epsg), pc.classification, pc.gps_time if with_gps else None

        sources.append(ChunkSource(bounds=bounds, read=read, name=str(path)))
    if extent is None and data_bounds:
        b = np.array(data_bounds)
        extent = (float(b[:, 0].min()), float(b[:, 1].min()), float(b[:, 2].max()), float(b[:, 3].max()))
    yield from sweep_tiles(
        sources,
        stride=stride,
        tile_size=tile_size,
        min_points=min_points,
        policy=policy,
        extent=extent,
        report=report,
    )
