"""The notes a job prints on stderr before it runs: the hint towards the fused dynamics
on a GPU, given only where that dynamics would accept the scenario and only on a GPU."""

from __future__ import annotations

import argparse
import shlex

import pytest

from diffcapture.cli.common import fused_dynamics_hint, scenario_from_args
from diffcapture.scenario import Scenario
from diffcapture.scenario_io import apply_overrides


def test_the_hint_names_a_setting_that_the_scenario_accepts():
    hint = fused_dynamics_hint(Scenario(), "gpu")
    assert hint is not None and "2.5-3 times faster" in hint
    words = shlex.split(hint.split(", ", 1)[1])  # as a shell would pass them
    assert words[0] == "--set"
    fused = apply_overrides(Scenario(), [words[1]])
    assert fused.simulation.dynamics == "fused"
    assert fused_dynamics_hint(fused, "gpu") is None  # taken: no hint again


@pytest.mark.parametrize("backend, overrides", [
    ("cpu", []),  # MJX's stages are the better choice on a CPU
    ("gpu", ['contact.law="mjx"']),  # MuJoCo's contacts: the fused dynamics refuses them
])
def test_no_hint_where_the_fused_dynamics_would_not_help_or_not_run(backend, overrides):
    assert fused_dynamics_hint(apply_overrides(Scenario(), overrides), backend) is None


def test_a_job_prints_the_hint_only_on_a_gpu(capsys):
    import jax

    args = argparse.Namespace(scenario=None, overrides=[])
    scenario_from_args(args, dynamics_hint=True)
    hint = fused_dynamics_hint(Scenario(), jax.default_backend())
    assert capsys.readouterr().err == (f"note: {hint}\n" if hint else "")
