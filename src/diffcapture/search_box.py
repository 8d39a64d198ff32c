"""Where a gain search looks: the search spaces by name, each gain's range (the box, which
can be widened by name), log-uniform draws in it, warm starts from a gain set one has, and
the conversions between flat log gains and `Gains`.

A search (`diffcapture.search`) works in a `GainSpace`'s flat log-gain coordinates, in
`space.names` order, inside the box of `space_box`.
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from diffcapture.control import BASE_PD_FIELDS, IMPEDANCE_FIELDS, Gains
from diffcapture.errors import ScenarioError
from diffcapture.objective import GainSpace

# The three search spaces: (per_arm, tune_base_pd).
SEARCH_SPACES = {"impedance": (False, False), "impedance+pd": (False, True),
                 "per-arm+pd": (True, True)}

# Each gain's range (SI): Table 2's family (m_T 2.5-200, c/m 50-100, k/m 0.05-1.5,
# rotational 10x translational) as independent bounds, and the base PD box
# (K_p 1-200 s^-2, K_d 1-40 s^-1).
GAIN_BOX = {"m_T": (2.5, 200.0), "c_T": (125.0, 20000.0), "k_T": (0.125, 300.0),
            "m_R": (25.0, 2000.0), "c_R": (1250.0, 200000.0), "k_R": (1.25, 3000.0),
            "kp_T": (1.0, 200.0), "kp_R": (1.0, 200.0), "kd_T": (1.0, 40.0),
            "kd_R": (1.0, 40.0)}


def search_space(name: str, n_arms: int) -> GainSpace:
    """The GainSpace of one of SEARCH_SPACES."""
    per_arm, pd = SEARCH_SPACES[name]
    return GainSpace(n_arms, per_arm=per_arm, tune_base_pd=pd)


def gain_box(overrides: Mapping[str, tuple[float, float]] | None = None
             ) -> dict[str, tuple[float, float]]:
    """GAIN_BOX with some gains' ranges replaced, `{name: (low, high)}` (SI, the names of
    GAIN_BOX). A tuned set at a bound of the default box (the 13-cell per-arm set has arm
    1's k_R at 2983 of 3000) says the box, not the search, may be what stops it.

    Raises ScenarioError naming a gain that GAIN_BOX does not have, or a range that is not
    0 < low < high, finite."""
    box = dict(GAIN_BOX)
    for name, bounds in (overrides or {}).items():
        if name not in GAIN_BOX:
            raise ScenarioError(f"search box: {name!r} is not a gain; allowed "
                                f"{', '.join(GAIN_BOX)}")
        lo, hi = (float(v) for v in bounds)
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
            raise ScenarioError(f"search box: {name} = {lo!r}:{hi!r} is out of range: "
                                "allowed finite 0 < low < high")
        box[name] = (lo, hi)
    return box


def parse_box(texts: Sequence[str]) -> dict[str, tuple[float, float]]:
    """`NAME=LOW:HIGH` strings (the benchmark's --box) as `gain_box` overrides.

    Raises ScenarioError naming the text that is not of that form."""
    out = {}
    for text in texts:
        name, _, rng = text.partition("=")
        lo, sep, hi = rng.partition(":")
        try:
            if not sep:
                raise ValueError
            out[name.strip()] = (float(lo), float(hi))
        except ValueError:
            raise ScenarioError(f"search box: {text!r} is not NAME=LOW:HIGH "
                                "(e.g. k_R=1.25:30000)") from None
    gain_box(out)  # validates names and ranges
    return out


def space_box(space: GainSpace, box: Mapping[str, tuple[float, float]] | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """(low, high), each (P,), of the flat log-gain coordinates, in `space.names` order,
    of `box` (a `gain_box`; default GAIN_BOX)."""
    box = GAIN_BOX if box is None else box
    names = [n.split("_arm")[0] for n in space.names]
    lo = np.log([box[n][0] for n in names])
    hi = np.log([box[n][1] for n in names])
    return lo, hi


def random_params(space: GainSpace, n: int, seed: int,
                  box: Mapping[str, tuple[float, float]] | None = None) -> np.ndarray:
    """(n, P) flat log gains, uniform in `space_box` (log-uniform gains)."""
    lo, hi = space_box(space, box)
    return np.random.default_rng(seed).uniform(lo, hi, (n, lo.size))


def flat_params(space: GainSpace, gains: Gains) -> np.ndarray:
    """The flat log gains (P,) of one unbatched gain set, in `space.names` order, with no
    box: the inverse of `gains_of`.

    Raises ScenarioError naming a gain that is not > 0, or per-arm gains given to a shared
    space."""
    return np.asarray(space.flatten(space.encode(jax.device_get(gains))), float)


def start_params(space: GainSpace, gains: Gains,
                 box: Mapping[str, tuple[float, float]] | None = None) -> np.ndarray:
    """`flat_params` of a set a search starts from (a gains file, for a warm start).

    Raises ScenarioError naming a gain outside the box (searches clip to it, so the start
    would silently move), and as `flat_params` does."""
    flat = flat_params(space, gains)
    lo, hi = space_box(space, box)
    # A search's best set went through float32 (JAX's default): its log gain was rounded
    # to float32 (up to half the float32 spacing at that log gain) and exp, good to an
    # ulp, rounded again (up to eps32 relative, the same in log gains). So a set at a
    # bound may sit that far past it; twice that is allowed, and the start clipped.
    eps32 = float(np.finfo(np.float32).eps)
    slack_lo, slack_hi = (np.spacing(np.abs(b).astype(np.float32)).astype(float)
                          + 2 * eps32 for b in (lo, hi))
    for j, name in enumerate(space.names):
        if not lo[j] - slack_lo[j] <= flat[j] <= hi[j] + slack_hi[j]:
            raise ScenarioError(
                f"start gain {name} = {math.exp(flat[j]):.6g} is outside the search box "
                f"[{math.exp(lo[j]):.6g}, {math.exp(hi[j]):.6g}]: widen it (--box "
                f"{name.split('_arm')[0]}=LOW:HIGH) or start elsewhere")
    return np.clip(flat, lo, hi)


def gains_of(space: GainSpace, flat: np.ndarray, fixed: Gains) -> Gains:
    """The numpy Gains batch (n, ...) of flat log gains (n, P); untuned gains from
    `fixed` (one unbatched set)."""
    flat = np.asarray(flat, np.float64)
    decode = jax.vmap(lambda x: space.decode(space.unflatten(x), fixed))
    with jax.default_device(jax.devices("cpu")[0]):
        return jax.device_get(decode(jnp.asarray(flat)))


def gains_row(gains: Gains, i: int = 0) -> dict[str, float]:
    """Element i of a Gains batch as a flat row for `gains_io.gains_batch` (arm 1's
    impedance when the arms differ), plus per-arm columns `<field>_arm<k>`."""
    row = {}
    for f in IMPEDANCE_FIELDS:
        per = np.asarray(getattr(gains.impedance, f))[i]
        row[f] = float(per[0])
        row.update({f"{f}_arm{k + 1}": float(v) for k, v in enumerate(per)})
    row.update({f: float(np.asarray(getattr(gains.base_pd, f))[i]) for f in BASE_PD_FIELDS})
    return row
