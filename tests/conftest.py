"""Suite-wide set-up: float64, a persistent compilation cache, shared models.

float64 is on for every test because the checks compare against C MuJoCo (double) and
finite differences at rounding-level tolerances. Compiled functions land in the
git-ignored `.jax_cache/` at the repository root, so a second run of the suite skips most
of the 20-60 s compiles. Models are built once per session and shared by every test
module that needs them.
"""

from __future__ import annotations

import functools
from pathlib import Path

import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir",
                  str(Path(__file__).resolve().parent.parent / ".jax_cache"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)

from diffcapture.mjcf import build_model  # noqa: E402
from diffcapture.rollout import simulate  # noqa: E402
from diffcapture.scenario import Scenario, Target  # noqa: E402

# A target this far from the plates is never touched within a few seconds, which makes
# the arms move in free space (closed-loop and MJX-vs-C checks without contact).
FREE_SPACE_GAP = 5.0  # m

# A short horizon past first contact (2 mm closed at 5 cm/s: about 0.04 s), shared by
# the rollout and gradient tests so that they reuse one compiled forward function. A
# whole number of log samples (Simulation.log_every steps) at dt = 1 or 2 ms.
SHORT_DURATION = 0.3  # s
SHORT_CHUNK_STEPS = 50


@pytest.fixture(scope="session")
def scenario() -> Scenario:
    """The paper's scenario with every default."""
    return Scenario()


@pytest.fixture(scope="session")
def bundle(scenario):
    """The default scenario's ModelBundle (penalty contact)."""
    return build_model(scenario)


@pytest.fixture(scope="session")
def free_space_scenario(scenario) -> Scenario:
    """The default scenario with the target FREE_SPACE_GAP away from the plates."""
    return scenario.replace(target=Target(initial_gap=FREE_SPACE_GAP))


@pytest.fixture(scope="session")
def free_space_bundle(free_space_scenario):
    return build_model(free_space_scenario)


@pytest.fixture(scope="session")
def simulate_short(bundle):
    """jit(simulate) of one environment of the default scenario over SHORT_DURATION:
    (gains, ic) -> (Accumulators, SimState)."""
    return jax.jit(functools.partial(simulate, bundle, duration=SHORT_DURATION,
                                     chunk_steps=SHORT_CHUNK_STEPS))
