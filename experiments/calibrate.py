"""Calibrate the paper's open modelling choices: a Latin hypercube of arm pose, plate
friction, contact law, exchange hold and delay and base PD bandwidth and damping ratio,
each combination run on Table 2's 35 sets, the nominal case and the worst case in one
batch, scored against the paper, with its sensitivity, Pareto front and chosen point.

    python experiments/calibrate.py --n 5000 --out runs/calibrate          # a GPU
    python experiments/calibrate.py --n 4 --duration 0.5 --out runs/cal-smoke  # a CPU

The same as `diffcapture calibrate`, written against the Python API. Resumable: the
finished chunks under OUT/chunks are reused by a rerun with the same arguments.
"""

from __future__ import annotations

import argparse

from diffcapture import (ProgressBar, Scenario, apply_overrides, plot_calibration,
                         run_calibration, sample_design, write_calibration_outputs)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=500)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/calibrate")
    p.add_argument("--duration", type=float, default=None, help="s (default 60)")
    p.add_argument("--max-batch", type=int, default=None)
    p.add_argument("--set", action="append", default=[], dest="overrides",
                   metavar="SECTION.KEY=VALUE")
    args = p.parse_args()
    scenario = apply_overrides(Scenario(), args.overrides)
    res = run_calibration(scenario, sample_design(args.n, args.seed), duration=args.duration,
                          max_batch=args.max_batch, cache_dir=f"{args.out}/chunks",
                          progress=ProgressBar("calibrate"))
    summary = write_calibration_outputs(res, scenario, args.out)
    plot_calibration(res, args.out)
    c = summary["chosen"]
    print(f"best agreement {summary['best_agreement']} of 35; chosen combination "
          f"{c['combination']} (agreement {c['table2_agree']}, narrative error "
          f"{c['narrative_error']:.3g}); {summary['meets_targets']} meet every target; "
          f"device {summary['device']['device_kind']}")


if __name__ == "__main__":
    main()
