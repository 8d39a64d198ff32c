"""`diffcapture export-mjcf`: the scenario's model as MJCF for plain MuJoCo."""

from __future__ import annotations

from diffcapture.cli.common import add_scenario_arguments, scenario_from_args
from diffcapture.errors import ScenarioError


def register(sub) -> None:
    p = sub.add_parser("export-mjcf", help="write the scenario's model as MJCF for plain MuJoCo",
                       description="Writes the model that every job simulates as an MJCF "
                                   "file that C MuJoCo opens.")
    p.add_argument("path", help="output .xml file (required)")
    p.add_argument("--force", action="store_true",
                   help="replace the file if it exists (default: refuse)")
    add_scenario_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from diffcapture.mjcf import export_mjcf
    from diffcapture.outputs import check_output_file

    scenario = scenario_from_args(args)
    check_output_file(args.path, "export-mjcf", force=args.force)
    try:
        export_mjcf(scenario, args.path)
    except ScenarioError:  # refused by name already
        raise
    except ValueError as err:  # MuJoCo's compiler refusing a value validation let through
        raise ScenarioError(f"MuJoCo cannot compile the scenario's model: {err}") from None
    print(f"wrote {args.path}")
    return 0
