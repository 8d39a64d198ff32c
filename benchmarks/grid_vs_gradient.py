"""Grid search against gradient search on the same objective, scenario and device.

    python benchmarks/grid_vs_gradient.py --out benchmarks/results            # GPU scale
    python benchmarks/grid_vs_gradient.py --dense 5 --random 35,175 \\
        --iterations 10 --multistart 0 --out DIR                               # CPU scale

Objective everywhere: the tuner's (Eq. 15's J plus the Section 4.1 penalties of
`tune.make_objective`), at the scenario's nominal target state, full duration unless
--duration is given.

- Grid: Table 2, then grids of the same family (m_T log-spaced over 2.5-200, c/m over
  50-100, k/m over 0.05-1.5, rotational gains 10x translational, as in Table 2) with
  about 5x, 25x, 125x its 35 points, and random search (log-uniform over the same box)
  with the same budgets. Each is one batched forward evaluation.
- Gradient: single starts from the scenario's default gains and from the worst and the
  best Table 2 sets (by the objective), and a multi-start batch of random starts, each
  tuned with Adam (`tune.Tuner`, forward or reverse mode).
- Cost axes: rollout evaluations, where one gradient iteration counts as its measured
  wall time over one forward evaluation of the same batch shape, and wall time.
- Robust part: the fraction of the Table 3 layout that passes for the grid's best set and
  for the gradient-tuned set (`sweep.run_applicability`).

Writes grid_vs_gradient-<device>-<date>.json, .md and .png under --out.
"""

from __future__ import annotations

import argparse
import datetime
import itertools
import json
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

GAINS = ("m_T", "c_T", "k_T", "m_R", "c_R", "k_R")
BOX = {"m_T": (2.5, 200.0), "c_over_m": (50.0, 100.0), "k_over_m": (0.05, 1.5)}


def family_grid(n_points: int) -> np.ndarray:
    """About n_points sets (n, 6) of Table 2's family: log-spaced m_T x c/m x k/m."""
    n_c = max(2, round((n_points / 17.5) ** (1 / 3)))
    n_m = max(4, round((n_points / n_c) ** 0.5 * 0.55))
    n_k = max(7, round(n_points / (n_m * n_c)))
    m = np.geomspace(*BOX["m_T"], n_m)
    c = np.geomspace(*BOX["c_over_m"], n_c)
    k = np.geomspace(*BOX["k_over_m"], n_k)
    rows = [(mm, mm * cc, mm * kk) for mm, cc, kk in itertools.product(m, c, k)]
    return np.array([(a, b, d, 10 * a, 10 * b, 10 * d) for a, b, d in rows])


