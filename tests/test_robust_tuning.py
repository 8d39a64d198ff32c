"""benchmarks/robust_tuning.py end to end on tiny runs: its JSON, gains files, figure and
Monte-Carlo verdicts; the hybrid, line-search and smoothed descents; repeats, warm
starts, boxes and scenario overrides; and the arguments it refuses by name.

A file of its own (it was part of test_search.py) because each run compiles the
benchmark's evaluators and gradient steps: with pytest-xdist's per-file distribution
the two halves run in parallel instead of one after the other.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from diffcapture.control import make_gains
from diffcapture.gains_io import load_gains_row
from diffcapture.montecarlo import wilson_interval

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))

TINY = 0.02  # s: 10 steps at 2 ms, enough to exercise every stage of the benchmark
# A few float64 operations on values of order 1: rounding stays within a few ulp.
EXACT = 8 * np.finfo(np.float64).eps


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
    assert 0.0 <= saved["montecarlo"]["defaults_success"] <= 1.0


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


def test_benchmark_refuses_bad_arguments(capsys):
    import robust_tuning

    with pytest.raises(SystemExit) as e:
        robust_tuning.main(["--alpha", "2"])
    assert e.value.code == 2
    assert "--alpha" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="--ics: 'cell:5' is out of range"):
        robust_tuning.main(["--ics", "cell:5", "--mc-samples", "0"])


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
