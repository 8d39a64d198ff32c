"""Grid search against gradient search on the same objective, scenario and device.

    python benchmarks/grid_vs_gradient.py --out benchmarks/results            # GPU scale
    python benchmarks/grid_vs_gradient.py --dense 5 --random 35,175 \\
        --iterations 10 --random-starts 0 --out DIR                            # CPU scale

Objective everywhere: the tuner's (Eq. 15's J plus the Section 4.1 penalties of
`diffcapture.make_objective`) at the scenario's nominal target state, full duration
unless --duration is given. Two search spaces (--spaces):

- "impedance": the six Impedance gains that Table 2 varies, base PD fixed at the
  scenario's values. Grids: Table 2, then grids of the same family (m_T log-spaced over
  2.5-200, c/m over 50-100, k/m over 0.05-1.5, rotational gains 10x translational, as in
  Table 2) with about 5x, 25x, 125x its 35 points; random search, log-uniform over the
  same box, with the same budgets.
- "impedance+pd": the same six gains and the four base PD gains (Eq. 8) that the paper
  fixed. Grids: Table 2 crossed with a 5 x 5 grid of (K_p, K_d), the translational and
  rotational values tied; random search over the impedance box times K_p in 1-200 s^-2
  and K_d in 1-40 s^-1, each of the four drawn on its own.

Gradient search in each space: Adam (`diffcapture.Tuner`, forward or reverse mode) from the
scenario's default gains and from the worst and the best Table 2 set (by the objective),
each start reported on its own; from --random-starts random sets of the space's box,
reported together as one multi-start search; and a hybrid (--refine N) that tunes from the
best set of the random search of N, its N rollouts counted. With --gradient-batch one (the
default on a GPU) all of a space's starts run in one vmapped batch; with per-method (the
default on a CPU, whose cost grows with the batch) each method's starts run in a batch
of their own.

Cost axes:
- rollout evaluations. A grid point is one. A gradient iteration of one start counts as
  its measured cost in forward rollouts at the same batch shape: the wall time of one
  tuning iteration of the S-start batch over the wall time of one forward evaluation of
  S gain sets (both compiled, both on this device). The report also gives the harsher
  count against the grids' cheapest cost of one rollout, in the large batches they ran
  in, which a GPU runs far more efficiently than a few starts.
- wall time after compilation (compile times are recorded apart). The starts of one batch
  share its wall time.

Robust part: the fraction of the Table 3 layout passing for the grid's best set and for
the best gradient-tuned set of each space (`sweep.run_applicability`).

Each finished section (a grid, a search space's gradient batch, the robust maps) is saved
at once under --work; a rerun with the same arguments skips it, so an interrupted run, or
one spread over several sessions, loses no finished work. Forward rollouts run through
`diffcapture.run_batch`, which saves each finished chunk of a grid or map there too, so an
interrupted section resumes from its last finished chunk. The report
(grid_vs_gradient-<device>-<date>[-<tag>].json, .md and .png under --out) is written from
whatever sections exist.
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import itertools
import json
import math
import os
import time
from pathlib import Path

import numpy as np

IMPEDANCE = ("m_T", "c_T", "k_T", "m_R", "c_R", "k_R")
BASE_PD = ("kp_T", "kp_R", "kd_T", "kd_R")
GAINS = IMPEDANCE + BASE_PD
BOX = {"m_T": (2.5, 200.0), "c_over_m": (50.0, 100.0), "k_over_m": (0.05, 1.5),
       "kp": (1.0, 200.0), "kd": (1.0, 40.0)}
SPACES = {"impedance": {"tune_base_pd": False}, "impedance+pd": {"tune_base_pd": True}}


# ---------------------------------------------------------------------------------------
# Gain sets (rows of GAINS, numpy)


def with_base_pd(impedance_rows: np.ndarray, base_pd: tuple[float, float, float, float]):
    """(n, 10) rows: (n, 6) impedance rows with one base PD set appended."""
    pd = np.broadcast_to(np.asarray(base_pd, float), (len(impedance_rows), 4))
    return np.concatenate([np.asarray(impedance_rows, float), pd], -1)


def family_grid(n_points: int) -> np.ndarray:
    """About n_points impedance sets (n, 6) of Table 2's family: log-spaced m_T x c/m x
    k/m, rotational gains 10x translational."""
    n_c = max(2, round((n_points / 17.5) ** (1 / 3)))
    n_m = max(4, round((n_points / n_c) ** 0.5 * 0.55))
    n_k = max(7, round(n_points / (n_m * n_c)))
    m = np.geomspace(*BOX["m_T"], n_m)
    c = np.geomspace(*BOX["c_over_m"], n_c)
    k = np.geomspace(*BOX["k_over_m"], n_k)
    rows = [(mm, mm * cc, mm * kk) for mm, cc, kk in itertools.product(m, c, k)]
    return np.array([(a, b, d, 10 * a, 10 * b, 10 * d) for a, b, d in rows])


def pd_cross_grid(impedance_rows: np.ndarray, n_kp: int = 5, n_kd: int = 5) -> np.ndarray:
    """Every impedance row with every (K_p, K_d) of an n_kp x n_kd log grid over the PD
    box, translational and rotational values tied: (n * n_kp * n_kd, 10)."""
    kps, kds = np.geomspace(*BOX["kp"], n_kp), np.geomspace(*BOX["kd"], n_kd)
    return np.concatenate([with_base_pd(impedance_rows, (kp, kp, kd, kd))
                           for kp in kps for kd in kds])


def random_sets(n: int, seed: int, base_pd: tuple | None) -> np.ndarray:
    """n log-uniform sets (n, 10) over the family box; with base_pd None the four PD
    gains are drawn too (K_p in BOX["kp"], K_d in BOX["kd"]), else they are base_pd."""
    rng = np.random.default_rng(seed)

    def draw(lo_hi, size=n):
        return np.exp(rng.uniform(*np.log(lo_hi), size))

    m, c, k = draw(BOX["m_T"]), draw(BOX["c_over_m"]), draw(BOX["k_over_m"])
    imp = np.stack([m, m * c, m * k, 10 * m, 10 * m * c, 10 * m * k], -1)
    if base_pd is not None:
        return with_base_pd(imp, base_pd)
    kp, kd = draw(BOX["kp"], (n, 2)), draw(BOX["kd"], (n, 2))
    return np.concatenate([imp, kp, kd], -1)


# ---------------------------------------------------------------------------------------
# Accounting (pure, tested)


def best_passing(loss: np.ndarray, J: np.ndarray, passed: np.ndarray) -> tuple[float, float, int]:
    """(objective, J, index) of the best passing set, or of the best set if none passes;
    NaN objectives never win."""
    idx = np.flatnonzero(passed) if passed.any() else np.arange(len(loss))
    finite = idx[np.isfinite(loss[idx])]
    if not finite.size:
        return math.inf, math.nan, -1
    i = int(finite[np.argmin(loss[finite])])
    return float(loss[i]), float(J[i]), i


def best_so_far(loss: np.ndarray, passed: np.ndarray) -> np.ndarray:
    """(K,) the best objective among passing iterates up to each iteration, over the
    starts of a (K, S) history; inf until one passes (NaN iterates ignored)."""
    masked = np.where(passed & np.isfinite(loss), loss, np.inf)
    return np.minimum.accumulate(masked.min(axis=1))


def first_reaching(curve: np.ndarray, evaluations: np.ndarray, level: float) -> float:
    """Evaluations at which a best-so-far curve first reaches <= level (NaN if never)."""
    hit = np.flatnonzero(curve <= level)
    return float(evaluations[hit[0]]) if hit.size else math.nan


# ---------------------------------------------------------------------------------------
# Sections


class Evaluator:
    """The tuner's objective on rows of GAINS, forward only, through `run_batch`.

    Every batch runs on one device (the tuner's, for a like-for-like cost) in run_batch's
    chunks of at most `max_batch` rollouts, the last padded by it; with `cache_dir` each
    finished chunk is saved there and a rerun loads it, so an interrupted grid loses no
    rollout. The objective is then scored on the host from the rollouts' accumulators
    (`score`). The untuned gains come from each row's own `Gains`, so one evaluator scores
    sets of either search space (the base PD columns are honoured even when they are not
    tuned). Compilation is kept out of the timings: before the first batch of a chunk
    size, `estimate_seconds` compiles that size's rollout (its probe's wall time is what
    compile_s records), so run_batch's chunk times are run time alone.
    """

    def __init__(self, scenario, options, max_batch: int, device, cache_dir=None):
        self.scenario, self.options = scenario, options
        self.duration = float(scenario.simulation.duration if options.duration is None
                              else options.duration)
        self.max_batch, self.devices, self.cache_dir = max_batch, (device,), cache_dir
        self.compile_s: dict[int, float] = {}
        self.batch_s: dict[int, float] = {}

    def gains(self, rows: np.ndarray):
        """The Gains batch (numpy) of rows of GAINS."""
        from diffcapture import gains_batch

        return gains_batch([dict(zip(GAINS, map(float, r))) for r in rows],
                           self.scenario.arms.n_arms)

    def _run(self, rows: np.ndarray, max_batch: int, cache_dir):
        """run_batch of the rows on the nominal target state, compiled beforehand; the
        fastest chunk time of each chunk size is kept in batch_s."""
        from diffcapture import ChunkLayout, estimate_seconds, repeated_nominal, run_batch

        size = ChunkLayout.plan(len(rows), max_batch, len(self.devices)).size
        if size not in self.compile_s:
            t0 = time.perf_counter()
            estimate_seconds(self.scenario, len(rows), self.duration, max_batch, self.devices,
                             saturation="smooth")
            self.compile_s[size] = time.perf_counter() - t0
        ics = repeated_nominal(self.scenario, len(rows))
        # The tuner's smooth saturation, so searches and gradient descent score one
        # objective; the Table 3 verdicts below use the physical clip.
        run = run_batch(self.scenario, self.gains(rows), ics, duration=self.duration,
                        max_batch=max_batch, cache_dir=cache_dir, devices=self.devices,
                        saturation="smooth")
        for wall in run.chunk_wall_s:
            self.batch_s[size] = min(wall, self.batch_s.get(size, math.inf))
        return run

    def score(self, result) -> dict[str, np.ndarray]:
        """Objective (J + P), J and pass flag of every rollout, as `make_objective`
        computes them for one start on one target state."""
        import jax
        import jax.numpy as jnp

        from diffcapture import cost_eq15, judged_margins, requirement_penalty

        acc = result.accumulators_tree()
        J, _ = cost_eq15(acc, self.scenario, self.duration)
        m = judged_margins(acc, self.scenario, self.duration)
        penalty = jax.vmap(lambda mi, ei: requirement_penalty(
            mi, ei, self.duration, self.options))(m, jnp.asarray(acc.excess))
        return {"loss": np.asarray(J + penalty, float), "J": np.asarray(J, float),
                "passed": np.asarray(jnp.all(m >= 0, -1))}

    def __call__(self, rows: np.ndarray) -> dict:
        """The score of every row, the batch's chunk size, and run_s, its wall time
        without compilation. A batch resumed from cached chunks has its time
        extrapolated from the chunks computed now (from one chunk run again if all were
        cached), since each chunk of a batch costs the same."""
        run = self._run(rows, self.max_batch, self.cache_dir)
        walls = run.chunk_wall_s or self._run(rows[:run.layout.size], run.layout.size,
                                              None).chunk_wall_s
        return {**self.score(run.result), "batch": run.layout.size,
                "run_s": float(np.mean(walls)) * run.layout.n_chunks}

    def batch_seconds(self, rows: np.ndarray) -> float:
        """The fastest of two timed forward batches of exactly these rows, uncached: the
        forward cost at a tuning batch's shape."""
        for _ in range(2):
            run = self._run(rows, len(rows), None)
        return self.batch_s[run.layout.size]


