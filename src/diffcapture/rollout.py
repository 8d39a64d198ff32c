"""Time and batch: scans of `step.physics_step` in chunks, vmap over a batch, running
metrics.

A rollout advances a batch of environments, each with its own gains and target initial
state, for the scenario's duration. Time is `lax.scan` over steps inside a jitted chunk;
the host loops over chunks (bounded memory, progress between chunks). Every quantity that
Section 4.1 and Eq. 16 need is accumulated inside the scan (`Accumulators`), so a large
batch never stores trajectories; decimated signal logs are kept only when asked.

Each element may carry its own physics (`physics.Physics`), in the same compiled program.
Two things about a physics batch are decided on the host before compiling
(`physics.CompileChoices`): the length of the command buffer (the largest delay) and
whether any element has measurement noise; each is static, so a batch without delays or
noise pays nothing for them.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from diffcapture.actuation import SATURATIONS
from diffcapture.conditions import TargetInitialState
from diffcapture.control import Gains
from diffcapture.measurement import default_noise, noise_is_on
from diffcapture.mjcf import ModelBundle
from diffcapture.physics import CompileChoices, Physics, check_physics, plant_of
from diffcapture.pytree import placed_abstract
from diffcapture.scenario import Scenario
from diffcapture.signals import (ACCUMULATOR_FIELDS, SIGNAL_INDEX, Accumulators, accumulate,
                                 initial_accumulators, signal_thresholds)
from diffcapture.step import initial_state, make_template, physics_step


def chunk_body(bundle: ModelBundle, n_steps_chunk: int, log_every: int | None, *,
               saturation: str = "clip", unroll: int | None = None):
    """The per-environment chunk: `n_steps_chunk` steps from (state, acc).

    Returns f(gains, state, acc, template, thresholds, total_steps, physics=None,
    noise_on=False) -> (state, acc, log), with log a dict of decimated signals when
    `log_every` is set, else None. With `physics` (one element's Physics), the plant is
    built from it, its measurement noise drawn only when `noise_on` (a Python bool), and
    the controller's hold is its traced `hold_steps` (controller.period_steps must be 1).
    `unroll`: controller periods per iteration of the scan (lax.scan's unroll; default
    the scenario's `simulation.scan_unroll`).
    """
    period = bundle.scenario.controller.period_steps
    unroll = bundle.scenario.simulation.scan_unroll if unroll is None else unroll
    dt = bundle.scenario.simulation.dt
    if n_steps_chunk % period:
        raise ValueError(f"chunk of {n_steps_chunk} steps is not a multiple of "
                         f"controller.period_steps = {period}")
    if log_every is not None and n_steps_chunk % log_every:
        raise ValueError(f"chunk of {n_steps_chunk} steps is not a multiple of "
                         f"log_every = {log_every}")
    if saturation not in SATURATIONS:
        raise ValueError(f"saturation = {saturation!r}: allowed {', '.join(SATURATIONS)}")

    def one_period(gains, carry, template, thresholds, total_steps, plant, traced_hold):
        state, acc = carry
        for j in range(period):
            t = state.step.astype(state.qpos.dtype) * dt
            active = state.step < total_steps
            update = (state.step % plant.hold_steps == 0) if traced_hold else (j == 0)
            new, sig = physics_step(bundle, template, gains, state, update, plant,
                                    saturation)
            acc = accumulate(acc, sig, t, dt, thresholds, active)
            state = jax.tree_util.tree_map(lambda a, b: jnp.where(active, a, b), new, state)
            state = state.replace(step=new.step)
        return (state, acc), sig

    def run(gains, state, acc, template, thresholds, total_steps, physics=None,
            noise_on=False):
        plant = plant_of(bundle, physics, noise_on)
        traced_hold = physics is not None

        def periods(carry, _):
            return one_period(gains, carry, template, thresholds, total_steps, plant,
                              traced_hold)

        if log_every is None:
            (state, acc), _ = jax.lax.scan(periods, (state, acc), None,
                                           length=n_steps_chunk // period, unroll=unroll)
            return state, acc, None

        per_sample = max(log_every // period, 1)

        def sample(carry, _):
            carry, sigs = jax.lax.scan(periods, carry, None, length=per_sample,
                                       unroll=min(unroll, per_sample))
            st = carry[0]
            return carry, {"signals": sigs[-1], "qpos": st.qpos, "qvel": st.qvel,
                           "ctrl": st.applied, "command": st.ctrl,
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
                 mesh: jax.sharding.Mesh | None = None, saturation: str = "clip",
                 unroll: int | None = None):
        self.bundle = bundle
        s = bundle.scenario
        self.dtype = dtype or jnp.result_type(float)
        self.duration = s.simulation.duration if duration is None else duration
        self.log_every = s.simulation.log_every if log else None
        self.total_steps, chunk, self.n_chunks = time_chunks(s, self.duration, chunk_steps,
                                                             self.log_every)
        self.chunk_steps = chunk
        self.mesh = mesh
        run = chunk_body(bundle, chunk, self.log_every, saturation=saturation, unroll=unroll)

        def body(gains, state, acc, template, thresholds, total, physics, noise_on):
            return jax.vmap(functools.partial(run, noise_on=noise_on),
                            in_axes=(0, 0, 0, None, None, None, 0))(
                gains, state, acc, template, thresholds, total, physics)

        dt = self.dtype

        def start(ics, delay_buffer):
            state = jax.vmap(lambda ic: initial_state(bundle, ic, dt, delay_buffer))(ics)
            acc = jax.vmap(lambda _: initial_accumulators(s, dt))(ics.vx)
            return state, acc

        # noise_on (argument 7) is static: one compiled chunk with noise, one without.
        if mesh is None:
            self._chunk = jax.jit(body, static_argnums=7)
            self._start = jax.jit(start, static_argnums=1)
        else:
            # Batch axis split over the mesh's "batch" axis; model template and thresholds
            # replicated. Devices exchange nothing until results come back to the host.
            batch = NamedSharding(mesh, PartitionSpec("batch"))
            replicated = NamedSharding(mesh, PartitionSpec())
            self._chunk = jax.jit(body, in_shardings=(batch, batch, batch, replicated,
                                                      replicated, replicated, batch),
                                  out_shardings=batch, static_argnums=7)
            self._start = jax.jit(start, static_argnums=1, in_shardings=batch,
                                  out_shardings=batch)
        self._template = make_template(bundle, self.dtype)
        self._thresholds = signal_thresholds(s, self.dtype)

    def _choices(self, physics: Physics | None) -> CompileChoices:
        """The command buffer's length and the noise switch: the scenario's delay (its
        plant's noise is constant, decided in `physics.scenario_plant`), or those of a
        physics batch, checked on the host first."""
        if physics is None:
            return CompileChoices(self.bundle.scenario.controller.delay_steps, False)
        return check_physics(physics, self.bundle)

    def _first_chunk_args(self, gains: Gains, ics: TargetInitialState,
                          physics: Physics | None) -> tuple:
        """The arguments of the batch's first chunk (noise switch last, static)."""
        cast = lambda x: np.asarray(x, self.dtype)  # noqa: E731
        gains, ics = jax.tree_util.tree_map(cast, gains), jax.tree_util.tree_map(cast, ics)
        choices = self._choices(physics)
        physics = _cast_physics(physics, self.dtype)
        state, acc = self._start(ics, choices.delay_buffer)
        return (gains, state, acc, self._template, self._thresholds,
                jnp.asarray(self.total_steps, jnp.int32), physics, choices.noise_on)

    def lower_chunk(self, gains: Gains, ics: TargetInitialState,
                    physics: Physics | None = None,
                    sharding: jax.sharding.Sharding | None = None) -> jax.stages.Lowered:
        """The chunk this batch runs, lowered (`.compile().as_text()` is the optimised
        program the backend executes: what profiling tools count kernels in).

        With `sharding`, every argument becomes an abstract value placed there, so the
        chunk is lowered for that sharding's devices: for instance a GPU described by
        `jax.experimental.topologies.get_topology_desc` on a machine that has none,
        whose compiled text is what that GPU would run. Nothing runs."""
        *arrays, noise_on = self._first_chunk_args(gains, ics, physics)
        if sharding is not None:
            arrays = placed_abstract(arrays, sharding)
        return self._chunk.lower(*arrays, noise_on)

    def seconds_per_step(self, gains: Gains, ics: TargetInitialState,
                         physics: Physics | None = None) -> float:
        """Wall time of one step of this batch, from a second run of one chunk (the
        first compiles, and the compiled chunk is then reused by the real run)."""
        args = self._first_chunk_args(gains, ics, physics)
        jax.block_until_ready(self._chunk(*args))
        t0 = time.perf_counter()
        jax.block_until_ready(self._chunk(*args))
        return (time.perf_counter() - t0) / self.chunk_steps

    def __call__(self, gains: Gains, ics: TargetInitialState,
                 progress: Callable[[int, int], None] | None = None,
                 physics: Physics | None = None) -> RolloutResult:
        """Runs the batch; `physics` (a Physics batch with the same leading axis, or
        None for the scenario's own physics) varies the physical system per element."""
        cast = (lambda x: jnp.asarray(x, self.dtype)) if self.mesh is None else \
            (lambda x: np.asarray(x, self.dtype))
        gains = jax.tree_util.tree_map(cast, gains)
        ics = jax.tree_util.tree_map(cast, ics)
        choices = self._choices(physics)
        physics = _cast_physics(physics, self.dtype, self.mesh is None)
        state, acc = self._start(ics, choices.delay_buffer)
        if self.mesh is None:
            # MJX commits its data to a device, so the chunk's outputs are committed; an
            # uncommitted first carry would make the second chunk compile again.
            device = next(iter(self._template.qpos.devices()))
            state, acc = jax.device_put((state, acc), device)
        logs = []
        total = jnp.asarray(self.total_steps, jnp.int32)
        for c in range(self.n_chunks):
            state, acc, log = self._chunk(gains, state, acc, self._template,
                                          self._thresholds, total, physics, choices.noise_on)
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
             checkpoint: bool = True, dtype=None, physics: Physics | None = None,
             delay_buffer: int | None = None, noise_on: bool | None = None,
             saturation: str = "smooth"):
    """One environment's full rollout as a single pure, differentiable function.

    Scans over chunks (each under `jax.checkpoint` when `checkpoint`, so reverse mode
    stores one state per chunk and recomputes inside) and returns (Accumulators, SimState).
    Use inside jit / grad / vmap; for host-side progress and big batches use `Rollout`.
    `physics`: one element's Physics (traced values allowed, so gradients with respect
    to a physical parameter work), with `delay_buffer` >= its delay_steps (default: the
    scenario's delay) and `noise_on` whether its measurement noise is drawn (default:
    whether any of its standard deviations is non-zero when they are concrete values,
    else whether the scenario's are). The actuators saturate smoothly by default
    (`actuation`), so the gradient stays informative where a command reaches its limit;
    below 0.9 of every limit the smooth saturation is the identity and the rollout
    equals `Rollout`'s.
    """
    duration = bundle.scenario.simulation.duration if duration is None else duration
    run_chunk, carry, n_chunks, _ = chunk_runner(
        bundle, ic, duration=duration, chunk_steps=chunk_steps, checkpoint=checkpoint,
        dtype=dtype, physics=physics, delay_buffer=delay_buffer, noise_on=noise_on,
        saturation=saturation)
    state, acc = jax.lax.scan(lambda c, _: (run_chunk(gains, c), None), carry, None,
                              length=n_chunks)[0]
    return acc, state


def chunk_runner(bundle: ModelBundle, ic: TargetInitialState, *, duration: float,
                 chunk_steps: int | None = None, checkpoint: bool = True, dtype=None,
                 physics: Physics | None = None, delay_buffer: int | None = None,
                 noise_on: bool | None = None, saturation: str = "smooth"):
    """What a pure single-environment rollout scans: (run_chunk(gains, carry) -> carry,
    the initial carry (SimState, Accumulators), the number of chunks, steps per chunk).
    `run_chunk` is under `jax.checkpoint` when `checkpoint`. Shared by `simulate` and the
    tuner's truncated rollout, which scan the same chunks with different gradients."""
    s = bundle.scenario
    dtype = dtype or jnp.result_type(float)
    total_steps, chunk, n_chunks = time_chunks(s, duration, chunk_steps, None)
    body = chunk_body(bundle, chunk, None, saturation=saturation)
    template = make_template(bundle, dtype)
    thresholds = signal_thresholds(s, dtype)
    total = jnp.asarray(total_steps, jnp.int32)
    if noise_on is None:
        noise_on = _default_noise_on(s, physics)

    def run_chunk(gains, carry):
        state, acc = carry
        state, acc, _ = body(gains, state, acc, template, thresholds, total, physics,
                             noise_on)
        return state, acc

    if checkpoint:
        run_chunk = jax.checkpoint(run_chunk)
    carry = (initial_state(bundle, ic, dtype, delay_buffer), initial_accumulators(s, dtype))
    return run_chunk, carry, n_chunks, chunk


def _default_noise_on(s: Scenario, physics: Physics | None) -> bool:
    """Whether one element's noise is drawn when the caller does not say: from the
    physics' standard deviations if they are concrete, else from the scenario's."""
    if physics is not None:
        try:
            return noise_is_on(jax.tree_util.tree_map(np.asarray, physics.noise))
        except jax.errors.TracerArrayConversionError:
            pass
    return noise_is_on(default_noise(s.controller, s.arms.n_arms))


def _cast_physics(physics: Physics | None, dtype, on_device: bool = True):
    """Float leaves of a physics batch in the rollout's dtype (the int leaves stay int32)."""
    if physics is None:
        return None
    to = jnp.asarray if on_device else np.asarray

    def cast(x):
        x = np.asarray(x)
        return to(x, dtype) if np.issubdtype(x.dtype, np.floating) else to(x, np.int32)

    return jax.tree_util.tree_map(cast, physics)
