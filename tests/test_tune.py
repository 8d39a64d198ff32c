"""Gradient tuning: the full pipeline's gradient (rollout -> requirements / Eq. 15 ->
objective) against central finite differences, checkpointed against plain reverse mode,
optimiser steps that lower the objective, the per-start guards, and named errors.

A gradient compile of this model costs minutes on a 2-core CPU, so the default run shares
two: one checkpointed reverse-mode step (`tuner`, 2 starts, 1 target state, 0.25 s) used
by every gradient test and by the CLI test (same shapes, so JAX's persistent cache serves
it), and one forward-mode step for the comparison of modes. The plain (un-checkpointed)
step is compared in a `slow` test.
"""

from __future__ import annotations

import dataclasses
import json
import re
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffcapture import tune as tune_module
from diffcapture.cli import main as cli_main
from diffcapture.control import make_gains, stack_gains
from diffcapture.errors import ScenarioError
from diffcapture.scenario_io import load_scenario
from diffcapture.conditions import TargetInitialState
from diffcapture.conditions import ic_grid, ic_samples
from diffcapture.gains_io import gains_toml_text, load_gains, tables_from_gains
from diffcapture.grids import table2_gains
from diffcapture.objective import GainSpace, forward_value_and_grad
from diffcapture.plots.tuning import plot_history
from diffcapture.reports.tuning import write_history_csv
from diffcapture.tune import Tuner, parse_start, perturbed_starts
from diffcapture.tune_options import FORWARD_PRIMALS, TuneOptions

# 0.25 s: contact begins at about 0.04 s, so the horizon holds the impact and its first
# rebound, in checkpointed chunks of 50 steps (the last one partly masked).
DURATION = 0.25
# The same float64 rollout compiled twice (checkpointed or not, forward or reverse mode,
# one or two initial states) may sum in a different order: a rounding difference of
# eps = 2.2e-16 an operation, carried through 125 steps of stiff contact dynamics whose
# sensitivity to the state reaches ~1e5-1e6 (the size of the log-gain gradients of this
# loss relative to the loss), and doubled by the squared hinge of the penalty. 1e-9 is
# that bound with a margin of a few; the gradient comparisons use the same figure.
SEPARATE_PROGRAMS_RTOL = 1e-9
OPTIONS = TuneOptions(iterations=4, learning_rate=0.05, duration=DURATION, chunk_steps=50,
                      tune_base_pd=True)
# Central differences in log-gain space. Measured at the default gains on this horizon
# (dt = 2 ms): h = 1e-3 matches every component whose size is above 1e-6 of the largest to
# <= 3e-5 relative; k_R's gradient is 6e-8 of the largest (the rotational stiffness hardly
# acts in 0.25 s) and below what differences resolve here, so it gets the absolute floor.
FD_STEP = 1e-3
FD_RTOL = 1e-3
FD_ATOL_OF_LARGEST = 1e-6


@pytest.fixture(scope="module")
def tuner(bundle):
    return Tuner(bundle, OPTIONS)


@pytest.fixture(scope="module")
def start(scenario):
    return make_gains(scenario)


@pytest.fixture(scope="module")
def nominal_ic(scenario):
    return TargetInitialState.from_scenario(scenario)


@pytest.fixture(scope="module")
def at_start(tuner, start, nominal_ic):
    """The objective's metrics and gradient at the default gains (both starts alike)."""
    return tuner.evaluate(stack_gains([start, start]), nominal_ic)


@pytest.fixture(scope="module")
def fd_gradient(tuner, start, nominal_ic):
    """Central differences of the loss in every log gain (one pair of starts a call)."""
    space = tuner.space
    theta = space.flatten(space.encode(jax.device_get(start)))
    fd = np.empty_like(theta)
    for j in range(len(theta)):
        plus, minus = theta.copy(), theta.copy()
        plus[j] += FD_STEP
        minus[j] -= FD_STEP
        pair = stack_gains([space.decode(space.unflatten(p), start) for p in (plus, minus)])
        loss = tuner.evaluate(pair, nominal_ic)["loss"]
        fd[j] = (loss[0] - loss[1]) / (2 * FD_STEP)
    return fd


