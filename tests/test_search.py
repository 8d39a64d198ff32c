"""Robust tuning: the CVaR and "cells" aggregates, the search boxes and seeds, equal-budget stopping,
truncated gradients, one CMA-ES generation through the batched evaluator, and the
benchmark's JSON on a tiny run."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffcapture.conditions import ic_samples
from diffcapture.control import make_gains
from diffcapture.errors import ScenarioError
from diffcapture.gains_io import load_gains_row
from diffcapture.montecarlo import wilson_interval
from diffcapture.objective import cvar, simulate_truncated
from diffcapture.rollout import simulate
from diffcapture.search import (PopulationEvaluator, SearchTrace, cells_objective,
                                objective_states, run_to_budget)
from diffcapture.search_box import random_params, search_space, space_box
from diffcapture.tune_options import TuneOptions

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))

# A few float64 operations on values of order 1: rounding stays within a few ulp.
EXACT = 8 * np.finfo(np.float64).eps
TINY = 0.02  # s: 10 steps at 2 ms, enough to exercise every stage of the evaluator


@pytest.mark.parametrize("alpha, expected", [
    (1.0, 2.5), (0.5, 3.5), (0.25, 4.0), (0.375, (4.0 + 0.5 * 3.0) / 1.5),
    (0.1, 4.0)])
def test_cvar_on_constructed_values(alpha, expected):
    values = jnp.asarray([3.0, 1.0, 4.0, 2.0])  # unsorted on purpose
    assert abs(float(cvar(values, alpha)) - expected) <= EXACT * expected


def test_cvar_batches_over_leading_axes_and_refuses_bad_alpha():
    v = jnp.asarray([[1.0, 5.0], [7.0, 3.0]])
    np.testing.assert_allclose(np.asarray(cvar(v, 0.5)), [5.0, 7.0], rtol=EXACT)
    for bad in (0.0, 1.5, -0.1):
        with pytest.raises(ScenarioError, match="alpha"):
            cvar(v, bad)


@pytest.mark.parametrize("name, n_params", [("impedance", 6), ("impedance+pd", 10),
                                            ("per-arm+pd", 16)])
def test_random_search_box_and_seed(name, n_params):
    space = search_space(name, 2)
    lo, hi = space_box(space)
    assert lo.shape == (n_params,) and np.all(hi > lo)
    x = random_params(space, 4000, seed=3)
    assert x.shape == (4000, n_params)
    assert np.all(x >= lo) and np.all(x <= hi)
    np.testing.assert_array_equal(x, random_params(space, 4000, seed=3))
    assert not np.array_equal(x, random_params(space, 4000, seed=4))
    # Log-uniform: the fraction in the lower half of each log range is 0.5 with a
    # standard error of 0.5 / sqrt(4000) = 0.0079; 5 standard errors allowed.
    lower = ((x - lo) / (hi - lo) < 0.5).mean(0)
    assert np.all(np.abs(lower - 0.5) < 5 * 0.5 / np.sqrt(4000))


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


@pytest.mark.parametrize("budget, expected_steps", [(3.5, 3), (3.0, 3), (0.5, 1)])
def test_run_to_budget_stops_before_passing_the_budget(budget, expected_steps):
    clock = FakeClock()
    losses = iter([5.0, 7.0, 2.0, 3.0, 1.0, 0.5])

    def step(k):
        clock.t += 1.0  # every step costs one second
        v = next(losses)
        return 4, np.array([v]), np.array([[float(k)]])

    tr = run_to_budget(step, budget, SearchTrace("test"), clock=clock)
    assert len(tr.wall_s) == expected_steps
    assert tr.wall_s == [1.0 * (k + 1) for k in range(expected_steps)]
    assert tr.rollouts == [4 * (k + 1) for k in range(expected_steps)]
    # best so far is monotone and remembers its parameters
    assert tr.best == list(np.minimum.accumulate([5.0, 7.0, 2.0][:expected_steps]))
    assert tr.best_params[0] == (2.0 if expected_steps >= 3 else 0.0)


@pytest.mark.parametrize("max_steps, expected_steps", [(2, 2), (1, 1), (10, 6)])
def test_run_to_budget_stops_at_max_steps(max_steps, expected_steps):
    """An unlimited budget with a step count: exactly that many steps (6 when the
    budget, 6.5 s of 1 s steps, ends first)."""
    clock = FakeClock()

    def step(k):
        clock.t += 1.0
        return 1, np.array([float(-k)]), np.array([[float(k)]])

    tr = run_to_budget(step, 6.5, SearchTrace("test"), clock=clock, max_steps=max_steps)
    assert len(tr.wall_s) == expected_steps


@pytest.fixture(scope="module")
def evaluator(scenario):
    ics = ic_samples(2, seed=0, dtype=np.float64)
    return PopulationEvaluator(scenario, search_space("impedance+pd", 2),
                               TuneOptions(duration=TINY), ics, alpha=0.5)


def test_evaluator_scores_every_set_on_every_state(evaluator):
    params = random_params(evaluator.space, 3, seed=0)
    out = evaluator(params)
    assert out["per_ic"].shape == (3, 2) and out["loss"].shape == (3,)
    # alpha = 0.5 of two states: the worse of the two
    np.testing.assert_allclose(out["loss"], out["per_ic"].max(1), rtol=EXACT)
    assert evaluator.rollouts == 6


def test_evaluator_scores_what_the_tuner_differentiates(scenario, bundle):
    """The forward evaluator and the Tuner score one objective: for a run shorter than
    the hold time neither judges the hold, so the two agree on the same sets and states.
    0.1 s: long enough for the plates to touch (at 0.02 s the gains do not matter yet).
    The tuner's objective is evaluated forward only, as its step evaluates it before
    differentiating (a gradient compile would cost minutes here and test nothing more:
    test_tune.py checks that gradient against finite differences).
    Tolerance: two separately compiled float64 programs (a batched scan against the
    tuner's checkpointed one) of 50 steps, summing in different orders; measured apart
    by about 4e-12 of the loss, 1e-9 leaves room for the contact dynamics to amplify
    that rounding differently elsewhere."""
    from diffcapture import Tuner, gains_of
    from diffcapture.conditions import as_batch

    ics = ic_samples(2, seed=0, dtype=np.float64)
    ev = PopulationEvaluator(scenario, search_space("impedance+pd", 2),
                             TuneOptions(duration=0.1), ics, alpha=0.5)
    params = random_params(ev.space, 2, seed=5)
    ours = ev(params)
    assert abs(ours["loss"][0] / ours["loss"][1] - 1) > 0.1  # the gains matter here
    options = dataclasses.replace(ev.options, per_arm=False, tune_base_pd=True)
    tuner = Tuner(bundle, options, alpha=ev.alpha)
    gains = gains_of(ev.space, params, ev.fixed)  # numpy, as the tuner's encode takes it
    encoded = tuner.space.encode(gains)
    states = as_batch(ev.ics, jnp.float64)
    theirs = jax.jit(jax.vmap(lambda p, g: tuner.objective(p, g, states)[0]))(encoded, gains)
    np.testing.assert_allclose(ours["loss"], np.asarray(theirs), rtol=1e-9)


def test_cells_objective_puts_the_states_passed_first():
    failed = np.array([3, 2, 2, 0, 1, 1])
    value = np.array([1.0, 5e4, 10.0, 7e8, np.inf, np.nan])
    out = cells_objective(value, failed)
    # v / (1 + v) in [0, 1), one division and one addition: a few ulp of failed + 1
    np.testing.assert_allclose(out[:4], failed[:4] + value[:4] / (1 + value[:4]),
                               rtol=EXACT)
    assert np.all(out[:4] >= failed[:4]) and np.all(out[:4] < failed[:4] + 1)
    # one state more passed beats any CVaR; among equal counts the lower CVaR wins
    assert out[3] < out[2] < out[1] < out[0]
    assert np.isinf(out[4]) and np.isinf(out[5])


def test_evaluator_cells_aggregate_is_the_same_rollouts_scored_by_count(scenario, evaluator):
    params = random_params(evaluator.space, 3, seed=0)
    plain = evaluator(params)
    by_cells = PopulationEvaluator(scenario, evaluator.space, evaluator.options,
                                   evaluator.ics, alpha=0.5, aggregate="cells")(params)
    # The same compiled rollouts on the same inputs: identical CVaR and pass fractions.
    np.testing.assert_array_equal(by_cells["cvar"], plain["loss"])
    np.testing.assert_array_equal(by_cells["pass_fraction"], plain["pass_fraction"])
    failed = np.rint(evaluator.n_ics * (1 - plain["pass_fraction"]))
    np.testing.assert_array_equal(by_cells["loss"], cells_objective(plain["loss"], failed))
    with pytest.raises(ValueError, match="aggregate: 'count' is not one of cvar, cells"):
        PopulationEvaluator(scenario, evaluator.space, evaluator.options, evaluator.ics,
                            aggregate="count")


def test_evaluator_saturation_reaches_the_rollout(scenario, monkeypatch):
    """saturation="clip" ranks on the physical clip the verdicts use: the evaluator asks
    run_batch for it (and for "smooth" by default), and its scores are those of the
    clipped rollouts. (Over a few steps the two saturations' scores can agree to float
    precision, so the request itself is what is checked.)"""
    import diffcapture.search as search
    from diffcapture.batch import run_batch
    from diffcapture.search_box import gains_of

    asked = []

    def spy(*args, **kwargs):
        asked.append(kwargs["saturation"])
        return run_batch(*args, **kwargs)

    monkeypatch.setattr(search, "run_batch", spy)
    limited = scenario.replace(actuators=dataclasses.replace(scenario.actuators, limits=True))
    space = search_space("impedance", 2)
    ics = ic_samples(1, seed=0, dtype=np.float64)
    params = random_params(space, 2, seed=0)
    options = TuneOptions(duration=TINY)
    clipped = PopulationEvaluator(limited, space, options, ics, saturation="clip")
    got = clipped(params)
    PopulationEvaluator(limited, space, options, ics)(params)
    assert asked == ["clip", "smooth"]
    run = run_batch(limited, gains_of(space, params, clipped.fixed),
                    jax.tree_util.tree_map(lambda x: np.tile(x, 2), clipped.ics),
                    duration=TINY, saturation="clip")
    np.testing.assert_array_equal(got["per_ic"][:, 0], clipped.score(run.result)[0])
    with pytest.raises(ValueError, match="saturation: 'hard' is not one of clip, smooth"):
        PopulationEvaluator(limited, space, options, ics, saturation="hard")


def test_one_cma_es_generation_through_the_evaluator(evaluator):
    pytest.importorskip("evosax")
    from diffcapture.search import cma_generation

    g = cma_generation(evaluator, population=4, seed=0)
    lo, hi = space_box(evaluator.space)
    assert g["params"].shape == (4, 10)
    assert np.all(g["params"] >= lo) and np.all(g["params"] <= hi)
    assert np.all(np.isfinite(g["loss"]))
    # The generation's scores are the evaluator's own, rollout for rollout.
    np.testing.assert_array_equal(g["loss"], evaluator(g["params"])["loss"])
    # CMA-ES's new mean is old mean + sum_i w_i (x_i - old mean) over the better half,
    # w_i >= 0 summing to at most 1 (Hansen's Eq. 42, c_m = 1; tied losses share a rank):
    # inside the bounding box of the candidates and the old mean (the box centre), and
    # moved. Tolerance: float32 rounding of box coordinates times the widest log range.
    pts = np.vstack([g["params"], (lo + hi) / 2])
    tol = 1e-6 * np.max(hi - lo)
    assert np.all(g["mean"] >= pts.min(0) - tol) and np.all(g["mean"] <= pts.max(0) + tol)
    assert np.linalg.norm(g["mean"] - (lo + hi) / 2) > tol


def test_truncated_rollout_keeps_the_primal_and_a_gradient(bundle, scenario):
    """The truncated rollout computes the same loss as `simulate`, and its derivative
    through the differentiated first chunk is finite and non-zero."""
    gains = make_gains(scenario)
    ic = jax.tree_util.tree_map(lambda x: x[0], ic_samples(1, seed=2, dtype=jnp.float64))

    def loss(scale, td):
        g = jax.tree_util.tree_map(lambda x: x * scale, gains)
        acc, _ = simulate_truncated(bundle, g, ic, duration=TINY, differentiated_s=td,
                                    chunk_steps=5)
        return acc.excess.sum() + acc.integral.sum()

    acc, _ = simulate(bundle, gains, ic, duration=TINY, chunk_steps=5)
    one = jnp.asarray(1.0)
    value, tangent = jax.jvp(lambda s: loss(s, 0.01), (one,), (one,))
    # Same operations in the same order: equal to the rounding of separately compiled
    # programs (a few ulp of each of the 10 steps' sums).
    np.testing.assert_allclose(value, acc.excess.sum() + acc.integral.sum(), rtol=1e-12)
    # The first 0.01 s (1 of 2 chunks) is differentiated: a finite, non-zero derivative.
    assert np.isfinite(tangent) and tangent != 0.0


def test_benchmark_keeps_finished_methods_when_stopped(tmp_path, monkeypatch):
    """A run stopped after its searches (here: the verdicts fail) keeps each finished
    method in the partial file."""
    import diffcapture
    import robust_tuning

    def stopped(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(diffcapture, "table3_pass_counts", stopped)
    with pytest.raises(KeyboardInterrupt):
        # Two seeds of one method (CMA-ES would need the optional evosax).
        robust_tuning.main([
            "--spaces", "impedance", "--methods", "random search", "--repeats", "2",
            "--duration", str(TINY), "--verdict-duration", str(TINY), "--budget-s", "0.01",
            "--population", "3", "--ics", "samples:1", "--mc-samples", "2",
            "--out", str(tmp_path)])
    (partial,) = tmp_path.glob("*.partial.json")
    saved = json.loads(partial.read_text())
    assert [(m["method"], m["seed"]) for m in saved["methods"]] == [
        ("random search", 0), ("random search", 1)]
    assert all(np.isfinite(m["best_objective"]) for m in saved["methods"])


def test_benchmark_json_schema_on_a_tiny_run(scenario, tmp_path):
    import robust_tuning

    result = robust_tuning.main([
        "--spaces", "impedance", "--methods", "random search,CMA-ES",
        "--duration", str(TINY), "--verdict-duration", str(TINY), "--budget-s", "0.01",
        "--population", "3", "--ics", "samples:1", "--mc-samples", "2",
        "--out", str(tmp_path)])
    files = sorted(p.name for p in tmp_path.iterdir())
    assert any(f.endswith(".json") for f in files) and any(f.endswith(".png") for f in files)
    saved = json.loads(next(tmp_path.glob("*.json")).read_text())
    assert saved["device"] == result["device"]
    # The benchmark tunes and judges with the actuators limited (the scenario default is
    # unlimited) and knows how many Table 3 cells any gains could pass.
    assert saved["objective"]["actuator_limits"] == "on"
    assert saved["verdict"]["impulse_bound_feasible_count"] == 20
    assert saved["methods"]
    for m in saved["methods"]:
        for key in ("space", "method", "wall_s", "rollouts", "best_objective",
                    "table3_pass_count"):
            assert key in m
        assert 0 <= m["table3_pass_count"] <= 30
        # its best set as a gains file that `range --gains` reads back, exactly (repr)
        row = load_gains_row(tmp_path / m["gains_file"], scenario, per_arm=True)
        for key in ("m_T", "k_R", "kp_T", "kd_R"):
            assert row[key] == m["best_gains"][key]
        # a budget shorter than one step: exactly one step ran
        assert m["steps"] == 1 and m["rollouts"] == 3
        # judged on the same 2 Monte-Carlo samples as the defaults: k of 2, Wilson's interval
        k = m["montecarlo_success"] * 2
        assert k in (0.0, 1.0, 2.0)
        np.testing.assert_allclose(m["montecarlo_interval"], wilson_interval(int(k), 2),
                                   rtol=EXACT)
    assert saved["montecarlo"]["n_samples"] == 2
    assert not list(tmp_path.glob("*.partial.json"))  # replaced by the full result
    assert 0.0 <= saved["montecarlo"]["defaults_success"] <= 1.0
    # --replot draws the figure again from the JSON alone
    png = next(tmp_path.glob("*.png"))
    png.unlink()
    json_path = next(tmp_path.glob("*.json"))
    assert robust_tuning.main(["--replot", str(json_path)]) == {"figure": str(png)}
    assert png.is_file() and png.stat().st_size > 0


def test_replot_refuses_what_is_not_a_result(tmp_path):
    import robust_tuning

    bad = tmp_path / "bad.json"
    bad.write_text('{"methods": []}')
    for path in (bad, tmp_path / "missing.json"):
        with pytest.raises(SystemExit, match="--replot: .* is not a readable robust_tuning "
                                             "result"):
            robust_tuning.main(["--replot", str(path)])


@pytest.mark.parametrize("saturation", ["smooth", "clip"])
def test_benchmark_cells_aggregate_runs_only_the_derivative_free_methods(tmp_path, saturation):
    import robust_tuning

    result = robust_tuning.main([
        "--spaces", "impedance", "--methods", "random search,gradient,hybrid",
        "--aggregate", "cells", "--search-saturation", saturation,
        "--duration", str(TINY), "--verdict-duration", str(TINY),
        "--budget-s", "0.01", "--population", "3", "--ics", "samples:1",
        "--mc-samples", "0", "--out", str(tmp_path)])
    assert [m["method"] for m in result["methods"]] == ["random search"]
    assert result["objective"]["saturation"] == saturation
    assert result["montecarlo"] is None and result["methods"][0]["montecarlo_success"] is None
    assert result["objective"]["aggregate"].startswith("states failed")
    (m,) = result["methods"]
    # best objective = states failed + a squashed CVaR in [0, 1)
    failed = int(np.floor(m["best_objective"]))
    assert m["objective_states_passed"] == 1 - failed and failed in (0, 1)


def test_benchmark_clip_saturation_skips_the_gradient_methods(tmp_path, capsys):
    """The clip has no gradient where it binds, so under --search-saturation clip the
    gradient and the hybrid are skipped (with a message naming the flag) whatever the
    aggregate; the mean objective is kept."""
    import robust_tuning

    result = robust_tuning.main([
        "--spaces", "impedance", "--methods", "random search,gradient,hybrid",
        "--search-saturation", "clip", "--duration", str(TINY),
        "--verdict-duration", str(TINY), "--budget-s", "0.01", "--population", "3",
        "--ics", "samples:1", "--mc-samples", "0", "--out", str(tmp_path)])
    assert [m["method"] for m in result["methods"]] == ["random search"]
    assert result["objective"]["saturation"] == "clip"
    assert result["objective"]["aggregate"].startswith("CVaR")
    out = capsys.readouterr().out
    assert "gradient skipped: --search-saturation clip is not differentiable" in out
    assert "hybrid skipped: --search-saturation clip is not differentiable" in out


def test_benchmark_hybrid_follows_its_first_phase_then_the_gradient(tmp_path):
    """With the same seed, the hybrid's first phase is the first-phase method's own run;
    then one gradient iteration from its best sets (the first always runs), which can only
    keep or lower the best objective so far."""
    import robust_tuning

    result = robust_tuning.main([
        "--spaces", "impedance", "--methods", "random search,hybrid",
        "--hybrid-from", "random search", "--duration", str(TINY),
        "--verdict-duration", str(TINY), "--budget-s", "0.01", "--population", "3",
        "--starts", "2", "--ics", "samples:1", "--mc-samples", "0",
        "--out", str(tmp_path)])
    search, hybrid = result["methods"]
    assert hybrid["method"] == "hybrid" and hybrid["hybrid_from"] == "random search"
    # the same draws through the same compiled evaluator: the same numbers, exactly
    assert hybrid["trace"]["best"][0] == search["trace"]["best"][0]
    assert hybrid["gradient_from_s"] == hybrid["trace"]["wall_s"][0]
    # one population of 3 x 1 state, then one iteration of 2 starts x 1 state
    assert hybrid["steps"] == 2 and hybrid["rollouts"] == 3 + 2
    assert hybrid["trace"]["best"][1] <= hybrid["trace"]["best"][0]
    assert hybrid["compile_s"] > 0


def test_benchmark_gradient_with_a_line_search(tmp_path):
    """--line-search: each step is one gradient at every start and the objective at every
    step size along it, in one batch; the entry says which descent ran."""
    import robust_tuning

    result = robust_tuning.main([
        "--spaces", "impedance", "--methods", "gradient", "--line-search", "0.01,0.1",
        "--duration", str(TINY), "--verdict-duration", str(TINY), "--budget-s", "0.01",
        "--starts", "2", "--ics", "samples:1", "--mc-samples", "0",
        "--out", str(tmp_path)])
    (m,) = result["methods"]
    assert m["descent"] == "line search over steps [0.01, 0.1]"
    # one step: 2 starts x 1 state, differentiated once and at 2 step sizes
    assert m["steps"] == 1 and m["rollouts"] == 2 * (1 + 2)
    assert np.isfinite(m["best_objective"])
    with pytest.raises(SystemExit):
        robust_tuning.main(["--line-search", "0.1,-1"])

    # experiments/gradient_probe.py on that run's best set: the Tuner and the evaluator
    # score the set alike, and a descent step never ends above where it started
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "experiments"))
    import gradient_probe

    out = gradient_probe.main([str(next(tmp_path.glob("robust_tuning-*.json"))),
                               "--method", "gradient", "--duration", str(TINY),
                               "--steps", "0.001", "--descend", "1",
                               "--out", str(tmp_path / "probe.json")])
    at = out["loss_at_set"]
    np.testing.assert_allclose(at["tuner"], at["evaluator"], rtol=1e-9)
    assert len(out["gradient"]) == 6 and out["gradient_norm"] > 0
    assert out["descent"]["best"][0] <= at["evaluator"] * (1 + 1e-9)
    assert out["descent"]["gradient"] == "forward-mode autodiff"
    # the same descent along the smoothed gradient, its draws' cost counted
    out = gradient_probe.main([str(next(tmp_path.glob("robust_tuning-*.json"))),
                               "--method", "gradient", "--duration", str(TINY),
                               "--steps", "0.001", "--descend", "1", "--smoothed", "0.03:2",
                               "--out", str(tmp_path / "probe-smoothed.json")])
    assert out["descent"]["gradient"] == {"smoothed_sigma": 0.03, "pairs": 2, "seed": 0}
    assert out["descent"]["rollouts"] == [1 * (5 + 3)]  # 1 set x 1 state x (5 + 3 steps)
    assert out["descent"]["best"][0] <= out["loss_at_set"]["evaluator"] * (1 + 1e-9)
    with pytest.raises(SystemExit):
        gradient_probe.main(["x.json", "--smoothed", "0.03"])


def test_benchmark_smoothed_gradient_runs_on_the_cells_objective(tmp_path, capsys):
    """--smoothed needs no differentiable objective: with --aggregate cells the gradient
    method runs (it is skipped without --smoothed), each step costing every start its
    2 x pairs + 1 evaluations and the step sizes; the entry says which gradient ran."""
    import robust_tuning

    result = robust_tuning.main([
        "--spaces", "impedance", "--methods", "gradient", "--line-search", "0.01,0.1",
        "--smoothed", "0.03:2", "--aggregate", "cells",
        "--duration", str(TINY), "--verdict-duration", str(TINY), "--budget-s", "0.01",
        "--starts", "2", "--ics", "samples:1", "--mc-samples", "0",
        "--out", str(tmp_path)])
    (m,) = result["methods"]
    assert m["gradient"] == ("Gaussian-smoothed, sigma 0.03 (log-gain units), "
                             "2 antithetic pairs")
    # one step: 2 starts x 1 state x (5 evaluations for the gradient + 2 step sizes)
    assert m["steps"] == 1 and m["rollouts"] == 2 * (5 + 2)
    assert np.isfinite(m["best_objective"])
    for bad, says in ((["--smoothed", "0.03:2"], "only with --line-search"),
                      (["--line-search", "0.1", "--smoothed", "0.03"], "SIGMA:PAIRS"),
                      (["--line-search", "0.1", "--smoothed", "-1:2"], "SIGMA:PAIRS")):
        with pytest.raises(SystemExit):
            robust_tuning.main(bad)
        assert says in capsys.readouterr().err


def test_benchmark_repeats_every_method_with_the_next_seeds(scenario, tmp_path, capsys):
    """--repeats 2 runs each method with seeds 5 and 6 in one process: an entry per seed
    and method, in that order, each with its own gains file and Monte-Carlo name; random
    search's draws follow the seed, so the two draws differ; a figure line per entry."""
    import robust_tuning

    result = robust_tuning.main([
        "--spaces", "impedance", "--methods", "random search,gradient",
        "--line-search", "0.1", "--smoothed", "0.03:1", "--seed", "5", "--repeats", "2",
        "--duration", str(TINY), "--verdict-duration", str(TINY), "--budget-s", "0.01",
        "--population", "3", "--starts", "1", "--ics", "samples:1", "--mc-samples", "2",
        "--out", str(tmp_path)])
    entries = result["methods"]
    assert [(m["method"], m["seed"]) for m in entries] == [
        ("random search", 5), ("gradient", 5), ("random search", 6), ("gradient", 6)]
    assert result["repeats"] == 2
    assert len({m["gains_file"] for m in entries}) == 4
    for m in entries:
        assert m["gains_file"].endswith(f"-seed{m['seed']}.toml")
        assert (tmp_path / m["gains_file"]).is_file()
        assert m["montecarlo_success"] is not None
    searches = [m for m in entries if m["method"] == "random search"]
    assert searches[0]["best_params"] != searches[1]["best_params"]
    out = capsys.readouterr().out
    assert "impedance: random search, seed 6: best" in out
    with pytest.raises(SystemExit):
        robust_tuning.main(["--repeats", "0"])
    assert "--repeats: 0 is out of range: allowed an integer >= 1" in capsys.readouterr().err


def test_deterministic_flag_is_added_before_jax_starts_and_refused_after(monkeypatch):
    """--deterministic puts XLA's deterministic-ops flag into XLA_FLAGS (once) while the
    backends have not started; in this process they have, so the benchmark refuses it by
    name rather than run without it."""
    import robust_tuning
    from jax._src import xla_bridge

    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_triton_gemm_any=true")
    monkeypatch.setattr(xla_bridge, "backends_are_initialized", lambda: False)
    robust_tuning._request_deterministic_ops()
    robust_tuning._request_deterministic_ops()
    assert os.environ["XLA_FLAGS"].split() == ["--xla_gpu_triton_gemm_any=true",
                                               robust_tuning.DETERMINISTIC_OPS]
    monkeypatch.setenv("XLA_FLAGS", "")
    monkeypatch.setattr(xla_bridge, "backends_are_initialized", lambda: True)
    with pytest.raises(SystemExit, match="--deterministic"):
        robust_tuning.main(["--deterministic", "--mc-samples", "0"])


def test_objective_states_by_name(scenario):
    """The layout's 30 cells, the 20 of them the impulse bound allows at the default pose
    (the cells `layout_feasible` marks, in layout order), or N samples; anything else is
    refused naming the field."""
    from diffcapture.conditions import table3_layout
    from diffcapture.envelope import layout_feasible

    every = objective_states("table3", scenario)
    feasible = objective_states("table3-feasible", scenario)
    keep = layout_feasible(scenario, table3_layout()).ravel()
    assert every.vx.shape == (30,) and feasible.vx.shape == (int(keep.sum()),) == (20,)
    np.testing.assert_array_equal(np.asarray(feasible.vx), np.asarray(every.vx)[keep])
    np.testing.assert_array_equal(np.asarray(feasible.rate), np.asarray(every.rate)[keep])
    assert objective_states("samples:3", scenario).vx.shape == (3,)
    # one head-on cell: the same state as the layout's own (12.5 cm/s, 2 deg/s)
    one = objective_states("cell:12.5,2", scenario)
    at = int(np.flatnonzero((np.abs(np.asarray(every.vx) + 0.125) < 1e-12)
                            & (np.abs(np.asarray(every.rate) - np.radians(2.0)) < 1e-12))[0])
    for field in ("vx", "vy", "rate"):
        np.testing.assert_array_equal(np.asarray(getattr(one, field)),
                                      np.asarray(getattr(every, field))[at:at + 1])
    for bad in ("samples:0", "samples:x", "table2", "", "cell:0,2", "cell:5", "cell:a,b",
                "cell:5,nan"):
        with pytest.raises(ValueError, match="ics"):
            objective_states(bad, scenario)


def test_benchmark_refuses_bad_arguments(capsys):
    import robust_tuning

    with pytest.raises(SystemExit) as e:
        robust_tuning.main(["--alpha", "2"])
    assert e.value.code == 2
    assert "--alpha" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="--ics: 'cell:5' is out of range"):
        robust_tuning.main(["--ics", "cell:5", "--mc-samples", "0"])


