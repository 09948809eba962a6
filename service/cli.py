"""``agloc`` — the command line.

Each sub-command lives beside the code it drives, in a module that exposes a ``configure_*(parser)``
function (adds its arguments; imports nothing heavy) and a ``run_*(args) -> int`` function (does the
work; heavy imports go inside). This file only lists them, so ``agloc --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# Before torch is imported: the default active OpenMP wait makes two-thread torch about ten times
# slower when the cores are shared (bench/bench_model.py measures it).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from model.errors import InvalidPointCloud  # noqa: E402

# (words, module, configure function, run function, one-line help), in ``agloc --help`` order.
COMMANDS: list[tuple[tuple[str, ...], str, str, str, str]] = [
    (("synth",), "synth.city.commands", "configure", "run",
     "generate a synthetic city (ALS LAZ tiles, ground scans, poses)"),
    (("dataset",), "synth.dataset_commands", "configure", "run",
     "build a CS-Campus3D-layout training/eval data set from synthetic cities"),
    (("train",), "model.commands", "configure_train", "run_train", "train the retrieval network"),
    (("eval",), "model.commands", "configure_eval", "run_eval",
     "evaluate a model (initial vs ER re-ranking, baselines) on a data set"),
    (("eval-pose",), "service.pose_commands", "configure_eval_pose", "run_eval_pose",
     "metric-pose figures of the service's pipeline on a synthetic city's ground scans"),
    (("model", "info"), "model.commands", "configure_info", "run_info",
     "print a network configuration and its parameter count"),
    (("model", "ensemble"), "model.commands", "configure_ensemble", "run_ensemble",
     "build an ensemble model from trained networks (projection fitted on a data set's training submaps)"),
    (("index",), "indexer.index_commands", "configure_index", "run_index",
     "cut ALS files (LAS/LAZ/COPC) into tiles and index them into a geo-tagged store"),
    (("verify",), "indexer.index_commands", "configure_verify", "run_verify",
     "check a store's files against its manifest"),
    (("catalog", "build"), "indexer.catalog_commands", "configure_build", "run_build",
     "write a catalog (STAC Collection) over shard stores"),
    (("catalog", "split"), "indexer.catalog_commands", "configure_split", "run_split",
     "cut a store into shard stores by block and write their catalog"),
    (("push",), "indexer.remote_commands", "configure_push", "run_push",
     "upload a store or catalog to object storage (s3://...)"),
    (("pull",), "indexer.remote_commands", "configure_pull", "run_pull",
     "download a store or catalog from object storage into a directory"),
    (("serve",), "service.commands", "configure_serve", "run_serve", "serve a store or a catalog over HTTP"),
    (("route",), "service.commands", "configure_route", "run_route",
     "one HTTP front for several serving nodes (routes by prior, merges answers)"),
    (("localize",), "service.commands", "configure_localize", "run_localize",
     "localize ground scans through a running service"),
    (("openapi",), "service.commands", "configure_openapi", "run_openapi",
     "write (or --check) openapi/openapi.json from the app"),
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="agloc", description="Aerial-ground LiDAR localization.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    groups: dict[str, argparse._SubParsersAction] = {}
    for words, module, configure, run, help_text in COMMANDS:
        mod = importlib.import_module(module)
        target = sub
        if len(words) == 2:
            if words[0] not in groups:
                group = sub.add_parser(words[0], help=f"{words[0]} commands")
                groups[words[0]] = group.add_subparsers(dest="subcommand", metavar="SUBCOMMAND")
                groups[words[0]].required = True
            target = groups[words[0]]
        p = target.add_parser(words[-1], help=help_text, description=help_text)
        getattr(mod, configure)(p)
        p.set_defaults(_run=(module, run), _name=" ".join(words))
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    module, run = args._run
    try:
        return int(getattr(importlib.import_module(module), run)(args) or 0)
    except InvalidPointCloud as exc:
        print(f"agloc {args._name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"agloc {args._name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
