"""The fused planar dynamics (`diffcapture.planar`, simulation.dynamics = "fused")
against MJX's own stages and against C MuJoCo, field by field at one state, and over a
rollout; its gradient against finite differences; and the models it refuses.

Float64 throughout (conftest).

Tolerances. At one state both sides evaluate the same formulas from the same inputs in a
different order (MJX's level-by-level tree passes and batched products, C MuJoCo's
loops, here unrolled scalar sums): a few rounding errors of eps = 2.2e-16 per operation,
over chains of at most a few hundred operations, relative to the field's own scale
(its largest entry): STATE_RTOL = 1e-12 leaves a factor of about ten over 100 eps.
Over a rollout the differences grow through 60 steps of contact dynamics as in
test_physics (which compares the same rollout arithmetic from differently rounded
inputs): ROLLOUT_RTOL = 1e-10 relative, NOISE_FLOOR = 1e-12 absolute.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from conftest import assert_rollouts_close
from diffcapture import planar
from diffcapture import step as loop
from diffcapture.conditions import TargetInitialState
from diffcapture.control import make_gains, stack_gains
from diffcapture.cost import cost_eq15
from diffcapture.errors import ScenarioError
from diffcapture.mjcf import build_model
from diffcapture.mjx_compat import mjx
from diffcapture.physics import default_physics, physics_plant, replace_physics, stack_physics
from diffcapture.planar_tree import planar_tree
from diffcapture.rollout import Rollout, simulate
from diffcapture.tune import Tuner
from diffcapture.tune_options import TuneOptions

STATE_RTOL = 1e-12
ROLLOUT_RTOL = 1e-10
NOISE_FLOOR = 1e-12
DURATION = 0.12  # s: the plates touch the target at about 0.04 s
CHUNK = 30
FD_RELATIVE_STEP = 1e-4
# Central differences of a smooth function: truncation O(h^2) ~ 1e-8 relative. The
# rounding of J is not eps: 60 steps of stiff contact (k = 1e6 N/m^1.5) amplify it to
# about 5e-12 (the differences' error at relative steps of 1e-6 and 1e-5 scales as
# 1 / h with that noise), so at h = 1e-3 (m_T = 10) it adds about 5e-12 / h = 5e-9 to
# a slope of 0.017, 3e-7 relative, within 1e-6.
FD_RTOL = 1e-6

FIELDS = ("xpos", "xquat", "xmat", "xipos", "site_xpos", "site_xmat", "subtree_com",
          "cdof", "cvel", "cdof_dot", "qfrc_bias", "qfrc_passive")


def _fused(scenario):
    return scenario.replace(simulation=dataclasses.replace(scenario.simulation,
                                                           dynamics="fused"))


def _random_state(bundle, seed):
    """A state far from the deployed pose, every coordinate moving."""
    rng = np.random.default_rng(seed)
    qpos = 0.4 * rng.standard_normal(bundle.mj_model.nq)
    qvel = 0.6 * rng.standard_normal(bundle.nv)
    return jnp.asarray(qpos), jnp.asarray(qvel)


def _assert_field(got, want, what, rtol=STATE_RTOL):
    got, want = np.asarray(got, float).reshape(np.shape(want)), np.asarray(want, float)
    scale = max(float(np.max(np.abs(want))), 1.0e-300)
    err = float(np.max(np.abs(got - want)))
    assert err <= rtol * scale, f"{what}: largest difference {err:.3e} at scale {scale:.3e}"


def _varied_model(bundle):
    """The default model with a Physics element that changes every model field the
    batch axis writes (target mass, inertia and centre of mass, spring-dampers, arm
    pose and mounting points)."""
    base = default_physics(bundle.scenario)
    varied = replace_physics(
        base, target_mass=np.float64(2400.0), target_inertia=np.float64(7000.0),
        target_com=np.array([0.05, -0.08]), spring_stiffness=np.float64(2.5e4),
        spring_damping=np.float64(260.0),
        joint_angles=base.joint_angles + np.array([[0.05, -0.03, 0.02], [-0.04, 0.02, -0.01]]),
        mount_points=base.mount_points + np.array([[0.0, 0.03], [0.0, -0.02]]))
    physics = jax.tree_util.tree_map(jnp.asarray, varied)
    return physics_plant(bundle, physics).model


@pytest.fixture(scope="module")
def both_stages(bundle):
    """jit((model, qpos, qvel, ctrl) -> MJX's and the fused results): MJX's data after
    its position and velocity stages, then actuation and one Euler step, and the
    fused data_at, actuator_force and euler from the same inputs. One compile serves
    every state and model (all model leaves as arrays: `_as_arrays`)."""
    template = loop.make_template(bundle, jnp.float64)
    tree = bundle.planar_tree

    @jax.jit
    def run(m, qpos, qvel, ctrl):
        ref = mjx.fwd_velocity(m, mjx.fwd_position(m, template.replace(qpos=qpos, qvel=qvel)))
        ref = mjx.fwd_actuation(m, ref.replace(ctrl=ctrl))
        smooth = ref.qfrc_passive - ref.qfrc_bias + ref.qfrc_actuator
        ref_step = mjx.euler(m, ref.replace(qfrc_smooth=smooth))
        got = planar.data_at(tree, m, template, qpos, qvel)
        got_step = planar.euler(tree, m, got, smooth)
        return {"ref": ref, "got": got, "ref_step": ref_step, "got_step": got_step,
                "got_actuator": planar.actuator_force(tree, m, got, ctrl)}

    return lambda m, qpos, qvel, ctrl=None: run(
        _as_arrays(m), qpos, qvel,
        jnp.zeros(bundle.mj_model.nu) if ctrl is None else ctrl)


def _as_arrays(m):
    return jax.tree_util.tree_map(jnp.asarray, m)


@pytest.mark.parametrize("model", ["scenario", "varied physics"])
@pytest.mark.parametrize("seed", [0, 1])
def test_position_and_velocity_stages_equal_mjx(bundle, both_stages, model, seed):
    """Every field the step reads, and the dense mass matrix, at a random state."""
    m = bundle.mjx_model if model == "scenario" else _varied_model(bundle)
    qpos, qvel = _random_state(bundle, seed)
    out = both_stages(m, qpos, qvel)
    want, got = out["ref"], out["got"]
    for name in FIELDS:
        _assert_field(getattr(got, name), getattr(want, name), name)
    _assert_field(mjx.full_m(m, got), mjx.full_m(m, want), "M")


def test_position_and_velocity_stages_equal_c_mujoco(bundle, both_stages):
    """The same fields from C MuJoCo's mj_forward at the same state."""
    mj = bundle.mj_model
    qpos, qvel = _random_state(bundle, 2)
    d = mujoco.MjData(mj)
    d.qpos[:], d.qvel[:] = np.asarray(qpos), np.asarray(qvel)
    mujoco.mj_forward(mj, d)
    M = np.zeros((mj.nv, mj.nv))
    mujoco.mj_fullM(mj, d, M)
    got = both_stages(bundle.mjx_model, qpos, qvel)["got"]
    for name in FIELDS:
        want = getattr(d, name)
        if name.endswith("mat"):
            want = want.reshape(-1, 3, 3)
        _assert_field(getattr(got, name), want, name)
    _assert_field(mjx.full_m(bundle.mjx_model, got), M, "M")


def test_actuation_and_euler_equal_mjx(bundle, both_stages):
    """Motors on joints and on the base's site, then one Euler step with the plates'
    damping implicit, against mjx.fwd_actuation and mjx.euler."""
    qpos, qvel = _random_state(bundle, 3)
    ctrl = jnp.asarray(20.0 * np.random.default_rng(3).standard_normal(bundle.mj_model.nu))
    out = both_stages(bundle.mjx_model, qpos, qvel, ctrl)
    _assert_field(out["got_actuator"], out["ref"].qfrc_actuator, "qfrc_actuator")
    _assert_field(out["got_step"].qvel, out["ref_step"].qvel, "qvel")
    _assert_field(out["got_step"].qpos, out["ref_step"].qpos, "qpos")


@pytest.fixture(scope="module")
def rollouts(scenario):
    """The same batch of three elements (the scenario's physics and two varied ones,
    different targets and delays) through the MJX and the fused dynamics."""
    gains = stack_gains([make_gains(scenario)] * 3)
    ics = TargetInitialState.from_speed_rate([5.0, 7.5, 3.0], [1.0, 2.0, 0.5],
                                             [180.0, 175.0, 190.0])
    base = default_physics(scenario)
    one = replace_physics(base, target_mass=np.float64(2400.0),
                          target_com=np.array([0.05, -0.08]),
                          joint_angles=base.joint_angles + 0.03, delay_steps=np.int32(1),
                          contact_friction=np.float64(0.2))
    two = replace_physics(base, spring_stiffness=np.float64(2.5e4),
                          mount_points=base.mount_points + 0.02, hold_steps=np.int32(2))
    physics = stack_physics([base, one, two])
    out = {}
    for dynamics in ("mjx", "fused"):
        s = scenario if dynamics == "mjx" else _fused(scenario)
        rollout = Rollout(build_model(s), duration=DURATION, chunk_steps=CHUNK)
        out[dynamics] = rollout(gains, ics, physics=physics)
    return out


def test_fused_rollout_equals_the_mjx_rollout(rollouts):
    """Accumulators (every Section 4.1 and Eq. 15 quantity) and final states, with
    contact, delays, holds and varied physics in the batch."""
    ref, got = rollouts["mjx"], rollouts["fused"]
    assert np.asarray(ref.accumulators["peak"]).max() > 1.0  # the plates did push (N)
    assert_rollouts_close(got, ref, ROLLOUT_RTOL, NOISE_FLOOR)


def test_gradient_through_the_fused_dynamics_matches_finite_differences(scenario):
    """d J / d (arm 1's m_T) by forward mode against central differences."""
    bundle = build_model(_fused(scenario))
    ic = TargetInitialState.from_scenario(scenario)
    gains = make_gains(scenario)

    def J(x):
        g = dataclasses.replace(gains, impedance=dataclasses.replace(
            gains.impedance, m_T=gains.impedance.m_T.at[0].set(x)))
        acc, _ = simulate(bundle, g, ic, duration=DURATION, chunk_steps=CHUNK)
        return cost_eq15(acc, scenario, DURATION)[0]

    x0 = float(gains.impedance.m_T[0])
    # One compile: the JVP's primal output is J itself, for the differences too.
    jvp = jax.jit(lambda x: jax.jvp(J, (x,), (1.0,)))
    _, slope = jvp(x0)
    h = FD_RELATIVE_STEP * x0
    fd = (float(jvp(x0 + h)[0]) - float(jvp(x0 - h)[0])) / (2 * h)
    assert math.isfinite(float(slope)) and float(slope) != 0.0
    np.testing.assert_allclose(float(slope), fd, rtol=FD_RTOL)


def test_planar_tree_refuses_what_it_does_not_cover():
    """A hinge about x, and a slide out of the plane: a named reason, not wrong numbers."""
    for joint, why in (('type="hinge" axis="1 0 0"', "hinge joint 0 does not turn about z"),
                       ('type="slide" axis="0 0 1"', "slide joint 0 leaves the x-y plane")):
        m = mujoco.MjModel.from_xml_string(f"""<mujoco><option integrator="Euler"/>
          <worldbody><body><joint {joint}/><geom size="0.1" contype="0" conaffinity="0"/>
          </body></worldbody></mujoco>""")
        with pytest.raises(ValueError, match=why):
            planar_tree(m)


def test_scenario_refuses_fused_dynamics_with_mujoco_contacts(scenario):
    """A scenario names the field, whichever of the two it sets last."""
    with pytest.raises(ScenarioError, match="simulation.dynamics"):
        _fused(scenario).replace(contact=dataclasses.replace(scenario.contact, law="mjx"))
    with pytest.raises(ScenarioError, match="simulation.dynamics"):
        scenario.replace(simulation=dataclasses.replace(scenario.simulation,
                                                        dynamics="warp"))


def test_reverse_mode_tuning_through_the_fused_dynamics_warns(scenario):
    """Reverse mode through the unrolled arithmetic is the slow combination
    (docs/benchmarks.md): the tuner says so; forward mode and MJX's stages stay quiet."""
    fused = build_model(_fused(scenario))
    with pytest.warns(UserWarning, match="reverse-mode gradients"):
        Tuner(fused, TuneOptions(gradient="reverse"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Tuner(fused, TuneOptions(gradient="forward"))
        Tuner(build_model(scenario), TuneOptions(gradient="reverse"))