def random_sets(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    u = lambda lo_hi: np.exp(rng.uniform(*np.log(lo_hi), n))  # noqa: E731
    m, c, k = u(BOX["m_T"]), u(BOX["c_over_m"]), u(BOX["k_over_m"])
    return np.stack([m, m * c, m * k, 10 * m, 10 * m * c, 10 * m * k], -1)


class Evaluator:
    """The tuner's objective on a batch of gain sets, forward only, one compile per size."""

    def __init__(self, tuner, scenario, ics, batch: int):
        from diffcapture.control import make_gains, stack_gains

        self.tuner, self.scenario, self.ics, self.batch = tuner, scenario, ics, batch
        self._make = lambda row: make_gains(scenario, dict(zip(GAINS, map(float, row))),
                                            dtype=tuner.dtype)
        self._stack = stack_gains
        self._f = jax.jit(jax.vmap(tuner.objective, in_axes=(0, 0, None)))
        self.seconds_per_batch = None

    def __call__(self, sets: np.ndarray) -> dict[str, np.ndarray]:
        out = {"loss": [], "J": [], "passed": []}
        for lo in range(0, len(sets), self.batch):
            chunk = sets[lo:lo + self.batch]
            pad = np.concatenate([chunk, np.repeat(chunk[-1:], self.batch - len(chunk), 0)])
            gains = self._stack([self._make(r) for r in pad])
            params = self.tuner.space.encode(jax.device_get(gains))
            t0 = time.perf_counter()
            loss, aux = jax.block_until_ready(self._f(params, gains, self.ics))
            dt = time.perf_counter() - t0
            if self.seconds_per_batch is None or dt < self.seconds_per_batch:
                self.seconds_per_batch = dt
            keep = len(chunk)
            out["loss"].append(np.asarray(loss)[:keep])
            out["J"].append(np.asarray(aux["J"])[:keep])
            out["passed"].append(np.asarray(aux["pass_fraction"])[:keep] >= 1.0)
        return {k: np.concatenate(v) for k, v in out.items()}


def best_passing(ev: dict[str, np.ndarray]) -> tuple[float, float]:
    """(best objective among passing sets, its J) or (best objective overall, J) if none."""
    idx = np.flatnonzero(ev["passed"]) if ev["passed"].any() else np.arange(len(ev["loss"]))
    i = idx[np.nanargmin(ev["loss"][idx])]
    return float(ev["loss"][i]), float(ev["J"][i])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dense", default="5,25,125", help="grid sizes as multiples of 35")
    ap.add_argument("--random", default="35,175,875,4375", help="random-search budgets")
    ap.add_argument("--iterations", type=int, default=30)
    ap.add_argument("--multistart", type=int, default=8, help="random starts in one batch")
    ap.add_argument("--gradient", choices=("forward", "reverse"), default="forward")
    ap.add_argument("--lr", type=float, default=0.05)
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--batch", type=int, default=None, help="forward batch (default 64 CPU, "
                    "4375 GPU)")
    ap.add_argument("--no-robust", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args()

    from diffcapture import Scenario, TargetInitialState, build_model, sweep
    from diffcapture.control import stack_gains
    from diffcapture.control import make_gains
    from diffcapture.tune import TuneOptions, Tuner

    scenario = Scenario()
    bundle = build_model(scenario)
    options = TuneOptions(iterations=args.iterations, learning_rate=args.lr,
                          duration=args.duration, gradient=args.gradient, schedule="cosine")
    tuner = Tuner(bundle, options)
    ics = jax.tree_util.tree_map(lambda x: jnp.atleast_1d(x),
                                 TargetInitialState.from_scenario(scenario, tuner.dtype))
    batch = args.batch or (64 if jax.default_backend() == "cpu" else 4375)
    ev = Evaluator(tuner, scenario, ics, batch)
    t_start = time.perf_counter()
    ev(np.array([[10.0, 500.0, 0.5, 100.0, 5000.0, 5.0]]))  # compile
    compile_forward_s = time.perf_counter() - t_start
    table2 = sweep.table2_grid(scenario)
    t2 = np.array([[table2.row(i)[g] for g in GAINS] for i in range(len(table2))])

    runs = []

    def grid_run(name, sets):
        t0 = time.perf_counter()
        e = ev(sets)
        wall = time.perf_counter() - t0
        loss, J = best_passing(e)
        runs.append({"method": name, "evaluations": len(sets), "wall_s": wall,
                     "best_objective": loss, "best_J": J, "passes": bool(e["passed"].any()),
                     "n_passing": int(e["passed"].sum())})
        print(json.dumps(runs[-1]), flush=True)
        return e

    e_t2 = grid_run("grid: Table 2", t2)
    for f in (int(x) for x in args.dense.split(",") if x):
        grid_run(f"grid: Table 2 family, ~{f}x", family_grid(35 * f))
    for n in (int(x) for x in args.random.split(",") if x):
        grid_run(f"random search, {n}", random_sets(n, args.seed))
    per_forward = ev.seconds_per_batch  # one batch of `batch` rollouts

    order = np.argsort(e_t2["loss"])
    start_sets = {"scenario default": tuple(getattr(scenario.impedance, g) for g in GAINS),
                  f"worst Table 2 (set {order[-1] + 1})": tuple(t2[order[-1]]),
                  f"best Table 2 (set {order[0] + 1})": tuple(t2[order[0]])}
    def tune_run(name, rows):
        gains = stack_gains([make_gains(scenario, dict(zip(GAINS, r)), dtype=tuner.dtype)
                             for r in rows])
        res = tuner.run(gains, ics)
        wall = float(np.sum(res.iteration_s))  # after compilation, like the grids
        h = res.history
        per_iter = float(np.median(res.iteration_s))
        # One gradient iteration of S starts, in forward evaluations of one environment:
        # its wall time over the forward batch's, times the forward batch size, over S.
        eq = per_iter / per_forward * batch / len(rows) if per_forward else float("nan")
        passing = h["pass_fraction"] >= 1
        # As for the grids: the best passing set, or the best of all when none passes.
        loss = np.where(passing, h["loss"], np.inf) if passing.any() else h["loss"]
        best_so_far = np.minimum.accumulate(np.nanmin(loss, axis=1))
        k_best = int(np.argmin(best_so_far))
        i_best = int(np.nanargmin(loss[k_best]))
        runs.append({"method": f"gradient: {name}", "starts": len(rows),
                     "iterations": int(h["loss"].shape[0]), "wall_s": wall,
                     "compile_s": res.compile_s, "iteration_s": per_iter,
                     "rollouts_per_iteration_per_start": eq,
                     "evaluations": eq * len(rows) * h["loss"].shape[0],
                     "best_objective": float(best_so_far[-1]),
                     "best_J": float(h["J"][k_best, i_best]),
                     "passes": bool(passing.any()),
                     "curve_objective": best_so_far.tolist(),
                     "curve_evaluations": (eq * len(rows) * np.arange(1, len(best_so_far) + 1)).tolist(),
                     "tuned_gains": dict(zip(GAINS, map(float, h["gains"][k_best, i_best, :6])))})
        print(json.dumps({k: v for k, v in runs[-1].items() if not k.startswith("curve")}),
              flush=True)
        return runs[-1]

    single = [tune_run(name, [row]) for name, row in start_sets.items()]
    if args.multistart:
        tune_run(f"{args.multistart} random starts", list(random_sets(args.multistart,
                                                                      args.seed + 1)))

    robust = None
    if not args.no_robust:
        best_grid = t2[order[0]]
        best_grad = min(single, key=lambda r: r["best_objective"])["tuned_gains"]
        sets = [("grid best", dict(zip(GAINS, map(float, best_grid)))), ("gradient", best_grad)]
        pd = {k: getattr(scenario.base_pd, k) for k in ("kp_T", "kp_R", "kd_T", "kd_R")}
        sets = [(n, {**g, **pd}) for n, g in sets]
        r = sweep.run_applicability(sets, scenario, sweep.table3_layout(),
                                    duration=args.duration)
        frac = r.cube(r.evaluation.passed).reshape(len(sets), -1).mean(1)
        robust = {name: float(f) for (name, _), f in zip(sets, frac)}
        print(json.dumps({"table3_pass_fraction": robust}), flush=True)

    dev = jax.devices()[0]
    target_J = runs[0]["best_objective"]
    result = {"benchmark": "grid vs gradient search", "device": dev.device_kind,
              "platform": dev.platform, "date": datetime.datetime.now(datetime.timezone.utc).isoformat(),
              "jax": jax.__version__, "dtype": str(np.dtype(tuner.dtype)),
              "duration_s": args.duration or scenario.simulation.duration,
              "forward_batch": batch, "compile_forward_s": compile_forward_s,
              "forward_batch_s": per_forward, "table2_best_objective": target_J,
              "runs": runs, "table3_pass_fraction": robust, "args": vars(args)}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = f"grid_vs_gradient-{dev.device_kind.replace(' ', '-')}-{datetime.date.today()}"
    (out / f"{stem}.json").write_text(json.dumps(result, indent=1))
    lines = [f"# Grid vs gradient search ({dev.device_kind}, {datetime.date.today()})", "",
             "| method | rollout evaluations | wall s | best objective (J + penalty) | J | "
             "passes | vs best Table 2 |", "|---|---:|---:|---:|---:|---|---:|"]
    for r in runs:
        rel = (r["best_objective"] - target_J) / target_J if math.isfinite(r["best_objective"]) else float("nan")
        lines.append(f"| {r['method']} | {r['evaluations']:.0f} | {r['wall_s']:.1f} | "
                     f"{r['best_objective']:.4g} | {r['best_J']:.4g} | {r['passes']} | "
                     f"{100 * rel:+.1f} % |")
    if robust:
        lines += ["", "Table 3 layout, fraction of cells passing: " +
                  ", ".join(f"{k} {v:.2f}" for k, v in robust.items())]
    (out / f"{stem}.md").write_text("\n".join(lines) + "\n")
    _plot(runs, target_J, out / f"{stem}.png")
    print("\n".join(lines))


def _plot(runs, target_J, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.5))
    for r in runs:
        if "curve_objective" in r:
            a.plot(r["curve_evaluations"], r["curve_objective"], marker=".", label=r["method"])
            b.plot(np.linspace(r["wall_s"] / len(r["curve_objective"]), r["wall_s"],
                               len(r["curve_objective"])), r["curve_objective"], marker=".")
        else:
            a.scatter([r["evaluations"]], [r["best_objective"]], marker="s", label=r["method"])
            b.scatter([r["wall_s"]], [r["best_objective"]], marker="s")
    for ax in (a, b):
        ax.axhline(target_J, color="k", ls="--", lw=1)
        ax.set_xscale("log")
        ax.set_ylabel("best objective among passing sets (Eq. 15 J + penalty)")
        ax.grid(alpha=0.3)
    a.set_xlabel("rollout evaluations (a gradient iteration at its measured cost)")
    b.set_xlabel("wall time (s)")
    a.legend(fontsize=7)
    fig.suptitle("Grid vs gradient search (dashed: best Table 2 set)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
