"""The target's initial state: the one builder of target initial conditions, the Table 3
layout, finer maps and sampled sets.

Every job that needs target initial states (the nominal case, grids, applicability maps,
robust tuning) builds them here, in float64 on the host, and casts them to the rollout's
dtype only when the batch goes to the device.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from diffcapture.errors import EmptyRangeError, ScenarioError
from diffcapture.pytree import pytree_dataclass
from diffcapture.scenario import Scenario

# Table 3's layout: target centre-of-mass initial speed (rows) and initial rate (columns).
TABLE3_SPEEDS_CM_S = (2.5, 5.0, 7.5, 10.0, 12.5)
TABLE3_RATES_DEG_S = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)
HEAD_ON_DEG = 180.0  # velocity direction straight at the SMS (the nominal case's -x)


@pytree_dataclass
class TargetInitialState:
    """The target's initial velocity, SI: vx, vy (m/s), rate (rad/s); any batch shape."""

    vx: jax.Array
    vy: jax.Array
    rate: jax.Array

    @staticmethod
    def from_scenario(s: Scenario, dtype=None) -> "TargetInitialState":
        """The scenario's own target motion (target_motion.vx_cm_s, vy_cm_s, rate_deg_s)."""
        return nominal_state(s, dtype)

    @staticmethod
    def from_speed_rate(speed_cm_s, rate_deg_s, direction_deg=HEAD_ON_DEG, dtype=None):
        """Speed and rate as Table 3 gives them; direction 180 deg = towards the SMS."""
        d, s, r = np.broadcast_arrays(np.asarray(direction_deg, np.float64),
                                      np.asarray(speed_cm_s, np.float64),
                                      np.asarray(rate_deg_s, np.float64))
        return as_dtype(target_states(d, s, r), dtype)


def target_states(direction_deg, speed_cm_s, rate_deg_s) -> TargetInitialState:
    """Numpy float64 TargetInitialState (SI) from a velocity direction (deg, 180 =
    head-on), a speed (cm/s) and a spin rate (deg/s), elementwise."""
    ang = np.deg2rad(np.asarray(direction_deg, np.float64))
    speed = np.asarray(speed_cm_s, np.float64) / 100.0
    return TargetInitialState(vx=speed * np.cos(ang), vy=speed * np.sin(ang),
                              rate=np.deg2rad(np.asarray(rate_deg_s, np.float64)))


def nominal_state(s: Scenario, dtype=None) -> TargetInitialState:
    """The scenario's target motion as one unbatched state in `dtype` (default: JAX's)."""
    dtype = dtype or jnp.result_type(float)
    tm = s.target_motion
    return TargetInitialState(vx=jnp.asarray(tm.vx_cm_s / 100, dtype),
                              vy=jnp.asarray(tm.vy_cm_s / 100, dtype),
                              rate=jnp.asarray(math.radians(tm.rate_deg_s), dtype))


def nominal_direction_speed(s: Scenario) -> tuple[float, float]:
    """The scenario's target motion as (direction deg, speed cm/s), the layout's axes."""
    tm = s.target_motion
    return math.degrees(math.atan2(tm.vy_cm_s, tm.vx_cm_s)), math.hypot(tm.vx_cm_s,
                                                                         tm.vy_cm_s)


def repeated_nominal(s: Scenario, n: int) -> TargetInitialState:
    """n copies of the scenario's target motion on the layout's axes (numpy float64)."""
    direction, speed = nominal_direction_speed(s)
    return target_states(np.full(n, direction), np.full(n, speed),
                         np.full(n, s.target_motion.rate_deg_s))


def as_dtype(ics: TargetInitialState, dtype=None) -> TargetInitialState:
    """The states as JAX arrays of `dtype` (default: JAX's float type)."""
    dtype = dtype or jnp.result_type(float)
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), ics)


def as_batch(ics: TargetInitialState, dtype) -> TargetInitialState:
    """At least one leading batch axis; refuses an empty set by name."""
    ics = jax.tree_util.tree_map(lambda x: jnp.atleast_1d(jnp.asarray(x, dtype)), ics)
    if ics.vx.shape[0] == 0:
        raise ScenarioError("the set of target initial conditions is empty: allowed at "
                            "least one (speed, rate, direction)")
    return ics


