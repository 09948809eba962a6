"""City-wide height rasters of a store (DTM, DSM, nDSM) as Cloud Optimized GeoTIFFs: writer and reader.

Format (store ``FORMAT_VERSION`` 2)::

    STORE/rasters/
      dtm.tif    ground height, metres (z of the ALS as read, in metres)
      dsm.tif    surface height, metres: the highest non-noise point of the cell (ASPRS 7/18 dropped at read)
      ndsm.tif   dsm − dtm, metres above ground, ≥ 0

Every file is one float32 band, nodata NaN, CRS ``EPSG:<the store's UTM zone>``, north-up (row 0 at the north
edge), square cells of ``res`` metres (default :data:`DEFAULT_RES`), written by GDAL's COG driver: tiles of
:data:`BLOCK` × :data:`BLOCK`, LERC_DEFLATE (the heights are rounded to ``quantum_m``, default 1/8 m, before;
LERC's ``MAX_Z_ERROR`` is half of that, which stores those values exactly), internal overviews
:data:`OVERVIEWS` (``max`` resampling for dsm/ndsm, ``average`` for dtm), IFDs before the data. The grid is
snapped outward to multiples of ``BLOCK * res`` metres in UTM (so every block of the writer is one tile and an
``--append`` grows the grid by whole tiles); cells outside the data are NaN. The tags ``AGLOC_BAND``,
``AGLOC_UNITS`` and ``AGLOC_PARAMS`` (JSON of :class:`RasterParams`) travel in each file.

Per cell (global cell ``(floor(e / res), floor(n / res))``):

* DSM: the max z of its points; empty cells stay NaN by default (an empty cell beside a wall is usually the
  ALS's shadow on the ground: filling it from the roof would move the outline the registration aligns to);
  with ``dsm_fill_m`` > 0 they take the min of their neighbours, up to that far from data.
* DTM: in a block (with its halo) holding ASPRS class-2 points, the mean z of the class-2 points of the cell;
  in a block without any (an unclassified file), the lowest point per cell filtered by the progressive
  morphological ground filter ``model.preprocess.ground_mask(..., "fast")``. Holes (under buildings, trees) take
  the nearest ground cell within ``fill_radius_m``; farther cells stay NaN.
* nDSM: ``max(dsm − dtm, 0)`` where both are known.

Locality: a block's values depend only on the points inside the block grown by its halo
(``fill_radius_m`` + 2 cells), computed block by block, so the result does not depend on how the work is split
and ``--append`` recomputes only the blocks whose halo touches a new file (or that are new), copies every other
block from the old store, and equals a from-scratch build bit for bit.

Write side (:func:`build_rasters`): one streaming pass over the ALS files, in strips of block columns
(``strip_width_m``); in a strip the files are read south to north and each block row is finished and written
(a window write into a tiled GTiff) as soon as no remaining file can reach it, so memory is bounded by the strip
width and the files' height, not by the city. Then overviews, then a COG copy. GDAL's cache is capped at
``cache_mb`` while writing.

Read side (:class:`RasterLayer`): :meth:`RasterLayer.window` returns a ``model.registration.MapWindow`` of a
band at any multiple of the base resolution (from the matching overview, then a NaN-aware max / mean pooling),
boundless (NaN outside the raster). Thread-safe: a GDAL handle is used by one reader at a time (a small pool per
band and level).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import threading
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage

from model.contract import GROUND_CLASS, NOISE_CLASSES
from model.registration import MapWindow

RASTER_DIR = "rasters"
BANDS: tuple[str, ...] = ("dtm", "dsm", "ndsm")
DEFAULT_RES = 0.5
"""Default cell edge, metres (``agloc index --raster-res``)."""
BLOCK = 512
"""Tile edge of the COGs and block edge of the writer, cells."""
OVERVIEWS: tuple[int, ...] = (2, 4, 8, 16)
RESAMPLING = {"dtm": "average", "dsm": "max", "ndsm": "max"}
"""Overview resampling per band (and the pooling :meth:`RasterLayer.window` uses at coarser resolutions)."""
UNITS = {"dtm": "metre", "dsm": "metre", "ndsm": "metre above ground"}
MAX_IDLE_HANDLES = 4
"""Idle GDAL handles kept per band and level by :class:`RasterLayer` (more are opened under concurrency)."""
MAX_WINDOW_CELLS = 1 << 26
"""Largest window :meth:`RasterLayer.window` returns (cells, at the requested resolution)."""


class RasterError(Exception):
    """A raster layer that cannot be written or read as asked (message for users)."""


@dataclass(frozen=True)
class RasterParams:
    """How the rasters are made. Lengths in metres.

    res: cell edge. fill_radius_m: DTM holes farther than this from any ground cell stay NaN (also sets the
    halo read around each block). dsm_fill_m: DSM holes up to this far from data take their neighbours' min.
    strip_width_m: width of the writer's strips of blocks (memory: each file is read once per strip it reaches).
    cache_mb: GDAL cache while writing. quantum_m: stored heights are rounded to multiples of this power of two
    (exact in float32; 1/8 m: error ≤ 6.25 cm, RMS 3.6 cm, below the vertical accuracy of public ALS and far
    below the 2.5 m the registration thresholds at), so that blocks copied by an append stay bit-identical and
    the files compress: the rasters of ``bench/bench_index.py --sizes 1``'s 1 km² city take 6.4 MiB at 1/8 m
    with LERC_DEFLATE, against 11.9 MiB at 1/32 m with DEFLATE + floating-point predictor; 0 = no rounding
    (then DEFLATE + predictor, lossless).
    """

    res: float = DEFAULT_RES
    fill_radius_m: float = 40.0
    dsm_fill_m: float = 0.0
    strip_width_m: float = 2048.0
    cache_mb: int = 64
    quantum_m: float = 2.0**-3

    def __post_init__(self) -> None:
        if not (math.isfinite(self.res) and 0.05 <= self.res <= 100.0):
            raise RasterError(f"raster res {self.res!r} m: expected 0.05 .. 100")
        if self.quantum_m != 0 and not (2.0**-12 <= self.quantum_m <= 1.0
                                        and math.log2(self.quantum_m) == round(math.log2(self.quantum_m))):
            raise RasterError(f"quantum_m {self.quantum_m!r}: expected 0 or a power of two in 2^-12 .. 1 m")
        if not (0.0 <= self.fill_radius_m <= 500.0 and 0.0 <= self.dsm_fill_m <= 50.0):
            raise RasterError("fill radii must be within 0 .. 500 m (DTM) and 0 .. 50 m (DSM)")

    def values(self) -> dict[str, float]:
        """The parameters that set the cell values (recorded in the files; the others only set memory use)."""
        return {"res": self.res, "fill_radius_m": self.fill_radius_m, "dsm_fill_m": self.dsm_fill_m,
                "quantum_m": self.quantum_m}

    def with_values_of(self, layer: RasterLayer) -> RasterParams:
        """These parameters with the cell-value parameters (:meth:`values`) that ``layer``'s files record, so that
        blocks computed now match the blocks copied from it."""
        rec = {k: v for k, v in (layer.params or {}).items() if k in self.values() and k != "res"}
        rec.setdefault("quantum_m", 0.0)  # files that record no quantum hold unrounded heights: keep them exact
        return replace(self, **rec, res=layer.res)

    @property
    def halo(self) -> int:
        """Cells read around each block (≥ the DTM fill radius)."""
        return int(math.ceil(self.fill_radius_m / self.res)) + 2

    @property
    def block_m(self) -> float:
        """Edge of one block (one COG tile), metres."""
        return BLOCK * self.res


@dataclass(frozen=True)
class RasterGrid:
    """The raster grid in global cell indices: column ``gi`` covers easting ``[gi * res, (gi + 1) * res)``,
    row ``gj`` northing ``[gj * res, (gj + 1) * res)``; blocks ``bx0..bx1`` × ``by0..by1`` (inclusive) of
    :data:`BLOCK` cells."""

    res: float
    bx0: int
    by0: int
    bx1: int
    by1: int

    @classmethod
    def for_extent(cls, extent: tuple[float, float, float, float], res: float) -> RasterGrid:
        """The block-snapped grid covering ``extent`` (xmin, ymin, xmax, ymax; metres UTM)."""
        x0, y0, x1, y1 = (float(v) for v in extent)
        if not all(math.isfinite(v) for v in (x0, y0, x1, y1)) or x1 < x0 or y1 < y0:
            raise RasterError(f"raster extent {extent} is not a box")
        bm = BLOCK * res
        return cls(res, math.floor(x0 / bm), math.floor(y0 / bm), math.floor(x1 / bm), math.floor(y1 / bm))

    @property
    def width(self) -> int:
        return (self.bx1 - self.bx0 + 1) * BLOCK

    @property
    def height(self) -> int:
        return (self.by1 - self.by0 + 1) * BLOCK

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax), metres UTM."""
        bm = BLOCK * self.res
        return (self.bx0 * bm, self.by0 * bm, (self.bx1 + 1) * bm, (self.by1 + 1) * bm)

    def transform(self, factor: int = 1) -> Any:
        """The north-up ``affine.Affine`` of the grid (of its overview ``factor``)."""
        from affine import Affine

        x0, _, _, y1 = self.bounds
        return Affine(self.res * factor, 0.0, x0, 0.0, -self.res * factor, y1)

    def window_of_block(self, bx: int, by: int) -> tuple[int, int]:
        """(col_off, row_off) of block (bx, by) in the raster."""
        return (bx - self.bx0) * BLOCK, (self.by1 - by) * BLOCK

    def contains_block(self, bx: int, by: int) -> bool:
        return self.bx0 <= bx <= self.bx1 and self.by0 <= by <= self.by1