def test_determinism_compare_finds_every_kind_of_difference():
    """benchmarks/determinism.py's comparison on constructed repeats: one element's
    accumulator bit, a relative J change and a verdict flip are each counted; equal NaNs
    are not a difference."""
    import determinism

    leaves = [np.array([[1.0, np.nan], [2.0, 3.0], [4.0, 5.0]])]
    J = np.array([10.0, 20.0, 40.0])
    passed = np.array([True, False, True])
    same = determinism.compare((leaves, J, passed), ([leaves[0].copy()], J.copy(),
                                                      passed.copy()))
    assert same["elements_differing"] == 0 and same["max_relative_J_difference"] == 0.0
    other = leaves[0].copy()
    other[1, 1] = np.nextafter(3.0, 4.0)  # one ulp in element 1
    d = determinism.compare((leaves, J, passed),
                            ([other], np.array([10.0, 21.0, 40.0]),
                             np.array([True, True, True])))
    assert d["elements_differing"] == 1 and d["verdicts_flipped"] == 1
    assert abs(d["max_relative_J_difference"] - 0.05) <= EXACT
    assert d["elements_J_differing_over_1e-3"] == 1


def test_determinism_benchmark_on_the_cpu_repeats_bit_for_bit(tmp_path):
    """A tiny run of the script: its JSON names the device and the flags, and on the CPU
    (XLA's CPU backend sums in a fixed order) the repeats are identical."""
    import determinism

    # The default dynamics named explicitly: the override reaches the scenario and the
    # JSON without a second program to compile.
    result = determinism.main(["--sets", "1", "--duration", str(TINY), "--repeats", "2",
                               "--set", "simulation.dynamics=mjx", "--out", str(tmp_path)])
    saved = json.loads(next(tmp_path.glob("determinism-*.json")).read_text())
    assert saved["device"] == result["device"] and "xla_flags" in saved
    assert saved["batch"]["overrides"] == ["simulation.dynamics=mjx"]
    assert saved["batch"]["dynamics"] == "mjx"
    assert saved["batch"]["elements"] == 30 and len(saved["wall_s"]) == 2
    if result["platform"] == "cpu":
        assert saved["bitwise_reproducible"]
        assert saved["versus_first_repeat"][0]["elements_differing"] == 0


