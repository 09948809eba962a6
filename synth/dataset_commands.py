"""``agloc dataset``: build a CS-Campus3D-layout training / evaluation set from synthetic cities."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from model.contract import MIN_POINTS, POSITIVE_RADIUS_M, STRIDE_M, TILE_SIZE_M

if TYPE_CHECKING:
    from synth.dataset import DatasetConfig


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the ``dataset`` arguments (imports nothing heavy)."""
    parser.add_argument("--train", nargs="+", required=True, metavar="CITY",
                        help="synthetic city folders for training (their test trajectories give within-city test sets)")
    parser.add_argument("--test", nargs="*", default=[], metavar="CITY",
                        help="held-out synthetic city folders (other seeds), each a whole evaluation set")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder (CS-Campus3D layout)")
    parser.add_argument("--test-trajectories", nargs="*", default=None, metavar="TRAJ",
                        help="trajectory names for the within-city test split ('traj3' or 'CITY:traj3'); "
                             "default: the last --test-fraction of each city's trajectories")
    parser.add_argument("--test-fraction", type=float, default=0.2, help="default test share of trajectories")
    parser.add_argument("--positive-radius", type=float, default=POSITIVE_RADIUS_M, help="metres (default %(default)s)")
    parser.add_argument("--negative-radius", type=float, default=None,
                        help="metres (default 2 x positive radius; at least the positive radius)")
    parser.add_argument("--stride", type=float, default=STRIDE_M, help="ALS grid stride, metres")
    parser.add_argument("--tile-size", type=float, default=TILE_SIZE_M, help="submap edge, metres")
    parser.add_argument("--ground-half-size", type=float, default=None,
                        help="half edge of the square kept around a ground scan's sensor, metres (default tile/2)")
    parser.add_argument("--min-points", type=int, default=MIN_POINTS, help="minimum non-ground points per submap")
    parser.add_argument("--edge-policy", choices=("center", "contained", "intersects"), default="center",
                        help="which grid centres at the data's edge get a submap")
    parser.add_argument("--scan-step", type=int, default=1, help="keep every k-th ground scan")
    parser.add_argument("--no-rotate", action="store_true", help="keep ground scans in the sensor heading frame")
    parser.add_argument("--no-negatives", action="store_true",
                        help="omit the O(N^2) 'negatives' lists from the training pickle")
    parser.add_argument("--workers", type=int, default=2, help="preprocessing processes (default 2; 1 = inline)")


# DatasetConfig field -> the ``agloc dataset`` option that sets it (the others are ``--<field with dashes>``)
_DATASET_OPTION = {"rotate_to_enu": "--no-rotate", "write_negatives": "--no-negatives"}


def dataset_config_from_args(args: argparse.Namespace) -> DatasetConfig:
    """The :class:`synth.dataset.DatasetConfig` of parsed ``agloc dataset`` options (pydantic's
    ``ValidationError`` on invalid values; ``n_points`` and the ground methods, which have no option, keep their
    defaults)."""
    from synth.dataset import DatasetConfig

    return DatasetConfig(
        test_trajectories=args.test_trajectories, test_fraction=args.test_fraction,
        positive_radius=args.positive_radius, negative_radius=args.negative_radius, stride=args.stride,
        tile_size=args.tile_size, ground_half_size=args.ground_half_size, min_points=args.min_points,
        edge_policy=args.edge_policy, rotate_to_enu=not args.no_rotate, write_negatives=not args.no_negatives,
        scan_step=args.scan_step, workers=args.workers,
    )


def run(args: argparse.Namespace) -> int:
    """Build the data set and print a short summary. Invalid options: a message naming the option, exit code 2,
    nothing written."""
    from model.commands import config_or_none
    from synth.dataset import build_dataset

    config = config_or_none("dataset", lambda: dataset_config_from_args(args), _DATASET_OPTION)
    if config is None:
        return 2
    summary = build_dataset(args.train, args.test, args.out, config)
    t = summary["training"]
    print(f"training: {t['aerial']} aerial + {t['ground']} ground submaps")
    for s in summary["evaluation_sets"]:
        print(f"eval set {s['index']}: {s['name']}: {s['database']} database, {s['queries']} queries "
              f"({s['queries_with_positive']} with a positive)")
    for name, c in summary["cities"].items():
        if c["skipped_aerial"] or c["skipped_ground"]:
            print(f"{name}: skipped {c['skipped_aerial']} aerial, {c['skipped_ground']} ground submaps "
                  f"(see build.json)")
    print(f"written to {args.out}")
    return 0
