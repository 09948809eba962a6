"""``agloc`` — the command line.

Each sub-command lives beside the code it drives, in a module that exposes ``configure(parser)`` (adds
its arguments; must import nothing heavy) and ``run(args) -> int`` (does the work; heavy imports go
inside). This file only lists them, so ``agloc --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from model.errors import InvalidPointCloud

# name -> (module, one-line help). Order is the order in ``agloc --help``.
COMMANDS: dict[str, tuple[str, str]] = {}


def _register(name: str, module: str, help_text: str) -> None:
    COMMANDS[name] = (module, help_text)


_register("synth", "indexer.synth.commands", "generate a synthetic city (ALS LAZ tiles, ground scans, poses)")
_register("dataset", "indexer.dataset_commands", "build a CS-Campus3D-layout training/eval data set from a synthetic city")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="agloc", description="Aerial-ground LiDAR localization.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        mod = importlib.import_module(module)
        mod.configure(p)
        p.set_defaults(_module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    mod = importlib.import_module(args._module)
    try:
        return int(mod.run(args) or 0)
    except InvalidPointCloud as exc:
        print(f"agloc {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"agloc {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
