"""White noise on the controller's measurements (measurement.py, scenario.Controller's
`*_noise` fields, Physics.noise): off, it leaves the compiled step exactly as it was; on,
it is a pure function of (seed, step) with the requested moments, independent of the
chunking, the same in a Physics batch as in the scenario that `scenario_with_physics`
writes for the element, and refused by name when it cannot be drawn.

Float64 (conftest). Rollouts last DURATION = 0.12 s (the plates touch the target at about
0.04 s), 60 steps in chunks of CHUNK = 30, the shapes of tests/test_physics.py.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import assert_close
from diffcapture.conditions import TargetInitialState
from diffcapture.control import make_gains, stack_gains
from diffcapture.cost import cost_eq15
from diffcapture.errors import ScenarioError
from diffcapture.measurement import MeasurementNoise, noise_draw
from diffcapture.mjcf import build_model
from diffcapture.physics import (check_physics, default_physics, replace_physics,
                                 scenario_with_physics, stack_physics)
from diffcapture.rollout import Rollout, simulate
from diffcapture.scenario import Scenario
from diffcapture.step import initial_state, make_template, physics_step

DURATION = 0.12  # s
CHUNK = 30  # steps: 60 steps in two chunks
OTHER_CHUNK = 20  # three chunks
# As in tests/test_physics.py: a batch element and the model built from its scenario do
# the same arithmetic from differently rounded inputs (traced against constant
# quaternions, target position, exponent), a few eps at t = 0 carried through 60 steps of
# contact dynamics; 1e-10 relative leaves a factor of ~1e5 for that growth, and values
# below NOISE_FLOOR (rounding noise of sums of terms of order 1-100) are compared there.
# The noise itself is the same draw on both sides (same key, same step, same std).
BATCH_VS_SCENARIO_RTOL = 1e-10
NOISE_FLOOR = 1e-12
# Noise levels of the rollouts: a few times the shipped spec's, so that the noise moves
# the result far above rounding.
STD = {"base_pose_noise": (2e-3, 2e-3, 1e-3), "base_rate_noise": (2e-3, 2e-3, 1e-3),
       "endpoint_pose_noise": (2e-3, 2e-3, 5e-3), "endpoint_rate_noise": (2e-3, 2e-3, 5e-3)}
# Moments of N independent normal draws: the mean within 5 standard errors sigma/sqrt(N),
# the sample standard deviation within 5 of its standard error sigma/sqrt(2N); each check
# fails by chance with probability 6e-7.
N_DRAWS = 20000
N_SE = 5.0


def _noisy(s: Scenario, seed: int, **std) -> Scenario:
    return s.replace(controller=dataclasses.replace(s.controller, noise_seed=seed,
                                                    **(std or STD)))


def _physics_noise(s: Scenario, seed: int, scale: float = 1.0):
    """The default physics with STD (times `scale`) and `seed` as its noise."""
    n_arms = s.arms.n_arms
    row = lambda name: scale * np.asarray(STD[name])  # noqa: E731
    return replace_physics(
        default_physics(s), noise_base_pose_std=row("base_pose_noise"),
        noise_base_rate_std=row("base_rate_noise"),
        noise_endpoint_pose_std=np.tile(row("endpoint_pose_noise"), (n_arms, 1)),
        noise_endpoint_rate_std=np.tile(row("endpoint_rate_noise"), (n_arms, 1)),
        noise_seed=np.int32(seed))


@pytest.fixture(scope="module")
def setup():
    s = Scenario()
    gains = stack_gains([make_gains(s)] * 3)
    ics = TargetInitialState.from_speed_rate([5.0, 5.0, 6.0], [1.0, 1.0, 1.5],
                                             [180.0, 180.0, 178.0])
    bundle = build_model(s)
    return s, bundle, gains, ics, Rollout(bundle, duration=DURATION, chunk_steps=CHUNK)


def _pick(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i:i + 1], tree)


def _close(a, b, what):
    assert_close(a, b, what, BATCH_VS_SCENARIO_RTOL, NOISE_FLOOR)


def _identical(a, b):
    for k, v in a.accumulators.items():
        np.testing.assert_array_equal(v, b.accumulators[k], err_msg=k)
    np.testing.assert_array_equal(a.final_qpos, b.final_qpos)
    np.testing.assert_array_equal(a.final_qvel, b.final_qvel)


# ---------------------------------------------------------------------------------------
# Off: the program of a plant without noise


def _step_text(bundle) -> str:
    """The lowered text of one closed-loop step of the scenario's own plant."""
    s = bundle.scenario
    template = make_template(bundle, jnp.float64)
    state = initial_state(bundle, TargetInitialState.from_scenario(s), jnp.float64)
    step = jax.jit(lambda g, st: physics_step(bundle, template, g, st, True))
    return step.lower(make_gains(s), state).as_text()


