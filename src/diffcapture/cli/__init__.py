"""The `diffcapture` command: one module a subcommand, the only place argparse lives.

Building the parser imports nothing heavy: each command module imports JAX, MJX and the
library only inside the function that runs it, so `--help` is instant.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from diffcapture.errors import ScenarioError

# Subcommand modules of this package, in the order `--help` lists them.
COMMANDS = ("nominal", "grid", "range", "tune", "calibrate", "scenario", "export_mjcf")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="diffcapture",
        description="Impedance+PD capture of a tumbling target: simulate, evaluate, tune.")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMANDS:
        importlib.import_module(f"diffcapture.cli.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ScenarioError as err:
        print(f"diffcapture: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