class Sections:
    """Finished sections, one JSON file each, written atomically under one folder."""

    def __init__(self, folder: Path):
        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)

    def _path(self, name: str) -> Path:
        return self.folder / ("".join(ch if ch.isalnum() else "_" for ch in name) + ".json")

    def get(self, name: str):
        p = self._path(name)
        return json.loads(p.read_text()) if p.exists() else None

    def values(self) -> list:
        """Every saved section, in file-name order."""
        return [json.loads(p.read_text()) for p in sorted(self.folder.glob("*.json"))]

    def put(self, name: str, value) -> None:
        tmp = self._path(name).with_suffix(".tmp")
        tmp.write_text(json.dumps(value, indent=1))
        os.replace(tmp, self._path(name))

    def run(self, name: str, make):
        """The section's saved value, or make() saved now."""
        done = self.get(name)
        if done is not None:
            print(f"{name}: finished earlier, reused", flush=True)
            return done
        value = make()
        self.put(name, value)
        print(json.dumps({k: v for k, v in value.items()
                          if k not in ("objective_all", "starts", "iteration_s")}), flush=True)
        return value


def grid_section(ev: Evaluator, space: str, method: str, rows: np.ndarray) -> dict:
    """One batched forward evaluation of a grid or random search (wall time without
    compilation, like the gradient's)."""
    e = ev(rows)
    loss, J, i = best_passing(e["loss"], e["J"], e["passed"])
    return {"space": space, "method": method, "kind": "grid", "evaluations": len(rows),
            "wall_s": e["run_s"], "batch": e["batch"],
            "best_objective": loss, "best_J": J, "passes": bool(e["passed"].any()),
            "n_passing": int(e["passed"].sum()),
            "best_gains": dict(zip(GAINS, map(float, rows[i]))) if i >= 0 else None,
            "objective_all": e["loss"].tolist()}