# --------------------------------------------------------------------------------------------- sources


def las_sources(files: Iterable[str | os.PathLike[str]], *, utm_epsg: int, crs: object | None = None,
                chunk_size: int = 1_000_000) -> list[Any]:
    """``indexer.tiling.ChunkSource`` per LAS/LAZ/COPC file: UTM bounds (padded 1 m) and a reader of
    ``(xyz (N, 3) float64 metres UTM, classification (N,) uint8 | None)`` chunks, noise classes dropped."""
    from indexer.crs import resolve_crs, to_utm
    from indexer.io import iter_las_chunks, las_info
    from indexer.tiling import ChunkSource

    out = []
    for f in files:
        path = Path(f)
        info = las_info(path)
        fcrs = resolve_crs(info.crs, crs, str(path))
        xmin, ymin, _, xmax, ymax, _ = info.bounds
        g = np.array([[x, y, 0.0] for x in np.linspace(xmin, xmax, 3) for y in np.linspace(ymin, ymax, 3)])
        u = to_utm(g, fcrs, utm_epsg)
        bounds = (float(u[:, 0].min()) - 1.0, float(u[:, 1].min()) - 1.0, float(u[:, 0].max()) + 1.0,
                  float(u[:, 1].max()) + 1.0)

        def read(path: Path = path, fcrs: object = fcrs) -> Iterator[tuple[np.ndarray, np.ndarray | None]]:
            for pc in iter_las_chunks(path, chunk_size=chunk_size, drop_classes=NOISE_CLASSES):
                yield to_utm(pc.xyz, fcrs, utm_epsg), pc.classification

        out.append(ChunkSource(bounds=bounds, read=read, name=str(path)))
    return out


