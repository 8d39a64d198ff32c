"""`diffcapture range`: where a gain set meets the Section 4.1 requirements over the
target's initial speed and rate: Table 3's layout by default, finer maps and velocity
directions on request, as Markdown, CSV and heatmaps."""

from __future__ import annotations

from pathlib import Path

from diffcapture.cli.common import (DEFAULT_GRID_DIR, DEFAULT_RANGE_DIR, MAX_BATCH_LIMIT,
                                    add_batch_arguments, add_scenario_arguments,
                                    check_max_batch, check_number, chunk_cache,
                                    duration_words, gains_files_or_grid_best, not_judged,
                                    out_folder, progress_bar, run_duration, run_in_parts,
                                    say_hold_not_judged, scenario_from_args)

RANGE_FILES = ("table3.csv", "table3.md", "table3_summary.json")
MAP_FILES = ("map.csv", "map.md", "map_summary.json", "map_verdict.png", "map_margin.png")


def register(sub) -> None:
    r = sub.add_parser(
        "range", help="applicability range of a gain set over the target's initial state",
        description="Runs Table 3's layout (target speed 2.5-12.5 cm/s x spin rate 0.5-3 "
                    "deg/s, head-on) with the best gain set of `diffcapture grid` (or "
                    "--gains) and writes table3.md, table3.csv, table3_summary.json and "
                    "README.md; --fine N M adds a finer map (map.csv, heatmaps).")
    r.add_argument("--out", metavar="DIR", default=str(DEFAULT_RANGE_DIR),
                   help=f"output folder (default {DEFAULT_RANGE_DIR})")
    r.add_argument("--gains", metavar="FILE", action="append", default=[],
                   help="gains TOML ([impedance], [base_pd]); repeat to compare sets "
                        f"(default: {DEFAULT_GRID_DIR / 'best.toml'} if it exists and the "
                        "scenario keeps the built-in gains, else the scenario's gains)")
    r.add_argument("--fine", nargs=2, type=int, metavar=("N", "M"),
                   help="also a map of N speeds x M rates over Table 3's ranges, 2.5-12.5 "
                        "cm/s and 0.5-3 deg/s (default: Table 3's cells only)")
    r.add_argument("--directions", type=int, default=1, metavar="K",
                   help="velocity directions in the fine map, spread over 180 +- "
                        "--direction-span deg (default 1: head-on)")
    r.add_argument("--direction-span", type=float, default=45.0, metavar="DEG",
                   help="half-width of the direction range, deg (default 45)")
    add_scenario_arguments(r)
    add_batch_arguments(r)
    r.set_defaults(func=run)


def _gain_sets(args, scenario):
    from diffcapture.gains_io import load_gains_row, scenario_gains

    paths = gains_files_or_grid_best(args.gains, scenario, "range")
    if not paths:
        return [("scenario", scenario_gains(scenario))]
    sets, seen = [], set()
    for p in paths:
        label = Path(p).stem
        while label in seen:
            label += "'"
        seen.add(label)
        sets.append((label, load_gains_row(p, scenario, per_arm=True)))
    return sets


def run(args) -> int:
    import jax

    from diffcapture.batch import estimate_seconds
    from diffcapture.conditions import fine_layout, table3_layout
    from diffcapture.plots.maps import plot_maps
    from diffcapture.reports.common import record_files
    from diffcapture.reports.sweeps import write_applicability_outputs
    from diffcapture.sweep import run_applicability

    from diffcapture.evaluation import without_judging

    scenario = scenario_from_args(args, dynamics_hint=True)
    sets = _gain_sets(args, scenario)
    duration = run_duration(args, scenario)
    check_max_batch(args)
    if args.fine:
        for name, v in zip(("--fine N", "--fine M"), args.fine):
            check_number(name, v, lo=1, hi=10_000, integer=True)
        check_number("--directions", args.directions, lo=1, hi=10_000, integer=True)
        check_number("--direction-span", args.direction_span, lo=0, hi=180)
        cells = args.fine[0] * args.fine[1] * args.directions * len(sets)
        check_number("--fine N x M x --directions x gain sets", cells, hi=MAX_BATCH_LIMIT,
                     integer=True)
    out = out_folder(args, RANGE_FILES + (MAP_FILES if args.fine else ()))
    cache = chunk_cache(args, out)
    unjudged = not_judged(scenario, duration)
    res = run_in_parts(args, lambda part: run_applicability(
        sets, scenario, table3_layout(), duration=duration, max_batch=args.max_batch,
        cache_dir=cache, progress=progress_bar(args, "table 3"), part=part))
    if res is None:
        return 0
    if unjudged:
        res.evaluation = without_judging(res.evaluation, unjudged)
    say_hold_not_judged(scenario, duration)
    summary = write_applicability_outputs(res, scenario, out, stem="table3")
    for label, n in summary["n_passed"].items():
        print(f"{label}: {n} of {summary['n_states']} Table 3 cells pass (the impulse bound "
              f"allows {summary['n_feasible']} for any gains)")
    print("wrote " + ", ".join(str(out / name) for name in RANGE_FILES))
    if args.fine:
        layout = fine_layout(args.fine[0], args.fine[1], args.directions, args.direction_span)
        n = len(layout) * len(sets)
        if jax.default_backend() == "cpu":
            print(f"timing a short probe to estimate the {n}-rollout map on this CPU ...")
            est = estimate_seconds(scenario, n, duration, args.max_batch)
            print(f"estimated {duration_words(est)} for {n} rollouts of {duration:g} s "
                  "(plus compilation); interrupt at any time and run the same command "
                  "again to resume")
        fine = run_in_parts(args, lambda part: run_applicability(
            sets, scenario, layout, duration=duration, max_batch=args.max_batch,
            cache_dir=cache, progress=progress_bar(args, "map"), part=part))
        if fine is None:
            return 0
        if unjudged:
            fine.evaluation = without_judging(fine.evaluation, unjudged)
        write_applicability_outputs(fine, scenario, out, stem="map")
        record_files(out / name for name in MAP_FILES)
        written = plot_maps(fine, out, scenario)
        tables = [out / name for name in MAP_FILES if name.endswith((".csv", ".md", ".json"))]
        print("wrote " + ", ".join(str(p) for p in [*tables, *written]))
    return 0