def gradient_section(tuner, ev: Evaluator, ics, space: str,
                     starts: dict[str, np.ndarray]) -> dict:
    """One vmapped tuning batch of every start, with per-start best-so-far curves and
    the measured cost of an iteration in forward rollouts of the same batch shape."""
    names, rows = list(starts), np.stack(list(starts.values()))
    gains = ev.gains(rows)

    def progress(k, m):
        print(f"  {space}: iteration {k}, best objective of the batch "
              f"{np.nanmin(np.asarray(m['loss'])):.5g}", flush=True)

    res = tuner.run(gains, ics, progress=progress)
    h = res.history
    S, K = len(rows), h["loss"].shape[0]
    forward_s = ev.batch_seconds(rows)
    per_iter = float(np.median(res.iteration_s))
    per_start = per_iter / forward_s
    passed = h["pass_fraction"] >= 1
    out = []
    for i, name in enumerate(names):
        curve = best_so_far(h["loss"][:, i:i + 1], passed[:, i:i + 1])
        ok = np.isfinite(h["loss"][:, i])
        good = np.where(passed[:, i] & ok, h["loss"][:, i], np.inf)
        k = int(np.argmin(good)) if np.isfinite(good).any() else (
            int(np.nanargmin(h["loss"][:, i])) if ok.any() else 0)
        out.append({
            "name": name, "start_gains": dict(zip(GAINS, map(float, rows[i]))),
            "curve_objective": curve.tolist(), "best_iteration": k,
            "best_objective": float(curve[-1]) if np.isfinite(curve[-1]) else float(
                h["loss"][k, i]),
            "best_J": float(h["J"][k, i]), "passes": bool(passed[:, i].any()),
            "tuned_gains": full_gains(res, i, k), "message": res.messages[i]})
    return {"space": space, "kind": "gradient", "gradient": tuner.options.gradient,
            "tuned": list(res.space.names), "starts": out, "iterations": K,
            "batch_starts": S, "compile_s": res.compile_s, "iteration_s": res.iteration_s,
            "wall_s": float(np.sum(res.iteration_s)), "forward_batch_s_same_shape": forward_s,
            "rollouts_per_iteration_per_start": per_start}