def memory_source(xyz: np.ndarray, classification: np.ndarray | None = None) -> Any:
    """A ``ChunkSource`` over points in memory: (N, 3) float64 metres UTM, (N,) ASPRS classes or None (noise
    classes 7/18 are dropped, as the LAS reader does)."""
    from indexer.tiling import ChunkSource

    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or not np.isfinite(xyz).all():
        raise RasterError(f"points must be finite (N, 3), got {xyz.shape}")
    cls = None if classification is None else np.asarray(classification).astype(np.uint8).reshape(-1)
    if cls is not None and len(cls) != len(xyz):
        raise RasterError(f"{len(cls)} classes for {len(xyz)} points")
    if cls is not None:
        keep = ~np.isin(cls, NOISE_CLASSES)
        xyz, cls = xyz[keep], cls[keep]
    if len(xyz) == 0:
        raise RasterError("no points")
    lo, hi = xyz.min(axis=0), xyz.max(axis=0)
    return ChunkSource(bounds=(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])),
                       read=lambda: iter([(xyz, cls)]), name="memory")


# --------------------------------------------------------------------------------------------- per block


def _fill_min(a: np.ndarray, steps: int) -> np.ndarray:
    """NaN cells of ``a`` take the min of their finite 3 × 3 neighbours, ``steps`` times (fills holes up to
    ``steps`` cells from data, Chebyshev)."""
    for _ in range(steps):
        hole = np.isnan(a)
        if not hole.any() or hole.all():
            break
        m = ndimage.minimum_filter(np.where(hole, np.inf, a), size=3, mode="constant", cval=np.inf)
        a = np.where(hole & np.isfinite(m), m, a)
    return a


def _fill_bounded(a: np.ndarray, radius_cells: float) -> np.ndarray:
    """NaN cells of ``a`` take the value of the nearest finite cell within ``radius_cells``; others stay NaN."""
    valid = np.isfinite(a)
    if valid.all() or not valid.any() or radius_cells <= 0:
        return a
    dist, idx = ndimage.distance_transform_edt(~valid, return_indices=True)
    out = a[tuple(idx)]
    out[dist > radius_cells] = np.nan
    return out


def _fallback_ground(zmin: np.ndarray, res: float) -> np.ndarray:
    """DTM cells from the lowest point per cell ((H, W) float32, +inf = empty) by the ``fast`` ground filter of
    ``model.preprocess``: the ground cells keep their height, the others become NaN."""
    from model.preprocess import ground_mask

    occ = np.isfinite(zmin)
    out = np.full(zmin.shape, np.nan, dtype=np.float32)
    if not occ.any():
        return out
    r, c = np.nonzero(occ)
    pts = np.column_stack([(c + 0.5) * res, (r + 0.5) * res, zmin[r, c].astype(np.float64)])
    g = ground_mask(pts, "fast")
    out[r[g], c[g]] = zmin[r[g], c[g]]
    return out


def finish_block(zmax: np.ndarray, zmin: np.ndarray, gsum: np.ndarray, gcnt: np.ndarray,
                 params: RasterParams) -> dict[str, np.ndarray]:
    """The three bands of one block from its accumulators over the block grown by the halo (all (H, W), row 0 at
    the south edge; ``zmax`` −inf / ``zmin`` +inf where empty, ``gsum``/``gcnt`` class-2 z sums and counts).
    Returns the core (:data:`BLOCK` × :data:`BLOCK`, north-up, float32) of dtm, dsm, ndsm."""
    h = params.halo
    dsm = np.where(np.isfinite(zmax), zmax, np.nan).astype(np.float32)
    if gcnt.any():
        with np.errstate(invalid="ignore", divide="ignore"):
            dtm = np.where(gcnt > 0, gsum.astype(np.float64) / np.maximum(gcnt, 1), np.nan).astype(np.float32)
    else:
        dtm = _fallback_ground(zmin, params.res)
    dtm = _fill_bounded(dtm, params.fill_radius_m / params.res)
    dsm = _fill_min(dsm, int(round(params.dsm_fill_m / params.res)))
    core = (slice(h, h + BLOCK), slice(h, h + BLOCK))
    dtm, dsm = dtm[core][::-1], dsm[core][::-1]
    with np.errstate(invalid="ignore"):
        ndsm = np.maximum(dsm.astype(np.float64) - dtm, 0.0)
    qm = params.quantum_m
    return {"dtm": quantize(dtm, qm), "dsm": quantize(dsm, qm), "ndsm": quantize(ndsm, qm)}


