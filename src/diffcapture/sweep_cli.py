"""The `diffcapture grid` and `diffcapture range` subcommands (front end of sweep.py).

`grid` runs a gain grid (Table 2 by default) on the nominal case and writes the best set;
`range` maps where a gain set meets the Section 4.1 requirements over the target's
initial speed and rate: Table 3's layout by default, finer maps and velocity directions
on request, as Markdown, CSV and heatmaps.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def _add_batch_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, metavar="S",
                   help="simulated seconds per rollout (default: the scenario's, 60 s)")
    p.add_argument("--max-batch", type=int, metavar="N",
                   help="most rollouts in one chunk (default: 64 on a CPU, 8192 on a GPU)")
    p.add_argument("--no-resume", action="store_true",
                   help="ignore finished chunks of an earlier run and recompute them")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--part", metavar="I/N",
                   help="compute only chunks c with c %% N == I, for N hosts or jobs sharing "
                        "--out; 'auto' takes I and N from jax.distributed (docs/scaling.md)")


def _part(args):
    """(index, count) from --part, starting jax.distributed for 'auto'."""
    if not args.part:
        return None
    from diffcapture.sweep import GridError

    if args.part == "auto":
        import jax

        if not getattr(args, "_distributed", False):  # once per process
            jax.distributed.initialize()
            args._distributed = True
        return jax.process_index(), jax.process_count()
    try:
        i, n = (int(v) for v in args.part.split("/"))
    except ValueError:
        raise GridError(f"--part {args.part!r}: expected I/N, e.g. 0/4, or auto") from None
    if not (n >= 1 and 0 <= i < n):
        raise GridError(f"--part {args.part}: allowed 0 <= I < N")
    return i, n


def _sweep_parts(args, job):
    """Runs job(part); a part that finishes before the others waits for them under
    jax.distributed (process 0 then merges) or says how to merge later."""
    from diffcapture.sweep import IncompleteSweep

    part = _part(args)
    try:
        return job(part)
    except IncompleteSweep as err:
        if args.part != "auto":
            print(f"part {part[0]}/{part[1]} done: {err}")
            return None
    from jax.experimental import multihost_utils

    multihost_utils.sync_global_devices("diffcapture sweep parts")
    if part[0] != 0:
        print(f"part {part[0]}/{part[1]} done; process 0 writes the results")
        return None
    return job(None)


def register(sub) -> None:
    from diffcapture.cli import add_scenario_arguments
    from diffcapture.sweep import DEFAULT_GRID_DIR, DEFAULT_RANGE_DIR

    g = sub.add_parser(
        "grid", help="run a gain grid (default: the paper's Table 2) and pick the best set",
        description="Runs every gain set of a grid on the scenario's nominal target motion "
                    "in one batch; writes grid.csv, grid.md, best.toml and summary.json.")
    g.add_argument("--out", metavar="DIR", default=str(DEFAULT_GRID_DIR),
                   help=f"output folder (default {DEFAULT_GRID_DIR})")
    g.add_argument("--grid", metavar="FILE",
                   help="a .csv of gain sets or a .toml Cartesian product (default: Table 2)")
    add_scenario_arguments(g)
    _add_batch_arguments(g)
    g.set_defaults(func=run_grid_command)

    r = sub.add_parser(
        "range", help="applicability range of a gain set over the target's initial state",
        description="Table 3's layout (speed 2.5-12.5 cm/s x rate 0.5-3 deg/s) with the "
                    "best gain set of `diffcapture grid`; --fine N M for a finer map.")
    r.add_argument("--out", metavar="DIR", default=str(DEFAULT_RANGE_DIR),
                   help=f"output folder (default {DEFAULT_RANGE_DIR})")
    r.add_argument("--gains", metavar="FILE", action="append", default=[],
                   help="gains TOML ([impedance], [base_pd]); repeat to compare sets "
                        f"(default: {DEFAULT_GRID_DIR / 'best.toml'} if it exists, else the "
                        "scenario's gains)")
    r.add_argument("--fine", nargs=2, type=int, metavar=("N", "M"),
                   help="also a map of N speeds x M rates over Table 3's ranges")
    r.add_argument("--directions", type=int, default=1, metavar="K",
                   help="velocity directions in the fine map, spread over 180 +- "
                        "--direction-span deg (default 1: head-on)")
    r.add_argument("--direction-span", type=float, default=45.0, metavar="DEG",
                   help="half-width of the direction range (default 45)")
    add_scenario_arguments(r)
    _add_batch_arguments(r)
    r.set_defaults(func=run_range_command)


def _progress(args, label):
    if args.quiet:
        return None
    from diffcapture.sweep import ProgressBar

    return ProgressBar(label)


def _cache_dir(args, out: Path):
    chunks = out / "chunks"
    if args.no_resume and chunks.exists():
        import shutil

        shutil.rmtree(chunks)
    return chunks


def run_grid_command(args) -> int:
    from diffcapture.cli import scenario_from_args
    from diffcapture.sweep import load_grid, run_grid, table2_grid, write_grid_outputs

    scenario = scenario_from_args(args)
    grid = load_grid(args.grid, scenario) if args.grid else table2_grid(scenario)
    out = Path(args.out)
    cache = _cache_dir(args, out)
    res = _sweep_parts(args, lambda part: run_grid(
        grid, scenario, duration=args.duration, max_batch=args.max_batch, cache_dir=cache,
        progress=_progress(args, "grid"), part=part))
    if res is None:
        return 0
    summary = write_grid_outputs(res, scenario, out)
    print(f"{summary['n_passed']} of {summary['n_sets']} gain sets met every requirement "
          f"({summary['n_diverged']} diverged); {res.wall_s:.1f} s wall")
    agree = summary["agreement"]
    if agree:
        print(f"agreement with the paper's Table 2: {agree['agree']} of {agree['of']}")
    if summary["best"]:
        print(f"best set: {summary['best']['set']} (J = {summary['best']['J']:.4g}) "
              f"-> {out / 'best.toml'}")
    else:
        print("no set met every requirement: no best.toml written")
    print(f"wrote {out / 'grid.csv'}, {out / 'grid.md'}, {out / 'summary.json'}")
    return 0


def _gain_sets(args, scenario):
    from diffcapture.sweep import DEFAULT_GRID_DIR, load_gains_file, scenario_gains

    paths = list(args.gains)
    if not paths and (DEFAULT_GRID_DIR / "best.toml").exists():
        paths = [str(DEFAULT_GRID_DIR / "best.toml")]
        print(f"gains: {paths[0]} (the grid's best set)")
    if not paths:
        print("gains: the scenario's [impedance] and [base_pd] values (no best.toml found)")
        return [("scenario", scenario_gains(scenario))]
    sets, seen = [], set()
    for p in paths:
        label = Path(p).stem
        while label in seen:
            label += "'"
        seen.add(label)
        sets.append((label, scenario_gains(load_gains_file(p, scenario))))
    return sets


def run_range_command(args) -> int:
    import jax

    from diffcapture.cli import scenario_from_args
    from diffcapture.sweep import (estimate_seconds, fine_layout, run_applicability,
                                   table3_layout, write_applicability_outputs)

    scenario = scenario_from_args(args)
    sets = _gain_sets(args, scenario)
    out = Path(args.out)
    cache = _cache_dir(args, out)
    duration = args.duration or scenario.simulation.duration
    res = _sweep_parts(args, lambda part: run_applicability(
        sets, scenario, table3_layout(), duration=duration, max_batch=args.max_batch,
        cache_dir=cache, progress=_progress(args, "table 3"), part=part))
    if res is None:
        return 0
    summary = write_applicability_outputs(res, scenario, out, stem="table3")
    for label, n in summary["n_passed"].items():
        print(f"{label}: {n} of {summary['n_states']} Table 3 cells pass")
    print(f"wrote {out / 'table3.md'}, {out / 'table3.csv'}")
    if args.fine:
        layout = fine_layout(args.fine[0], args.fine[1], args.directions, args.direction_span)
        n = len(layout) * len(sets)
        if jax.default_backend() == "cpu":
            print(f"timing a short probe to estimate the {n}-rollout map on this CPU ...")
            est = estimate_seconds(scenario, n, duration, args.max_batch)
            print(f"estimated {_duration_words(est)} for {n} rollouts of {duration:g} s "
                  "(plus compilation); interrupt at any time and run the same command "
                  "again to resume")
        fine = _sweep_parts(args, lambda part: run_applicability(
            sets, scenario, layout, duration=duration, max_batch=args.max_batch,
            cache_dir=cache, progress=_progress(args, "map"), part=part))
        if fine is None:
            return 0
        write_applicability_outputs(fine, scenario, out, stem="map")
        written = plot_maps(fine, scenario, out)
        print("wrote " + ", ".join(str(p) for p in [out / "map.csv", *written]))
    return 0


def _duration_words(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def plot_maps(res, scenario, out: Path) -> list[Path]:
    """Heatmaps of the verdict and of the smallest requirement margin, one panel per gain
    set (rows) and velocity direction (columns); margin 0 (the threshold) drawn as a
    contour."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap, TwoSlopeNorm

    from diffcapture.sweep import min_margin

    lay = res.layout
    passed = res.cube(res.evaluation.passed).astype(float)
    margin = res.cube(min_margin(res.evaluation))
    speeds, rates = np.asarray(lay.speeds_cm_s), np.asarray(lay.rates_deg_s)
    extent = [_edges(rates)[0], _edges(rates)[1], _edges(speeds)[0], _edges(speeds)[1]]
    paths = []
    finite = margin[np.isfinite(margin)]
    lim = max(float(np.max(np.abs(finite))) if finite.size else 1.0, 1e-9)
    for kind in ("verdict", "margin"):
        n_g, n_d = len(res.labels), len(lay.directions_deg)
        fig, axes = plt.subplots(n_g, n_d, figsize=(max(4.2 * n_d + 1, 7.0), 3.6 * n_g + 0.8),
                                 squeeze=False, constrained_layout=True)
        for g in range(n_g):
            for d in range(n_d):
                ax = axes[g, d]
                if kind == "verdict":
                    im = ax.imshow(passed[g, d], origin="lower", aspect="auto", extent=extent,
                                   cmap=ListedColormap(["#d7301f", "#1a9850"]), vmin=0, vmax=1,
                                   interpolation="nearest")
                else:
                    data = np.where(np.isfinite(margin[g, d]), margin[g, d], -lim)
                    im = ax.imshow(data, origin="lower", aspect="auto", extent=extent,
                                   cmap="RdYlGn", norm=TwoSlopeNorm(0.0, -lim, lim),
                                   interpolation="nearest")
                    if len(speeds) > 1 and len(rates) > 1:
                        ax.contour(rates, speeds, data, levels=[0.0], colors="k",
                                   linewidths=1.0)
                ax.set_xlabel("target initial rate ω0 (deg/s)")
                ax.set_ylabel("target initial speed V0 (cm/s)")
                ax.set_title(f"{res.labels[g]}, direction {lay.directions_deg[d]:g} deg",
                             fontsize=9)
            if kind == "verdict":
                cb = fig.colorbar(im, ax=axes[g, :].tolist(), ticks=[0.25, 0.75])
                cb.ax.set_yticklabels(["fails", "passes"])
            else:
                fig.colorbar(im, ax=axes[g, :].tolist(),
                             label="smallest requirement margin (0 = threshold)")
        what = ("Section 4.1 verdict" if kind == "verdict"
                else "smallest Section 4.1 margin")
        fig.suptitle(f"Applicability map (cf. Table 3): {what}\n"
                     f"{res.run.result.duration:g} s manoeuvre", fontsize=10)
        path = out / f"map_{kind}.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        paths.append(path)
    return paths


def _edges(centres: np.ndarray) -> tuple[float, float]:
    if len(centres) == 1:
        return float(centres[0]) - 0.5, float(centres[0]) + 0.5
    step = (centres[-1] - centres[0]) / (len(centres) - 1)
    return float(centres[0] - step / 2), float(centres[-1] + step / 2)