def split_gradient_section(section: dict, groups: dict[str, dict]) -> dict[str, dict]:
    """The sections of one batch that tuned several methods' starts together, one per
    method: `groups` maps a section name to its start names and any fields of its own
    (a hybrid's `offset_evaluations`, say). Each keeps the shared batch's timings, so its
    cost per start is the one measured at the batch's shape."""
    by_name = {s["name"]: s for s in section["starts"]}
    out = {}
    for name, group in groups.items():
        fields = {k: v for k, v in group.items() if k != "starts"}
        out[name] = {**section, **fields, "starts": [by_name[n] for n in group["starts"]],
                     "shared_batch": True}
    return out


def full_gains(res, start: int, iteration: int) -> dict[str, float]:
    """All ten gains of one start at one iteration (arm 1's impedance: the spaces here
    share one set between the arms)."""
    g = res.gains_at(start, iteration)
    out = {f: float(np.asarray(getattr(g.impedance, f))[0]) for f in IMPEDANCE}
    out.update({f: float(np.asarray(getattr(g.base_pd, f))) for f in BASE_PD})
    return out


RANDOM_START = "random start"


def gradient_section_names(space: str, random_starts: int, refine: int) -> dict[str, str]:
    """The saved section of each gradient method of a space: the named starts, the
    random starts' multi-start batch and the hybrid that refines a random search."""
    return {"named": f"{space}/gradient",
            "multistart": f"{space}/gradient, {random_starts} random starts",
            "refine": f"{space}/gradient from random {refine}"}


def gradient_runs(section: dict) -> list[dict]:
    """Report rows of one gradient section: each named start alone, and the random
    starts together as one multi-start batch (the best over them at each iteration).
    A section that refines a search's best set counts that search's evaluations first
    (`offset_evaluations`)."""
    per, K = section["rollouts_per_iteration_per_start"], section["iterations"]
    named = [s for s in section["starts"] if not s["name"].startswith(RANDOM_START)]
    rand = [s for s in section["starts"] if s["name"].startswith(RANDOM_START)]

    offset = section.get("offset_evaluations", 0)

    def row(method, n_starts, curve, best, passes):
        evals = offset + per * n_starts * np.arange(1, K + 1)
        final = float(curve[-1]) if np.isfinite(curve[-1]) else best["best_objective"]
        return {"space": section["space"], "method": method, "kind": "gradient",
                "evaluations": float(evals[-1]), "wall_s": section["wall_s"],
                "best_objective": final, "best_J": best["best_J"],
                "passes": passes, "curve_objective": list(map(float, curve)),
                "curve_evaluations": evals.tolist(), "tuned_gains": best["tuned_gains"]}

    rows = [row(f"gradient: {s['name']}", 1, np.array(s["curve_objective"]), s, s["passes"])
            for s in named]
    if rand:
        curves = np.array([s["curve_objective"] for s in rand])
        best = min(rand, key=lambda s: (not s["passes"], s["best_objective"]))
        rows.append(row(f"gradient: {len(rand)} random starts", len(rand), curves.min(0),
                        best, any(s["passes"] for s in rand)))
    return rows


