"""The `diffcapture` command: one subcommand per job, each defined beside its job.

Every job module exposes `register(subparsers)`, which adds its subcommand and sets
`func(args) -> int` on the parsed arguments.
"""

from __future__ import annotations

import argparse
import sys

from diffcapture.scenario import ScenarioError


def _register_export(sub) -> None:
    p = sub.add_parser("export-mjcf", help="write the scenario's model as MJCF for plain MuJoCo")
    p.add_argument("path", help="output .xml file")
    add_scenario_arguments(p)

    def run(args) -> int:
        from diffcapture.mjcf import export_mjcf

        export_mjcf(scenario_from_args(args), args.path)
        print(f"wrote {args.path}")
        return 0

    p.set_defaults(func=run)


def _register_scenario(sub) -> None:
    p = sub.add_parser("scenario", help="print (or write) the effective scenario as TOML")
    p.add_argument("--write", metavar="FILE", help="write it to FILE instead of stdout")
    add_scenario_arguments(p)

    def run(args) -> int:
        from diffcapture.scenario import scenario_to_toml

        text = scenario_to_toml(scenario_from_args(args))
        if args.write:
            with open(args.write, "w") as fh:
                fh.write(text)
            print(f"wrote {args.write}")
        else:
            print(text)
        return 0

    p.set_defaults(func=run)


def add_scenario_arguments(p: argparse.ArgumentParser) -> None:
    """--scenario FILE and --set section.key=value, shared by every job."""
    p.add_argument("--scenario", metavar="FILE", help="scenario TOML file")
    p.add_argument("--set", metavar="SECTION.KEY=VALUE", action="append", default=[],
                   dest="overrides", help="override one scenario value (repeatable)")


def scenario_from_args(args):
    from diffcapture.scenario import Scenario, load_scenario, parse_override, scenario_from_dict

    s = load_scenario(args.scenario) if getattr(args, "scenario", None) else Scenario()
    for text in getattr(args, "overrides", []):
        s = scenario_from_dict(parse_override(text), s)
    return s


def _job_registrars():
    """Each job's register(); imported here so that `diffcapture --help` lists them."""
    registrars = [_register_export, _register_scenario]
    from diffcapture import sweep_cli; registrars.append(sweep_cli.register)  # grid, range
    from diffcapture import tune; registrars.append(tune.register)  # tune
    from diffcapture import nominal; registrars.append(nominal.register)  # nominal
    return registrars


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="diffcapture",
        description="Impedance+PD capture of a tumbling target: simulate, evaluate, tune.")
    sub = parser.add_subparsers(dest="command", required=True)
    for register in _job_registrars():
        register(sub)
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