def test_zero_noise_compiles_the_same_step(setup):
    """Zero standard deviations (whatever the seed) give the step of the default
    scenario, letter for letter; any non-zero one brings the random-number draw in."""
    s, bundle, _, _, _ = setup
    zero = {name: (0.0, 0.0, 0.0) for name in STD}
    plain = _step_text(bundle)
    assert "threefry" not in plain
    assert _step_text(build_model(_noisy(s, 12345, **zero))) == plain
    one = dict(zero, endpoint_rate_noise=(0.0, 0.0, 1e-3))
    assert "threefry" in _step_text(build_model(_noisy(s, 0, **one)))


def test_zero_noise_gives_the_default_numbers(setup):
    s, _, gains, ics, rollout = setup
    zero = {name: (0.0, 0.0, 0.0) for name in STD}
    plain = rollout(gains, ics)
    seeded = Rollout(build_model(_noisy(s, 99, **zero)), duration=DURATION,
                     chunk_steps=CHUNK)(gains, ics)
    _identical(seeded, plain)


def test_a_batch_without_noise_draws_nothing(setup):
    """A Physics batch whose standard deviations are all zero (seeds set or not) runs the
    chunk without random numbers; the noise switch is static (check_physics)."""
    s, bundle, gains, ics, rollout = setup
    quiet = stack_physics([_physics_noise(s, k, scale=0.0) for k in (1, 2, 3)])
    noisy = stack_physics([_physics_noise(s, k) for k in (1, 2, 3)])
    assert check_physics(quiet, bundle).noise_on is False
    assert check_physics(noisy, bundle).noise_on is True
    state, acc = rollout._start(ics, 0)
    args = (gains, state, acc, rollout._template, rollout._thresholds,
            jnp.asarray(rollout.total_steps, jnp.int32),
            jax.tree_util.tree_map(jnp.asarray, quiet))
    assert "threefry" not in rollout._chunk.lower(*args, False).as_text()
    assert "threefry" in rollout._chunk.lower(*args, True).as_text()


# ---------------------------------------------------------------------------------------
# On: deterministic, chunking-independent, a batch element equal to its own scenario


@pytest.fixture(scope="module")
def noisy_runs(setup):
    """Elements 0 and 2: seed 11; element 1: seed 12 (same std). The batch, and element 0's
    own scenario (scenario_with_physics) at two chunk sizes."""
    s, _, gains, ics, rollout = setup
    items = [_physics_noise(s, 11), _physics_noise(s, 12), _physics_noise(s, 11)]
    ics = TargetInitialState.from_speed_rate([5.0, 5.0, 5.0], [1.0, 1.0, 1.0],
                                             [180.0, 180.0, 180.0])
    batch = rollout(gains, ics, physics=stack_physics(items))
    own = build_model(scenario_with_physics(s, items[0]))
    ref = {c: Rollout(own, duration=DURATION, chunk_steps=c)(_pick(gains, 0), _pick(ics, 0))
           for c in (CHUNK, OTHER_CHUNK)}
    plain = rollout(gains, ics)
    return s, items, batch, ref, plain


def test_scenario_with_physics_carries_the_noise(noisy_runs):
    s, items, _, _, _ = noisy_runs
    written = scenario_with_physics(s, items[0])
    assert written.controller.noise_seed == 11
    for name, value in STD.items():
        assert getattr(written.controller, name) == value, name
    back = default_physics(written).noise
    for field in ("base_pose_std", "base_rate_std", "endpoint_pose_std",
                  "endpoint_rate_std", "seed"):
        np.testing.assert_array_equal(getattr(back, field), getattr(items[0].noise, field))
    per_arm = replace_physics(items[0], noise_endpoint_pose_std=np.array(
        [[1e-3, 1e-3, 1e-3], [2e-3, 1e-3, 1e-3]]))
    with pytest.raises(ScenarioError, match="one endpoint_pose_noise for every arm"):
        scenario_with_physics(s, per_arm)