# ---------------------------------------------------------------------------------------
# Main


def _args():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spaces", default="impedance,impedance+pd",
                    help="comma-separated search spaces: " + ", ".join(SPACES))
    ap.add_argument("--dense", default="5,25,125", help="family grid sizes as multiples of 35")
    ap.add_argument("--random", default="35,175,875,4375", help="random-search budgets")
    ap.add_argument("--iterations", type=int, default=15)
    ap.add_argument("--random-starts", type=int, default=8,
                    help="random starts, tuned together in one batch (0: none)")
    ap.add_argument("--refine", type=int, default=35,
                    help="also tune from the best set of the random search of this budget "
                         "(one of --random; 0: no)")
    ap.add_argument("--gradient-batch", choices=("auto", "one", "per-method"),
                    default="auto",
                    help="tune every start of a space in one batch, or the named starts, "
                         "the random starts and the hybrid in a batch each (auto: one on "
                         "a GPU, where a batch of a dozen costs what one start does; "
                         "per-method on a CPU)")
    ap.add_argument("--gradient", choices=("forward", "reverse"), default="forward")
    ap.add_argument("--lr", type=float, default=0.2,
                    help="Adam's initial step in log-gain space (cosine schedule)")
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--batch", type=int, default=None,
                    help="largest forward batch, run_batch's max_batch (default: its own, "
                         "64 on CPU, 8192 on GPU)")
    ap.add_argument("--sections", default="grids,gradient,robust",
                    help="which sections to run (comma-separated, of grids, gradient, "
                         "robust); the report uses every section finished so far")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tag", default="", help="suffix of the report's file names")
    ap.add_argument("--work", default="runs/grid_vs_gradient",
                    help="folder of finished sections (a rerun resumes from it)")
    ap.add_argument("--out", default="benchmarks/results")
    return ap.parse_args()


def _key(*parts) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:10]


