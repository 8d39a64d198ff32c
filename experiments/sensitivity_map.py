"""Which gain matters most: dJ/d gain at the grid's best set, by one reverse-mode pass.

Prints and plots, for each Impedance gain and each base PD gain, the elasticity
dJ/d(log g) = g dJ/dg (the change of J for a 100 % relative change of that gain, to first
order), of the exact Eq. 15 J (no requirement penalty) at the grid's best set
(runs/grid/best.toml, else the scenario's gains). With --map N M it repeats this over an
N x M speed x rate grid of target initial states over Table 3's ranges and draws one
heatmap per gain of the elasticity, which shows where in the applicability range each gain
is the one to adjust.

    python experiments/sensitivity_map.py                      # nominal case, 60 s
    python experiments/sensitivity_map.py --map 5 6            # Table 3 grid (GPU)
    python experiments/sensitivity_map.py --duration 2         # a CPU smoke run
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from diffcapture import (Scenario, TargetInitialState, TuneOptions, Tuner, build_model,  # noqa: E402
                         load_gains, make_gains, stack_gains)

GRID_BEST = Path("runs") / "grid" / "best.toml"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="runs/sensitivity")
    p.add_argument("--duration", type=float, default=None, help="s (default 60)")
    p.add_argument("--chunk-steps", type=int, default=None,
                   help="steps per checkpointed chunk (default: the scenario's)")
    p.add_argument("--map", nargs=2, type=int, metavar=("N", "M"), default=None)
    args = p.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenario = Scenario()
    gains = load_gains(GRID_BEST, scenario) if GRID_BEST.exists() else make_gains(scenario)
    label = "grid's best set" if GRID_BEST.exists() else "scenario's gains"
    # No penalty: the gradient is that of J alone.
    options = TuneOptions(iterations=1, duration=args.duration, chunk_steps=args.chunk_steps,
                          tune_base_pd=True, penalty_weight=0.0, hold_weight=0.0)
    tuner = Tuner(build_model(scenario), options)
    names = tuner.space.names
    starts = stack_gains([gains])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    m = tuner.evaluate(starts, TargetInitialState.from_scenario(scenario))
    elasticity = tuner.space.flatten(m["grads"])[0]
    J = float(m["J"][0])
    order = np.argsort(-np.abs(elasticity))
    print(f"J = {J:.6g} at the {label}; dJ/dlog(gain), largest first:")
    for j in order:
        print(f"  {names[j]:5s} {elasticity[j]: .4g}  ({100 * elasticity[j] / J:+.2f} % of J "
              "per 100 % change)")
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.bar(names, elasticity, color=["C0" if e < 0 else "C3" for e in elasticity])
    ax.axhline(0, color="k", lw=0.8)
    ax.set_ylabel("dJ / d log(gain) (Eq. 15 J, dimensionless)")
    ax.set_title(f"Sensitivity of J (Eq. 15) to each gain at the {label}")
    fig.tight_layout()
    fig.savefig(out / "sensitivity.png", dpi=120)
    plt.close(fig)
    summary = {"gains": label, "J": J, "elasticity": dict(zip(names, map(float, elasticity))),
               "terms": m["terms"][0].tolist(), "device": jax.devices()[0].device_kind}

    if args.map:
        n, k = args.map
        speeds = np.linspace(2.5, 12.5, n)
        rates = np.linspace(0.5, 3.0, k)
        grid = np.full((n, k, len(names)), np.nan)
        for a, v in enumerate(speeds):
            for b, w in enumerate(rates):
                ic = TargetInitialState.from_speed_rate(v, w)
                grid[a, b] = tuner.space.flatten(tuner.evaluate(starts, ic)["grads"])[0]
            print(f"speed {v:.3g} cm/s done", flush=True)
        cols = 5
        rows = -(-len(names) // cols)
        fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.8 * rows), squeeze=False)
        for j, name in enumerate(names):
            ax = axes.flat[j]
            lim = np.nanmax(np.abs(grid[..., j])) or 1.0
            im = ax.imshow(grid[..., j], origin="lower", aspect="auto", cmap="coolwarm",
                           vmin=-lim, vmax=lim, extent=(rates[0], rates[-1], speeds[0], speeds[-1]))
            ax.set_title(f"dJ/dlog {name}", fontsize=9)
            ax.set_xlabel("initial rate (deg/s)")
            ax.set_ylabel("initial speed (cm/s)")
            fig.colorbar(im, ax=ax)
        for ax in list(axes.flat)[len(names):]:
            ax.axis("off")
        fig.suptitle(f"Elasticity of J (Eq. 15) over the applicability range, {label}")
        fig.tight_layout()
        fig.savefig(out / "sensitivity_map.png", dpi=110)
        plt.close(fig)
        np.savez(out / "sensitivity_map.npz", speeds_cm_s=speeds, rates_deg_s=rates,
                 elasticity=grid, names=np.array(names))
        dominant = np.array(names)[np.argmax(np.abs(grid), -1)]
        summary["dominant_gain_map"] = {"speeds_cm_s": speeds.tolist(),
                                        "rates_deg_s": rates.tolist(),
                                        "dominant": dominant.tolist()}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