class _Quadratic:
    """A stand-in for PopulationEvaluator: |x - c|^2 in the impedance space's box, c its
    centre, `n_ics` objective states a set; it keeps what it was asked to evaluate."""

    def __init__(self):
        self.space = search_space("impedance", 2)
        lo, hi = space_box(self.space)
        self.centre, self.n_ics, self.asked = (lo + hi) / 2, 2, []

    def __call__(self, flat):
        self.asked.append(np.array(flat))
        return {"loss": ((np.asarray(flat) - self.centre) ** 2).sum(1)}

    def gradient(self, flat):
        return ((flat - self.centre) ** 2).sum(1), 2 * (np.asarray(flat) - self.centre)


def _ticking_clock():
    """Each step of run_to_budget "takes" exactly 1 s (it reads the clock twice)."""
    k = iter(range(1000))
    return lambda: float(next(k))


def test_line_search_descent_takes_the_largest_step_that_lowers_and_counts():
    from diffcapture.descent import line_search_descent

    ev = _Quadratic()
    lo, hi = space_box(ev.space)
    far = lo + 0.1 * (hi - lo)
    d0 = float(np.linalg.norm(far - ev.centre))
    assert d0 > 3.0
    # the second start sits at the minimum: g = 0, no direction, and nothing non-finite
    trace = line_search_descent(ev, ev.gradient, np.stack([far, ev.centre]), budget_s=2.5,
                                steps=(0.01, 0.1, 1.0), clock=_ticking_clock())
    assert len(trace.best) == 2 and trace.best == [0.0, 0.0]
    # each step: 2 starts x 2 states, once with the gradient and at 3 step sizes
    assert trace.rollouts == [16, 32]
    # the far start moved 1.0 straight at the centre each step (the box does not clip)
    first, second = (a[0:3] for a in ev.asked)  # the far start's candidates
    np.testing.assert_allclose(np.linalg.norm(first - far, axis=1), [0.01, 0.1, 1.0],
                               rtol=1e-12)
    after_one = far + (ev.centre - far) / d0  # where step 1 took it
    np.testing.assert_allclose(np.linalg.norm(second - after_one, axis=1),
                               [0.01, 0.1, 1.0], rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(second[2] - ev.centre), d0 - 2.0, rtol=1e-12)
    with pytest.raises(ValueError, match="steps"):
        line_search_descent(ev, ev.gradient, far[None], budget_s=1.0, steps=())


