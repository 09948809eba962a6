"""Test helpers for the service: a tiny synthetic world, a real store over it (embedded with the
deterministic :class:`model.handcrafted.HandcraftedEmbedder`) and an in-process uvicorn server on
a free loopback port. Also used by ``bench/bench_service.py``.

The world (:func:`make_world`) is a flat ground with random box buildings, sampled as points with
ASPRS classes (2 ground, 6 building). Tiles are 100 m squares of its ALS points on the 19 m grid; a
ground scan at (e, n) is the world's points around it, shifted to the sensor frame (origin at the
sensor, 2 m above ground, z up, x east unless a yaw is given).
"""

from __future__ import annotations

import atexit
import functools
import shutil
import socket
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from model.contract import STRIDE_M, TILE_SIZE_M

EPSG = 32611
CITY = "testville"
ORIGIN_E = 702_000.0 - (702_000.0 % STRIDE_M)  # a grid multiple of the stride
ORIGIN_N = 5_662_000.0 - (5_662_000.0 % STRIDE_M)
SENSOR_HEIGHT_M = 2.0


@dataclass
class World:
    """Points (N, 3) float64 metres UTM and their ASPRS classes (N,) uint8."""

    xyz: np.ndarray
    classification: np.ndarray
    size_m: float


def make_world(size_m: float = 300.0, *, density: float = 1.5, n_buildings: int = 70, seed: int = 0) -> World:
    """A deterministic square city of ``size_m`` metres from (ORIGIN_E, ORIGIN_N); ~density points/m²."""
    rng = np.random.default_rng(seed)
    n_ground = int(size_m * size_m * density)
    g = np.column_stack([rng.uniform(0, size_m, n_ground), rng.uniform(0, size_m, n_ground), rng.normal(0, 0.05, n_ground)])
    parts, classes = [g], [np.full(n_ground, 2, np.uint8)]
    for _ in range(n_buildings):
        w, d = rng.uniform(8, 25, 2)
        h = rng.uniform(4, 35)
        x0, y0 = rng.uniform(0, size_m - w), rng.uniform(0, size_m - d)
        n_roof = int(w * d * density * 3)
        roof = np.column_stack([rng.uniform(x0, x0 + w, n_roof), rng.uniform(y0, y0 + d, n_roof), np.full(n_roof, h)])
        n_wall = int(2 * (w + d) * h * density)
        t = rng.uniform(0, 2 * (w + d), n_wall)
        wx = np.where(t < w, x0 + t, np.where(t < w + d, x0 + w, np.where(t < 2 * w + d, x0 + (2 * w + d - t), x0)))
        wy = np.where(t < w, y0, np.where(t < w + d, y0 + (t - w), np.where(t < 2 * w + d, y0 + d, y0 + (2 * (w + d) - t))))
        wall = np.column_stack([wx, wy, rng.uniform(0, h, n_wall)])
        parts += [roof, wall]
        classes += [np.full(n_roof + n_wall, 6, np.uint8)]
    xyz = np.concatenate(parts)
    xyz[:, 0] += ORIGIN_E
    xyz[:, 1] += ORIGIN_N
    return World(xyz=xyz, classification=np.concatenate(classes), size_m=size_m)


def crop(world: World, e: float, n: float, half: float = TILE_SIZE_M / 2) -> tuple[np.ndarray, np.ndarray]:
    """World points in the square of half edge ``half`` around (e, n): (xyz, classification)."""
    m = (np.abs(world.xyz[:, 0] - e) <= half) & (np.abs(world.xyz[:, 1] - n) <= half)
    return world.xyz[m], world.classification[m]


def ground_scan(world: World, e: float, n: float, *, max_points: int | None = None, seed: int = 1,
                yaw_rad: float = 0.0) -> np.ndarray:
    """A scan at (e, n) in the sensor frame: (N, 3) float64 metres, origin at the sensor (2 m above ground),
    its +x axis at ``yaw_rad`` counter-clockwise from east (0: x east)."""
    xyz, _ = crop(world, e, n)
    if max_points is not None and len(xyz) > max_points:
        xyz = xyz[np.random.default_rng(seed).choice(len(xyz), max_points, replace=False)]
    local = xyz - np.array([e, n, SENSOR_HEIGHT_M])
    if yaw_rad:
        c, s = np.cos(yaw_rad), np.sin(yaw_rad)
        local = np.column_stack([c * local[:, 0] + s * local[:, 1], -s * local[:, 0] + c * local[:, 1], local[:, 2]])
    return local


def tile_centers(world: World) -> np.ndarray:
    """(K, 2) grid centres (multiples of the stride) whose 100 m square lies inside the world."""
    lo = np.ceil((ORIGIN_E + TILE_SIZE_M / 2) / STRIDE_M) * STRIDE_M
    hi = ORIGIN_E + world.size_m - TILE_SIZE_M / 2
    es = np.arange(lo, hi + 1e-6, STRIDE_M)
    lo_n = np.ceil((ORIGIN_N + TILE_SIZE_M / 2) / STRIDE_M) * STRIDE_M
    ns = np.arange(lo_n, ORIGIN_N + world.size_m - TILE_SIZE_M / 2 + 1e-6, STRIDE_M)
    return np.array([(e, n) for n in ns for e in es], dtype=np.float64)


