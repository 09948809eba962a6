"""``agloc index`` and ``agloc verify``: argument parsing (light imports only) and the runners.

Wiring (``service/cli.py``): ``configure_index``/``run_index`` for ``index``, ``configure_verify``/``run_verify``
for ``verify``. The runners return the exit code: 0 success, 1 verification failure, 2 bad input or a job that
cannot run as asked (the message says why).
"""

from __future__ import annotations

import argparse
import sys


def configure_index(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``agloc index ALS_FILE... --out STORE ...``."""
    from model.contract import DEFAULT_MODEL, MIN_POINTS, STRIDE_M, TILE_SIZE_M

    parser.add_argument("als_files", nargs="+", metavar="ALS_FILE",
                        help="ALS files (LAS/LAZ/COPC; any CRS, feet or metres), globs or directories of them")
    parser.add_argument("--out", required=True, metavar="STORE",
                        help="store directory to write, or an object-store URL (s3://bucket/city: built in --work-dir,"
                             " then pushed; see agloc push)")
    parser.add_argument("--work-dir", default=None, metavar="DIR",
                        help="with --out URL: where the store is built (default: a folder of AGLOC_CACHE_DIR, else"
                             " ~/.cache/agloc; --resume needs the same one)")
    parser.add_argument("--city", default="city", help="city name, the first part of each tile id (default: city)")
    parser.add_argument("--crs", default=None, help="CRS for files whose header has none, e.g. EPSG:2154")
    parser.add_argument("--utm-zone", default=None, help="UTM zone, e.g. 11N or EPSG:32611 (default: from the data)")
    parser.add_argument("--tile-size", type=float, default=TILE_SIZE_M, help=f"tile edge, m (default {TILE_SIZE_M:g})")
    parser.add_argument("--stride", type=float, default=STRIDE_M, help=f"grid stride, m (default {STRIDE_M:g})")
    parser.add_argument("--min-points", type=int, default=MIN_POINTS,
                        help=f"minimum points per tile, before and after ground removal (default {MIN_POINTS})")
    parser.add_argument("--model", default=DEFAULT_MODEL, help=f"shipped model name or weights path (default: {DEFAULT_MODEL})")
    parser.add_argument("--batch-size", type=int, default=32, help="tiles per embedding batch and checkpoint")
    parser.add_argument("--workers", type=int, default=1, help="processes for ground removal/preprocessing")
    parser.add_argument("--ground", default="auto", choices=("auto", "classification", "csf", "fast"),
                        help="ground removal: auto = ASPRS class 2 when the tile has it, else CSF")
    parser.add_argument("--index", default="auto", choices=("auto", "flat", "ivfpq"),
                        help="first-stage FAISS index: exact flat, IVF-PQ, or auto (IVF-PQ from 200k tiles)")
    parser.add_argument("--edge-policy", default="center", choices=("center", "contained", "intersects"),
                        help="which grid centres near the data's edge get a tile (see indexer.tiling)")
    parser.add_argument("--strip-width", type=float, default=1000.0,
                        help="tile the city in strips of this width, m, to bound memory (0 = one strip; default 1000)")
    parser.add_argument("--raster-res", type=float, default=0.5,
                        help="cell of the DTM/DSM/nDSM raster layer, m (default 0.5; 0 = no rasters)")
    parser.add_argument("--skip-bad-files", action="store_true",
                        help="skip unreadable/corrupt ALS files (listed in the manifest) instead of stopping")
    parser.add_argument("--engine", default="local", choices=("local", "ray"),
                        help="where tiling, preprocessing and embedding run: local worker processes (default) or a"
                             " Ray cluster (needs the 'ray' extra: pip install 'agloc[ray]')")
    parser.add_argument("--address", default=None, metavar="ADDR",
                        help="Ray cluster address for --engine ray, e.g. ray://head:10001 or auto (default: start a"
                             " local cluster)")
    parser.add_argument("--resume", action="store_true", help="continue an interrupted run (STORE.partial/)")
    parser.add_argument("--append", action="store_true", help="add new ALS files to an existing store")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run_index(args: argparse.Namespace) -> int:
    """Run ``agloc index``; prints the summary."""
    from pathlib import Path

    from indexer.index_pipeline import IndexConfig, IndexJobError
    from indexer.index_pipeline import run_index as _run
    from indexer.remote import build_dir, is_url
    from indexer.store import StoreError
    from model.commands import config_or_none

    url = args.out if is_url(args.out) else None
    if args.work_dir and url is None:
        print("agloc index: error: --work-dir is for --out URL (a local --out is built in place)", file=sys.stderr)
        return 2
    out = build_dir(url, args.work_dir) if url else Path(args.out)
    cfg = config_or_none("index", lambda: IndexConfig(
        inputs=list(args.als_files), out=out, push_to=url, city=args.city, crs=args.crs, utm_zone=args.utm_zone,
        tile_size=args.tile_size, stride=args.stride, min_points=args.min_points, model=args.model,
        batch_size=max(1, args.batch_size), workers=max(1, args.workers), resume=args.resume,
        append=args.append, ground=args.ground, index=args.index, policy=args.edge_policy,
        strip_width=args.strip_width, raster_res=args.raster_res, skip_bad_files=args.skip_bad_files,
        progress=not args.no_progress and sys.stderr.isatty(), engine=args.engine, address=args.address,
    ), {"inputs": "ALS_FILE", "policy": "--edge-policy"})
    if cfg is None:
        return 2
    try:
        summary = _run(cfg)
    except (IndexJobError, StoreError) as exc:
        print(f"agloc index: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a full disk, a file-size limit, a read-only folder (rasterio's IO errors too)
        print(f"agloc index: error: {exc} (the previous store, if any, is untouched; once the cause is fixed, "
              f"--resume continues from the last complete shard)", file=sys.stderr)
        return 2
    print(summary.text())
    return 0


def configure_verify(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``agloc verify STORE``."""
    parser.add_argument("store", metavar="STORE", help="store directory")
    parser.add_argument("--sources", action="store_true",
                        help="also check the source ALS files at their recorded paths against their checksums")
    parser.add_argument("-q", "--quiet", action="store_true", help="print only failures and the verdict")


def run_verify(args: argparse.Namespace) -> int:
    """Run ``agloc verify``: 0 when every checksum and count agrees, 1 otherwise."""
    from indexer.store import verify_store

    rep = verify_store(args.store, check_sources=args.sources)
    for line in rep.lines:
        if not args.quiet or line.startswith("FAIL"):
            print(line)
    print(f"{args.store}: {'OK' if rep.ok else 'FAIL (' + str(len(rep.problems)) + ' problems)'}")
    return 0 if rep.ok else 1


# ``configure``/``run`` pair for a registry that expects one pair per module: ``agloc index``.
configure = configure_index
run = run_index