def main() -> None:
    args = _args()
    import jax
    import jax.numpy as jnp

    from diffcapture import (Scenario, TargetInitialState, TuneOptions, Tuner, build_model,
                             default_max_batch, run_applicability, table2_grid,
                             table3_layout)

    spaces = [s for s in args.spaces.split(",") if s]
    wanted = {s for s in args.sections.split(",") if s}
    for name, given, allowed in (("--spaces", spaces, SPACES),
                                 ("--sections", wanted, ("grids", "gradient", "robust"))):
        bad = [s for s in given if s not in allowed]
        if bad:
            raise SystemExit(f"{name}: {bad[0]!r} is not one of {', '.join(allowed)}")

    scenario = Scenario()
    bundle = build_model(scenario)
    dev = jax.devices()[0]
    dtype = str(np.dtype(jnp.result_type(float)))
    card = dev.device_kind.replace(" ", "-")
    # Grids depend on the device, precision, horizon and seed; the gradient sections and
    # the robust maps that use their results also on the tuning settings.
    grid_key = _key(card, dtype, args.duration, args.seed)
    one_batch = (args.gradient_batch == "one" or
                 (args.gradient_batch == "auto" and dev.platform != "cpu"))
    grad_key = _key(card, dtype, args.duration, args.seed, args.iterations,
                    args.gradient, args.lr, *(("one batch",) if one_batch else ()))
    grid_sections = Sections(Path(args.work) / f"grids-{card}-{grid_key}")
    grad_sections = Sections(Path(args.work) / f"gradient-{card}-{grad_key}")
    print(f"sections under {grid_sections.folder} and {grad_sections.folder}", flush=True)

    def options_for(space):
        return TuneOptions(iterations=args.iterations, learning_rate=args.lr,
                           duration=args.duration, gradient=args.gradient,
                           schedule="cosine", **SPACES[space])

    def tuner_for(space):
        return Tuner(bundle, options_for(space))

    ics = jax.tree_util.tree_map(jnp.atleast_1d, TargetInitialState.from_scenario(scenario))
    # The objective's penalty settings are the same in both spaces.
    ev = Evaluator(scenario, options_for("impedance"), args.batch or default_max_batch(),
                   dev, cache_dir=grid_sections.folder / "chunks")

    default_pd = tuple(getattr(scenario.base_pd, f) for f in BASE_PD)
    default_row = np.array([getattr(scenario.impedance, f) for f in IMPEDANCE] + list(default_pd))
    table2 = table2_grid(scenario)
    t2 = with_base_pd(np.array([[table2.row(i)[g] for g in IMPEDANCE]
                                for i in range(len(table2))]), default_pd)

    # Table 2 runs whenever anything runs: the other sections need its ranking.
    t2_run = grid_sections.run("impedance/grid: Table 2",
                               lambda: grid_section(ev, "impedance", "grid: Table 2", t2))
    if "grids" in wanted:
        for space in spaces:
            if space == "impedance":
                plans = [(f"grid: Table 2 family, ~{f}x",
                          with_base_pd(family_grid(35 * f), default_pd))
                         for f in (int(x) for x in args.dense.split(",") if x)]
            else:
                plans = [("grid: Table 2 x base PD 5x5", pd_cross_grid(t2[:, :6]))]
            pd = default_pd if space == "impedance" else None
            plans += [(f"random search, {n}", random_sets(n, args.seed, pd))
                      for n in (int(x) for x in args.random.split(",") if x)]
            for method, rows in plans:
                grid_sections.run(f"{space}/{method}", lambda space=space, method=method,
                                  rows=rows: grid_section(ev, space, method, rows))

    objective = np.array(t2_run["objective_all"], float)
    order = np.argsort(np.where(np.isfinite(objective), objective, np.inf))
    if "gradient" in wanted:
        for space in spaces:
            # Each method's starts, under the name of the section that reports them.
            names = gradient_section_names(space, args.random_starts, args.refine)
            plans = {names["named"]: ({
                "scenario default": default_row,
                f"worst Table 2 (set {order[-1] + 1})": t2[order[-1]],
                f"best Table 2 (set {order[0] + 1})": t2[order[0]]}, {})}
            if args.random_starts:
                pd = default_pd if space == "impedance" else None
                plans[names["multistart"]] = ({
                    f"{RANDOM_START} {j + 1}": r for j, r in enumerate(
                        random_sets(args.random_starts, args.seed + 1, pd))}, {})
            if args.refine:
                # Random search, then gradient descent from its best set: the usual hybrid.
                search = grid_sections.get(f"{space}/random search, {args.refine}")
                if search is None or search["best_gains"] is None:
                    print(f"{space}: no random search of {args.refine} to refine", flush=True)
                else:
                    plans[names["refine"]] = (
                        {f"best of random search, {args.refine}":
                         np.array([search["best_gains"][g] for g in GAINS])},
                        {"offset_evaluations": search["evaluations"],
                         "wall_s_before": search["wall_s"]})
            todo = {name: plan for name, plan in plans.items()
                    if grad_sections.get(name) is None}
            if one_batch and todo:
                starts = {n: r for st, _ in todo.values() for n, r in st.items()}
                section = gradient_section(tuner_for(space), ev, ics, space, starts)
                parts = split_gradient_section(section, {
                    name: {"starts": list(st), **fields} for name, (st, fields) in todo.items()})
                for name, part in parts.items():
                    grad_sections.put(name, part)
                print(json.dumps({k: v for k, v in section.items()
                                  if k not in ("starts", "iteration_s")}), flush=True)
            for name, (st, fields) in plans.items():
                grad_sections.run(name, lambda space=space, st=st, fields=fields: {
                    **gradient_section(tuner_for(space), ev, ics, space, st), **fields})

    if "robust" in wanted:
        def robust():
            # Table 2's best set, then each space's best grid or random-search set and
            # its best gradient-tuned set (from any start, the multi-start batch's and the
            # hybrid's included).
            sets = [("Table 2 best", dict(zip(GAINS, map(float, t2[order[0]]))))]
            saved = grid_sections.values()
            for space in spaces:
                found = [v for v in saved if v["space"] == space and v["best_gains"]
                         and v["passes"]]
                if found:
                    best = min(found, key=lambda v: v["best_objective"])
                    sets.append((f"best grid or random set ({space})", best["best_gains"]))
                names = gradient_section_names(space, args.random_starts, args.refine)
                tuned = [st for name in names.values() if (g := grad_sections.get(name))
                         for st in g["starts"] if st["passes"]]
                if tuned:
                    best = min(tuned, key=lambda st: st["best_objective"])
                    sets.append((f"best gradient-tuned set ({space})", best["tuned_gains"]))
            r = run_applicability(sets, scenario, table3_layout(), duration=args.duration,
                                  cache_dir=grad_sections.folder / "chunks")
            frac = r.cube(r.evaluation.passed).reshape(len(sets), -1).mean(1)
            return {"kind": "robust", "layout": "Table 3",
                    "pass_fraction": {n: float(f) for (n, _), f in zip(sets, frac)},
                    "gains": dict(sets)}
        grad_sections.run("robust", robust)

    report(args, grid_sections, grad_sections, spaces, dev, dtype, ev)