class _RowAcc:
    """Accumulators of one block row of a strip, grown by the halo: (BLOCK + 2h, nb * BLOCK + 2h) cells whose
    (0, 0) is global cell (gi0, gj0): max z, class-2 z sum (float32) and count, and the min z of the points of
    unclassified chunks (chunks without any class-2 point; allocated on first use)."""

    def __init__(self, gi0: int, gj0: int, nb: int, h: int) -> None:
        self.gi0, self.gj0 = gi0, gj0
        self.shape = (BLOCK + 2 * h, nb * BLOCK + 2 * h)
        self.zmax = np.full(self.shape, -np.inf, dtype=np.float32)
        self.zmin: np.ndarray | None = None
        self.gsum = np.zeros(self.shape, dtype=np.float32)
        self.gcnt = np.zeros(self.shape, dtype=np.int32)

    def add(self, gi: np.ndarray, gj: np.ndarray, z: np.ndarray, ground: np.ndarray | None) -> None:
        """Points at global cells (gi, gj) (all inside the accumulator), heights z (m), class-2 mask of a classified
        chunk (None: an unclassified chunk)."""
        lin = (gj - self.gj0) * self.shape[1] + (gi - self.gi0)
        zf = z.astype(np.float32)
        np.maximum.at(self.zmax.reshape(-1), lin, zf)
        if ground is not None:
            if ground.any():
                np.add.at(self.gsum.reshape(-1), lin[ground], zf[ground])
                np.add.at(self.gcnt.reshape(-1), lin[ground], 1)
        else:
            if self.zmin is None:
                self.zmin = np.full(self.shape, np.inf, dtype=np.float32)
            np.minimum.at(self.zmin.reshape(-1), lin, zf)

    def block(self, k: int, h: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The accumulators of the strip's k-th block, grown by the halo."""
        s = slice(k * BLOCK, k * BLOCK + BLOCK + 2 * h)
        zmin = self.zmin[:, s] if self.zmin is not None else np.full((self.shape[0], BLOCK + 2 * h), np.inf,
                                                                     dtype=np.float32)
        return self.zmax[:, s], zmin, self.gsum[:, s], self.gcnt[:, s]


# --------------------------------------------------------------------------------------------- write


BlockSink = Callable[[int, int, dict[str, np.ndarray]], None]


def _strip_blocks(grid: RasterGrid, nb: int) -> list[list[int]]:
    """The block columns of each strip of ``nb`` block columns, west to east (a block's values do not depend on
    the strips: see :func:`finish_block`)."""
    cols = list(range(grid.bx0, grid.bx1 + 1))
    return [cols[i:i + nb] for i in range(0, len(cols), nb)]


def _rasterize_strip(sources: Sequence[Any], params: RasterParams, cols: list[int], need: set[tuple[int, int]],
                     emit: BlockSink) -> None:
    """Read the files reaching the strip of block columns ``cols`` south to north and emit each needed block as
    soon as no remaining file can reach its row (see the module docstring). A chunk without any class-2 point is
    "unclassified": its points feed the lowest-point grid of the ground fallback."""
    res, h = params.res, params.halo
    nb = len(cols)
    gi_lo = cols[0] * BLOCK - h
    x_lo, x_hi = gi_lo * res, (gi_lo + nb * BLOCK + 2 * h) * res
    rows_needed = sorted({by for _, by in need})

    def reaches(src: Any) -> bool:
        return src.bounds[2] >= x_lo and src.bounds[0] <= x_hi and any(
            src.bounds[3] >= (by * BLOCK - h) * res and src.bounds[1] <= ((by + 1) * BLOCK + h) * res
            for by in rows_needed)

    files = sorted((src for src in sources if reaches(src)), key=lambda src: (src.bounds[1], src.bounds[0], src.name))
    acc: dict[int, _RowAcc] = {}
    done: set[int] = set()

    def flush(upto_m: float) -> None:
        for by in rows_needed:
            if by in done or ((by + 1) * BLOCK + h) * res > upto_m:
                continue
            done.add(by)
            row = acc.pop(by, None)
            if row is None:
                continue
            for k, bx in enumerate(cols):
                if (bx, by) in need:
                    emit(bx, by, finish_block(*row.block(k, h), params))

    for n, src in enumerate(files):
        for chunk in src.read():
            xyz = np.asarray(chunk[0], dtype=np.float64)
            classified = chunk[1] is not None and bool(np.any(np.asarray(chunk[1]) == GROUND_CLASS))
            gi = np.floor(xyz[:, 0] / res).astype(np.int64)
            gj = np.floor(xyz[:, 1] / res).astype(np.int64)
            keep = (gi >= gi_lo) & (gi < gi_lo + nb * BLOCK + 2 * h)
            if not keep.any():
                continue
            gi, gj, z = gi[keep], gj[keep], xyz[keep, 2]
            cls = np.asarray(chunk[1])[keep] if classified else None
            lo, hi = int(gj.min()), int(gj.max())
            for by in rows_needed:
                gj0 = by * BLOCK - h
                if by in done or hi < gj0 or lo >= gj0 + BLOCK + 2 * h:
                    continue
                sel = (gj >= gj0) & (gj < gj0 + BLOCK + 2 * h)
                if not sel.any():
                    continue
                row = acc.get(by)
                if row is None:
                    row = acc[by] = _RowAcc(gi_lo, gj0, nb, h)
                row.add(gi[sel], gj[sel], z[sel], None if cls is None else cls[sel] == GROUND_CLASS)
        flush(files[n + 1].bounds[1] if n + 1 < len(files) else math.inf)
    flush(math.inf)


def _gtiff_profile(grid: RasterGrid, utm_epsg: int, level: int = 0) -> dict[str, Any]:
    """Intermediate tiled GTiff of the grid at pyramid ``level`` (0 = full resolution)."""
    f = 1 if level == 0 else OVERVIEWS[level - 1]
    return {"driver": "GTiff", "width": grid.width // f, "height": grid.height // f, "count": 1, "dtype": "float32",
            "crs": f"EPSG:{int(utm_epsg)}", "transform": grid.transform(f), "nodata": float("nan"), "tiled": True,
            "blockxsize": min(BLOCK, grid.width // f), "blockysize": min(BLOCK, grid.height // f), "compress": "zstd", "zstd_level": 1, "predictor": 3,
            "sparse_ok": True, "interleave": "band"}


COG_OPTIONS = {"BLOCKSIZE": str(BLOCK), "OVERVIEWS": "FORCE_USE_EXISTING", "NUM_THREADS": "1", "BIGTIFF": "IF_SAFER"}
"""GDAL COG driver options of the final files (the overviews are built beforehand, per band); the compression is
:func:`_compression`."""


def _compression(params: RasterParams) -> dict[str, str]:
    """GDAL creation options of the COGs. With rounded heights: LERC_DEFLATE with ``MAX_Z_ERROR`` = ``quantum_m`` / 2.
    LERC codes each tile as integer steps of 2 · ``MAX_Z_ERROR`` = ``quantum_m`` above the tile's minimum, itself
    a multiple of the quantum, so the stored values come back bit for bit (``tests/test_raster.py``); LERC is built
    into GDAL since 2.4. Without rounding (``quantum_m`` 0): lossless DEFLATE with the floating-point predictor."""
    if params.quantum_m > 0:
        return {"COMPRESS": "LERC_DEFLATE", "MAX_Z_ERROR": repr(params.quantum_m / 2)}
    return {"COMPRESS": "DEFLATE", "PREDICTOR": "YES", "LEVEL": "9"}


def quantize(a: np.ndarray, quantum: float) -> np.ndarray:
    """``a`` rounded to multiples of ``quantum`` (a power of two: exact in float32), float32; NaN stays NaN."""
    if quantum <= 0:
        return np.asarray(a, dtype=np.float32)
    q = 1.0 / quantum
    return (np.round(np.asarray(a, dtype=np.float64) * q) / q).astype(np.float32)


def build_rasters(
    sources: Sequence[Any],
    out_dir: str | os.PathLike[str],
    *,
    utm_epsg: int,
    extent: tuple[float, float, float, float] | None = None,
    params: RasterParams | None = None,
    old: RasterLayer | None = None,
    recompute: Callable[[int, int], bool] | None = None,
    progress: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """Write ``dtm.tif``, ``dsm.tif``, ``ndsm.tif`` into ``out_dir`` (created, must hold no raster yet) from
    ``sources`` (``indexer.tiling.ChunkSource``, see :func:`las_sources`) and return the manifest section
    (:func:`describe_rasters`).

    ``extent`` (metres UTM) defaults to the union of the sources' bounds. With ``old`` (the previous store's
    layer, same res) only the blocks for which ``recompute(bx, by)`` is true, and blocks outside ``old``'s grid,
    are computed from points; every other block is copied from ``old``. ``progress`` gets the blocks done.
    """
    import rasterio

    p = params or RasterParams()
    if not sources:
        raise RasterError("no point sources for the rasters")
    if extent is None:
        b = np.array([src.bounds for src in sources], dtype=np.float64)
        extent = (float(b[:, 0].min()), float(b[:, 1].min()), float(b[:, 2].max()), float(b[:, 3].max()))
    grid = RasterGrid.for_extent(extent, p.res)
    if old is not None and abs(old.res - p.res) > 1e-9:
        raise RasterError(f"the old raster layer has {old.res} m cells, not {p.res} m")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    work = out / ".work"
    if work.exists():
        shutil.rmtree(work)
    work.mkdir()
    nb = max(1, int(p.strip_width_m // p.block_m))
    with rasterio.Env(GDAL_CACHEMAX=int(p.cache_mb), GDAL_NUM_THREADS="1"):
        dsts = {(b, lv): rasterio.open(work / _level_name(b, lv), "w", **_gtiff_profile(grid, utm_epsg, lv))
                for b in BANDS for lv in range(len(OVERVIEWS) + 1)}
        try:
            def emit(bx: int, by: int, bands: dict[str, np.ndarray]) -> None:
                if all(np.isnan(a).all() for a in bands.values()):
                    return
                col, row = grid.window_of_block(bx, by)
                for b, a in bands.items():
                    _write_pyramid(dsts, b, a, col, row, p.quantum_m)
                if progress is not None:
                    progress(1)

            for cols in _strip_blocks(grid, nb):
                blocks = {(bx, by) for bx in cols for by in range(grid.by0, grid.by1 + 1)}
                need = blocks
                if old is not None:
                    need = {bb for bb in blocks if not old.grid.contains_block(*bb) or recompute is None
                            or recompute(*bb)}
                    for bx, by in sorted(blocks - need):
                        emit(bx, by, {b: old.read_block(b, bx, by) for b in BANDS})
                if need:
                    _rasterize_strip(sources, p, cols, need, emit)
        finally:
            for d in dsts.values():
                d.close()
        for b in BANDS:
            _write_cog(work, out, b, grid, utm_epsg, p)
    shutil.rmtree(work)
    return describe_rasters(out)


def _level_name(band: str, level: int) -> str:
    return f"{band}.tif" if level == 0 else f"{band}.ovr{OVERVIEWS[level - 1]}.tif"


def _write_pyramid(dsts: dict[tuple[str, int], Any], band: str, a: np.ndarray, col: int, row: int,
                   quantum: float) -> None:
    """Write one block (BLOCK × BLOCK, north-up) of ``band`` at (col, row) and its pooled overview cells (max, or
    the mean of the finite base cells, cascaded 2 × 2 level by level; :data:`OVERVIEWS` are successive 2×)."""
    from rasterio.windows import Window

    dsts[(band, 0)].write(a, 1, window=Window(col, row, BLOCK, BLOCK))
    if RESAMPLING[band] == "max":
        m = a
        for lv, f in enumerate(OVERVIEWS, start=1):
            m = np.fmax(np.fmax(m[0::2, 0::2], m[0::2, 1::2]), np.fmax(m[1::2, 0::2], m[1::2, 1::2]))
            dsts[(band, lv)].write(m, 1, window=Window(col // f, row // f, m.shape[1], m.shape[0]))
        return
    fin = np.isfinite(a)
    sm, n = np.where(fin, a, 0.0).astype(np.float64), fin.astype(np.int32)
    for lv, f in enumerate(OVERVIEWS, start=1):
        sm = sm[0::2, 0::2] + sm[0::2, 1::2] + sm[1::2, 0::2] + sm[1::2, 1::2]
        n = n[0::2, 0::2] + n[0::2, 1::2] + n[1::2, 0::2] + n[1::2, 1::2]
        v = quantize(np.where(n > 0, sm / np.maximum(n, 1), np.nan), quantum)
        dsts[(band, lv)].write(v, 1, window=Window(col // f, row // f, v.shape[1], v.shape[0]))


def _write_cog(work: Path, out: Path, band: str, grid: RasterGrid, utm_epsg: int, params: RasterParams) -> None:
    """The COG of ``band``: a VRT over the intermediate base GTiff with the pooled levels as its overviews
    (GDAL's overview builder has no ``max``), copied by the COG driver with those overviews."""
    from xml.sax.saxutils import escape

    import rasterio.shutil

    gt = ", ".join(repr(float(v)) for v in grid.transform().to_gdal())
    ovr = "".join(f'<Overview><SourceFilename relativeToVRT="1">{_level_name(band, lv)}</SourceFilename>'
                  f"<SourceBand>1</SourceBand></Overview>" for lv in range(1, len(OVERVIEWS) + 1))
    tags = {"AGLOC_BAND": band, "AGLOC_UNITS": UNITS[band], "AGLOC_PARAMS": json.dumps(params.values(), sort_keys=True),
            "AGLOC_OVERVIEW_RESAMPLING": RESAMPLING[band]}
    md = "".join(f'<MDI key="{k}">{escape(v)}</MDI>' for k, v in tags.items())
    w, h = grid.width, grid.height
    vrt = (f'<VRTDataset rasterXSize="{w}" rasterYSize="{h}"><SRS>EPSG:{int(utm_epsg)}</SRS>'
           f"<GeoTransform>{gt}</GeoTransform><Metadata>{md}</Metadata>"
           f'<VRTRasterBand dataType="Float32" band="1"><NoDataValue>nan</NoDataValue>'
           f"<Description>{band}</Description><SimpleSource>"
           f'<SourceFilename relativeToVRT="1">{_level_name(band, 0)}</SourceFilename><SourceBand>1</SourceBand>'
           f'<SrcRect xOff="0" yOff="0" xSize="{w}" ySize="{h}"/><DstRect xOff="0" yOff="0" xSize="{w}" '
           f'ySize="{h}"/></SimpleSource>{ovr}</VRTRasterBand></VRTDataset>')
    (work / f"{band}.vrt").write_text(vrt, encoding="utf-8")
    rasterio.shutil.copy(str(work / f"{band}.vrt"), str(out / f"{band}.tif"), driver="COG", **COG_OPTIONS,
                         **_compression(params))
    aux = out / f"{band}.tif.aux.xml"
    if aux.exists():
        aux.unlink()


def describe_rasters(raster_dir: str | os.PathLike[str], rel_dir: str = RASTER_DIR) -> dict[str, Any]:
    """The manifest's ``rasters`` section for the COGs in ``raster_dir``: res, epsg, bands (name → path relative
    to the store, resampling, units), bounds (xmin, ymin, xmax, ymax; metres), width, height, transform (GDAL
    order), block, overviews, params."""
    layer = RasterLayer.open(raster_dir)
    try:
        return layer.section(rel_dir)
    finally:
        layer.close()


# --------------------------------------------------------------------------------------------- read


def snap_window(bounds: tuple[float, float, float, float], res: float) -> tuple[int, int, int, int]:
    """The cells of a window over ``bounds`` (x_min, y_min, x_max, y_max; metres) at ``res`` metres, snapped
    outward to multiples of ``res``: ``(wx0, wy0, w, h)``, the window covering ``[wx0·res, (wx0 + w)·res)`` ×
    ``[wy0·res, (wy0 + h)·res)``. ``ValueError`` past :data:`MAX_WINDOW_CELLS`."""
    x0, y0, x1, y1 = (float(v) for v in bounds)
    wx0, wx1 = math.floor(x0 / res + 1e-9), math.ceil(x1 / res - 1e-9)
    wy0, wy1 = math.floor(y0 / res + 1e-9), math.ceil(y1 / res - 1e-9)
    w, h = max(1, wx1 - wx0), max(1, wy1 - wy0)
    if w * h > MAX_WINDOW_CELLS:
        raise ValueError(f"window of {w} × {h} cells is larger than {MAX_WINDOW_CELLS} cells")
    return wx0, wy0, w, h


class RasterLayer:
    """The rasters of a store, read-only (see the module docstring). ``bounds`` (xmin, ymin, xmax, ymax; metres
    UTM), ``res`` (m), ``crs_epsg``, ``grid`` (:class:`RasterGrid`)."""

    def __init__(self, root: Path, grid: RasterGrid, crs_epsg: int, params: dict[str, Any]) -> None:
        self.root = root
        self.grid = grid
        self.res = grid.res
        self.crs_epsg = int(crs_epsg)
        self.bounds = grid.bounds
        self.params = params
        self._lock = threading.Lock()
        self._free: dict[tuple[str, int], list[Any]] = {}
        self._closed = False

    @classmethod
    def open(cls, path: str | os.PathLike[str]) -> RasterLayer:
        """Open the rasters of the store at ``path`` (or the rasters directory itself). Raises
        :class:`RasterError` when a band is missing, unreadable or off the common grid."""
        import rasterio

        p = Path(path)
        root = p / RASTER_DIR if (p / RASTER_DIR).is_dir() else p
        ref: tuple[Any, ...] | None = None
        params: dict[str, Any] = {}
        for b in BANDS:
            f = root / f"{b}.tif"
            if not f.is_file():
                raise RasterError(f"{f}: missing raster band {b}")
            try:
                with rasterio.open(f) as d:
                    key = (d.crs.to_epsg() if d.crs else None, tuple(d.transform)[:6], d.width, d.height)
                    if d.count != 1 or d.dtypes[0] != "float32":
                        raise RasterError(f"{f}: expected one float32 band, got {d.count} × {d.dtypes}")
                    params = json.loads(d.tags().get("AGLOC_PARAMS", "{}"))
            except rasterio.errors.RasterioError as exc:
                raise RasterError(f"{f}: unreadable raster ({exc})") from exc
            if ref is not None and key != ref:
                raise RasterError(f"{f}: grid {key} differs from the other bands' {ref}")
            ref = key
        assert ref is not None
        epsg, tr, w, h = ref
        res = float(tr[0])
        if epsg is None or abs(tr[4] + res) > 1e-9 or tr[1] != 0 or tr[3] != 0 or w % BLOCK or h % BLOCK:
            raise RasterError(f"{root}: rasters are not on a north-up block grid with a UTM EPSG ({ref})")
        bm = BLOCK * res
        bx0, by1 = round(tr[2] / bm), round(tr[5] / bm) - 1
        grid = RasterGrid(res, bx0, by1 - h // BLOCK + 1, bx0 + w // BLOCK - 1, by1)
        if max(abs(grid.bounds[0] - tr[2]), abs(grid.bounds[3] - tr[5])) > 1e-6:
            raise RasterError(f"{root}: raster origin ({tr[2]}, {tr[5]}) is not on the {bm} m block lattice")
        return cls(root, grid, int(epsg), params)

    def section(self, rel_dir: str = RASTER_DIR) -> dict[str, Any]:
        """The manifest's ``rasters`` entry (see :func:`describe_rasters`)."""
        return {
            "dir": rel_dir, "res": self.res, "epsg": self.crs_epsg,
            "bands": {b: {"path": f"{rel_dir}/{b}.tif", "resampling": RESAMPLING[b], "units": UNITS[b]}
                      for b in BANDS},
            "bounds": [float(v) for v in self.bounds], "width": self.grid.width, "height": self.grid.height,
            "transform": [float(v) for v in self.grid.transform().to_gdal()], "block": BLOCK,
            "overviews": list(OVERVIEWS), "params": self.params,
        }

    # -- handles ------------------------------------------------------------------------------------
    @contextlib.contextmanager
    def _ds(self, band: str, level: int) -> Iterator[Any]:
        """A dataset of ``band`` at overview ``level`` (0 = full resolution, i = OVERVIEWS[i - 1]) for this caller
        alone: taken from the pool (or opened) and given back after use, so concurrent readers never share a GDAL
        handle and the open handles are bounded by the peak concurrency (:data:`MAX_IDLE_HANDLES` kept idle)."""
        import rasterio

        if band not in BANDS:
            raise ValueError(f"unknown band {band!r}; expected one of {', '.join(BANDS)}")
        key = (band, level)
        with self._lock:
            if self._closed:
                raise RasterError(f"{self.root}: the raster layer is closed")
            free = self._free.setdefault(key, [])
            d = free.pop() if free else None
        if d is None:
            kw = {"OVERVIEW_LEVEL": str(level - 1)} if level else {}
            d = rasterio.open(self.root / f"{band}.tif", **kw)
        try:
            yield d
        finally:
            with self._lock:
                keep = not self._closed and len(self._free.setdefault(key, [])) < MAX_IDLE_HANDLES
                if keep:
                    self._free[key].append(d)
            if not keep:
                d.close()

    def close(self) -> None:
        """Close the idle handles; handles in use are closed when given back."""
        with self._lock:
            self._closed = True
            idle = [d for ds in self._free.values() for d in ds]
            self._free.clear()
        for d in idle:
            d.close()

    # -- reading ------------------------------------------------------------------------------------
    def _read_level(self, band: str, level: int, col: int, row: int, w: int, h: int) -> np.ndarray:
        """(h, w) float32 cells of ``band`` at ``level`` from (col, row) of that level, NaN outside the raster."""
        from rasterio.windows import Window

        f = 1 if level == 0 else OVERVIEWS[level - 1]
        lw, lh = self.grid.width // f, self.grid.height // f
        out = np.full((h, w), np.nan, dtype=np.float32)
        c0, r0, c1, r1 = max(col, 0), max(row, 0), min(col + w, lw), min(row + h, lh)
        if c1 > c0 and r1 > r0:
            with self._ds(band, level) as d:
                out[r0 - row:r1 - row, c0 - col:c1 - col] = d.read(1, window=Window(c0, r0, c1 - c0, r1 - r0))
        return out

    def read_block(self, band: str, bx: int, by: int) -> np.ndarray:
        """Block (bx, by) of ``band`` at full resolution: (BLOCK, BLOCK) float32, north-up, NaN outside."""
        col, row = self.grid.window_of_block(bx, by)
        return self._read_level(band, 0, col, row, BLOCK, BLOCK)

    def window(self, bounds: tuple[float, float, float, float], res: float, band: str = "ndsm") -> MapWindow:
        """The cells of ``band`` covering ``bounds`` (x_min, y_min, x_max, y_max; metres UTM) at ``res`` metres
        (a multiple of :attr:`res`), snapped outward to multiples of ``res``; NaN outside the raster or where
        there is no data. Coarser cells are the max (dsm, ndsm) or mean (dtm) of the finite base cells, read from
        the largest overview that divides the factor."""
        x0, y0, x1, y1 = (float(v) for v in bounds)
        if not all(math.isfinite(v) for v in (x0, y0, x1, y1, float(res))) or x1 <= x0 or y1 <= y0:
            raise ValueError(f"bounds {bounds} must be finite with x_min < x_max and y_min < y_max")
        k = float(res) / self.res
        kk = int(round(k))
        if kk < 1 or abs(k - kk) > 1e-6:
            raise ValueError(f"res {res} m is not a multiple of the raster's {self.res} m")
        r = kk * self.res
        wx0, wy0, w, h = snap_window(bounds, r)
        wy1 = wy0 + h
        level = max(i for i, f in enumerate((1, *OVERVIEWS)) if kk % f == 0)
        f = 1 if level == 0 else OVERVIEWS[level - 1]
        m = kk // f
        col = wx0 * m - (self.grid.bx0 * BLOCK) // f
        row = ((self.grid.by1 + 1) * BLOCK) // f - wy1 * m
        a = self._read_level(band, level, col, row, w * m, h * m)
        if m > 1:
            a = _pool(a.reshape(h, m, w, m), RESAMPLING[band])
        return MapWindow(values=a, x_min=wx0 * r, y_max=(wy0 + h) * r, res=r)


def _pool(a: np.ndarray, how: str) -> np.ndarray:
    """(h, m, w, m) → (h, w) float32: NaN-aware max or mean over each m × m cell; NaN where all are NaN."""
    fin = np.isfinite(a)
    n = fin.sum(axis=(1, 3))
    if how == "max":
        v = np.where(fin, a, -np.inf).max(axis=(1, 3))
    else:
        v = np.where(fin, a, 0.0).sum(axis=(1, 3), dtype=np.float64) / np.maximum(n, 1)
    return np.where(n > 0, v, np.nan).astype(np.float32)


# --------------------------------------------------------------------------------------------- verify


def check_rasters(store_dir: str | os.PathLike[str], section: dict[str, Any]) -> list[tuple[bool, str]]:
    """Checks of a store's rasters against its manifest section: (ok, message) per check — each band opens,
    is a tiled COG in the manifest's CRS, transform and size with its overviews, and decodes block by block."""
    import rasterio

    root = Path(store_dir)
    out: list[tuple[bool, str]] = []
    for b, ent in sorted((section.get("bands") or {}).items()):
        rel = str(ent.get("path", f"{RASTER_DIR}/{b}.tif"))
        try:
            with rasterio.open(root / rel) as d:
                epsg = d.crs.to_epsg() if d.crs else None
                out.append((epsg == int(section["epsg"]), f"{rel}: CRS EPSG:{epsg}, manifest EPSG:{section['epsg']}"))
                same = (np.allclose(d.transform.to_gdal(), section["transform"], rtol=0, atol=1e-6)
                        and (d.width, d.height) == (int(section["width"]), int(section["height"])))
                out.append((same, f"{rel}: transform and size {'match' if same else 'differ from'} the manifest"))
                ovr = d.overviews(1)
                layout = d.tags(ns="IMAGE_STRUCTURE").get("LAYOUT")
                blocks = d.block_shapes[0]
                cog = blocks == (BLOCK, BLOCK) and layout == "COG" and ovr == list(section["overviews"])
                out.append((cog, f"{rel}: COG layout {layout}, tiles {blocks}, overviews {ovr}"))
                for _, win in d.block_windows(1):
                    d.read(1, window=win)
            for lv in range(len(ovr)):
                with rasterio.open(root / rel, OVERVIEW_LEVEL=str(lv)) as o:
                    for _, win in o.block_windows(1):
                        o.read(1, window=win)
            out.append((True, f"{rel}: every block of the image and its overviews decodes"))
        except (rasterio.errors.RasterioError, OSError, KeyError, TypeError, ValueError) as exc:
            out.append((False, f"{rel}: unreadable raster ({exc})"))
    return out
