"""`diffcapture montecarlo`: the probability that a gain set captures the target under
dispersions of what is known only roughly, with its 95 % interval; several gain sets on
the same samples (common random numbers) in one batch."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from diffcapture.cli.common import (GRID_BEST, add_batch_arguments, add_scenario_arguments,
                                    check_max_batch, check_number, chunk_cache,
                                    gains_files_or_grid_best, not_judged, out_folder,
                                    run_duration, say_hold_not_judged, scenario_from_args)
from diffcapture.errors import ScenarioError

DEFAULT_OUT = "runs/montecarlo"


def register(sub) -> None:
    p = sub.add_parser(
        "montecarlo", help="success probability of gain sets under dispersions of the "
                           "target, contact, measurements and delay (Monte Carlo)",
        description="Draws N samples of a dispersion spec (TOML; default: the package's "
                    "documented example), runs every sample with every gain set in one "
                    "batch and writes summary.json (success probability with a 95 % "
                    "Wilson interval, failure rates, quantiles, paired differences), "
                    "samples.csv, worst/ (scenario files `diffcapture nominal` "
                    "reproduces), figures and a README.md.")
    p.add_argument("--spec", metavar="FILE",
                   help="dispersion spec TOML (default: the package's dispersion.toml)")
    p.add_argument("--gains", metavar="FILE", action="append", default=[],
                   help="gains TOML file (repeatable: each set runs on the same samples); "
                        f"default: {GRID_BEST} if it exists and the scenario keeps the "
                        "built-in gains, else the scenario's [impedance]/[base_pd]")
    p.add_argument("-n", "--samples", type=int, default=200, metavar="N",
                   help="number of samples (default 200)")
    p.add_argument("--seed", type=int,
                   help="override the spec's seed (default: the spec's own, recorded)")
    p.add_argument("--worst", type=int, default=5, metavar="K",
                   help="worst samples saved per gain set (default 5)")
    p.add_argument("--out", metavar="DIR", default=DEFAULT_OUT,
                   help=f"output folder (default {DEFAULT_OUT})")
    add_scenario_arguments(p)
    add_batch_arguments(p, parts=False)
    p.set_defaults(func=run)


def gains_to_run(paths: list[str], scenario):
    """(name, gain tables) of each --gains file; with none, the grid's best set where
    `implicit_grid_best` takes it (as nominal, range and tune do), else the scenario's
    own gains. Says which on stdout."""
    from diffcapture.gains_io import default_gain_tables, read_gain_tables

    paths = gains_files_or_grid_best(paths, scenario, "montecarlo")
    if not paths:
        return [("scenario", default_gain_tables(scenario))]
    stems = [Path(p).stem for p in paths]
    names = [stem if stems.count(stem) == 1 else f"{i + 1}:{stem}"
             for i, stem in enumerate(stems)]
    return [(name, read_gain_tables(path, scenario)) for name, path in zip(names, paths)]


def run(args) -> int:
    import jax

    from diffcapture.progress import ProgressBar
    from diffcapture.dispersions import default_spec_path, draw_samples, load_spec
    from diffcapture.montecarlo import run_montecarlo
    from diffcapture.plots.montecarlo import plot_histograms, plot_success_vs_parameters
    from diffcapture.reports.common import device_info, record_files
    from diffcapture.reports.montecarlo import (HISTOGRAMS, SUCCESS_VS_PARAMETERS,
                                                write_montecarlo_outputs)

    t_start = time.perf_counter()
    scenario = scenario_from_args(args, dynamics_hint=True)
    duration = run_duration(args, scenario)
    check_number("-n", args.samples, lo=1, hi=10_000_000, integer=True)
    check_number("--worst", args.worst, lo=0, hi=1000, integer=True)
    check_max_batch(args)
    if scenario.contact.law != "penalty":
        raise ScenarioError("contact.law = 'mjx' is out of range for montecarlo: allowed "
                            "'penalty' (dispersed physics need the penalty law)")
    spec = load_spec(args.spec or default_spec_path(), scenario)
    if args.seed is not None:
        spec = spec.with_seed(args.seed)
    gain_sets = gains_to_run(args.gains, scenario)
    samples = draw_samples(spec, scenario, args.samples)
    out = out_folder(args, ["summary.json", "samples.csv", "spec.toml", "README.md",
                            HISTOGRAMS, SUCCESS_VS_PARAMETERS])
    device = jax.devices()[0]
    print(f"montecarlo: {samples.n} samples x {len(gain_sets)} gain set(s), "
          f"{duration:g} s each, seed {spec.seed}, on "
          f"{device.platform} ({device.device_kind})", file=sys.stderr, flush=True)
    progress = None if args.quiet else ProgressBar("montecarlo")
    t0 = time.perf_counter()
    result = run_montecarlo(scenario, samples, gain_sets, duration=duration,
                            max_batch=args.max_batch, cache_dir=chunk_cache(args, out),
                            progress=progress, not_judged=not_judged(scenario, duration))
    say_hold_not_judged(scenario, duration)
    timings = {"run_s": time.perf_counter() - t0,
               "computed_chunks": len(result.run.computed_chunks),
               "n_chunks": result.run.layout.n_chunks}
    summary = write_montecarlo_outputs(out, result, spec, device_info(result.run.n_devices),
                                       n_worst=args.worst, timings=timings)
    record_files([out / HISTOGRAMS, out / SUCCESS_VS_PARAMETERS])
    plot_histograms(result, out / HISTOGRAMS)
    plot_success_vs_parameters(result, out / SUCCESS_VS_PARAMETERS)
    for name, s in summary["gain_sets"].items():
        p = s["success"]
        fails = ", ".join(f"{r} {100 * v['p']:.1f} %" for r, v in s["failure_rates"].items()
                          if v["k"])
        print(f"{name}: success {p['k']}/{p['n']} = {100 * p['p']:.1f} % (95 % Wilson "
              f"{100 * p['low']:.1f}-{100 * p['high']:.1f} %); failures: {fails or 'none'}")
    for d in summary["differences"]:
        print(f"{d['first']} - {d['second']}: {100 * d['difference']:+.1f} points (95 % "
              f"paired {100 * d['low']:+.1f} to {100 * d['high']:+.1f}; discordant "
              f"{d['only_first']} / {d['only_second']})")
    print(f"wall time {time.perf_counter() - t_start:.1f} s; wrote {out}/")
    return 0
