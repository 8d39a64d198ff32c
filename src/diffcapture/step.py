"""One step of the closed loop, for one environment: contact forces, the controller, the
actuators, MJX's dynamics and Euler integration, with the divergence guard.

Divergence guard: an environment whose state turns non-finite or leaves a physical bound
is frozen at its last finite state and flagged, so it cannot poison anything else.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from diffcapture import contact as contact_law
from diffcapture import planar
from diffcapture.actuation import actuator_loads, delayed, lagged, saturate, static_flags
from diffcapture.conditions import TargetInitialState
from diffcapture.control import Gains, control_inputs, controls
from diffcapture.jacobians import wrench_to_qfrc
from diffcapture.mjcf import ModelBundle
from diffcapture.mjx_compat import (POSITION_STAGES, euler_factorises, has_constraint_rows, mjx,
                                    position_stage, solve_m)
from diffcapture.physics import Plant, scenario_plant
from diffcapture.pytree import pytree_dataclass
from diffcapture.smallmath import every, pick, total

# Beyond these, an environment has left physics (a 60 s capture moves metres, not km).
DIVERGENCE_SPEED = 1.0e3  # m/s or rad/s on any coordinate
DIVERGENCE_POSITION = 1.0e3  # m or rad on any coordinate


@pytree_dataclass
class SimState:
    """What carries from one step to the next (Q = 0 is the initial pose)."""

    qpos: jax.Array
    qvel: jax.Array
    ctrl: jax.Array  # the controller's latest command, held between its updates
    applied: jax.Array  # what the actuators deliver (after delay, saturation and lag)
    pending: jax.Array  # (D, nu) commands still on their way (delay), newest first
    step: jax.Array  # int32 step index
    diverged: jax.Array  # bool, frozen since `diverged_at`
    diverged_at: jax.Array  # s, or -1


def initial_state(bundle: ModelBundle, ic: TargetInitialState, dtype,
                  delay_buffer: int | None = None) -> SimState:
    """Q = 0 (the deployed pose), the target's initial velocity, no command yet.
    `delay_buffer`: commands kept for the delay (default the scenario's delay_steps)."""
    nv, nu = bundle.nv, bundle.mj_model.nu
    lay = bundle.layout
    if delay_buffer is None:
        delay_buffer = bundle.scenario.controller.delay_steps
    qvel = jnp.zeros(nv, dtype)
    qvel = qvel.at[lay.target_dofs].set(jnp.stack([ic.vx, ic.vy, ic.rate]).astype(dtype))
    return SimState(qpos=jnp.zeros(bundle.mj_model.nq, dtype), qvel=qvel,
                    ctrl=jnp.zeros(nu, dtype), applied=jnp.zeros(nu, dtype),
                    pending=jnp.zeros((delay_buffer, nu), dtype),
                    step=jnp.zeros((), jnp.int32),
                    diverged=jnp.zeros((), bool), diverged_at=jnp.asarray(-1.0, dtype))


def _shares_euler_factorisation(plant: Plant, template: mjx.Data) -> bool:
    """True when the only use of M's factorisation would be the smooth acceleration that
    Euler recomputes: no constraint rows (no solver) and Euler's implicit damping on,
    which factorises M + dt D itself. Then the step factorises once, in Euler."""
    return not has_constraint_rows(template) and euler_factorises(plant.model)


def _fused(bundle: ModelBundle) -> bool:
    """Whether the step's smooth dynamics is `planar`'s fused one (simulation.dynamics)."""
    return bundle.scenario.simulation.dynamics == "fused"


def _data_at(bundle: ModelBundle, plant: Plant, template: mjx.Data,
             state: SimState) -> mjx.Data:
    """Position and velocity stages of MJX forward dynamics at the state (without the
    factorisation of M where Euler factorises M + dt D anyway), or the fused planar
    equivalent (`simulation.dynamics`)."""
    m = plant.model
    if _fused(bundle):
        return planar.data_at(bundle.planar_tree, m, template, state.qpos, state.qvel)
    d = template.replace(qpos=state.qpos, qvel=state.qvel)
    if _shares_euler_factorisation(plant, template):
        for name in POSITION_STAGES:
            if name != "factor_m":
                d = position_stage(name)(m, d)
    else:
        d = mjx.fwd_position(m, d)
    return mjx.fwd_velocity(m, d)


def _finish_step(bundle: ModelBundle, plant: Plant, d: mjx.Data, ctrl, xfrc) -> mjx.Data:
    """Actuation, acceleration (and MJX's constraint solver when it has contacts), Euler.

    The contact wrenches of `xfrc` act only on the plates and the target, so they are
    mapped to generalized forces for those bodies alone (`jacobians.wrench_to_qfrc`) and
    the smooth acceleration is formed here, as mjx.fwd_acceleration does but without its
    pass over every body of the tree.
    """
    m = plant.model
    lay = bundle.layout
    qfrc = jnp.zeros_like(d.qvel)
    for body in (*(int(b) for b in lay.plate_bodies), int(lay.target_body)):
        qfrc = qfrc + wrench_to_qfrc(bundle.mj_model, d, body, xfrc[body, :3], xfrc[body, 3:])
    d = d.replace(ctrl=ctrl, qfrc_applied=qfrc)
    if _fused(bundle):
        tree = bundle.planar_tree
        d = d.replace(qfrc_actuator=planar.actuator_force(tree, m, d, ctrl))
        qfrc_smooth = d.qfrc_passive - d.qfrc_bias + d.qfrc_actuator + d.qfrc_applied
        return planar.euler(tree, m, d, qfrc_smooth)
    d = mjx.fwd_actuation(m, d)
    qfrc_smooth = d.qfrc_passive - d.qfrc_bias + d.qfrc_actuator + d.qfrc_applied
    if _shares_euler_factorisation(plant, d):
        # Euler solves (M + dt D) qacc = qfrc_smooth with its own factorisation and reads
        # neither qacc_smooth nor qacc (only as the next solver warm start: no solver).
        return mjx.euler(m, d.replace(qfrc_smooth=qfrc_smooth))
    d = d.replace(qfrc_smooth=qfrc_smooth, qacc_smooth=solve_m(m, d, qfrc_smooth))
    if not has_constraint_rows(d):
        d = d.replace(qacc=d.qacc_smooth)
    else:
        d = mjx.solve(m, d)
    return mjx.euler(m, d)


def _contact(bundle: ModelBundle, plant: Plant, d: mjx.Data):
    """Contact wrenches, forces on each plate and gaps for the configured law."""
    if bundle.scenario.contact.law == "penalty":
        return contact_law.penalty_contact(bundle, d, plant.contact)
    gaps = contact_law.plate_target_gaps(bundle, d)
    return jnp.zeros_like(d.xfrc_applied), None, gaps


def _signals(bundle: ModelBundle, d: mjx.Data, plate_forces, gaps, delivered,
             loads) -> jax.Array:
    lay = bundle.layout
    n = bundle.scenario.arms.n_arms
    base = pick(d.qpos, lay.base_dofs)
    tvel = pick(d.qvel, lay.target_dofs)
    forces = contact_law.safe_norm(plate_forces)
    return jnp.concatenate([
        forces, gaps,
        jnp.stack([contact_law.safe_norm(base[:2]), jnp.abs(base[2]),
                   contact_law.safe_norm(tvel[:2]), jnp.abs(tvel[2])]),
        jnp.abs(delivered[:3]),
        total(jnp.abs(delivered[3:3 + n * bundle.scenario.arms.n_links]))[None],
        loads,
    ])


def _actuate(bundle: ModelBundle, plant: Plant, state: SimState, command, saturation: str):
    """(delivered, pending, loads): the command through delay, saturation and lag."""
    flags = static_flags(plant.actuator_limits, plant.actuator_lag, state.pending.shape[0])
    demand, pending = delayed(command, state.pending, plant.delay_steps)
    loads = actuator_loads(demand, plant.actuator_limits)
    delivered = saturate(demand, plant.actuator_limits, saturation) if flags["limits"] \
        else demand
    if flags["lag"]:
        delivered = lagged(state.applied, delivered, plant.actuator_lag,
                           bundle.scenario.simulation.dt)
    return delivered, pending, loads


def physics_step(bundle, template, gains: Gains, state: SimState, update_control,
                 plant: Plant | None = None, saturation: str = "clip"):
    """One step of the closed loop: contact forces, (controller), actuators, dynamics,
    integration, for the plant (default: the scenario's own).

    Returns the new state and this instant's signal vector. When `update_control` is
    False the previous command is held (zero-order hold between controller updates);
    it may be a traced bool (a per-element hold). `saturation`: "clip" or "smooth"
    (`actuation`). An update's measurement noise (if the plant has any) is keyed by
    `state.step`.
    """
    plant = plant or scenario_plant(bundle)
    d = _data_at(bundle, plant, template, state)
    xfrc, plate_forces, gaps = _contact(bundle, plant, d)
    if isinstance(update_control, bool):
        command = (controls(gains, control_inputs(bundle, d, plant, state.step), bundle,
                            plant) if update_control else state.ctrl)
    else:
        command = jnp.where(update_control,
                            controls(gains, control_inputs(bundle, d, plant, state.step),
                                     bundle, plant), state.ctrl)
    delivered, pending, loads = _actuate(bundle, plant, state, command, saturation)
    d = _finish_step(bundle, plant, d, delivered, xfrc)
    if plate_forces is None:
        plate_forces = contact_law.mjx_contact_plate_forces(bundle, d)
    sig = _signals(bundle, d.replace(qpos=state.qpos, qvel=state.qvel), plate_forces, gaps,
                   delivered, loads)
    # NaN and inf compare false, so the bounds flag them as well.
    bad = ~every(jnp.concatenate([jnp.abs(d.qvel) < DIVERGENCE_SPEED,
                                  jnp.abs(d.qpos) < DIVERGENCE_POSITION,
                                  jnp.isfinite(command)]))
    keep = state.diverged | bad
    dt = bundle.scenario.simulation.dt
    t = state.step.astype(state.qpos.dtype) * dt
    new = SimState(
        qpos=jnp.where(keep, state.qpos, d.qpos), qvel=jnp.where(keep, state.qvel, d.qvel),
        ctrl=jnp.where(keep, state.ctrl, command),
        applied=jnp.where(keep, state.applied, delivered),
        pending=jnp.where(keep, state.pending, pending), step=state.step + 1, diverged=keep,
        diverged_at=jnp.where(bad & ~state.diverged, t, state.diverged_at))
    sig = jnp.where(jnp.isfinite(sig), sig, jnp.inf)
    return new, sig


def make_template(bundle: ModelBundle, dtype) -> mjx.Data:
    d = mjx.make_data(bundle.mjx_model)
    return jax.tree_util.tree_map(
        lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, d)