def test_same_seed_same_noise_other_seed_other_noise(noisy_runs):
    _, _, batch, _, plain = noisy_runs
    for k, v in batch.accumulators.items():
        np.testing.assert_array_equal(v[0], v[2], err_msg=k)
    np.testing.assert_array_equal(batch.final_qvel[0], batch.final_qvel[2])
    assert not np.array_equal(batch.final_qvel[0], batch.final_qvel[1])
    # the noise moved the result far above rounding (the noiseless run of element 0)
    moved = np.max(np.abs(batch.final_qvel[0] - plain.final_qvel[0]))
    assert moved > 1e-6 * np.max(np.abs(plain.final_qvel[0]))


def test_noise_does_not_depend_on_the_chunking(noisy_runs):
    """The draw is keyed by the global step index, so another cut into chunks gives the
    same run bit for bit (the chunk bodies are the same computation)."""
    _, _, _, ref, _ = noisy_runs
    _identical(ref[CHUNK], ref[OTHER_CHUNK])


def test_batch_element_equals_its_scenario_built_alone(noisy_runs):
    _, _, batch, ref, _ = noisy_runs
    for k, v in ref[CHUNK].accumulators.items():
        _close(batch.accumulators[k][0], v[0], k)
    _close(batch.final_qpos[0], ref[CHUNK].final_qpos[0], "qpos")
    _close(batch.final_qvel[0], ref[CHUNK].final_qvel[0], "qvel")


def test_simulate_defaults_to_the_physics_noise(setup, noisy_runs):
    """`simulate` with concrete physics draws its noise without being told (and the same
    rollout as the batch)."""
    _, bundle, gains, _, _ = setup
    _, items, batch, _, _ = noisy_runs
    ic = TargetInitialState.from_speed_rate(5.0, 1.0, 180.0)
    one = jax.tree_util.tree_map(lambda x: x[0], gains)
    _, state = simulate(bundle, one, ic, duration=DURATION, chunk_steps=CHUNK,
                        physics=jax.tree_util.tree_map(jnp.asarray, items[0]),
                        saturation="clip")
    _close(state.qvel, batch.final_qvel[0], "simulate qvel")


# Central differences of a smooth float64 function (tests/test_physics.py): with a
# relative step of 1e-4, truncation and rounding both stay below 1e-6 relative here;
# 1e-5 leaves a margin of ten.
FD_RELATIVE_STEP = 1e-4
FD_RTOL = 1e-5


def test_gradient_passes_through_the_noise(setup):
    """The cost's derivative with respect to a scale of every standard deviation
    (traced physics, so `noise_on` is given), forward mode against central differences of
    the values of the same compiled function: the draw is differentiable where it is
    added."""
    s, bundle, _, _, _ = setup
    gains, ic = make_gains(s), TargetInitialState.from_scenario(s)
    base = jax.tree_util.tree_map(jnp.asarray, _physics_noise(s, 5))

    def J(scale):
        noise = jax.tree_util.tree_map(lambda x: x * scale if x.dtype.kind == "f" else x,
                                       base.noise)
        acc, _ = simulate(bundle, gains, ic, duration=DURATION, chunk_steps=CHUNK,
                          physics=base.replace(noise=noise), noise_on=True)
        return cost_eq15(acc, s, DURATION)[0]

    # One compiled function gives both: the value (for the differences) and the JVP.
    value_and_jvp = jax.jit(lambda x: jax.jvp(J, (x,), (jnp.ones_like(x),)))
    x0, h = jnp.asarray(1.0), FD_RELATIVE_STEP
    grad = float(value_and_jvp(x0)[1])
    fd = (float(value_and_jvp(x0 + h)[0]) - float(value_and_jvp(x0 - h)[0])) / (2 * h)
    assert math.isfinite(grad) and grad != 0.0
    np.testing.assert_allclose(grad, fd, rtol=FD_RTOL)


