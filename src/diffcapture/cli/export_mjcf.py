"""`diffcapture export-mjcf`: the scenario's model as MJCF for plain MuJoCo."""

from __future__ import annotations

from diffcapture.cli.common import add_scenario_arguments, scenario_from_args


def register(sub) -> None:
    p = sub.add_parser("export-mjcf", help="write the scenario's model as MJCF for plain MuJoCo",
                       description="Writes the model that every job simulates as an MJCF "
                                   "file that C MuJoCo opens.")
    p.add_argument("path", help="output .xml file (required)")
    add_scenario_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from diffcapture.mjcf import export_mjcf

    export_mjcf(scenario_from_args(args), args.path)
    print(f"wrote {args.path}")
    return 0
