"""``agloc push LOCAL URL`` and ``agloc pull URL DIR``: stores and catalogs in object storage (:mod:`indexer.remote`).
``configure_*(parser)`` adds arguments (imports nothing heavy), ``run_*(args) -> int`` does the work. Wired into
:mod:`service.cli`.
"""

from __future__ import annotations

import argparse
import sys
import time

_CONFIG = ("credentials and endpoint from fsspec's configuration: AWS_* variables or ~/.aws for S3, FSSPEC_S3_ENDPOINT_URL"
           " for another S3-compatible service")


def configure_push(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``agloc push``."""
    parser.description = f"{parser.description}; {_CONFIG}"
    parser.add_argument("local", metavar="STORE|CATALOG", help="store or catalog directory (verified before upload)")
    parser.add_argument("url", metavar="URL", help="where it goes, e.g. s3://bucket/stores/city")
    parser.add_argument("--full", action="store_true",
                        help="upload every file (default: skip those the remote manifest lists unchanged)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run_push(args: argparse.Namespace) -> int:
    """Upload; exit 2 with the reason when the store fails verification or the URL cannot be written."""
    from indexer.remote import push
    from indexer.store import StoreError

    t = time.perf_counter()
    try:
        sent = push(args.local, args.url, progress=not args.no_progress and sys.stderr.isatty(), full=args.full)
    except StoreError as exc:
        print(f"agloc push: error: {exc}", file=sys.stderr)
        return 2
    print(f"{args.local} -> {args.url}: {sent / 2**20:.1f} MiB uploaded in {time.perf_counter() - t:.1f} s")
    return 0


def configure_pull(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``agloc pull``."""
    parser.description = f"{parser.description}; {_CONFIG}"
    parser.add_argument("url", metavar="URL", help="a store or catalog pushed by agloc push or agloc index --out URL")
    parser.add_argument("dir", metavar="DIR", help="local directory: new, or an earlier copy (only changes are fetched)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run_pull(args: argparse.Namespace) -> int:
    """Download and check; exit 2 with the reason when the remote is not a whole store or catalog."""
    from indexer.remote import pull
    from indexer.store import StoreError

    t = time.perf_counter()
    try:
        out = pull(args.url, args.dir, progress=not args.no_progress and sys.stderr.isatty())
    except StoreError as exc:
        print(f"agloc pull: error: {exc}", file=sys.stderr)
        return 2
    print(f"{args.url} -> {out} in {time.perf_counter() - t:.1f} s")
    return 0