def report(args, grid_sections: Sections, grad_sections: Sections, spaces, dev, dtype,
           ev: Evaluator) -> None:
    """JSON, Markdown and PNG from every finished section."""
    import jax

    sections = grid_sections.values()
    t2 = grid_sections.get("impedance/grid: Table 2")
    target = t2["best_objective"]
    runs = [t2]
    gradient, refined_sections, multistart_sections = {}, {}, {}
    for space in spaces:
        runs += sorted((v for v in sections if v["space"] == space
                        and v["method"] != "grid: Table 2"),
                       key=lambda v: (not v["method"].startswith("grid"), v["evaluations"]))
        names = gradient_section_names(space, args.random_starts, args.refine)
        gradient[space] = grad_sections.get(names["named"])
        if gradient[space] is not None:
            runs += gradient_runs(gradient[space])
        multi = grad_sections.get(names["multistart"])
        multistart_sections[space] = multi
        if args.random_starts and multi is not None:
            runs += gradient_runs(multi)
        refined = grad_sections.get(names["refine"])
        refined_sections[space] = refined
        if args.refine and refined is not None:
            runs += [{**r, "method": r["method"] + " (its evaluations included)",
                      "wall_s": r["wall_s"] + refined["wall_s_before"]}
                     for r in gradient_runs(refined)]
    grids = [r for r in runs if r["kind"] == "grid"]
    best_grid = min(grids, key=lambda r: r["best_objective"])
    best_in_space = {sp: min((r for r in grids if r["space"] == sp),
                             key=lambda r: r["best_objective"], default=None) for sp in spaces}
    targets = []
    for r in runs:
        r["vs_table2_best"] = (r["best_objective"] - target) / target
        ref = best_in_space.get(r["space"])
        if r["kind"] == "gradient" and ref is not None:
            # The two targets, against the best grid of the same search space: reach it
            # with at most a fifth of its rollouts, end 20 % below Table 2's best.
            reach = first_reaching(np.array(r["curve_objective"]),
                                   np.array(r["curve_evaluations"]), ref["best_objective"])
            r["evaluations_to_reach_best_grid"] = reach
            targets.append({
                "space": r["space"], "method": r["method"], "best_grid": ref["method"],
                "best_grid_objective": ref["best_objective"],
                "best_grid_evaluations": ref["evaluations"],
                "evaluations_to_reach_best_grid": reach,
                "reaches_with_a_fifth": bool(reach <= ref["evaluations"] / 5),
                "ends_20_percent_below_table2": bool(r["best_objective"] <= 0.8 * target)})
    # The grids' cheapest measured cost of one rollout, for the harsher count of a
    # gradient iteration: against the large forward batches the grids ran in.
    grid_rollout_s = min(r["wall_s"] / r["evaluations"] for r in grids)
    for g in gradient.values():
        if g:
            g["rollouts_per_iteration_per_start_vs_grid"] = (
                float(np.median(g["iteration_s"])) / g["batch_starts"] / grid_rollout_s)
    robust = grad_sections.get("robust")
    result = {
        "benchmark": "grid vs gradient search", "device": dev.device_kind,
        "platform": dev.platform,
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(),
        "jax": jax.__version__, "dtype": dtype, "duration_s": args.duration,
        "table2_best_objective": target,
        "best_grid": {k: best_grid[k] for k in ("space", "method", "evaluations",
                                                "best_objective", "best_gains")},
        "targets": targets,
        "forward_compile_s_by_batch": ev.compile_s, "forward_batch_s_by_batch": ev.batch_s,
        "grid_seconds_per_rollout": grid_rollout_s,
        **{key: {sp: ({k: v for k, v in g.items() if k != "starts"} if g else None)
                 for sp, g in by_space.items()}
           for key, by_space in (("gradient_sections", gradient),
                                 ("refine_sections", refined_sections),
                                 ("multistart_sections", multistart_sections))},
        "runs": [{k: v for k, v in r.items() if k != "objective_all"} for r in runs],
        "robust": robust, "args": vars(args)}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = f"grid_vs_gradient-{dev.device_kind.replace(' ', '-')}-{datetime.date.today()}"
    stem += f"-{args.tag}" if args.tag else ""
    (out / f"{stem}.json").write_text(json.dumps(result, indent=1, default=float))
    lines = [f"# Grid vs gradient search ({dev.device_kind}, {datetime.date.today()}, {dtype})",
             "", "| space | method | rollout evaluations | wall s | best objective (J + "
             "penalty) | J | passes | vs best Table 2 | evaluations to reach the space's best grid |",
             "|---|---|---:|---:|---:|---:|---|---:|---:|"]
    for r in runs:
        reach = r.get("evaluations_to_reach_best_grid")
        reach = "" if reach is None else ("never" if math.isnan(reach) else f"{reach:.0f}")
        lines.append(f"| {r['space']} | {r['method']} | {r['evaluations']:.0f} | "
                     f"{r['wall_s']:.1f} | {r['best_objective']:.4g} | {r['best_J']:.4g} | "
                     f"{r['passes']} | {100 * r['vs_table2_best']:+.1f} % | {reach} |")
    lines.append("")
    for sp, ref in best_in_space.items():
        if ref is not None:
            lines.append(f"Best grid of the {sp} space: {ref['method']}, objective "
                         f"{ref['best_objective']:.4g} from {ref['evaluations']} rollouts.")
    for t in targets:
        lines.append(f"Targets, {t['space']} {t['method']}: reaches that grid's best with at "
                     f"most a fifth of its rollouts: {t['reaches_with_a_fifth']}; ends 20 % "
                     f"below the best Table 2 set: {t['ends_20_percent_below_table2']}.")
    for s, g in gradient.items():
        if g:
            lines.append(
                f"Gradient iteration ({s}, {len(g['tuned'])} gains, {g['gradient']} mode, "
                f"{g['batch_starts']} starts in one batch): {np.median(g['iteration_s']):.2f} s, "
                f"{g['rollouts_per_iteration_per_start']:.2f} rollouts a start at the same "
                f"batch shape, {g['rollouts_per_iteration_per_start_vs_grid']:.0f} at the "
                f"grids' cheapest cost of a rollout ({1e3 * grid_rollout_s:.1f} ms).")
    if robust:
        lines += ["", "Table 3 layout, fraction of cells passing: " + ", ".join(
            f"{k} {v:.2f}" for k, v in robust["pass_fraction"].items())]
    (out / f"{stem}.md").write_text("\n".join(lines) + "\n")
    _plot(runs, target, best_in_space, out / f"{stem}.png")
    print("\n".join(lines))