def build_test_store(out: Path, world: World, embedder: Any | None = None, *, calibration: dict | None = None,
                     rasters: bool = False, epsg: int = EPSG, centers: np.ndarray | None = None) -> Path:
    """Index every tile of ``world`` (its points in EPSG:``epsg``) with the real preprocessing and the real store
    writer, or only those at ``centers`` ((K, 2) metres, grid multiples). ``rasters``: also the DTM/DSM/nDSM
    layer from the world's points (written beside ``out`` first), so the service registers scans to a metric pose
    and serves map tiles. The tiles' occupancy is written too when the embedder can score partial views (as
    ``agloc index`` does)."""
    from indexer.crs import utm_zone_label
    from indexer.raster import build_rasters, memory_source
    from indexer.store import ModelInfo, TileRecord, build_store
    from indexer.tiling import faiss_id, grid_index, tile_id
    from model.handcrafted import HandcraftedEmbedder
    from model.preprocess import preprocess_submap
    from model.visibility import PackedOccupancy, scores_partial_views

    embedder = embedder or HandcraftedEmbedder()
    zone = utm_zone_label(epsg)
    records, points = [], []
    for e, n in tile_centers(world) if centers is None else centers:
        xyz, cls = crop(world, e, n)
        sub = preprocess_submap(xyz, (e, n), ground="classification", classification=cls, submap_id=f"{e:.0f}-{n:.0f}")
        i, j = grid_index((e, n))
        records.append(TileRecord(
            tile_id=tile_id(CITY, zone, e, n), faiss_id=faiss_id(i, j, epsg), easting=float(e), northing=float(n),
            footprint_utm=(e - 50.0, n - 50.0, e + 50.0, n + 50.0), n_points=len(xyz), n_nonground=sub.n_nonground,
            source_files=["world.laz"], acquisition_date="2024-05-01", date_source="header_creation_date",
        ))
        points.append(sub.points)
    desc = embedder.embed(np.stack(points))
    occupancy = PackedOccupancy.of(embedder, np.stack(points)) if scores_partial_views(embedder) else None
    extra = {"calibration": calibration} if calibration else None
    raster_dir = None
    if rasters:
        raster_dir = out.parent / f"{out.name}-rasters"
        build_rasters([memory_source(world.xyz, world.classification)], raster_dir, utm_epsg=epsg)
    return build_store(out, descriptors=desc, tiles=records, model=ModelInfo.from_embedder(embedder), city=CITY,
                       utm_epsg=epsg, tile_size=TILE_SIZE_M, stride=STRIDE_M, min_points=1000, k_max=16, default_k=8,
                       extra=extra, created_utc="2026-01-01T00:00:00Z", rasters=raster_dir, occupancy=occupancy)


def ply_bytes(xyz: np.ndarray, *, binary: bool = True) -> bytes:
    """A PLY file (float32 x, y, z) of the points, as bytes."""
    xyz = np.asarray(xyz, dtype=np.float32)
    fmt = "binary_little_endian" if binary else "ascii"
    head = f"ply\nformat {fmt} 1.0\nelement vertex {len(xyz)}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    if binary:
        return head.encode() + xyz.astype("<f4").tobytes()
    return head.encode() + "".join(f"{a:.3f} {b:.3f} {c:.3f}\n" for a, b, c in xyz).encode()


class LiveServer:
    """uvicorn serving ``app`` in a thread on a free 127.0.0.1 port (the port is bound before start)."""

    def __init__(self, app: Any) -> None:
        import uvicorn

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.port = int(self.sock.getsockname()[1])
        self.url = f"http://127.0.0.1:{self.port}"
        config = uvicorn.Config(app, log_level="warning", lifespan="on", timeout_graceful_shutdown=2)
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True)

    def __enter__(self) -> LiveServer:
        self.thread.start()
        deadline = time.monotonic() + 30
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.01)
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=10)
        self.sock.close()


@functools.lru_cache(maxsize=1)
def shared_world_and_store() -> tuple[World, Path]:
    """The tests' tiny world (200 m, 25 tiles) and its store, built once per process (removed at exit)."""
    root = Path(tempfile.mkdtemp(prefix="agloc-svc-"))
    atexit.register(shutil.rmtree, root, ignore_errors=True)
    world = make_world(200.0, n_buildings=35, seed=3)
    return world, build_test_store(root / "store", world, calibration={"radius_m_90": 42.0})


@functools.lru_cache(maxsize=1)
def shared_raster_world_and_store() -> tuple[World, Path]:
    """The tests' tiny world and its store with the raster layer (map tiles, metric pose), built once per
    process (removed at exit)."""
    root = Path(tempfile.mkdtemp(prefix="agloc-map-"))
    atexit.register(shutil.rmtree, root, ignore_errors=True)
    world = make_world(200.0, n_buildings=35, seed=3)
    return world, build_test_store(root / "store", world, calibration={"radius_m_90": 42.0}, rasters=True)
