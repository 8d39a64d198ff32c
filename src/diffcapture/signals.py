"""The signal layout and the running metrics: what a rollout measures at every step, and
the accumulators over the manoeuvre that Section 4.1 and Eq. 16 are judged from.

Defined once, below the engine: `rollout` fills the accumulators inside its scan,
`requirements` and `cost` read them, and `accumulators_from_samples` rebuilds them from
logged samples by running the very same `accumulate` over the samples on the host.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from diffcapture.pytree import pytree_dataclass
from diffcapture.scenario import Scenario

# Names of the per-step signals, in the order of the signal vector.
SIGNALS = (
    "contact_force_arm1",  # |F_c| on plate 1 (N)
    "contact_force_arm2",  # |F_c| on plate 2 (N)
    "gap_arm1",  # plate 1 - target signed distance (m), < 0 in contact
    "gap_arm2",
    "base_displacement",  # |(e_Tx, e_Ty)| of the base centre of mass (m)
    "base_attitude",  # |e_Rz| (rad)
    "target_speed",  # |v_t| (m/s)
    "target_rate",  # |omega_t| (rad/s)
    "u_T_x",  # |base force along body x| (N)
    "u_T_y",  # |base force along body y| (N)
    "u_R",  # |base torque| (N m)
    "u_J",  # sum over all arm joints of |joint torque| (N m)
)
SIGNAL_INDEX = {name: i for i, name in enumerate(SIGNALS)}
SIGNAL_UNITS = {"contact_force_arm1": "N", "contact_force_arm2": "N", "gap_arm1": "m",
                "gap_arm2": "m", "base_displacement": "m", "base_attitude": "rad",
                "target_speed": "m/s", "target_rate": "rad/s", "u_T_x": "N", "u_T_y": "N",
                "u_R": "N m", "u_J": "N m"}
# After SIGNALS, one load signal per actuator (ctrl order): |demanded command| / limit,
# dimensionless, 0 for an unlimited actuator, above 1 while it saturates.
LOAD_PREFIX = "load_"
ACCUMULATOR_FIELDS = ("peak", "integral", "last_exceed", "excess", "time_over", "final",
                      "first_contact", "last_contact")


def actuator_names(s: Scenario) -> tuple[str, ...]:
    """The actuators in ctrl order, named as in the model (mjcf.scenario_to_mjcf)."""
    joints = tuple(f"arm{k + 1}_joint{j + 1}_torque" for k in range(s.arms.n_arms)
                   for j in range(s.arms.n_links))
    return ("base_force_x", "base_force_y", "base_torque_z") + joints


def signal_names(s: Scenario) -> tuple[str, ...]:
    """Every signal of the scenario's signal vector: SIGNALS, then the actuator loads."""
    return SIGNALS + tuple(LOAD_PREFIX + a for a in actuator_names(s))


def load_slice(s: Scenario) -> slice:
    """Where the actuator loads sit in the signal vector."""
    return slice(len(SIGNALS), len(signal_names(s)))


@pytree_dataclass
class Accumulators:
    """Running metrics over the manoeuvre, one row per signal of SIGNALS.

    peak (K,) the maximum; integral (K,) the time integral (mean = integral / duration);
    last_exceed (K,) the last time the signal was above its threshold (-1: never);
    excess (K,) the time integral of max(signal - threshold, 0)^2 / threshold^2, a smooth
    measure of violation; time_over (K,) the time spent above the threshold (for an
    actuator load: the time in saturation); final (K,) the last value; first_contact,
    last_contact (n_arms,) the first and last instant with a non-zero contact force (-1:
    never). K is len(signal_names(scenario)).
    """

    peak: jax.Array
    integral: jax.Array
    last_exceed: jax.Array
    excess: jax.Array
    time_over: jax.Array
    final: jax.Array
    first_contact: jax.Array
    last_contact: jax.Array


def initial_accumulators(s: Scenario, dtype, xp=jnp) -> Accumulators:
    """Accumulators before the first step (xp: jax.numpy inside jit, numpy on the host)."""
    k, n_arms = len(signal_names(s)), s.arms.n_arms
    return Accumulators(peak=xp.full(k, -xp.inf, dtype), integral=xp.zeros(k, dtype),
                        last_exceed=xp.full(k, -1.0, dtype), excess=xp.zeros(k, dtype),
                        time_over=xp.zeros(k, dtype), final=xp.zeros(k, dtype),
                        first_contact=xp.full(n_arms, -1.0, dtype),
                        last_contact=xp.full(n_arms, -1.0, dtype))