def _plot(runs, target, best_in_space, path) -> None:
    """One row per search space: best passing objective against rollout evaluations
    (left) and against wall time (right); grids and searches as squares, gradient runs
    as best-so-far curves."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    spaces = [sp for sp in best_in_space if best_in_space[sp] is not None]
    fig, axes = plt.subplots(len(spaces), 2, figsize=(13, 4.8 * len(spaces)), squeeze=False)
    for row, sp in enumerate(spaces):
        a, b = axes[row]
        mine = [r for r in runs if r["space"] == sp or r["method"] == "grid: Table 2"]
        colours = iter(plt.rcParams["axes.prop_cycle"].by_key()["color"] * 3)
        for r in mine:
            c = next(colours)
            if r["kind"] == "gradient":
                y = np.array(r["curve_objective"])
                x = np.array(r["curve_evaluations"])
                t = np.linspace(r["wall_s"] / len(y), r["wall_s"], len(y))
                ok = np.isfinite(y)
                a.plot(x[ok], y[ok], marker=".", color=c, label=r["method"])
                b.plot(t[ok], y[ok], marker=".", color=c)
            elif np.isfinite(r["best_objective"]):
                a.scatter([r["evaluations"]], [r["best_objective"]], marker="s", s=50,
                          color=c, label=r["method"], zorder=3)
                b.scatter([r["wall_s"]], [r["best_objective"]], marker="s", s=50, color=c,
                          zorder=3)
        for ax in (a, b):
            ax.axhline(target, color="k", ls="--", lw=1)
            ax.axhline(0.8 * target, color="r", ls=":", lw=1)
            ax.axhline(best_in_space[sp]["best_objective"], color="g", ls="-.", lw=1)
            ax.set_xscale("log")
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
            ax.set_ylabel("best passing objective (J + penalty)")
            ax.grid(alpha=0.3, which="both")
        a.set_title(f"{sp} space: against rollout evaluations", fontsize=10)
        b.set_title(f"{sp} space: against wall time after compilation", fontsize=10)
        a.set_xlabel("rollout evaluations (a gradient iteration at its measured cost)")
        b.set_xlabel("wall time (s); the starts of one batch share its time")
        a.legend(fontsize=7, loc="upper right")
    fig.suptitle("Grid vs gradient search. Dashed: best Table 2 set; dotted: 20 % below "
                 "it; dash-dot: the space's best grid or random search", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
