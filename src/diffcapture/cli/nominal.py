"""`diffcapture nominal`: the nominal capture of Section 4 with one gain set, and its
outputs (Figs. 5-10, an animation, summary.json, trajectory.npz, verdict.txt: the table
also printed on stdout).

The gain set is the scenario's `[impedance]` / `[base_pd]` (the Table 2 row 1:50:0.05
unless the scenario sets others), a gains TOML file (`--gains`, the format the grid and
tune jobs write as best.toml; the grid's own when it exists and the scenario keeps the
built-in gains) and `--gain name=value` overrides, in that order.
"""

from __future__ import annotations

import sys
import time
from dataclasses import replace

from diffcapture.cli.common import (add_safety_arguments, add_scenario_arguments,
                                    implicit_grid_best, not_judged, out_folder,
                                    run_duration, scenario_from_args)
from diffcapture.errors import ScenarioError

# Fewest logged samples the figures of a run need (a line needs two points).
MIN_LOGGED_SAMPLES = 2

DEFAULT_OUT = "runs/nominal"


def _progress_printer(duration: float):
    """The rollout's progress(done_steps, total_steps) as a bar in simulated seconds."""
    from diffcapture.progress import ProgressBar

    bar = ProgressBar("nominal", unit="s simulated", chunked=False)

    def progress(done: int, total: int) -> None:
        bar(duration * done / total, duration)

    progress.bar = bar
    return progress


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "nominal", help="run the nominal capture (Section 4) and write Figs. 5-10, an "
                        "animation, summary.json and trajectory.npz",
        description="Runs the nominal capture of Section 4 with one gain set and writes "
                    "Figs. 5-10 (PNG), actuator and plate-spring figures, capture.gif, "
                    "summary.json, trajectory.npz, gains.toml, verdict.txt and README.md. Runs on the CPU in JAX's default float type (float32; "
                    "set JAX_ENABLE_X64=1 for float64).")
    p.add_argument("--out", default=DEFAULT_OUT, metavar="DIR",
                   help=f"output folder (default {DEFAULT_OUT})")
    add_scenario_arguments(p)
    p.add_argument("--gains", metavar="FILE",
                   help="gains TOML file: [impedance] m_T c_T k_T m_R c_R k_R (a number or "
                        "one per arm), optional [base_pd] kp_T kp_R kd_T kd_R (e.g. a grid "
                        "or tune best.toml); default runs/grid/best.toml when `diffcapture grid` has "
                        "written it and the scenario keeps the built-in gains, else the "
                        "scenario's [impedance]/[base_pd]")
    p.add_argument("--gain", metavar="NAME=VALUE", action="append", default=[],
                   dest="gain_overrides",
                   help="override one gain in SI units (m_T kg, c_T N s/m, k_T N/m, m_R kg m^2, "
                        "c_R N m s/rad, k_R N m/rad), e.g. m_T=20 or c_T=[500,600] for one "
                        "value per arm (repeatable; default: none)")
    p.add_argument("--duration", type=float, metavar="SECONDS",
                   help="simulated time, s (default simulation.duration, 60 s)")
    p.add_argument("--contact", choices=("penalty", "mjx"),
                   help="contact law: penalty (k d^1.5, computed in JAX) or mjx (MuJoCo's soft "
                        "contact) (default contact.law, penalty)")
    p.add_argument("--platform", choices=("cpu", "default"), default="cpu",
                   help="where to run: cpu (default) or JAX's default device (a GPU if any)")
    add_safety_arguments(p)
    p.set_defaults(func=run)


def gain_tables(args, scenario) -> dict:
    """The run's gain tables: the scenario's, or --gains (or the grid's best set, see
    implicit_grid_best), then each --gain override."""
    from diffcapture.gains_io import (default_gain_tables, merge_gain_tables,
                                      parse_gain_override, read_gain_tables)

    gains_path = args.gains
    if gains_path is None and (grid_best := implicit_grid_best(scenario, "nominal")):
        gains_path = str(grid_best)
        print(f"nominal: gains from {gains_path} (the grid's best set)", file=sys.stderr)
    try:
        tables = (read_gain_tables(gains_path, scenario) if gains_path
                  else default_gain_tables(scenario))
    except ScenarioError as e:
        raise ScenarioError(f"--gains: {e}") from None
    for text in args.gain_overrides:
        tables = merge_gain_tables(tables, parse_gain_override(text), scenario,
                                   f"--gain {text}")
    return tables


def run(args) -> int:
    import jax

    from diffcapture.nominal import requirement_rows, run_nominal
    from diffcapture.evaluation import without_judging
    from diffcapture.reports.nominal import format_table, output_names, write_outputs

    t_start = time.perf_counter()
    s = scenario_from_args(args, dynamics_hint=True)
    if args.contact is not None:
        s = s.replace(contact=replace(s.contact, law=args.contact))
    tables = gain_tables(args, s)
    duration = run_duration(args, s)
    s = s.replace(simulation=replace(s.simulation, duration=duration))
    samples = s.n_steps // s.simulation.log_every
    if samples < MIN_LOGGED_SAMPLES:
        raise ScenarioError(
            f"simulation.log_every = {s.simulation.log_every} leaves {samples} logged "
            f"sample(s) in {s.n_steps} steps ({duration:g} s): allowed at most "
            f"{max(s.n_steps // MIN_LOGGED_SAMPLES, 1)} steps for the figures' "
            f"{MIN_LOGGED_SAMPLES} samples, or a longer --duration")
    out_folder(args, output_names())
    device = jax.devices("cpu")[0] if args.platform == "cpu" else jax.devices()[0]
    print(f"nominal: {s.simulation.duration:g} s on {device.platform} "
          f"({device.device_kind})", file=sys.stderr, flush=True)
    progress = _progress_printer(s.simulation.duration)
    progress.bar.compiling("the logged rollout", device.platform, job="nominal")
    bundle, result, ev, timings = run_nominal(s, tables, device=device, progress=progress)
    if unjudged := not_judged(s, duration):
        ev = without_judging(ev, unjudged)
    from pathlib import Path

    from diffcapture.outputs import remove_written_tree

    created = not Path(args.out).exists()
    try:
        summary = write_outputs(args.out, bundle, result, ev, tables, device, timings)
    except BaseException:
        if created:  # leave no half-written folder behind
            remove_written_tree(args.out)
        raise
    print(format_table(requirement_rows(result, ev, s), ev))
    print(f"wall time {time.perf_counter() - t_start:.1f} s (simulation "
          f"{timings['simulate_s']:.1f} s incl. compile, outputs {timings['outputs_s']:.1f} s), "
          f"{summary['dtype']} on {device.platform}; wrote {args.out}/")
    return 0
