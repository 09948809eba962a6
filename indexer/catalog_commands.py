"""``agloc catalog build OUT STORE...`` and ``agloc catalog split STORE OUT``: sharded stores
(:mod:`indexer.catalog`). ``configure_*(parser)`` adds arguments (imports nothing heavy), ``run_*(args) -> int``
does the work. Wired into :mod:`service.cli`.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def configure_build(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``agloc catalog build``."""
    parser.add_argument("out", type=Path, metavar="OUT", help="catalog directory (collection.json, items/)")
    parser.add_argument("stores", type=Path, nargs="+", metavar="STORE", help="shard stores written by `agloc index`")
    parser.add_argument("--name", help="collection id (default: OUT's directory name)")
    _graph_arg(parser)


def _graph_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--graph", choices=("shards", "global"), default="shards",
                        help="ER graph: the union of the shards' own graphs (default; nothing to build) or the exact"
                             " kNN graph over all tiles, built now into OUT/graph/ (ER then equals one store's)")


def _summary(out: Path) -> str:
    from indexer.catalog import read_collection

    coll, shards = read_collection(out)
    graph = "global graph" if coll.get("agloc:graph") else "per-shard graphs"
    lines = [f"catalog {out}: {len(shards)} shards, {coll['agloc:tiles']} tiles, model {coll['agloc:model']['name']},"
             f" ER over {graph}"]
    for s in shards:
        lines.append(f"  {s.shard_id:<16} EPSG:{s.epsg} {s.tiles:>9} tiles  bbox {', '.join(f'{v:.5f}' for v in s.bbox_wgs84)}")
    return "\n".join(lines)


def run_build(args: argparse.Namespace) -> int:
    """Write the catalog over the given stores; exit 2 with the reason when they do not make one."""
    from indexer.catalog import build_catalog
    from indexer.store import StoreError

    try:
        out = build_catalog(args.out, args.stores, name=args.name, graph=args.graph)
    except StoreError as exc:
        print(f"agloc catalog build: error: {exc}", file=sys.stderr)
        return 2
    print(_summary(out))
    return 0


def configure_split(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``agloc catalog split``."""
    parser.add_argument("store", type=Path, metavar="STORE", help="store to cut into shards")
    parser.add_argument("out", type=Path, metavar="OUT", help="catalog directory (shards under OUT/shards/)")
    parser.add_argument("--block-m", type=float, default=10_000.0, help="block edge, metres UTM (default 10000)")
    parser.add_argument("--origin", type=float, nargs=2, default=(0.0, 0.0), metavar=("EASTING", "NORTHING"),
                        help="where the block lattice is anchored, metres UTM (default 0 0)")
    _graph_arg(parser)


def run_split(args: argparse.Namespace) -> int:
    """Cut the store into one shard store per block and write the catalog over them."""
    from indexer.catalog import split_store
    from indexer.store import StoreError

    t0 = time.perf_counter()
    try:
        out = split_store(args.store, args.out, block_m=args.block_m, origin=tuple(args.origin), graph=args.graph)
    except StoreError as exc:
        print(f"agloc catalog split: error: {exc}", file=sys.stderr)
        return 2
    print(_summary(out))
    print(f"split in {time.perf_counter() - t0:.1f} s")
    return 0