def test_gradient_matches_central_differences_for_every_gain(tuner, at_start, fd_gradient):
    space = tuner.space
    assert space.names == ("m_T", "c_T", "k_T", "m_R", "c_R", "k_R",
                           "kp_T", "kp_R", "kd_T", "kd_R")
    analytic = space.flatten(at_start["grads"])[0]
    np.testing.assert_array_equal(space.flatten(at_start["grads"])[1], analytic)
    scale = np.max(np.abs(analytic))
    assert np.isfinite(scale) and scale > 0
    np.testing.assert_allclose(analytic, fd_gradient, rtol=FD_RTOL,
                               atol=FD_ATOL_OF_LARGEST * scale)


def test_loss_is_J_plus_penalty_and_J_is_exact(tuner, at_start):
    m = at_start
    assert np.isfinite(m["J"][0]) and m["J"][0] > 0
    # loss is J + penalty in one float64 addition on the device, recomputed here by
    # another: two roundings of 1.1e-16 relative; 1e-12 bounds them (also if XLA sums the
    # terms of J and the penalty in one reassociated sum of ~20 terms: 20 eps = 4e-15).
    np.testing.assert_allclose(m["loss"], m["J"] + m["penalty"], rtol=1e-12)
    # On 0.25 s the target is still far above 0.5 cm/s: requirement 4 must be penalised.
    assert m["margins"][0][3] < 0 and m["penalty"][0] > 0


@pytest.mark.slow  # a second reverse-mode compile of the tuner (minutes on 2 cores). The
# two programs differ only by jax.checkpoint around each chunk, which recomputes rather
# than stores; the checkpointed gradient's central-difference check above stays in the
# default run (as in test_gradients.py, whose plain-mode comparison is slow too).
def test_checkpointed_and_plain_gradients_agree(bundle, tuner, start, nominal_ic, at_start):
    plain = Tuner(bundle, dataclasses.replace(OPTIONS, checkpoint=False))
    m = plain.evaluate(stack_gains([start, start]), nominal_ic)
    np.testing.assert_allclose(m["loss"], at_start["loss"], rtol=SEPARATE_PROGRAMS_RTOL)
    np.testing.assert_allclose(plain.space.flatten(m["grads"]),
                               tuner.space.flatten(at_start["grads"]),
                               rtol=SEPARATE_PROGRAMS_RTOL, atol=0)


def test_forward_mode_gradient_equals_reverse_mode(bundle, tuner, start, nominal_ic, at_start):
    forward = Tuner(bundle, dataclasses.replace(OPTIONS, gradient="forward"))
    m = forward.evaluate(stack_gains([start, start]), nominal_ic)
    np.testing.assert_allclose(m["loss"], at_start["loss"], rtol=SEPARATE_PROGRAMS_RTOL)
    np.testing.assert_allclose(forward.space.flatten(m["grads"]),
                               tuner.space.flatten(at_start["grads"]),
                               rtol=SEPARATE_PROGRAMS_RTOL, atol=0)


@pytest.mark.slow  # a third compile of the tuner's step; the same property is checked
# fast on an analytic objective below (test_forward_primal_modes_give_value_and_grad).
def test_forward_mode_with_the_primal_per_direction_equals_reverse_mode(
        bundle, tuner, start, nominal_ic, at_start):
    forward = Tuner(bundle, dataclasses.replace(OPTIONS, gradient="forward",
                                                forward_primal="per_direction"))
    m = forward.evaluate(stack_gains([start, start]), nominal_ic)
    np.testing.assert_allclose(m["loss"], at_start["loss"], rtol=SEPARATE_PROGRAMS_RTOL)
    np.testing.assert_allclose(forward.space.flatten(m["grads"]),
                               tuner.space.flatten(at_start["grads"]),
                               rtol=SEPARATE_PROGRAMS_RTOL, atol=0)


@pytest.mark.parametrize("primal", FORWARD_PRIMALS)
def test_forward_primal_modes_give_value_and_grad(primal):
    # A smooth objective of a two-leaf PyTree with an aux PyTree, in float64: forward mode
    # along each basis direction must give jax.value_and_grad's value, aux and gradient,
    # whichever side of the directions' batch the primal is computed on. Both are the
    # same few float64 operations in another order: 1e-14 relative is tens of eps.
    def objective(p, scale):
        loss = scale * jnp.sum(jnp.sin(p["a"]) * p["b"][0]) + jnp.exp(p["b"]).sum()
        return loss, {"half": 0.5 * loss, "a_sq": p["a"] ** 2}

    params = {"a": jnp.array([0.3, -1.2, 2.0], jnp.float64), "b": jnp.array([0.7, 0.1])}
    (want, want_aux), want_grad = jax.value_and_grad(objective, has_aux=True)(params, 2.5)
    (got, got_aux), got_grad = jax.jit(forward_value_and_grad(objective, primal))(params, 2.5)
    np.testing.assert_allclose(got, want, rtol=1e-14)
    for k in want_aux:
        np.testing.assert_allclose(got_aux[k], want_aux[k], rtol=1e-14)
        assert np.shape(got_aux[k]) == np.shape(want_aux[k])
    for k in want_grad:
        np.testing.assert_allclose(got_grad[k], want_grad[k], rtol=1e-14, atol=1e-14)


