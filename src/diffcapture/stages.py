"""The closed-loop step split into its stages, each a pure function of one environment's
arrays with its inputs evaluated at a given state, so that a profiler can compile, count
and time each stage alone (benchmarks/profile_step.py).

Stages: MJX's position sub-stages (kinematics, com_pos, crb, factor_m, and the rest of
fwd_position: collision, constraints, transmission), fwd_position whole, fwd_velocity,
the penalty contact, the controller's parts (endpoint Jacobians J_ll, J'_ll Q', the
measured inputs whole, the two arms' damped pseudo-inverses, the base PD, the control
law whole), the actuators and MJX's actuation, the smooth acceleration solve (solve_m),
Euler, and the whole step. `null` (on a vector) and `null.data` (on MJX data) are the
identity: the harness's own cost for a stage of each kind of input.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from diffcapture import step as step_mod
from diffcapture.conditions import TargetInitialState
from diffcapture.control import (base_body_frame, base_generalized_force, control_inputs,
                                 controls, impedance_qacc, impedance_qaccs,
                                 make_gains)
from diffcapture.jacobians import point_jacobian, point_jacobian_dot, wrench_to_qfrc
from diffcapture.mjcf import ModelBundle
from diffcapture.mjx_compat import POSITION_STAGES, mjx, position_stage, solve_m
from diffcapture.physics import scenario_plant

# The sub-stages of fwd_position reported one by one; the others are timed together.
_OWN_POSITION_STAGES = ("kinematics", "com_pos", "crb", "factor_m")


def _position_part(names):
    def run(m, d):
        for name in names:
            d = position_stage(name)(m, d)
        return d
    return run


def profile_state(bundle: ModelBundle, dtype, seed: int = 0):
    """A state with every coordinate moving (random joint rates, the target approaching)."""
    key = jax.random.PRNGKey(seed)
    ic = TargetInitialState.from_scenario(bundle.scenario, dtype)
    state = step_mod.initial_state(bundle, ic, dtype)
    qvel = state.qvel + 0.05 * jax.random.normal(key, state.qvel.shape, dtype)
    qpos = 0.01 * jax.random.normal(jax.random.fold_in(key, 1), state.qpos.shape, dtype)
    return state.replace(qvel=qvel, qpos=qpos)


def step_stages(bundle: ModelBundle, dtype, seed: int = 0) -> list[tuple[str, object, tuple]]:
    """[(name, f, args)]: each stage as f(*args) for one environment, args evaluated at
    `profile_state`. The default gains and the scenario's own plant."""
    lay = bundle.layout
    plant = scenario_plant(bundle)
    m = plant.model
    template = step_mod.make_template(bundle, dtype)
    gains = make_gains(bundle.scenario, dtype=dtype)
    state = profile_state(bundle, dtype, seed)
    damping = bundle.scenario.controller.pinv_damping
    n_arms = bundle.scenario.arms.n_arms
    rest = tuple(s for s in POSITION_STAGES if s not in _OWN_POSITION_STAGES)

    d0 = template.replace(qpos=state.qpos, qvel=state.qvel)
    ev = jax.jit  # inputs of later stages: the earlier stages' outputs
    d_kin = ev(lambda d: position_stage("kinematics")(m, d))(d0)
    d_com = ev(lambda d: position_stage("com_pos")(m, d))(d_kin)
    crb_part = _position_part(("camlight", "tendon", "crb", "tendon_armature"))
    d_crb = ev(lambda d: crb_part(m, d))(d_com)
    d_fac = ev(lambda d: position_stage("factor_m")(m, d))(d_crb)
    d_pos = ev(lambda d: mjx.fwd_position(m, d))(d0)
    d_vel = ev(lambda d: mjx.fwd_velocity(m, d))(d_pos)
    xfrc, _, _ = ev(lambda d: step_mod._contact(bundle, plant, d))(d_vel)
    u = ev(lambda d: control_inputs(bundle, d, plant))(d_vel)
    command = ev(lambda g, uu: controls(g, uu, bundle, plant))(gains, u)

    def jacobians(d):
        return [point_jacobian(bundle.mj_model, d, d.site_xpos[int(lay.endpoint_sites[k])],
                               int(lay.last_link_bodies[k])) for k in range(n_arms)]

    def jdot_qdot(d):
        out = []
        for k in range(n_arms):
            jp, jr = point_jacobian_dot(bundle.mj_model, d,
                                        d.site_xpos[int(lay.endpoint_sites[k])],
                                        int(lay.last_link_bodies[k]))
            out.append(jnp.stack([jp[:, 0], jp[:, 1], jr[:, 2]]) @ d.qvel)
        return out

    def pseudo_inverses(g, uu):  # as the law runs them: both arms at once
        return impedance_qaccs(g.impedance, uu, damping)

    def pseudo_inverses_lu(g, uu):  # one arm at a time, jnp.linalg.solve (LU)
        return [impedance_qacc(g.impedance, uu, k, damping) for k in range(n_arms)]

    def base_pd(g, uu):
        return base_body_frame(uu.base_angle, base_generalized_force(g.base_pd, uu, lay))

    def actuation(st, cmd, d, xf):
        delivered, _, _ = step_mod._actuate(bundle, plant, st, cmd, "clip")
        qfrc = jnp.zeros_like(d.qvel)
        for body in (*(int(b) for b in lay.plate_bodies), int(lay.target_body)):
            qfrc = qfrc + wrench_to_qfrc(bundle.mj_model, d, body, xf[body, :3],
                                         xf[body, 3:])
        d = mjx.fwd_actuation(m, d.replace(ctrl=delivered, qfrc_applied=qfrc))
        return d.replace(qfrc_smooth=d.qfrc_passive - d.qfrc_bias + d.qfrc_actuator
                         + d.qfrc_applied)

    d_act = ev(actuation)(state, command, d_vel, xfrc)
    d_acc = d_act.replace(qacc=ev(lambda d: solve_m(m, d, d.qfrc_smooth))(d_act))

    return [
        ("null", lambda x: x, (state.qpos,)),
        ("null.data", lambda d: d, (d_vel,)),
        ("kinematics", lambda d: position_stage("kinematics")(m, d), (d0,)),
        ("com_pos", lambda d: position_stage("com_pos")(m, d), (d_kin,)),
        ("crb", lambda d: crb_part(m, d), (d_com,)),
        ("factor_m", lambda d: position_stage("factor_m")(m, d), (d_crb,)),
        ("position_rest", lambda d: _position_part(rest)(m, d), (d_fac,)),
        ("fwd_position", lambda d: mjx.fwd_position(m, d), (d0,)),
        ("fwd_position_without_factor_m",
         lambda d: _position_part(tuple(x for x in POSITION_STAGES if x != "factor_m"))(m, d),
         (d0,)),
        ("fwd_velocity", lambda d: mjx.fwd_velocity(m, d), (d_pos,)),
        ("contact", lambda d: step_mod._contact(bundle, plant, d), (d_vel,)),
        ("controller.jacobians", jacobians, (d_vel,)),
        ("controller.jdot_qdot", jdot_qdot, (d_vel,)),
        ("controller.inputs", lambda d: control_inputs(bundle, d, plant), (d_vel,)),
        ("controller.pseudo_inverses", pseudo_inverses, (gains, u)),
        ("controller.pseudo_inverses_lu", pseudo_inverses_lu, (gains, u)),
        ("controller.base_pd", base_pd, (gains, u)),
        ("controller.law", lambda g, uu: controls(g, uu, bundle, plant), (gains, u)),
        ("actuation", actuation, (state, command, d_vel, xfrc)),
        ("solve_m", lambda d: solve_m(m, d, d.qfrc_smooth), (d_act,)),
        ("euler", lambda d: mjx.euler(m, d), (d_acc,)),
        ("step", lambda g, st: step_mod.physics_step(bundle, template, g, st, True),
         (gains, state)),
    ]