@dataclass(frozen=True)
class ApplicabilityLayout:
    """Target initial states on a speed x rate (x direction) lattice.

    Elements are ordered direction, then speed, then rate (rate fastest), so a
    (n_directions, n_speeds, n_rates) reshape gives the map.
    """

    speeds_cm_s: tuple[float, ...] = TABLE3_SPEEDS_CM_S
    rates_deg_s: tuple[float, ...] = TABLE3_RATES_DEG_S
    directions_deg: tuple[float, ...] = (HEAD_ON_DEG,)

    @property
    def shape(self) -> tuple[int, int, int]:
        return len(self.directions_deg), len(self.speeds_cm_s), len(self.rates_deg_s)

    def __len__(self) -> int:
        return math.prod(self.shape)

    def states(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(direction_deg, speed_cm_s, rate_deg_s), each flat (len(self),)."""
        d, s, r = np.meshgrid(self.directions_deg, self.speeds_cm_s, self.rates_deg_s,
                              indexing="ij")
        return d.ravel(), s.ravel(), r.ravel()


def table3_layout() -> ApplicabilityLayout:
    """Table 3: 5 speeds x 6 rates, head-on."""
    return ApplicabilityLayout()


def fine_layout(n_speeds: int, n_rates: int, n_directions: int = 1,
                direction_span_deg: float = 45.0) -> ApplicabilityLayout:
    """A finer map over Table 3's ranges; directions spread evenly over head-on +- span."""
    for name, n in (("speeds", n_speeds), ("rates", n_rates), ("directions", n_directions)):
        if n < 1:
            raise EmptyRangeError(f"a map needs at least one of each axis: {name} = {n}")
    speeds = np.linspace(TABLE3_SPEEDS_CM_S[0], TABLE3_SPEEDS_CM_S[-1], n_speeds)
    rates = np.linspace(TABLE3_RATES_DEG_S[0], TABLE3_RATES_DEG_S[-1], n_rates)
    if n_directions == 1:
        dirs = np.array([HEAD_ON_DEG])
    else:
        dirs = np.linspace(HEAD_ON_DEG - direction_span_deg, HEAD_ON_DEG + direction_span_deg,
                           n_directions)
    as_t = lambda a: tuple(float(v) for v in a)  # noqa: E731
    return ApplicabilityLayout(as_t(speeds), as_t(rates), as_t(dirs))


def ic_grid(speeds_cm_s, rates_deg_s, directions_deg=(HEAD_ON_DEG,),
            dtype=None) -> TargetInitialState:
    """Every combination of target speed (cm/s), rate (deg/s) and velocity direction (deg,
    180 = towards the SMS), as one batch (the Table 3 axes)."""
    speeds, rates, dirs = (np.asarray(v, float).ravel()
                           for v in (speeds_cm_s, rates_deg_s, directions_deg))
    if speeds.size * rates.size * dirs.size == 0:
        raise ScenarioError("the set of target initial conditions is empty: give at least "
                            "one speed, one rate and one direction")
    S, W, D = np.meshgrid(speeds, rates, dirs, indexing="ij")
    return as_dtype(target_states(D.ravel(), S.ravel(), W.ravel()), dtype)


def ic_samples(n: int, speed_range_cm_s=(2.5, 12.5), rate_range_deg_s=(0.5, 3.0),
               direction_range_deg=(HEAD_ON_DEG, HEAD_ON_DEG), *, seed: int = 0,
               dtype=None) -> TargetInitialState:
    """n target initial states drawn uniformly over the given ranges."""
    if not (isinstance(n, int) and not isinstance(n, bool) and n >= 1):
        raise ScenarioError(f"the set of target initial conditions is empty (n = {n!r}): "
                            "allowed at least one sample")
    rng = np.random.default_rng(seed)
    speed, rate, direction = (rng.uniform(lo, hi, n) for lo, hi in
                              (speed_range_cm_s, rate_range_deg_s, direction_range_deg))
    return as_dtype(target_states(direction, speed, rate), dtype)
