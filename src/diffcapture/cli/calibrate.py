"""`diffcapture calibrate`: a seeded design of the paper's open modelling choices, each
combination run on Table 2, the nominal case and the worst case in one batch, scored
against the paper; writes the table, the sensitivity, the Pareto front and figures."""

from __future__ import annotations

from pathlib import Path

from diffcapture.cli.common import (add_batch_arguments, add_scenario_arguments,
                                    check_max_batch, check_number, chunk_cache, out_folder,
                                    not_judged, progress_bar, run_duration,
                                    run_in_parts, say_hold_not_judged,
                                    scenario_from_args)

DEFAULT_OUT = Path("runs") / "calibrate"


def register(sub) -> None:
    g = sub.add_parser(
        "calibrate", help="sample the open modelling choices and score each against the paper",
        description="Samples N combinations of the open modelling choices (arm pose, plate "
                    "friction, contact law, exchange hold and delay, base PD bandwidth and "
                    "damping ratio; ranges in docs/calibration.md) as a Latin hypercube, "
                    "runs Table 2's 35 sets, the nominal case and the worst case (12.5 cm/s, "
                    "3 deg/s) for each in one batch, and writes calibration.csv / .md, "
                    "sensitivity.csv, summary.json, chosen.toml and figures. Resumable: "
                    "finished chunks under DIR/chunks are reused.")
    g.add_argument("--n", type=int, default=500, metavar="N",
                   help="number of combinations (default 500; >= 5000 on a GPU)")
    g.add_argument("--seed", type=int, default=0, help="design seed (default 0)")
    g.add_argument("--out", metavar="DIR", default=str(DEFAULT_OUT),
                   help=f"output folder (default {DEFAULT_OUT})")
    g.add_argument("--narrative-only", action="store_true",
                   help="only the nominal and worst cases (no Table 2): a cheap screen "
                        "(default: Table 2 as well)")
    g.add_argument("--no-figures", action="store_true", help="write no figures (default: write them)")
    add_scenario_arguments(g)
    add_batch_arguments(g)
    g.set_defaults(func=run)


def run(args) -> int:
    check_number("--n", args.n, lo=1, hi=10_000_000, integer=True)
    check_number("--seed", args.seed, lo=0, hi=2**63 - 1, integer=True)
    check_max_batch(args)
    from diffcapture.calibration import run_calibration, sample_design
    from diffcapture.plots.calibration import FIGURES
    from diffcapture.reports.calibration import OUTPUT_FILES, write_calibration_outputs

    scenario = scenario_from_args(args, dynamics_hint=True)
    duration = run_duration(args, scenario)
    out = out_folder(args, list(OUTPUT_FILES) + ([] if args.no_figures else list(FIGURES)))
    unjudged = not_judged(scenario, duration)
    say_hold_not_judged(scenario, duration)
    design = sample_design(args.n, args.seed)
    cache = chunk_cache(args, out)
    res = run_in_parts(args, lambda part: run_calibration(
        scenario, design, duration=duration, max_batch=args.max_batch,
        cache_dir=cache, progress=progress_bar(args, "calibrate"), part=part,
        table2=not args.narrative_only, not_judged=unjudged))
    if res is None:
        return 0
    summary = write_calibration_outputs(res, scenario, out)
    if not args.no_figures:
        from diffcapture.plots.calibration import plot_calibration
        from diffcapture.reports.common import record_files

        record_files([out / name for name in FIGURES])
        plot_calibration(res, out)
    c = summary["chosen"]
    print(f"{summary['combinations']} combinations x {summary['elements'] // summary['combinations']}"
          f" elements, {summary['computed_chunks']} chunks computed; best Table 2 agreement "
          f"{summary['best_agreement']} of {summary['table2_sets']}; "
          f"{summary['meets_targets']} meet every target")
    print(f"chosen combination {c['combination']}: agreement {c['table2_agree']}, "
          f"narrative error {c['narrative_error']:.3g}, worst case "
          f"{'as' if c['worst_case_ok'] else 'not as'} in the paper -> {out / 'chosen.toml'}")
    print(f"wrote {out / 'calibration.csv'}, {out / 'calibration.md'}, "
          f"{out / 'sensitivity.csv'}, {out / 'summary.json'}")
    return 0
