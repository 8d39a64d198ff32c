"""White noise on what the controller measures: zero-mean Gaussian noise on the base pose
and velocity and on each arm's last-link endpoint pose and velocity, drawn afresh at every
controller update (scenario.Controller's `*_noise` fields; the constant biases live
beside them in `physics`).

The draw at physics step k is `jax.random.normal` under the key
`fold_in(key(seed), k)`: a pure function of (seed, step index). A rollout therefore
carries no random state, gives the same noise however it is cut into chunks or batched,
and is differentiable (the noise is added to the measurement and does not depend on the
state, so a gradient passes through it unchanged). The normals are formed in the
rollout's dtype, so a float32 and a float64 run of one seed see different (equally
distributed) noise. Whether any standard deviation is non-zero is decided on the host
(`check_noise`, `constant_noise`), so a plant without noise compiles to a step with no
random-number work at all.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from diffcapture.errors import ScenarioError
from diffcapture.pytree import pytree_dataclass
from diffcapture.scenario import MAX_NOISE_SEED, Controller


@pytree_dataclass
class MeasurementNoise:
    """Standard deviations of the measurement noise and its key (one element's shapes).

    base_pose_std (3,) x m, y m, attitude rad; base_rate_std (3,) m/s, m/s, rad/s;
    endpoint_pose_std (n_arms, 3) x m, y m, angle rad; endpoint_rate_std (n_arms, 3)
    m/s, m/s, rad/s; seed () int32 in [0, 2^31 - 1].
    """

    base_pose_std: jax.Array
    base_rate_std: jax.Array
    endpoint_pose_std: jax.Array
    endpoint_rate_std: jax.Array
    seed: jax.Array


# Each standard deviation and the Controller field it comes from.
STD_FIELDS = {"base_pose_std": "base_pose_noise", "base_rate_std": "base_rate_noise",
              "endpoint_pose_std": "endpoint_pose_noise",
              "endpoint_rate_std": "endpoint_rate_noise"}
_PER_ARM = ("endpoint_pose_std", "endpoint_rate_std")


def default_noise(ctl: Controller, n_arms: int) -> MeasurementNoise:
    """The controller's noise as numpy (float64; the seed int32), the endpoint values
    repeated for every arm."""
    std = {}
    for name, field in STD_FIELDS.items():
        value = np.asarray(getattr(ctl, field), np.float64)
        std[name] = np.tile(value, (n_arms, 1)) if name in _PER_ARM else value
    return MeasurementNoise(**std, seed=np.asarray(ctl.noise_seed, np.int32))


def noise_is_on(noise: MeasurementNoise) -> bool:
    """Whether any standard deviation of a numpy-valued MeasurementNoise is non-zero."""
    return any(bool(np.any(np.asarray(getattr(noise, name)) != 0)) for name in STD_FIELDS)


def constant_noise(ctl: Controller, n_arms: int) -> MeasurementNoise | None:
    """The scenario's own plant's noise as constants, or None when every standard
    deviation is zero (then the step draws nothing)."""
    noise = default_noise(ctl, n_arms)
    return noise if noise_is_on(noise) else None


def check_noise(noise: MeasurementNoise, n_arms: int) -> bool:
    """Refuses noise the step cannot draw, naming the field; returns whether any standard
    deviation is non-zero (the static switch of a batch). Host side, numpy values."""
    shapes = {"base_pose_std": (3,), "base_rate_std": (3,),
              "endpoint_pose_std": (n_arms, 3), "endpoint_rate_std": (n_arms, 3)}
    for name, shape in shapes.items():
        v = np.asarray(getattr(noise, name))
        if v.shape[-len(shape):] != shape:
            raise ScenarioError(f"physics.noise.{name}: allowed shape (..., "
                                f"{', '.join(map(str, shape))}), got {v.shape}")
        if not (np.all(np.isfinite(v)) and np.all(v >= 0)):
            bad = v[~(np.isfinite(v) & (v >= 0))].ravel()[0]
            raise ScenarioError(f"physics.noise.{name}: allowed finite numbers >= 0 "
                                f"(standard deviations), got {bad!r}")
    seed = np.asarray(noise.seed)
    if not (np.issubdtype(seed.dtype, np.integer) and np.all(seed >= 0)
            and np.all(seed <= MAX_NOISE_SEED)):
        raise ScenarioError(f"physics.noise.seed: allowed integers in [0, {MAX_NOISE_SEED}]")
    return noise_is_on(noise)


def controller_noise(noise: MeasurementNoise) -> dict:
    """The Controller fields of one unbatched MeasurementNoise (for the scenario that
    reproduces a batch element); a scenario holds one endpoint noise for both arms."""
    out = {}
    for name, field in STD_FIELDS.items():
        v = np.asarray(getattr(noise, name), np.float64)
        if name in _PER_ARM:
            if not np.all(v == v[0]):
                raise ScenarioError(f"a scenario holds one {field} for every arm: these "
                                    f"physics have per-arm values ({v.tolist()})")
            v = v[0]
        out[field] = tuple(float(x) for x in v)
    out["noise_seed"] = int(np.asarray(noise.seed))
    return out


def noise_draw(noise: MeasurementNoise, step, dtype):
    """The noise of the controller update at physics step `step` (int32, may be traced):
    (base pose (3,), base velocity (3,), endpoint poses (n_arms, 3), endpoint velocities
    (n_arms, 3)), each a standard normal draw times its standard deviation. One draw of
    2 (1 + n_arms) 3 independent normals under fold_in(key(seed), step), so the arms'
    noises are independent of each other and of the base's."""
    n_arms = np.shape(noise.endpoint_pose_std)[-2]
    key = jax.random.fold_in(jax.random.key(noise.seed), step)
    z = jax.random.normal(key, (2, 1 + n_arms, 3), dtype)
    as_rows = lambda base, arms: jnp.concatenate(  # noqa: E731
        [jnp.asarray(base, dtype)[None], jnp.asarray(arms, dtype)])
    pose = z[0] * as_rows(noise.base_pose_std, noise.endpoint_pose_std)
    rate = z[1] * as_rows(noise.base_rate_std, noise.endpoint_rate_std)
    return pose[0], rate[0], pose[1:], rate[1:]