def signal_thresholds(s: Scenario, dtype=None) -> jax.Array:
    """Per-signal threshold for last_exceed / excess / time_over (Section 4.1; 1 for an
    actuator load, its limit); inf where none."""
    r = s.requirements
    inf = math.inf
    values = [r.max_contact_force, r.max_contact_force, r.distance_tolerance,
              r.distance_tolerance, r.max_base_displacement,
              math.radians(r.max_base_attitude_deg), r.max_target_speed_cm_s / 100,
              math.radians(r.max_target_rate_deg_s), inf, inf, inf, inf]
    values += [1.0] * len(actuator_names(s))
    return jnp.asarray(values, dtype or jnp.result_type(float))


def accumulate(acc: Accumulators, sig, t, dt, thresholds, active, xp=jnp) -> Accumulators:
    """The accumulators after one more signal sample `sig` at time t, held for dt; an
    element that is not `active` (past its end) keeps its accumulators."""
    finite_thr = xp.isfinite(thresholds)
    safe_thr = xp.where(finite_thr, thresholds, 1.0)
    over = sig > thresholds
    excess = xp.where(finite_thr, xp.maximum(sig - safe_thr, 0.0) / safe_thr, 0.0) ** 2
    n = acc.first_contact.shape[0]
    touching = sig[:n] > 0
    new = Accumulators(
        peak=xp.maximum(acc.peak, sig),
        integral=acc.integral + sig * dt,
        last_exceed=xp.where(over, t, acc.last_exceed),
        excess=acc.excess + excess * dt,
        time_over=acc.time_over + xp.where(over, dt, 0.0),
        final=sig,
        first_contact=xp.where(touching & (acc.first_contact < 0), t, acc.first_contact),
        last_contact=xp.where(touching, t, acc.last_contact),
    )
    return jax.tree_util.tree_map(lambda a, b: xp.where(active, a, b), new, acc)


def initial_signals(scenario: Scenario) -> dict[str, float]:
    """Signals at t = 0 that the scenario fixes: Q = 0, plates `initial_gap` from the
    target (no contact force), the target's initial velocity. The control effort at
    t = 0 is not known without the controller."""
    tm = scenario.target_motion
    out = {"base_displacement": 0.0, "base_attitude": 0.0,
           "target_speed": math.hypot(tm.vx_cm_s, tm.vy_cm_s) / 100,
           "target_rate": abs(math.radians(tm.rate_deg_s))}
    for k in range(scenario.arms.n_arms):
        out[f"contact_force_arm{k + 1}"] = 0.0
        out[f"gap_arm{k + 1}"] = scenario.target.initial_gap
    return out


def accumulators_from_samples(signals: np.ndarray, signal_time: np.ndarray, sample_dt: float,
                              scenario: Scenario, initial: dict[str, float] | None = None
                              ) -> dict[str, np.ndarray]:
    """The accumulators estimated from sampled signals (T, K), each sample held for
    `sample_dt`, by running `accumulate` over the samples in float64 on the host.

    Thresholds are compared as the scan compares them, in the signals' own dtype (a
    float32 value and threshold compare the same after an exact widening to float64).
    Peaks include the t = 0 values in `initial`. Returned with a batch axis of 1, as
    `RolloutResult.accumulators`.
    """
    raw = np.asarray(signals)
    thr = np.asarray(signal_thresholds(scenario)).astype(raw.dtype).astype(np.float64)
    acc = initial_accumulators(scenario, np.float64, xp=np)
    for sig, t in zip(raw.astype(np.float64), np.asarray(signal_time, np.float64)):
        acc = accumulate(acc, sig, t, sample_dt, thr, True, xp=np)
    out = {k: np.asarray(getattr(acc, k), np.float64) for k in ACCUMULATOR_FIELDS}
    for name, v in (initial or {}).items():
        k = SIGNAL_INDEX[name]
        out["peak"][k] = max(out["peak"][k], v)
    return {k: v[None] for k, v in out.items()}