# ---------------------------------------------------------------------------------------
# The draw's moments


def test_draws_have_the_requested_moments():
    n_arms = 2
    noise = MeasurementNoise(base_pose_std=np.array([1e-3, 2e-3, 3e-4]),
                             base_rate_std=np.array([4e-3, 5e-4, 6e-5]),
                             endpoint_pose_std=np.array([[1e-3, 3e-3, 2e-2]] * n_arms),
                             endpoint_rate_std=np.array([[7e-4, 8e-3, 9e-2]] * n_arms),
                             seed=np.int32(7))
    steps = jnp.arange(N_DRAWS, dtype=jnp.int32)
    draws = jax.jit(jax.vmap(lambda k: noise_draw(noise, k, jnp.float64)))(steps)
    stds = (noise.base_pose_std, noise.base_rate_std, noise.endpoint_pose_std,
            noise.endpoint_rate_std)
    for x, std in zip(draws, stds):
        x = np.asarray(x)
        assert x.shape == (N_DRAWS,) + np.shape(std)
        z = x / std  # standard normal draws
        assert np.all(np.abs(z.mean(0)) < N_SE / math.sqrt(N_DRAWS))
        assert np.all(np.abs(z.std(0) - 1.0) < N_SE / math.sqrt(2 * N_DRAWS))
    # independent components: the correlation of any two is within 5 standard errors
    # (1 / sqrt(N)) of zero, the two arms' included
    z = np.concatenate([np.asarray(x).reshape(N_DRAWS, -1) / np.reshape(std, -1)
                        for x, std in zip(draws, stds)], 1)
    corr = np.corrcoef(z, rowvar=False)
    off = corr[~np.eye(corr.shape[0], dtype=bool)]
    assert np.all(np.abs(off) < N_SE / math.sqrt(N_DRAWS))
    # consecutive steps are independent too (white): lag-one correlation of each
    lag1 = np.array([np.corrcoef(z[:-1, j], z[1:, j])[0, 1] for j in range(z.shape[1])])
    assert np.all(np.abs(lag1) < N_SE / math.sqrt(N_DRAWS))
    # a pure function of (seed, step)
    again = noise_draw(noise, jnp.int32(123), jnp.float64)
    for x, y in zip(again, draws):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y)[123])


# ---------------------------------------------------------------------------------------
# Refused by name


@pytest.mark.parametrize("field,value,message", [
    ("base_pose_noise", (-1e-3, 0.0, 0.0), "controller.base_pose_noise"),
    ("base_rate_noise", (0.0, float("nan"), 0.0), "controller.base_rate_noise"),
    ("endpoint_pose_noise", (0.0, 0.0, float("inf")), "controller.endpoint_pose_noise"),
    ("endpoint_rate_noise", (0.0, 0.0), "controller.endpoint_rate_noise"),
    ("noise_seed", -1, "controller.noise_seed"),
    ("noise_seed", 2**31, "controller.noise_seed"),
    ("noise_seed", 1.5, "controller.noise_seed"),
])
def test_bad_scenario_noise_is_refused_by_name(field, value, message):
    s = Scenario()
    with pytest.raises(ScenarioError, match=message.replace(".", r"\.")) as err:
        s.replace(controller=dataclasses.replace(s.controller, **{field: value}))
    assert "allowed" in str(err.value)


@pytest.mark.parametrize("field,value,message", [
    ("noise_base_pose_std", np.array([-1e-3, 0.0, 0.0]), "physics.noise.base_pose_std"),
    ("noise_endpoint_rate_std", np.full((2, 3), np.nan), "physics.noise.endpoint_rate_std"),
    ("noise_endpoint_pose_std", np.zeros(3), "physics.noise.endpoint_pose_std: allowed shape"),
    ("noise_seed", np.int32(-4), "physics.noise.seed"),
    ("noise_seed", np.float64(3.0), "physics.noise.seed"),
])
def test_bad_physics_noise_is_refused_by_name(setup, field, value, message):
    s, bundle, _, _, _ = setup
    with pytest.raises(ScenarioError, match=message.replace(".", r"\.")):
        check_physics(replace_physics(default_physics(s), **{field: value}), bundle)