def test_line_search_descent_stays_and_shrinks_when_no_step_lowers():
    """A gradient that points uphill (the sign flipped): no candidate is better, so the
    point stays where it is and its step sizes shrink by `shrink` each step."""
    from diffcapture.descent import line_search_descent

    ev = _Quadratic()
    lo, hi = space_box(ev.space)
    x0 = (lo + 0.3 * (hi - lo))[None]
    uphill = lambda x: (lambda loss, g: (loss, -g))(*ev.gradient(x))  # noqa: E731
    trace = line_search_descent(ev, uphill, x0, budget_s=2.5, steps=(0.5,), shrink=3.0,
                                clock=_ticking_clock())
    loss0 = float(((x0 - ev.centre) ** 2).sum())
    assert trace.best == [loss0, loss0]
    np.testing.assert_allclose([np.linalg.norm(a[0] - x0[0]) for a in ev.asked],
                               [0.5, 0.5 / 3.0], rtol=1e-12)


class _Function(_Quadratic):
    """`_Quadratic`'s stand-in with another loss: f(flat (n, P)) -> (n,)."""

    def __init__(self, f):
        super().__init__()
        self.f = f

    def __call__(self, flat):
        self.asked.append(np.array(flat))
        return {"loss": self.f(np.asarray(flat))}


