"""Physics as a batch axis: the physical parameters that may differ between the elements
of one compiled batch, and the per-element plant that the step reads them from.

A batch varies gains and the target's initial state; `Physics` adds the paper's open
modelling choices (Section 4 leaves them to the simulation): the target's mass, inertia
and centre-of-mass offset, the contact law's parameters, the plates' spring-dampers, the
arms' pose at t = 0 (joint angles and mounting points, which set the lever arm of the
contact points about the target's centre of mass), the controller's exchange with the
plant (a zero-order hold and a delay, as in a co-simulation), the actuators' limits
and lag, constant biases of the poses the controller measures and the standard deviations
and key of the white noise on its measurements (`measurement`). Each leaf is an array
with an optional leading batch axis.

Inside the jitted step, `plant_of(bundle, physics)` writes them into a copy of the MJX
model (`body_mass`, `body_inertia`, `body_ipos`, `body_pos`, `body_quat`,
`jnt_stiffness`, `dof_damping`) and derives what the controller needs (the endpoints'
initial pose), so one compiled program serves every value of the same shapes. With
`physics=None` the plant is the scenario's own, built from Python constants: the
default costs nothing extra and gives the numbers of a model built from the scenario.

The model's constraint-solver quantities (`*_invweight0`) are not recomputed, so varied
physics is refused with MJX's own contact law (`contact.law = "mjx"`); the default
penalty law reads everything from the fields above.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffcapture.errors import ScenarioError
from diffcapture.measurement import (MeasurementNoise, check_noise, constant_noise,
                                     controller_noise, default_noise)
from diffcapture.mjcf import ModelBundle, arm_plates
from diffcapture.mjx_compat import mjx
from diffcapture.pytree import pytree_dataclass
from diffcapture.scenario import Scenario


@pytree_dataclass
class ContactParams:
    """The penalty law's parameters (see scenario.Contact for their meaning and units)."""

    stiffness: jax.Array
    exponent: jax.Array
    damping: jax.Array
    damping_depth: jax.Array
    friction: jax.Array
    friction_velocity: jax.Array


CONTACT_FIELDS = tuple(f.name for f in dataclasses.fields(ContactParams))


@pytree_dataclass
class ActuatorParams:
    """Actuator limits (0 or inf: unlimited) and first-order lag of every actuator:
    limits (nu,) in ctrl order: base force x, y (N, body frame), base torque (N m), then
    each arm's joint torques (N m); lag (nu,) time constants (s), 0 for none."""

    limits: jax.Array
    lag: jax.Array


@pytree_dataclass
class Physics:
    """Per-element physical parameters, SI (one environment's shapes shown).

    target_mass (), target_inertia () about the target's centre of mass (kg m^2),
    target_com (2,) the centre of mass's offset from the target's geometric centre in the
    target frame (m); contact (ContactParams); spring_stiffness (), spring_damping ()
    of both plates; joint_angles (n_arms, n_links) the deployed relative angles at t = 0
    (rad); mount_points (n_arms, 2) in the base frame (m); hold_steps () int, the
    controller's command is recomputed every hold_steps physics steps and held between;
    delay_steps () int, a command reaches the actuators delay_steps steps after it was
    computed; actuators (ActuatorParams); base_measurement_bias (3,) (x m, y m,
    attitude rad) and endpoint_measurement_bias (n_arms, 3) (x m, y m, angle rad): what
    the controller's measured base and endpoint poses add to the true ones
    (scenario.Controller); noise (measurement.MeasurementNoise): the white noise on
    those measurements.
    """

    target_mass: jax.Array
    target_inertia: jax.Array
    target_com: jax.Array
    contact: ContactParams
    spring_stiffness: jax.Array
    spring_damping: jax.Array
    joint_angles: jax.Array
    mount_points: jax.Array
    hold_steps: jax.Array
    delay_steps: jax.Array
    actuators: ActuatorParams
    base_measurement_bias: jax.Array
    endpoint_measurement_bias: jax.Array
    noise: MeasurementNoise


