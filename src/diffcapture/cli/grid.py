"""`diffcapture grid`: a gain grid (Table 2 by default) on the nominal case, in one batch,
and its best set."""

from __future__ import annotations


from diffcapture.cli.common import (DEFAULT_GRID_DIR, add_batch_arguments,
                                    add_scenario_arguments, check_max_batch, chunk_cache,
                                    out_folder, progress_bar, run_duration, run_in_parts,
                                    not_judged, say_hold_not_judged,
                                    scenario_from_args)

GRID_FILES = ("grid.csv", "grid.md", "best.toml", "summary.json")


def register(sub) -> None:
    g = sub.add_parser(
        "grid", help="run a gain grid (default: the paper's Table 2) and pick the best set",
        description="Runs every gain set of a grid on the scenario's nominal target motion "
                    "in one batch; writes grid.csv, grid.md, best.toml, summary.json and "
                    "README.md.")
    g.add_argument("--out", metavar="DIR", default=str(DEFAULT_GRID_DIR),
                   help=f"output folder (default {DEFAULT_GRID_DIR})")
    g.add_argument("--grid", metavar="FILE",
                   help="a .csv of gain sets or a .toml Cartesian product (default: Table 2)")
    add_scenario_arguments(g)
    add_batch_arguments(g)
    g.set_defaults(func=run)


def run(args) -> int:
    from diffcapture.evaluation import without_judging
    from diffcapture.grids import load_grid, table2_grid
    from diffcapture.reports.sweeps import write_grid_outputs
    from diffcapture.sweep import run_grid

    scenario = scenario_from_args(args, dynamics_hint=True)
    grid = load_grid(args.grid, scenario) if args.grid else table2_grid(scenario)
    duration = run_duration(args, scenario)
    check_max_batch(args)
    out = out_folder(args, GRID_FILES)
    cache = chunk_cache(args, out)
    res = run_in_parts(args, lambda part: run_grid(
        grid, scenario, duration=duration, max_batch=args.max_batch, cache_dir=cache,
        progress=progress_bar(args, "grid"), part=part))
    if res is None:
        return 0
    if unjudged := not_judged(scenario, duration):
        res.evaluation = without_judging(res.evaluation, unjudged)
    say_hold_not_judged(scenario, duration)
    summary = write_grid_outputs(res, scenario, out)
    print(f"{summary['n_passed']} of {summary['n_sets']} gain sets met every requirement "
          f"({summary['n_diverged']} diverged); {res.wall_s:.1f} s wall")
    agree = summary["agreement"]
    if agree and summary["agreement_caveat"]:
        print(f"agreement with the paper's Table 2: {summary['agreement_caveat']}")
    elif agree:
        print(f"agreement with the paper's Table 2: {agree['agree']} of {agree['of']}")
    if summary["best"]:
        print(f"best set: {summary['best']['set']} (J = {summary['best']['J']:.4g}) "
              f"-> {out / 'best.toml'}")
    else:
        print("no set met every requirement: no best.toml written"
              + (f" (an earlier {out / 'best.toml'} is kept)" if (out / "best.toml").exists()
                 else ""))
    print(f"wrote {out / 'grid.csv'}, {out / 'grid.md'}, {out / 'summary.json'}")
    return 0