def test_lowered_step_with_a_sharding_is_the_same_program(tuner, start, nominal_ic):
    # Abstract arguments placed on a device lower to the program evaluate() and run()
    # compile, but for the placement written on each argument: how the forward
    # gradient's kernels get counted for a GPU that is not present
    # (benchmarks/gpu_kernel_counts.py --forward-gradient).
    starts = stack_gains([start, start])
    text = tuner.lower_step(starts, nominal_ic).as_text()
    cpu = jax.sharding.SingleDeviceSharding(jax.devices("cpu")[0])
    placed = tuner.lower_step(starts, nominal_ic, sharding=cpu).as_text()
    # The placement: on each argument and result, and the (empty) mesh they refer to.
    annotation = re.compile(r" \{sdy\.sharding = #sdy\.sharding<[^>]*>\}"
                            r"|\n *sdy\.mesh @empty_mesh = [^\n]*")
    assert placed != text and annotation.sub("", placed) == annotation.sub("", text)


def test_forward_primal_option_is_checked():
    with pytest.raises(ScenarioError, match=r"forward_primal.*shared or per_direction"):
        TuneOptions(forward_primal="twice")
    with pytest.raises(ValueError, match="primal"):
        forward_value_and_grad(lambda p: (p.sum(), ()), "twice")


@pytest.fixture(scope="module")
def runaway(start):
    """A start whose base PD gain is absurd: the base command overflows after impact."""
    return start.replace(base_pd=start.base_pd.replace(kp_T=jnp.asarray(1e300)))


@pytest.fixture(scope="module")
def run_result(tuner, start, runaway, nominal_ic):
    return tuner.run(stack_gains([start, runaway]), nominal_ic)


def test_optimiser_steps_lower_the_objective(run_result):
    loss = run_result.history["loss"][:, 0]
    assert np.all(np.isfinite(loss))
    # Each Adam step goes downhill here, and four of them cut the loss by > 1 %.
    assert np.all(np.diff(loss) < 0), loss
    assert loss[-1] < 0.99 * loss[0], loss
    assert run_result.best_iteration[0] == OPTIONS.iterations - 1
    assert run_result.messages[0] is None


def test_optimiser_moves_along_the_known_descent_direction(run_result, fd_gradient):
    # The direction downhill is known from finite differences alone; Adam's first step
    # (after clipping) moves each log gain by -lr * sign(gradient).
    p = run_result.history["params"][:, 0]
    step = p[1] - p[0]
    clipped = fd_gradient * min(1.0, OPTIONS.clip_norm / np.linalg.norm(fd_gradient))
    clear = np.abs(clipped) > 1e-5  # well above Adam's eps = 1e-8
    assert clear.sum() >= 8
    np.testing.assert_allclose(step[clear], -OPTIONS.learning_rate * np.sign(fd_gradient[clear]),
                               rtol=1e-3)


def test_a_diverging_start_stops_alone(run_result):
    msg = run_result.messages[1]
    assert msg is not None and "start 1 stopped at iteration" in msg and "diverged" in msg
    stopped = int(msg.split("iteration ")[1].split(":")[0])
    assert np.all(np.isnan(run_result.history["loss"][stopped + 1:, 1]))
    # Start 0 ran to the end and is the best; the stopped start keeps a finite iterate
    # only if it had one before stopping.
    assert run_result.best_start == 0
    assert np.all(run_result.history["finite"][:, 0])


def test_second_run_reuses_the_compiled_step(tuner, start, nominal_ic, run_result):
    before = tuner.compile_s
    tuner.evaluate(stack_gains([start, start]), nominal_ic)
    assert tuner.compile_s == before and len(tuner._compiled) == 1