def _draws(seed, shape):
    """The normal draws a SmoothedGradient of this seed makes on its first call."""
    return np.random.Generator(np.random.PCG64(seed)).standard_normal(shape)


def test_smoothed_gradient_of_a_quadratic_is_its_gradient_through_the_draws():
    """For f = |x - c|^2, f(x + s e) - f(x - s e) = 4 s e.(x - c) exactly, so the
    estimate is (2 / K) sum_k e_k e_k^T (x - c), the exact gradient seen through the
    draws' sample covariance. Float64, |x - c| ~ 1 and s = 0.03: each difference loses
    about |f| / |difference| ~ 30 ulp, so 1e-10 relative is generous."""
    from diffcapture.descent import SmoothedGradient

    ev = _Quadratic()
    lo, hi = space_box(ev.space)
    x = np.stack([lo + 0.45 * (hi - lo), lo + 0.55 * (hi - lo)])
    sg = SmoothedGradient(ev, sigma=0.03, pairs=5, seed=3)
    loss, g = sg(x)
    e = _draws(3, (2, 5, x.shape[1]))
    expected = 2 / 5 * np.einsum("skp,skq,sq->sp", e, e, x - ev.centre)
    np.testing.assert_allclose(g, expected, rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(loss, ((x - ev.centre) ** 2).sum(1))
    # one batch of x and its 2 K neighbours; the neighbours are x +- s e
    assert len(ev.asked) == 1 and ev.asked[0].shape == (2 * 11, x.shape[1])
    np.testing.assert_allclose(ev.asked[0][1:6] - x[0], 0.03 * e[0], rtol=0, atol=1e-14)
    assert sg.evaluations_per_point == 11
    # the next call draws afresh
    sg(x)
    assert not np.array_equal(ev.asked[1][1:6] - x[0], ev.asked[0][1:6] - x[0])


def test_smoothed_gradient_sees_a_jump_that_the_pathwise_gradient_misses():
    """f = 1 where x_0 > t, 0 elsewhere: its pathwise gradient is 0 everywhere but the
    smoothed objective Phi((x_0 - t) / s) has slope phi(0.5) / s at x_0 = t - s / 2. The
    estimate is unbiased; with 4 000 pairs it lies within 5 standard errors (from the
    pairs' own spread) of that slope, and of 0 in the other coordinates."""
    from diffcapture.descent import SmoothedGradient

    sigma, pairs = 0.05, 4000
    base = _Quadratic()
    lo, hi = space_box(base.space)
    x = lo + 0.5 * (hi - lo)
    t = x[0] + sigma / 2
    ev = _Function(lambda flat: (flat[:, 0] > t).astype(float))
    _, g = SmoothedGradient(ev, sigma, pairs, seed=1)(x[None])
    e = _draws(1, (1, pairs, x.size))[0]
    f = (ev.asked[0][:, 0] > t).astype(float)
    terms = (f[1:1 + pairs] - f[1 + pairs:])[:, None] * e / (2 * sigma)
    se = terms.std(0, ddof=1) / np.sqrt(pairs)
    slope = np.exp(-0.5 * 0.5 ** 2) / np.sqrt(2 * np.pi) / sigma
    assert abs(g[0, 0] - slope) <= 5 * se[0]
    assert np.all(np.abs(g[0, 1:]) <= 5 * se[1:])
    assert g[0, 0] > 0.5 * slope  # and not by luck: 5 se is a small part of the slope
    assert 5 * se[0] < 0.2 * slope


def test_smoothed_gradient_drops_the_pairs_with_a_non_finite_loss():
    """A pair with an infinite loss at either end adds nothing and is not counted; with
    none left the estimate is NaN (unusable for the line search), the loss still given."""
    from diffcapture.descent import SmoothedGradient

    base = _Quadratic()
    lo, hi = space_box(base.space)
    x = lo + 0.5 * (hi - lo)
    sigma, pairs = 0.03, 8
    wall = x[1] + 0.5 * sigma
    quad = lambda flat: ((flat - base.centre) ** 2).sum(1)  # noqa: E731
    ev = _Function(lambda flat: np.where(flat[:, 1] > wall, np.inf, quad(flat)))
    loss, g = SmoothedGradient(ev, sigma, pairs, seed=4)(x[None])
    e = _draws(4, (1, pairs, x.size))[0]
    keep = np.abs(e[:, 1]) <= 0.5  # both ends below the wall
    assert 0 < keep.sum() < pairs
    d = quad(x + sigma * e[keep]) - quad(x - sigma * e[keep])
    np.testing.assert_allclose(g[0], d @ e[keep] / (2 * sigma * keep.sum()),
                               rtol=1e-10, atol=1e-12)
    ev_inf = _Function(lambda flat: np.full(len(flat), np.inf))
    loss, g = SmoothedGradient(ev_inf, sigma, pairs)(x[None])
    assert np.all(np.isnan(g)) and loss[0] == np.inf
    for bad in (dict(sigma=0.0, pairs=2), dict(sigma=0.1, pairs=0),
                dict(sigma=float("nan"), pairs=2), dict(sigma=0.1, pairs=1.5)):
        with pytest.raises(ValueError, match="sigma"):
            SmoothedGradient(base, **bad)


def test_clip_shrinkage_is_the_mean_shrinkage_of_a_clipped_antithetic_pair():
    """c = Phi(a) + Phi(b) - 1: 1/2 on a face, 1 far inside, and the closed form agrees
    with the mean of e (clip(e, -b, a) - clip(-e, -b, a)) / 2 by quadrature (a fine
    midpoint rule over +-12 sigma: its error is far below 1e-9)."""
    from diffcapture.descent import clip_shrinkage

    lo, hi = np.array([0.0, 0.0, 0.0, 0.0]), np.array([1.0, 1.0, 1.0, 0.05])
    x = np.array([1.0, 0.99, 0.5, 0.02])  # on a face, 0.5 sigma in, far in, narrow box
    sigma = 0.02
    c = clip_shrinkage(x, lo, hi, sigma)
    np.testing.assert_allclose(c[:3], [0.5, math.erf(0.5 / math.sqrt(2)) / 2 + 0.5, 1.0],
                               rtol=1e-12)
    n = 400_000
    e = -12 + 24 * (np.arange(n) + 0.5) / n
    w = np.exp(-0.5 * e ** 2) / math.sqrt(2 * math.pi) * 24 / n
    a, b = (hi - x) / sigma, (x - lo) / sigma
    quad = [np.sum(w * e * (np.clip(e, -bi, ai) - np.clip(-e, -bi, ai))) / 2
            for ai, bi in zip(a, b)]
    np.testing.assert_allclose(c, quad, rtol=0, atol=1e-9)
    assert clip_shrinkage(np.array([1.5]), lo[:1], hi[:1], sigma)[0] == 0.5  # outside


def test_smoothed_gradient_of_an_affine_objective_is_unbiased_at_the_box_faces():
    """f = w.x with x on the upper face in coordinate 0 and half a sigma inside the lower
    face in coordinate 1: the estimate's mean is w in every coordinate (clipping alone
    would give w_0 / 2 in the first). With 4 000 pairs it lies within 5 standard errors,
    from the pairs' own spread, of w, and the first coordinate's 5 standard errors are
    a small part of the w_0 / 2 that the rescaling corrects."""
    from diffcapture.descent import SmoothedGradient, clip_shrinkage

    sigma, pairs = 0.05, 4000
    base = _Quadratic()
    lo, hi = space_box(base.space)
    x = lo + 0.5 * (hi - lo)
    x[0], x[1] = hi[0], lo[1] + 0.5 * sigma
    w = np.linspace(1.0, -1.0, x.size)
    ev = _Function(lambda flat: flat @ w)
    _, g = SmoothedGradient(ev, sigma, pairs, seed=6)(x[None])
    e = _draws(6, (1, pairs, x.size))[0]
    f = ev.asked[0] @ w
    terms = (f[1:1 + pairs] - f[1 + pairs:])[:, None] * e / (
        2 * sigma * clip_shrinkage(x, lo, hi, sigma))
    np.testing.assert_allclose(g[0], terms.mean(0), rtol=1e-10, atol=1e-12)
    se = terms.std(0, ddof=1) / np.sqrt(pairs)
    assert np.all(np.abs(g[0] - w) <= 5 * se)
    assert 5 * se[0] < 0.25 * abs(w[0])  # so w_0 / 2 would have been caught


@pytest.mark.parametrize("text", ["0.03", "0:4", "-1:4", "0.03:0", "0.03:1.5", "a:b", "nan:4"])
def test_parse_smoothing_refuses_what_is_not_sigma_pairs(text):
    from diffcapture.tune_options import parse_smoothing

    assert parse_smoothing("0.03:4") == (0.03, 4) and parse_smoothing(None) is None
    with pytest.raises(ValueError, match="--smoothed: .* allowed SIGMA:PAIRS"):
        parse_smoothing(text)


def test_line_search_descent_on_a_smoothed_gradient_descends_and_counts_its_cost():
    from diffcapture.descent import SmoothedGradient, line_search_descent

    ev = _Quadratic()
    lo, hi = space_box(ev.space)
    x0 = (lo + 0.3 * (hi - lo))[None]
    sg = SmoothedGradient(ev, sigma=0.05, pairs=4, seed=0)
    trace = line_search_descent(ev, sg, x0, budget_s=3.0, steps=(0.1, 0.3),
                                clock=_ticking_clock())
    # each step: 1 start x 2 states x (9 gradient evaluations + 2 step sizes)
    assert trace.rollouts == [22, 44, 66]
    loss0 = float(((x0 - ev.centre) ** 2).sum())
    assert trace.best[-1] < trace.best[0] <= loss0


def test_line_search_descent_counts_a_better_neighbour_but_moves_along_the_line():
    """From far off the quadratic's centre, with neighbours 0.5 away and a line search
    of 1e-6 steps, some neighbour beats every line candidate: the trace's best is that
    neighbour (its loss and its point), while the start itself moves only 1e-6."""
    from diffcapture.descent import SmoothedGradient, line_search_descent

    ev = _Quadratic()
    lo, hi = space_box(ev.space)
    x0 = lo + 0.3 * (hi - lo)
    sg = SmoothedGradient(ev, sigma=0.5, pairs=4, seed=2)
    trace = line_search_descent(ev, sg, x0[None], budget_s=2.5, steps=(1e-6,),
                                clock=_ticking_clock())
    assert len(trace.best) == 2
    neighbours, candidates = ev.asked[0][1:], ev.asked[1]
    quad = lambda flat: ((flat - ev.centre) ** 2).sum(1)  # noqa: E731
    best_near = int(np.argmin(quad(neighbours)))
    assert quad(neighbours)[best_near] < quad(candidates).min() < quad(x0[None])[0]
    assert trace.best[0] == quad(neighbours)[best_near]
    everything = np.concatenate(ev.asked)  # both steps' points, neighbours and lines
    assert trace.best[1] == quad(everything).min()
    np.testing.assert_array_equal(trace.best_params, everything[np.argmin(quad(everything))])
    np.testing.assert_array_equal(sg.neighbours[0], ev.asked[2][1:])  # the last call's
    assert np.linalg.norm(ev.asked[2][0] - x0) <= 1e-6 * (1 + 1e-9)  # moved along -g only


def test_gain_box_overrides_one_range_and_refuses_bad_ones():
    from diffcapture.search_box import GAIN_BOX, gain_box, parse_box

    box = gain_box(parse_box(["k_R=1.25:30000", " m_T = 1:400"]))
    assert box["k_R"] == (1.25, 30000.0) and box["m_T"] == (1.0, 400.0)
    assert all(box[k] == v for k, v in GAIN_BOX.items() if k not in ("k_R", "m_T"))
    space = search_space("per-arm+pd", 2)
    lo, hi = space_box(space, box)
    lo0, hi0 = space_box(space)
    changed = [n for j, n in enumerate(space.names) if (lo[j], hi[j]) != (lo0[j], hi0[j])]
    assert changed == ["m_T_arm1", "k_R_arm1", "m_T_arm2", "k_R_arm2"]
    assert abs(hi[space.names.index("k_R_arm2")] - np.log(30000.0)) <= EXACT * 11
    for bad, match in (("k_X=1:2", "k_X"), ("k_R=2:1", "k_R"), ("k_R=0:1", "k_R"),
                       ("k_R=1-2", "NAME=LOW:HIGH"), ("k_R=a:b", "NAME=LOW:HIGH"),
                       ("k_R=1:inf", "k_R")):
        with pytest.raises(ScenarioError, match=match):
            parse_box([bad])


def test_start_params_round_trips_a_gains_file_and_refuses_what_a_box_would_move(
        scenario, tmp_path):
    from diffcapture.gains_io import gains_toml_text, load_gains
    from diffcapture.search_box import gain_box, gains_of, start_params

    space = search_space("per-arm+pd", 2)
    flat = random_params(space, 1, seed=11)[0]
    gains = jax.tree_util.tree_map(lambda x: np.asarray(x)[0],
                                   gains_of(space, flat[None], make_gains(scenario)))
    from diffcapture.gains_io import tables_from_gains
    path = tmp_path / "set.toml"
    path.write_text(gains_toml_text(tables_from_gains(gains)))
    back = start_params(space, load_gains(path, scenario))
    # exp then log, written with repr: a few ulp of log-gains of order 10
    np.testing.assert_allclose(back, flat, rtol=0, atol=EXACT * 10)
    # a set beyond a gain's bound: named, with the way out (the default box ends at 3000)
    high = dataclasses.replace(gains, impedance=dataclasses.replace(
        gains.impedance, k_R=np.array([5000.0, 10.0])))
    with pytest.raises(ScenarioError, match=r"k_R_arm1 = 5000 .*--box k_R="):
        start_params(space, high)
    inside = start_params(space, high, gain_box({"k_R": (1.0, 1e4)}))
    assert abs(inside[space.names.index("k_R_arm1")] - np.log(5000.0)) <= EXACT * 10
    # a search's set at a bound, rounded to float32 just past it (m_T's bound is 200:
    # 200.00001525878906 is its float32 neighbour above), starts at the bound; a gain
    # 1e-5 past it is a different set and is refused
    j = space.names.index("m_T_arm2")
    lo, hi = space_box(space)
    for past, accepted in ((float(np.nextafter(np.float32(200.0), np.float32(300.0))), True),
                           (200.0 * (1 + 1e-5), False)):
        edge = dataclasses.replace(gains, impedance=dataclasses.replace(
            gains.impedance, m_T=np.array([50.0, past])))
        if accepted:
            assert start_params(space, edge)[j] == hi[j] == np.log(200.0)
        else:
            with pytest.raises(ScenarioError, match=r"m_T_arm2 = 200.002 .*--box m_T="):
                start_params(space, edge)
    # arms that differ cannot start a shared space
    with pytest.raises(ScenarioError, match="differ between the arms"):
        start_params(search_space("impedance", 2), high)


@pytest.mark.parametrize("box", [None, {"k_R": (1.25, 3e4), "c_R": (125.0, 2e6),
                                   "c_T": (12.5, 2e4), "m_T": (0.25, 200.0)}])
def test_start_params_takes_a_set_a_float32_search_wrote_at_every_bound(scenario, box):
    """A search's best set at a bound is its float64 log gain rounded to float32, then
    exp in float32: it is taken, for every gain at either bound, and starts inside the
    box within that rounding (half a float32 spacing of the log gain, plus eps32 for an
    exp good to an ulp)."""
    from diffcapture.search_box import gain_box, gains_of, start_params

    space = search_space("per-arm+pd", 2)
    lo, hi = space_box(space, gain_box(box))
    for bound in (lo, hi):
        written = np.exp(bound.astype(np.float32)).astype(float)  # float32 exp, then repr
        gains = jax.tree_util.tree_map(
            lambda x: np.asarray(x)[0],
            gains_of(space, np.log(written)[None], make_gains(scenario)))
        start = start_params(space, gains, gain_box(box))
        assert np.all((lo <= start) & (start <= hi))
        rounding = 0.5 * np.spacing(np.abs(bound).astype(np.float32)).astype(float) \
            + float(np.finfo(np.float32).eps)
        assert np.all(np.abs(start - bound) <= rounding)


def test_random_search_from_a_start_evaluates_it_first():
    from diffcapture.search import random_search

    ev = _Quadratic()
    lo, hi = space_box(ev.space)
    start = lo + 0.37 * (hi - lo)
    trace = random_search(ev, 1.5, population=4, seed=2, start=start,
                          clock=_ticking_clock())
    np.testing.assert_array_equal(ev.asked[0][0], start)
    np.testing.assert_array_equal(ev.asked[0][1:], random_params(ev.space, 4, 2)[1:])
    assert trace.best[0] <= float(((start - ev.centre) ** 2).sum())


def test_fitness_ranks_keep_the_float64_order_that_float32_ties():
    """One failed state with CVaRs of 1.0e6 and 1.1e6: the cells objectives differ in
    float64 but round to one float32 value, so CMA-ES is told their ranks instead; a
    non-finite loss ranks last, ties keep their order."""
    from diffcapture.cmaes import fitness_ranks
    from diffcapture.search import cells_objective

    tied = cells_objective(np.array([1.1e6, 1.0e6]), np.array([1, 1]))
    assert tied[0] > tied[1] and np.float32(tied[0]) == np.float32(tied[1])
    losses = np.array([tied[0], np.nan, tied[1], 0.5, np.inf, 0.5])
    np.testing.assert_array_equal(fitness_ranks(losses), [3, 4, 2, 0, 5, 1])
    assert fitness_ranks(losses).dtype == np.float64


@pytest.mark.skipif(not __import__("importlib").util.find_spec("evosax"),
                    reason="CMA-ES needs the optional evosax")
def test_cma_es_from_a_start_evaluates_it_first():
    """A warm-started CMA-ES is never worse than its start: the start itself is the first
    generation's first candidate (and only the first generation's), so the trace's first
    best is at most the start's loss."""
    from diffcapture.search import cma_es

    ev = _Quadratic()
    lo, hi = space_box(ev.space)
    start = lo + 0.37 * (hi - lo)
    trace = cma_es(ev, 3.0, population=6, seed=1, sigma=0.25, start=start,
                   clock=_ticking_clock())
    assert len(ev.asked) == 3
    np.testing.assert_array_equal(ev.asked[0][0], start)
    assert not np.any(np.all(ev.asked[0][1:] == start, axis=1))
    assert not np.any(np.all(ev.asked[1] == start, axis=1))
    assert trace.best[0] <= float(((start - ev.centre) ** 2).sum())
    cold = _Quadratic()
    cma_es(cold, 0.5, population=6, seed=1, sigma=0.25, clock=_ticking_clock())
    assert not np.any(np.all(cold.asked[0] == start, axis=1))


@pytest.mark.skipif(not __import__("importlib").util.find_spec("evosax"),
                    reason="CMA-ES needs the optional evosax")
def test_cma_es_warm_start_centres_the_first_generation_on_the_start():
    """The distribution starts at the given set: its mean is the start (to float32 in box
    units), and a small sigma keeps every first-generation candidate near it."""
    from diffcapture.search import CMAES

    space = search_space("impedance+pd", 2)
    lo, hi = space_box(space)
    start = lo + np.linspace(0.1, 0.9, lo.size) * (hi - lo)
    opt = CMAES(space, population=16, seed=0, sigma=1e-3, start=start)
    box_units = 4 * np.finfo(np.float32).eps * (hi - lo)
    assert np.all(np.abs(opt.mean - start) <= box_units + EXACT)
    cand = opt.ask()
    # 1e-3 box units a step, 10 gains: far beyond 10 sigma is (hi - lo) * 0.02
    assert np.all(np.abs(cand - start) <= 0.02 * (hi - lo))
    with pytest.raises(ScenarioError, match="sigma"):
        CMAES(space, population=4, sigma=0.0)


def test_benchmark_warm_start_and_box_in_the_json(scenario, tmp_path):
    import robust_tuning
    from diffcapture.gains_io import gains_toml_text, tables_from_gains

    gains = jax.device_get(make_gains(scenario))
    path = tmp_path / "start.toml"
    path.write_text(gains_toml_text(tables_from_gains(gains)))
    result = robust_tuning.main([
        "--spaces", "impedance+pd", "--methods", "random search",
        "--duration", str(TINY), "--verdict-duration", str(TINY), "--budget-s", "0.01",
        "--population", "3", "--ics", "samples:1", "--mc-samples", "0",
        "--start-from", str(path), "--box", "kp_T=0.5:300", "--out", str(tmp_path),
        "--set", "target.inertia=15790", "--set", "actuators.limits=false"])
    assert result["start_from"] == str(path)
    assert result["search_box"]["kp_T"] == [0.5, 300.0]
    # --set reaches the scenario the objective and the verdicts use: limits off, and
    # twice the target's inertia leaves the impulse bound 9 of the 30 cells (20 at 1x).
    assert result["scenario_overrides"] == ["target.inertia=15790", "actuators.limits=false"]
    assert result["objective"]["actuator_limits"] == "off"
    assert result["verdict"]["impulse_bound_feasible_count"] == 9
    (m,) = result["methods"]
    # random search's first draw is the start (the defaults), whose objective is finite
    assert np.isfinite(m["best_objective"])
    header = (tmp_path / m["gains_file"]).read_text().splitlines()[0]
    assert "limits off; target.inertia=15790, actuators.limits=false" in header
    with pytest.raises(SystemExit, match="box"):
        robust_tuning.main(["--box", "kp_T=3:1", "--mc-samples", "0"])
    with pytest.raises(SystemExit):
        robust_tuning.main(["--start-from", str(tmp_path / "missing.toml")])
    with pytest.raises(SystemExit, match="actuators.base_torque_limit"):
        robust_tuning.main(["--set", "actuators.base_torque_limit=-1", "--mc-samples", "0"])
