"""Sweep one scenario parameter the paper did not vary, e.g. the target's mass or the
end-effector spring stiffness, and plot how each Section 4.1 margin and J move with it.

Each value is a different model (a static part of the compiled rollout), so the values
run one after another; at each value the gain set runs on the nominal case and on the
target initial states of Table 3's layout in one batch, and the plot shows the nominal
margins and the fraction of Table 3 cells that pass.

    python experiments/parameter_sweep.py --parameter target.mass \
        --values 700,1400,2721,5400,11000 --out runs/target_mass
    python experiments/parameter_sweep.py --parameter spring.stiffness \
        --values 3e3,1e4,3e4,1e5,3e5 --gains runs/grid/best.toml

--gains takes a grid row (one set for both arms, whose gains --parameter may then sweep)
or a per-arm file such as `robust_tuning.py` writes (its gains then stay fixed, so
--parameter must name a physical parameter). Bad input ends with one line naming it.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path

import numpy as np

from diffcapture import (REQUIREMENTS, Scenario, ScenarioError, evaluate, gains_batch,
                         load_gains_row, min_margin, parse_override, run_batch,
                         scenario_from_dict, scenario_gains, scenario_with_gains,
                         table3_layout, target_states)

GAIN_SECTIONS = ("impedance.", "base_pd.")


def main() -> int:
    try:
        sweep()
    except ScenarioError as e:  # bad input: one line naming it, not a traceback
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


def fixed_per_arm_gains(path: str | None, parameter: str, base: Scenario) -> dict | None:
    """The gains file's row when it holds per-arm values (kept fixed over the sweep),
    None for a shared-arm file or none; a per-arm file with a gain as --parameter is
    refused, since the sweep could not vary that gain for both arms at once."""
    if path is None:
        return None
    row = load_gains_row(path, base, per_arm=True)
    if not any(isinstance(v, list) for v in row.values()):
        return None
    if parameter.startswith(GAIN_SECTIONS):
        raise ScenarioError(f"--parameter {parameter}: a gain cannot be swept with the "
                            f"per-arm gains file {path}; allowed a physical parameter "
                            "(for example target.mass), or a shared-arm gains file")
    return row


def sweep() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--parameter", default="target.mass", help="section.key of the scenario")
    p.add_argument("--values", default="700,1400,2721,5400,11000",
                   help="comma-separated values (TOML syntax each)")
    p.add_argument("--gains", default=None, help="gains TOML (default: the scenario's)")
    p.add_argument("--duration", type=float, default=None, help="s (default 60)")
    p.add_argument("--out", default="runs/parameter_sweep")
    args = p.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    base = Scenario()
    per_arm_row = fixed_per_arm_gains(args.gains, args.parameter, base)
    if args.gains and per_arm_row is None:
        base = scenario_with_gains(args.gains, base)
    tm = base.target_motion
    # Element 0 is the nominal case, then Table 3's 30 cells: one batch per value.
    d, sp, r = table3_layout().states()
    d = np.concatenate([[math.degrees(math.atan2(tm.vy_cm_s, tm.vx_cm_s))], d])
    sp = np.concatenate([[math.hypot(tm.vx_cm_s, tm.vy_cm_s)], sp])
    r = np.concatenate([[tm.rate_deg_s], r])
    rows = []
    for text in args.values.split(","):
        s = scenario_from_dict(parse_override(f"{args.parameter}={text.strip()}"), base)
        value = float(text)
        row = per_arm_row if per_arm_row is not None else scenario_gains(s)
        gains = gains_batch([row] * len(d), s.arms.n_arms)
        run = run_batch(s, gains, target_states(d, sp, r), duration=args.duration,
                        cache_dir=out / "chunks")
        ev = evaluate(run.result, s)
        row = {"value": value, "passed": bool(ev.passed[0]), "J": float(ev.J[0]),
               "min_margin": float(min_margin(ev)[0]),
               "table3_pass_fraction": float(ev.passed[1:].mean()),
               "diverged": bool(ev.diverged[0])}
        row.update({f"{k}_margin": float(ev.margins[k][0]) for k in REQUIREMENTS})
        rows.append(row)
        print(f"{args.parameter} = {value:g}: nominal {'pass' if row['passed'] else 'fail'}"
              f" (smallest margin {row['min_margin']:.3g}, J {row['J']:.4g}); "
              f"Table 3 cells passing {row['table3_pass_fraction']:.0%}")
    with open(out / "parameter_sweep.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    plot(rows, args.parameter, out / "parameter_sweep.png")
    print(f"wrote {out}/parameter_sweep.csv and {out}/parameter_sweep.png")


def plot(rows, parameter: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter

    x = np.array([r["value"] for r in rows])
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2), constrained_layout=True)
    for k in REQUIREMENTS:
        ax1.plot(x, [r[f"{k}_margin"] for r in rows], "o-", label=k)
    ax1.axhline(0.0, color="k", lw=1, ls="--", label="threshold (margin 0)")
    ax1.set_xscale("log")
    ax1.set_xlabel(f"{parameter} (scenario units)")
    ax1.xaxis.set_minor_formatter(NullFormatter())
    ax1.set_ylabel("requirement margin, nominal case (fraction of threshold)")
    ax1.set_yscale("symlog", linthresh=1.0)
    ax1.legend(fontsize=8)
    ax2.plot(x, [100 * r["table3_pass_fraction"] for r in rows], "s-", color="C5")
    ax2.set_xscale("log")
    ax2.set_xlabel(f"{parameter} (scenario units)")
    ax2.xaxis.set_minor_formatter(NullFormatter())
    ax2.set_ylabel("Table 3 cells that pass (%)")
    ax2.set_ylim(-5, 105)
    fig.suptitle(f"Sensitivity to {parameter} (Section 4.1 requirements, cf. Tables 2-3)")
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