def actuator_arrays(s: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """(limits, lag) (nu,) in ctrl order from the scenario's [actuators] section; a limit
    that is switched off (`actuators.limits = false`) is inf."""
    a = s.actuators
    n_joints = s.arms.n_arms * s.arms.n_links
    limits = np.array([a.base_force_limit, a.base_force_limit, a.base_torque_limit]
                      + [a.joint_torque_limit] * n_joints, np.float64)
    if not a.limits:
        limits = np.full_like(limits, np.inf)
    lag = np.array([a.base_lag] * 3 + [a.joint_lag] * n_joints, np.float64)
    return limits, lag


def default_physics(s: Scenario) -> Physics:
    """The scenario's own values as an unbatched Physics (numpy; float64, int32)."""
    c = s.contact
    limits, lag = actuator_arrays(s)
    f64 = lambda v: np.asarray(v, np.float64)  # noqa: E731
    return Physics(
        target_mass=f64(s.target.mass), target_inertia=f64(s.target.inertia),
        target_com=f64(s.target.com_offset),
        contact=ContactParams(**{k: f64(getattr(c, k)) for k in CONTACT_FIELDS}),
        spring_stiffness=f64(s.spring.stiffness), spring_damping=f64(s.spring.damping),
        joint_angles=np.deg2rad(f64(s.arms.joint_angles_deg)),
        mount_points=f64(s.arms.mount_points),
        hold_steps=np.asarray(s.controller.period_steps, np.int32),
        delay_steps=np.asarray(s.controller.delay_steps, np.int32),
        actuators=ActuatorParams(limits=limits, lag=lag),
        base_measurement_bias=f64(s.controller.base_measurement_bias),
        endpoint_measurement_bias=f64(s.controller.endpoint_measurement_bias),
        noise=default_noise(s.controller, s.arms.n_arms))


def stack_physics(items: list[Physics]) -> Physics:
    """A batch (leading axis) from a list of Physics (numpy)."""
    return jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *items)


def broadcast_physics(physics: Physics, n: int) -> Physics:
    """n copies of one unbatched Physics (numpy), e.g. a shared value for a whole batch."""
    return jax.tree_util.tree_map(lambda x: np.repeat(np.asarray(x)[None], n, axis=0),
                                  physics)


def replace_physics(physics: Physics, **values: Any) -> Physics:
    """Physics with fields replaced; `contact_<name>`, `actuator_<name>` and `noise_<name>`
    address the fields of contact (ContactParams), actuators and noise."""
    nested = {"contact": "contact_", "actuators": "actuator_", "noise": "noise_"}
    top = {k: v for k, v in values.items() if not k.startswith(tuple(nested.values()))}
    for field, prefix in nested.items():
        inner = {k[len(prefix):]: v for k, v in values.items() if k.startswith(prefix)}
        if inner:
            top[field] = getattr(physics, field).replace(**inner)
    return physics.replace(**top)


# ---------------------------------------------------------------------------------------
# Checks on the host, before anything is compiled


_POSITIVE = ("target_mass", "target_inertia", "spring_stiffness", "contact.stiffness",
             "contact.damping_depth", "contact.friction_velocity")
_NON_NEGATIVE = ("spring_damping", "contact.damping", "contact.friction", "actuators.lag")


def _leaf(physics: Physics, name: str) -> np.ndarray:
    value: Any = physics
    for part in name.split("."):
        value = getattr(value, part)
    return np.asarray(value)


class CompileChoices(NamedTuple):
    """What of a Physics batch the compiled program depends on beyond its values: the
    command buffer's length (`delay_buffer_length`) and whether any element has
    measurement noise (if none has, the step draws no random numbers)."""
    delay_buffer: int
    noise_on: bool


DELAY_BUFFER_BLOCK = 8  # steps


