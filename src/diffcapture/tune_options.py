"""How a tuning run searches: the options of `diffcapture tune`, and the smoothing of the
line-search descents (`parse_smoothing`). Free of JAX, so that the command line can show
their defaults and refuse bad values without importing it."""

from __future__ import annotations

import math
from dataclasses import dataclass

from diffcapture.scenario import require

SCHEDULES = ("constant", "cosine", "exponential")
GRADIENT_MODES = ("reverse", "forward")
FORWARD_PRIMALS = ("shared", "per_direction")


@dataclass(frozen=True)
class TuneOptions:
    """How the gains are tuned.

    - `iterations`: gradient evaluations per start (each is one forward and one backward
      rollout); the best evaluated iterate of each start is kept.
    - `learning_rate`: Adam's step in log-gain space; 0.05 changes a gain by about 5 %
      a step, small enough to stay in the basin the start lies in.
    - `schedule`: "constant", "cosine" (decays to `final_lr_fraction` of the rate over the
      iterations) or "exponential" (the same end point, geometric).
    - `clip_norm`: global-norm clipping of the log-space gradient before Adam, so that one
      huge gradient (an impact that just appears or vanishes) cannot swamp Adam's moment
      estimates.
    - `per_arm`: one impedance set per arm instead of one shared by both.
    - `tune_base_pd`: also tune K_pT, K_pR, K_dT, K_dR (Eq. 8).
    - `penalty_weight` w, `penalty_margin` delta, `hold_weight` w_hold: the requirement
      penalty of the module docstring. w = 100 makes a 10 % violation cost as much as one
      unit of J's largest weighted terms.
    - `duration`: simulated seconds (None: the scenario's 60 s); `chunk_steps`: steps per
      checkpointed chunk (None: the scenario's); `checkpoint`: checkpoint the chunks.
    - `gradient`: "reverse" (reverse-mode autodiff through the checkpointed rollout) or
      "forward" (forward mode, one tangent per tuned gain pushed through the same
      rollout at once). Both are exact and agree to rounding. Forward mode keeps no tape
      at all and, with 6-10 gains on a GPU that is latency-bound at batch 1, costs a
      small multiple of one forward rollout; reverse mode's cost does not grow with the
      number of gains.
    - `forward_primal`: in forward mode, "shared" computes the undifferentiated rollout
      once beside the tangents (the least arithmetic: the CPU, large batches);
      "per_direction" computes it once per tangent, in the tangents' batch, so that the
      compiler fuses each operation with its tangent: fewer kernels a step where a GPU
      is latency-bound (`objective.forward_value_and_grad`, docs/benchmarks.md). Measured
      for the 60 s capture's 6 gains with the fused dynamics: 4.56 against 4.92 s on
      one H200 (101 MB of device memory at the peak against 0.14 MB), and five times
      slower on a 2-core CPU; hence "shared" by default.
    """

    iterations: int = 40
    learning_rate: float = 0.05
    schedule: str = "constant"
    final_lr_fraction: float = 0.1
    clip_norm: float = 1.0
    per_arm: bool = False
    tune_base_pd: bool = False
    penalty_weight: float = 100.0
    penalty_margin: float = 0.05
    hold_weight: float = 1.0
    duration: float | None = None
    chunk_steps: int | None = None
    checkpoint: bool = True
    gradient: str = "reverse"
    forward_primal: str = "shared"

    def __post_init__(self):
        require(isinstance(self.iterations, int) and self.iterations >= 1, "iterations",
                 "an integer >= 1", self.iterations)
        require(math.isfinite(self.learning_rate) and self.learning_rate > 0,
                 "learning_rate", "a finite number > 0", self.learning_rate)
        require(self.schedule in SCHEDULES, "schedule", " or ".join(SCHEDULES), self.schedule)
        require(0 < self.final_lr_fraction <= 1, "final_lr_fraction", "(0, 1]",
                 self.final_lr_fraction)
        require(math.isfinite(self.clip_norm) and self.clip_norm > 0, "clip_norm",
                 "a finite number > 0", self.clip_norm)
        for name in ("penalty_weight", "penalty_margin", "hold_weight"):
            v = getattr(self, name)
            require(math.isfinite(v) and v >= 0, name, "a finite number >= 0", v)
        if self.duration is not None:
            require(math.isfinite(self.duration) and self.duration > 0, "duration",
                     "a finite number of seconds > 0", self.duration)
        if self.chunk_steps is not None:
            require(isinstance(self.chunk_steps, int) and self.chunk_steps >= 1,
                     "chunk_steps", "an integer >= 1", self.chunk_steps)
        require(self.gradient in GRADIENT_MODES, "gradient", " or ".join(GRADIENT_MODES),
                 self.gradient)
        require(self.forward_primal in FORWARD_PRIMALS, "forward_primal",
                 " or ".join(FORWARD_PRIMALS), self.forward_primal)


# The smoothing's allowed range, one rule for `parse_smoothing` and
# `descent.SmoothedGradient`: sigma in log-gain units (1e3 is far past any box's width).
SMOOTHING_RANGE = "sigma > 0 and below 1e3 (log-gain units) and an integer pairs >= 1"


def smoothing_in_range(sigma, pairs) -> bool:
    """Whether (sigma, pairs) is within SMOOTHING_RANGE; NaN and non-integer pairs are
    not."""
    try:
        return 0 < float(sigma) < 1e3 and int(pairs) == pairs and pairs >= 1
    except (TypeError, ValueError):
        return False


def parse_smoothing(text: str | None) -> tuple[float, int] | None:
    """"SIGMA:PAIRS" (as `--smoothed` takes it, e.g. "0.03:4") as (sigma, pairs) for
    `descent.SmoothedGradient`, None for None (no smoothing); anything else raises
    ValueError saying what is allowed.
    Here, free of JAX, so that a script can refuse a bad value before JAX starts (and
    before it reads JAX_ENABLE_X64 or XLA_FLAGS)."""
    if text is None:
        return None
    sigma, _, pairs = str(text).partition(":")
    try:
        value = (float(sigma), int(pairs))
    except ValueError:
        value = (math.nan, 0)
    if not smoothing_in_range(*value):
        raise ValueError(f"--smoothed: {text!r} is out of range: allowed SIGMA:PAIRS, "
                         f"{SMOOTHING_RANGE}")
    return value
