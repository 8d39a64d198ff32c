"""Time and batch: one physics step, scans in chunks, vmap over a batch, running metrics.

A rollout advances a batch of environments, each with its own gains and target initial
state, for the scenario's duration. Time is `lax.scan` over steps inside a jitted chunk;
the host loops over chunks (bounded memory, progress between chunks). Every quantity that
Section 4.1 and Eq. 16 need is accumulated inside the scan (`Accumulators`), so a large
batch never stores trajectories; decimated signal logs are kept only when asked.

Divergence guard: an environment whose state turns non-finite or leaves a physical bound
is frozen at its last finite state and flagged, so it cannot poison anything else.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from diffcapture import contact as contact_law
from diffcapture.conditions import TargetInitialState
from diffcapture.control import Gains, control_inputs, controls
from diffcapture.jacobians import wrench_to_qfrc
from diffcapture.mjcf import ModelBundle
from diffcapture.mjx_compat import has_constraint_rows, mjx, solve_m
from diffcapture.pytree import pytree_dataclass
from diffcapture.scenario import Scenario
from diffcapture.signals import (ACCUMULATOR_FIELDS, SIGNAL_INDEX, Accumulators, accumulate,
                                 initial_accumulators, signal_thresholds)

# Beyond these, an environment has left physics (a 60 s capture moves metres, not km).
DIVERGENCE_SPEED = 1.0e3  # m/s or rad/s on any coordinate
DIVERGENCE_POSITION = 1.0e3  # m or rad on any coordinate


@pytree_dataclass
class SimState:
    """What carries from one step to the next (Q = 0 is the initial pose)."""

    qpos: jax.Array
    qvel: jax.Array
    ctrl: jax.Array  # held between controller updates
    step: jax.Array  # int32 step index
    diverged: jax.Array  # bool, frozen since `diverged_at`
    diverged_at: jax.Array  # s, or -1


def initial_state(bundle: ModelBundle, ic: TargetInitialState, dtype) -> SimState:
    nv = bundle.nv
    lay = bundle.layout
    qvel = jnp.zeros(nv, dtype)
    qvel = qvel.at[lay.target_dofs].set(jnp.stack([ic.vx, ic.vy, ic.rate]).astype(dtype))
    return SimState(qpos=jnp.zeros(bundle.mj_model.nq, dtype), qvel=qvel,
                    ctrl=jnp.zeros(bundle.mj_model.nu, dtype), step=jnp.zeros((), jnp.int32),
                    diverged=jnp.zeros((), bool), diverged_at=jnp.asarray(-1.0, dtype))


def _data_at(bundle: ModelBundle, template: mjx.Data, state: SimState) -> mjx.Data:
    """Position and velocity stages of MJX forward dynamics at the state."""
    m = bundle.mjx_model
    d = template.replace(qpos=state.qpos, qvel=state.qvel)
    d = mjx.fwd_position(m, d)
    return mjx.fwd_velocity(m, d)


def _finish_step(bundle: ModelBundle, d: mjx.Data, ctrl, xfrc) -> mjx.Data:
    """Actuation, acceleration (and MJX's constraint solver when it has contacts), Euler.

    The contact wrenches of `xfrc` act only on the plates and the target, so they are
    mapped to generalized forces for those bodies alone (`jacobians.wrench_to_qfrc`) and
    the smooth acceleration is formed here, as mjx.fwd_acceleration does but without its
    pass over every body of the tree.
    """
    m = bundle.mjx_model
    lay = bundle.layout
    qfrc = jnp.zeros_like(d.qvel)
    for body in (*(int(b) for b in lay.plate_bodies), int(lay.target_body)):
        qfrc = qfrc + wrench_to_qfrc(bundle.mj_model, d, body, xfrc[body, :3], xfrc[body, 3:])
    d = d.replace(ctrl=ctrl, qfrc_applied=qfrc)
    d = mjx.fwd_actuation(m, d)
    qfrc_smooth = d.qfrc_passive - d.qfrc_bias + d.qfrc_actuator + d.qfrc_applied
    d = d.replace(qfrc_smooth=qfrc_smooth, qacc_smooth=solve_m(m, d, qfrc_smooth))
    if not has_constraint_rows(d):
        d = d.replace(qacc=d.qacc_smooth)
    else:
        d = mjx.solve(m, d)
    return mjx.euler(m, d)


def _contact(bundle: ModelBundle, d: mjx.Data):
    """Contact wrenches, forces on each plate and gaps for the configured law."""
    if bundle.scenario.contact.law == "penalty":
        return contact_law.penalty_contact(bundle, d)
    gaps = contact_law.plate_target_gaps(bundle, d)
    return jnp.zeros_like(d.xfrc_applied), None, gaps


def _signals(bundle: ModelBundle, d: mjx.Data, plate_forces, gaps, ctrl) -> jax.Array:
    lay = bundle.layout
    n = bundle.scenario.arms.n_arms
    base = d.qpos[lay.base_dofs]
    tvel = d.qvel[lay.target_dofs]
    forces = contact_law.safe_norm(plate_forces)
    return jnp.concatenate([
        forces, gaps,
        jnp.stack([contact_law.safe_norm(base[:2]), jnp.abs(base[2]),
                   contact_law.safe_norm(tvel[:2]), jnp.abs(tvel[2])]),
        jnp.abs(ctrl[:3]), jnp.abs(ctrl[3:3 + n * bundle.scenario.arms.n_links]).sum()[None],
    ])


def physics_step(bundle, template, gains: Gains, state: SimState, update_control: bool):
    """One step of the closed loop: contact forces, (controller), dynamics, integration.

    Returns the new state and this instant's signal vector. When `update_control` is
    False the previous ctrl is held (zero-order hold between controller updates).
    """
    d = _data_at(bundle, template, state)
    xfrc, plate_forces, gaps = _contact(bundle, d)
    ctrl = controls(gains, control_inputs(bundle, d), bundle) if update_control else state.ctrl
    d = _finish_step(bundle, d, ctrl, xfrc)
    if plate_forces is None:
        plate_forces = contact_law.mjx_contact_plate_forces(bundle, d)
    sig = _signals(bundle, d.replace(qpos=state.qpos, qvel=state.qvel), plate_forces, gaps,
                   ctrl)
    bad = ~(jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel))
            & (jnp.max(jnp.abs(d.qvel)) < DIVERGENCE_SPEED)
            & (jnp.max(jnp.abs(d.qpos)) < DIVERGENCE_POSITION)
            & jnp.all(jnp.isfinite(ctrl)))
    keep = state.diverged | bad
    dt = bundle.scenario.simulation.dt
    t = state.step.astype(state.qpos.dtype) * dt
    new = SimState(
        qpos=jnp.where(keep, state.qpos, d.qpos), qvel=jnp.where(keep, state.qvel, d.qvel),
        ctrl=jnp.where(keep, state.ctrl, ctrl), step=state.step + 1, diverged=keep,
        diverged_at=jnp.where(bad & ~state.diverged, t, state.diverged_at))
    sig = jnp.where(jnp.isfinite(sig), sig, jnp.inf)
    return new, sig


def make_template(bundle: ModelBundle, dtype) -> mjx.Data:
    d = mjx.make_data(bundle.mjx_model)
    return jax.tree_util.tree_map(
        lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, d)


def chunk_body(bundle: ModelBundle, n_steps_chunk: int, log_every: int | None):
    """The per-environment chunk: `n_steps_chunk` steps from (state, acc).

    Returns f(gains, state, acc, template, thresholds, total_steps) -> (state, acc, log),
    with log a dict of decimated signals when `log_every` is set, else None.
    """
    period = bundle.scenario.controller.period_steps
    dt = bundle.scenario.simulation.dt
    if n_steps_chunk % period:
        raise ValueError(f"chunk of {n_steps_chunk} steps is not a multiple of "
                         f"controller.period_steps = {period}")
    if log_every is not None and n_steps_chunk % log_every:
        raise ValueError(f"chunk of {n_steps_chunk} steps is not a multiple of "
                         f"log_every = {log_every}")

    def one_period(gains, carry, template, thresholds, total_steps):
        state, acc = carry
        for j in range(period):
            t = state.step.astype(state.qpos.dtype) * dt
            active = state.step < total_steps
            new, sig = physics_step(bundle, template, gains, state, update_control=(j == 0))
            acc = accumulate(acc, sig, t, dt, thresholds, active)
            state = jax.tree_util.tree_map(lambda a, b: jnp.where(active, a, b), new, state)
            state = state.replace(step=new.step)
        return (state, acc), sig

    def run(gains, state, acc, template, thresholds, total_steps):
        def periods(carry, _):
            return one_period(gains, carry, template, thresholds, total_steps)

        if log_every is None:
            (state, acc), _ = jax.lax.scan(periods, (state, acc), None,
                                           length=n_steps_chunk // period)
            return state, acc, None

        per_sample = max(log_every // period, 1)

        def sample(carry, _):
            carry, sigs = jax.lax.scan(periods, carry, None, length=per_sample)
            st = carry[0]
            return carry, {"signals": sigs[-1], "qpos": st.qpos, "ctrl": st.ctrl,
                           "time": st.step.astype(st.qpos.dtype) * dt}

        (state, acc), log = jax.lax.scan(sample, (state, acc), None,
                                         length=n_steps_chunk // (per_sample * period))
        return state, acc, log

    return run


def time_chunks(s: Scenario, duration: float, chunk_steps: int | None,
                log_every: int | None) -> tuple[int, int, int]:
    """(total steps, steps per chunk, number of chunks) for a rollout of `duration`.

    A chunk is at most `chunk_steps` (default simulation.chunk_steps) and a whole number of
    controller periods and of log intervals; the last chunk runs past the end masked.
    """
    total_steps = int(round(duration / s.simulation.dt))
    unit = s.controller.period_steps
    if log_every is not None:
        unit = math.lcm(log_every, unit)
    chunk = chunk_steps or s.simulation.chunk_steps
    chunk = max(unit, (min(chunk, total_steps) // unit) * unit)
    return total_steps, chunk, -(-total_steps // chunk)


@dataclass
class RolloutResult:
    """Host-side results of a batched rollout (numpy arrays, leading batch axis)."""

    accumulators: dict[str, np.ndarray]
    diverged: np.ndarray
    diverged_at: np.ndarray
    final_qpos: np.ndarray
    final_qvel: np.ndarray
    duration: float
    log: dict[str, np.ndarray] | None = None

    def signal(self, stat: str, name: str) -> np.ndarray:
        """One accumulated statistic of one signal, e.g. signal('peak', 'target_speed')."""
        return self.accumulators[stat][..., SIGNAL_INDEX[name]]

    def mean(self, name: str) -> np.ndarray:
        return self.signal("integral", name) / self.duration

    def accumulators_tree(self) -> Accumulators:
        """The accumulators as the PyTree that evaluation functions take."""
        return Accumulators(**self.accumulators)


class Rollout:
    """A compiled batched rollout for one scenario (compile once, call many times).

    `Rollout(bundle)(gains, ics)` runs every (gains[i], ics[i]) for the scenario's
    duration in chunks of `simulation.chunk_steps` steps, reporting progress to
    `progress(done_steps, total_steps)` between chunks. Arrays of the same shapes reuse
    the compiled chunk. With `mesh` (a one-axis mesh named "batch"), the batch is sharded
    over its devices with NamedSharding; the batch size must be a multiple of its size.
    """

    def __init__(self, bundle: ModelBundle, *, dtype=None, log: bool = False,
                 chunk_steps: int | None = None, duration: float | None = None,
                 mesh: jax.sharding.Mesh | None = None):
        self.bundle = bundle
        s = bundle.scenario
        self.dtype = dtype or jnp.result_type(float)
        self.duration = s.simulation.duration if duration is None else duration
        self.log_every = s.simulation.log_every if log else None
        self.total_steps, chunk, self.n_chunks = time_chunks(s, self.duration, chunk_steps,
                                                             self.log_every)
        self.chunk_steps = chunk
        self.mesh = mesh
        body = jax.vmap(chunk_body(bundle, chunk, self.log_every),
                        in_axes=(0, 0, 0, None, None, None))
        n_arms, dt = s.arms.n_arms, self.dtype

        def start(ics):
            state = jax.vmap(lambda ic: initial_state(bundle, ic, dt))(ics)
            acc = jax.vmap(lambda _: initial_accumulators(n_arms, dt))(ics.vx)
            return state, acc

        if mesh is None:
            self._chunk = jax.jit(body)
            self._start = jax.jit(start)
        else:
            # Batch axis split over the mesh's "batch" axis; model template and thresholds
            # replicated. Devices exchange nothing until results come back to the host.
            batch = NamedSharding(mesh, PartitionSpec("batch"))
            replicated = NamedSharding(mesh, PartitionSpec())
            self._chunk = jax.jit(body, in_shardings=(batch, batch, batch, replicated,
                                                      replicated, replicated),
                                  out_shardings=batch)
            self._start = jax.jit(start, in_shardings=batch, out_shardings=batch)
        self._template = make_template(bundle, self.dtype)
        self._thresholds = signal_thresholds(s, self.dtype)

    def seconds_per_step(self, gains: Gains, ics: TargetInitialState) -> float:
        """Wall time of one step of this batch, from a second run of one chunk (the
        first compiles, and the compiled chunk is then reused by the real run)."""
        cast = lambda x: np.asarray(x, self.dtype)  # noqa: E731
        gains, ics = jax.tree_util.tree_map(cast, gains), jax.tree_util.tree_map(cast, ics)
        state, acc = self._start(ics)
        args = (gains, state, acc, self._template, self._thresholds,
                jnp.asarray(self.total_steps, jnp.int32))
        jax.block_until_ready(self._chunk(*args))
        t0 = time.perf_counter()
        jax.block_until_ready(self._chunk(*args))
        return (time.perf_counter() - t0) / self.chunk_steps

    def __call__(self, gains: Gains, ics: TargetInitialState,
                 progress: Callable[[int, int], None] | None = None) -> RolloutResult:
        cast = (lambda x: jnp.asarray(x, self.dtype)) if self.mesh is None else \
            (lambda x: np.asarray(x, self.dtype))
        gains = jax.tree_util.tree_map(cast, gains)
        ics = jax.tree_util.tree_map(cast, ics)
        state, acc = self._start(ics)
        if self.mesh is None:
            # MJX commits its data to a device, so the chunk's outputs are committed; an
            # uncommitted first carry would make the second chunk compile again.
            device = next(iter(self._template.qpos.devices()))
            state, acc = jax.device_put((state, acc), device)
        logs = []
        total = jnp.asarray(self.total_steps, jnp.int32)
        for c in range(self.n_chunks):
            state, acc, log = self._chunk(gains, state, acc, self._template,
                                          self._thresholds, total)
            if log is not None:
                logs.append(jax.device_get(log))
            if progress is not None:
                jax.block_until_ready(state.qpos)
                progress(min((c + 1) * self.chunk_steps, self.total_steps), self.total_steps)
        log_out = None
        if logs:
            log_out = {k: np.concatenate([l[k] for l in logs], axis=1) for k in logs[0]}
            # Half a step of slack: in float32, step * dt at the last step can round
            # just above the duration.
            half_step = 0.5 * self.bundle.scenario.simulation.dt
            keep = log_out["time"][0] <= self.duration + half_step
            log_out = {k: v[:, keep] for k, v in log_out.items()}
        acc = jax.device_get(acc)
        return RolloutResult(
            accumulators={k: np.asarray(getattr(acc, k)) for k in ACCUMULATOR_FIELDS},
            diverged=np.asarray(state.diverged), diverged_at=np.asarray(state.diverged_at),
            final_qpos=np.asarray(state.qpos), final_qvel=np.asarray(state.qvel),
            duration=self.duration, log=log_out)


def simulate(bundle: ModelBundle, gains: Gains, ic: TargetInitialState, *,
             duration: float | None = None, chunk_steps: int | None = None,
             checkpoint: bool = True, dtype=None):
    """One environment's full rollout as a single pure, differentiable function.

    Scans over chunks (each under `jax.checkpoint` when `checkpoint`, so reverse mode
    stores one state per chunk and recomputes inside) and returns (Accumulators, SimState).
    Use inside jit / grad / vmap; for host-side progress and big batches use `Rollout`.
    """
    s = bundle.scenario
    dtype = dtype or jnp.result_type(float)
    duration = s.simulation.duration if duration is None else duration
    total_steps, chunk, n_chunks = time_chunks(s, duration, chunk_steps, None)
    body = chunk_body(bundle, chunk, None)
    template = make_template(bundle, dtype)
    thresholds = signal_thresholds(s, dtype)
    total = jnp.asarray(total_steps, jnp.int32)

    def run_chunk(carry, _):
        state, acc = carry
        state, acc, _ = body(gains, state, acc, template, thresholds, total)
        return (state, acc), None

    if checkpoint:
        run_chunk = jax.checkpoint(run_chunk)
    carry = (initial_state(bundle, ic, dtype), initial_accumulators(s.arms.n_arms, dtype))
    (state, acc), _ = jax.lax.scan(run_chunk, carry, None, length=n_chunks)
    return acc, state