def delay_buffer_length(largest_delay: int) -> int:
    """0 without a delay, else the next multiple of DELAY_BUFFER_BLOCK: the length is a
    shape, and batches differing only in their largest delay (a calibration search's)
    would recompile (70 s on a GPU, a batch 6 s). Each element reads its own delay."""
    return -(-max(int(largest_delay), 0) // DELAY_BUFFER_BLOCK) * DELAY_BUFFER_BLOCK


def check_physics(physics: Physics, bundle: ModelBundle) -> CompileChoices:
    """Refuses physics the step cannot simulate, naming the field; returns the choices
    the compiled program depends on (CompileChoices)."""
    s = bundle.scenario
    if s.contact.law != "penalty" and not _is_default(physics, s):
        raise ScenarioError("physics varied per element needs contact.law = 'penalty': "
                            "MJX's own contact keeps the solver weights of the model it "
                            "was built from")
    for name in _POSITIVE + _NON_NEGATIVE + ("target_com", "joint_angles", "mount_points",
                                             "contact.exponent", "base_measurement_bias",
                                             "endpoint_measurement_bias"):
        v = _leaf(physics, name)
        if not np.all(np.isfinite(v)):
            raise ScenarioError(f"physics.{name}: allowed finite numbers, got {v.ravel()[:3]}")
    for name in _POSITIVE:
        if not np.all(_leaf(physics, name) > 0):
            raise ScenarioError(f"physics.{name}: allowed > 0")
    for name in _NON_NEGATIVE:
        if not np.all(_leaf(physics, name) >= 0):
            raise ScenarioError(f"physics.{name}: allowed >= 0")
    exponent = _leaf(physics, "contact.exponent")
    if not np.all((exponent >= 1) & (exponent <= 3)):
        raise ScenarioError("physics.contact.exponent: allowed [1, 3]")
    limits = _leaf(physics, "actuators.limits")
    if not np.all((limits > 0) | np.isnan(limits)) or np.isnan(limits).any():
        raise ScenarioError("physics.actuators.limits: allowed > 0 (inf: unlimited)")
    n_arms, n_links = s.arms.n_arms, s.arms.n_links
    shapes = {"joint_angles": (n_arms, n_links), "mount_points": (n_arms, 2),
              "target_com": (2,), "actuators.limits": (bundle.mj_model.nu,),
              "actuators.lag": (bundle.mj_model.nu,), "base_measurement_bias": (3,),
              "endpoint_measurement_bias": (n_arms, 3)}
    for name, shape in shapes.items():
        if _leaf(physics, name).shape[-len(shape):] != shape:
            raise ScenarioError(f"physics.{name}: allowed shape (..., "
                                f"{', '.join(map(str, shape))}), got "
                                f"{_leaf(physics, name).shape}")
    hold, delay = _leaf(physics, "hold_steps"), _leaf(physics, "delay_steps")
    if not (np.issubdtype(hold.dtype, np.integer) and np.all(hold >= 1)):
        raise ScenarioError("physics.hold_steps: allowed integers >= 1")
    if not (np.issubdtype(delay.dtype, np.integer) and np.all(delay >= 0)):
        raise ScenarioError("physics.delay_steps: allowed integers >= 0")
    if s.controller.period_steps != 1 and not np.all(hold == s.controller.period_steps):
        raise ScenarioError("physics.hold_steps varies per element only with "
                            "controller.period_steps = 1 (the step then holds the command)")
    noise_on = check_noise(physics.noise, n_arms)
    return CompileChoices(delay_buffer_length(delay.max() if delay.size else 0), noise_on)


def _is_default(physics: Physics, s: Scenario) -> bool:
    ref = default_physics(s)
    return all(np.all(np.asarray(a) == np.asarray(b)) for a, b in
               zip(jax.tree_util.tree_leaves(physics), jax.tree_util.tree_leaves(ref)))


# ---------------------------------------------------------------------------------------
# The plant one element sees (inside jit)


@dataclass(frozen=True)
class Plant:
    """What the step reads about the physical system, for one element: the MJX model,
    the contact law's parameters, the endpoints' pose at t = 0 (the Impedance law's
    desired pose) and the plates' joint damping. Python constants for the scenario's own
    plant, traced arrays for a Physics element. Built inside traced code, never passed
    across a jit boundary."""

    model: mjx.Model
    contact: Any  # scenario.Contact (constants) or ContactParams (arrays)
    endpoint_initial_xy: Any  # (n_arms, 2)
    last_link_angle: Any  # (n_arms,)
    dof_damping: Any  # (nv,)
    actuator_limits: Any  # (nu,)
    actuator_lag: Any  # (nu,)
    hold_steps: Any  # () int
    delay_steps: Any  # () int
    base_measurement_bias: Any = None  # (3,); None: measured = true (no work)
    endpoint_measurement_bias: Any = None  # (n_arms, 3); None: measured = true
    measurement_noise: Any = None  # MeasurementNoise; None: no noise (no random numbers)


def _bias_constant(value) -> np.ndarray | None:
    a = np.asarray(value, np.float64)
    return a if np.any(a != 0) else None


def scenario_plant(bundle: ModelBundle) -> Plant:
    """The scenario's own plant, from the bundle's constants (no extra work in the step)."""
    lay = bundle.layout
    limits, lag = actuator_arrays(bundle.scenario)
    ctl = bundle.scenario.controller
    return Plant(model=bundle.mjx_model, contact=bundle.scenario.contact,
                 endpoint_initial_xy=lay.endpoint_initial_xy,
                 last_link_angle=lay.deployed_last_link_angle,
                 dof_damping=bundle.mj_model.dof_damping, actuator_limits=limits,
                 actuator_lag=lag, hold_steps=ctl.period_steps, delay_steps=ctl.delay_steps,
                 base_measurement_bias=_bias_constant(ctl.base_measurement_bias),
                 endpoint_measurement_bias=_bias_constant(ctl.endpoint_measurement_bias),
                 measurement_noise=constant_noise(ctl, bundle.scenario.arms.n_arms))


def _quat_z(angle):
    return jnp.stack([jnp.cos(angle / 2), jnp.zeros_like(angle), jnp.zeros_like(angle),
                      jnp.sin(angle / 2)], -1)


def plate_front_x(s: Scenario, joint_angles, mount_points):
    """x (base frame) of the plates' foremost front corner at t = 0 for the given pose
    (`mjcf.arm_plates` in jnp, so that a traced pose places the target)."""
    return jnp.max(arm_plates(s, joint_angles, mount_points, xp=jnp)["front_x"])


def physics_plant(bundle: ModelBundle, physics: Physics, noise_on: bool = False) -> Plant:
    """The plant of one (unbatched, traced) Physics element; its measurement noise only
    when `noise_on` (static: CompileChoices.noise_on of the batch)."""
    s, lay, mj = bundle.scenario, bundle.layout, bundle.mj_model
    m = bundle.mjx_model
    dtype = physics.target_mass.dtype
    tb = lay.target_body
    inertia = jnp.broadcast_to(physics.target_inertia, (3,)).astype(m.body_inertia.dtype)
    body_pos, body_quat = m.body_pos, m.body_quat
    for k in range(s.arms.n_arms):
        first = int(lay.link_bodies[k, 0])
        body_pos = body_pos.at[first, :2].set(physics.mount_points[k].astype(body_pos.dtype))
        links = lay.link_bodies[k]
        body_quat = body_quat.at[links].set(_quat_z(physics.joint_angles[k]).astype(
            body_quat.dtype))
    front = plate_front_x(s, physics.joint_angles, physics.mount_points)
    target_x = front + s.target.initial_gap + s.target.target_side / 2
    body_pos = body_pos.at[tb, 0].set(target_x.astype(body_pos.dtype))
    stiffness = m.jnt_stiffness.at[lay.plate_joints].set(
        physics.spring_stiffness.astype(m.jnt_stiffness.dtype))
    damping = m.dof_damping.at[lay.plate_dofs].set(
        physics.spring_damping.astype(m.dof_damping.dtype))
    # The target's hinge sits at its centre of mass (mjcf), so it moves with the offset.
    jnt_pos = m.jnt_pos.at[lay.target_hinge, :2].set(
        physics.target_com.astype(m.jnt_pos.dtype))
    model = m.replace(
        jnt_pos=jnt_pos,
        body_mass=m.body_mass.at[tb].set(physics.target_mass.astype(m.body_mass.dtype)),
        body_inertia=m.body_inertia.at[tb].set(inertia),
        body_ipos=m.body_ipos.at[tb, :2].set(physics.target_com.astype(m.body_ipos.dtype)),
        body_pos=body_pos, body_quat=body_quat, jnt_stiffness=stiffness,
        dof_damping=damping)
    d0 = mjx.make_data(model)
    d0 = mjx.kinematics(model, d0.replace(qpos=jnp.zeros(mj.nq, d0.qpos.dtype)))
    endpoints = d0.site_xpos[lay.endpoint_sites, :2].astype(dtype)
    return Plant(model=model, contact=physics.contact, endpoint_initial_xy=endpoints,
                 last_link_angle=jnp.sum(physics.joint_angles, -1), dof_damping=damping,
                 actuator_limits=physics.actuators.limits,
                 actuator_lag=physics.actuators.lag, hold_steps=physics.hold_steps,
                 delay_steps=physics.delay_steps,
                 base_measurement_bias=physics.base_measurement_bias,
                 endpoint_measurement_bias=physics.endpoint_measurement_bias,
                 measurement_noise=physics.noise if noise_on else None)


def plant_of(bundle: ModelBundle, physics: Physics | None, noise_on: bool = False) -> Plant:
    """The plant of one element: the scenario's own when physics is None (its noise
    from the scenario's constants), else physics_plant(bundle, physics, noise_on)."""
    return (scenario_plant(bundle) if physics is None
            else physics_plant(bundle, physics, noise_on))


def scenario_with_physics(s: Scenario, physics: Physics) -> Scenario:
    """The scenario whose own model is the given (unbatched) Physics: the reference a
    batch element must match, built the slow way (a new MJCF, a new compile), and the
    file a Monte-Carlo sample is saved as. The target's side is written out explicitly
    (Physics varies mass and inertia at fixed geometry)."""
    p = jax.tree_util.tree_map(np.asarray, physics)
    limits, lag = np.asarray(p.actuators.limits), np.asarray(p.actuators.lag)
    contact = dataclasses.replace(s.contact, **{k: float(getattr(p.contact, k))
                                                for k in CONTACT_FIELDS})
    angles = tuple(tuple(math.degrees(float(a)) for a in row) for row in p.joint_angles)
    mounts = tuple(tuple(float(v) for v in row) for row in p.mount_points)
    same_joint_limits = np.all(limits[3:] == limits[3])
    same_lag = np.all(lag[3:] == lag[3]) and np.all(lag[:3] == lag[0])
    if not (limits[0] == limits[1] and same_joint_limits and same_lag):
        raise ScenarioError("a scenario holds one limit and lag per actuator kind: these "
                            "physics have per-actuator values")
    finite = np.isfinite(limits)
    if finite.any() != finite.all():
        raise ScenarioError("a scenario switches all actuator limits on or off together")
    actuators = dataclasses.replace(
        s.actuators, limits=bool(finite.all()),
        base_force_limit=float(limits[0]) if finite.all() else s.actuators.base_force_limit,
        base_torque_limit=float(limits[2]) if finite.all() else s.actuators.base_torque_limit,
        joint_torque_limit=float(limits[3]) if finite.all() else s.actuators.joint_torque_limit,
        base_lag=float(lag[0]), joint_lag=float(lag[3]))
    return s.replace(
        # The batch axis keeps the target's geometry: its side stays what it was, even
        # where the scenario derives it from mass and inertia.
        target=dataclasses.replace(s.target, mass=float(p.target_mass),
                                   inertia=float(p.target_inertia),
                                   side=s.target.target_side,
                                   com_offset=tuple(float(v) for v in p.target_com)),
        contact=contact,
        spring=dataclasses.replace(s.spring, stiffness=float(p.spring_stiffness),
                                   damping=float(p.spring_damping)),
        arms=dataclasses.replace(s.arms, joint_angles_deg=angles, mount_points=mounts),
        controller=dataclasses.replace(
            s.controller, period_steps=int(p.hold_steps), delay_steps=int(p.delay_steps),
            base_measurement_bias=tuple(float(v) for v in p.base_measurement_bias),
            endpoint_measurement_bias=tuple(tuple(float(v) for v in row)
                                            for row in p.endpoint_measurement_bias),
            **controller_noise(p.noise)),
        actuators=actuators)