def test_outputs_round_trip(run_result, tmp_path, scenario):
    write_history_csv(run_result, tmp_path / "history.csv")
    lines = (tmp_path / "history.csv").read_text().splitlines()
    n_evaluated = int(np.sum(~np.isnan(run_result.history["loss"])))
    assert len(lines) == 1 + n_evaluated
    header = lines[0].split(",")
    for col in ("iteration", "J", "e_T", "e_Rt", "penalty", "grad_norm", "m_T", "kd_R"):
        assert col in header
    best = run_result.best_gains()
    (tmp_path / "best.toml").write_text(gains_toml_text(tables_from_gains(best), "test"))
    back = load_gains(tmp_path / "best.toml", scenario)
    for a, b in zip(jax.tree_util.tree_leaves(best), jax.tree_util.tree_leaves(back)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-15)
    # A shared set is also a scenario file (what `nominal --scenario` reads).
    s = load_scenario(tmp_path / "best.toml")
    assert s.impedance.c_T == pytest.approx(float(best.impedance.c_T[0]), rel=1e-15)
    plot_history(run_result, tmp_path / "J.png", reference_J=float(run_result.history["J"][0, 0]))
    assert (tmp_path / "J.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_tune_writes_every_file(tmp_path, monkeypatch, tuner):
    # The command must build exactly the options of `tuner`; it then gets `tuner` itself,
    # whose compiled step has the same shapes (2 starts, 1 state), instead of a new compile.
    built = []

    def same_tuner(bundle, options, **kwargs):
        built.append(options)
        return tuner

    monkeypatch.setattr(tune_module, "Tuner", same_tuner)
    monkeypatch.chdir(tmp_path)  # no runs/grid/best.toml here: start from the defaults
    out = tmp_path / "tune"
    rc = cli_main(["tune", "--out", str(out), "--duration", str(DURATION), "--allow-short",
                   "--chunk-steps",
                   "50", "--tune-base-pd", "--starts", "2", "--iterations",
                   str(OPTIONS.iterations), "--lr", str(OPTIONS.learning_rate)])
    assert rc == 0 and built == [OPTIONS]
    for name in ("history.csv", "best.toml", "summary.json", "J_vs_iteration.png"):
        assert (out / name).stat().st_size > 0, name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["best"]["loss"] < summary["best"]["initial_loss"]
    assert summary["tuned_parameters"][-1] == "kd_R" and len(summary["per_start"]) == 2
    assert set(tomllib.loads((out / "best.toml").read_text())) == {"impedance", "base_pd"}
    lines = (out / "history.csv").read_text().splitlines()
    assert len(lines) == 1 + 2 * OPTIONS.iterations


# ---------------------------------------------------------------------------------------
# Named errors (no compile)


def test_negative_start_gain_is_refused(scenario):
    bad = make_gains(scenario, impedance={"c_T": -5.0})
    with pytest.raises(ScenarioError, match=r"impedance\.c_T.*> 0"):
        GainSpace(2).encode(bad)
    with pytest.raises(ScenarioError, match=r"base_pd\.kd_R.*> 0"):
        GainSpace(2, tune_base_pd=True).encode(make_gains(scenario, base_pd={"kd_R": 0.0}))


def test_zero_learning_rate_and_other_bad_options_are_refused():
    with pytest.raises(ScenarioError, match=r"learning_rate = 0.*> 0"):
        TuneOptions(learning_rate=0.0)
    with pytest.raises(ScenarioError, match="iterations"):
        TuneOptions(iterations=0)
    with pytest.raises(ScenarioError, match="schedule"):
        TuneOptions(schedule="linear")


def test_empty_initial_condition_set_is_refused(tuner, start):
    with pytest.raises(ScenarioError, match="empty"):
        ic_grid([], [1.0])
    with pytest.raises(ScenarioError, match="empty"):
        ic_samples(0)
    empty = TargetInitialState(vx=np.zeros(0), vy=np.zeros(0), rate=np.zeros(0))
    with pytest.raises(ScenarioError, match="empty"):
        tuner.run(stack_gains([start, start]), empty)


def test_cli_refuses_bad_options(tmp_path, capsys):
    assert cli_main(["tune", "--out", str(tmp_path), "--lr", "0"]) == 2
    assert "learning_rate" in capsys.readouterr().err
    assert cli_main(["tune", "--out", str(tmp_path), "--start", "table2:99"]) == 2
    assert "table2 row" in capsys.readouterr().err


def test_gains_files_are_checked(tmp_path, scenario):
    path = tmp_path / "g.toml"
    path.write_text("[impedance]\nm_T = -1.0\n")
    with pytest.raises(ScenarioError, match=r"impedance\.m_T"):
        load_gains(path, scenario)
    path.write_text("[impedance]\nmass = 1.0\n")
    with pytest.raises(ScenarioError, match="unknown key impedance.mass"):
        load_gains(path, scenario)
    path.write_text("[impedance]\nk_T = [0.5, 0.7]\n")
    g = load_gains(path, scenario)
    np.testing.assert_array_equal(np.asarray(g.impedance.k_T), [0.5, 0.7])
    with pytest.raises(ScenarioError, match="differ between the arms"):
        GainSpace(2).encode(g)
    assert GainSpace(2, per_arm=True).encode(g)["log_impedance"].shape == (2, 6)


def test_starts_from_table2_and_perturbations(scenario):
    g = table2_gains(1, scenario)
    np.testing.assert_allclose(np.asarray(g.impedance.m_T), 2.5)
    np.testing.assert_allclose(np.asarray(g.impedance.k_R), 1.25)
    assert float(parse_start("table2:35", scenario).impedance.m_T[0]) > 0
    space = GainSpace(2)
    batch = perturbed_starts(g, 4, space, spread=0.5, seed=1)
    m_T = np.asarray(batch.impedance.m_T)
    assert m_T.shape == (4, 2) and np.all(m_T > 0)
    np.testing.assert_allclose(m_T[0], 2.5, rtol=1e-15)
    assert len(np.unique(m_T[:, 0])) == 4


def test_ic_grid_is_the_cartesian_product():
    ics = ic_grid([2.5, 5.0], [1.0, 2.0, 3.0], [180.0])
    assert ics.vx.shape == (6,)
    np.testing.assert_allclose(np.asarray(ics.vx)[[0, 3]], [-0.025, -0.05], atol=1e-15)
    np.testing.assert_allclose(np.degrees(np.asarray(ics.rate))[:3], [1.0, 2.0, 3.0])


def test_robust_loss_is_the_mean_over_initial_states(tuner, start):
    # Forward only, one compile: the objective over (a, b) against the objective over
    # (a, a) and (b, b), which are the single-state objectives (same shapes, no recompile).
    ics = ic_grid([5.0, 10.0], [1.0])
    objective = jax.jit(tuner.objective)
    params = jax.tree_util.tree_map(lambda x: x[0], tuner.space.encode(
        jax.device_get(stack_gains([start]))))
    both = objective(params, start, ics)
    singles = [objective(params, start, jax.tree_util.tree_map(lambda x: x[jnp.array([i, i])], ics))
               for i in range(2)]
    np.testing.assert_allclose(both[0], np.mean([float(l) for l, _ in singles]),
                               rtol=SEPARATE_PROGRAMS_RTOL)
    np.testing.assert_allclose(both[1]["margins"],
                               np.minimum(singles[0][1]["margins"], singles[1][1]["margins"]),
                               rtol=SEPARATE_PROGRAMS_RTOL)


@pytest.mark.slow
def test_robust_objective_is_the_mean_over_initial_states(bundle, tuner, start):
    # A third gradient compile (two initial states), hence slow; the per-state objective
    # it averages is the one the fast tests check.
    ics = ic_grid([5.0, 10.0], [1.0])
    robust = Tuner(bundle, OPTIONS).evaluate(stack_gains([start, start]), ics)
    singles = [tuner.evaluate(stack_gains([start, start]),
                              jax.tree_util.tree_map(lambda x: x[i:i + 1], ics))
               for i in range(2)]
    np.testing.assert_allclose(robust["loss"][0], np.mean([m["loss"][0] for m in singles]),
                               rtol=SEPARATE_PROGRAMS_RTOL)
    mean_grad = np.mean([tuner.space.flatten(m["grads"])[0] for m in singles], 0)
    # Components near 0 (k_R's is 6e-8 of the largest) carry the error of the largest one:
    # SEPARATE_PROGRAMS_RTOL relative to the gradient's scale, as an absolute floor.
    np.testing.assert_allclose(tuner.space.flatten(robust["grads"])[0], mean_grad,
                               rtol=SEPARATE_PROGRAMS_RTOL,
                               atol=SEPARATE_PROGRAMS_RTOL * np.abs(mean_grad).max())
    np.testing.assert_allclose(robust["margins"][0],
                               np.minimum(singles[0]["margins"][0], singles[1]["margins"][0]))
