"""experiments/parameter_sweep.py's gains and input handling (no rollout runs here):
a per-arm gains file stays fixed over the sweep, a gain cannot be swept with one, and
bad input ends with one line naming it and exit status 2."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from diffcapture.errors import ScenarioError
from diffcapture.scenario import Scenario

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "experiments"))
import parameter_sweep  # noqa: E402

PER_ARM = "[impedance]\nm_T = [20.0, 30.0]\n"
SHARED = "[impedance]\nm_T = 20.0\n"


def _file(tmp_path, text):
    path = tmp_path / "gains.toml"
    path.write_text(text)
    return str(path)


def test_a_per_arm_file_is_kept_whole_for_a_physical_parameter(tmp_path):
    row = parameter_sweep.fixed_per_arm_gains(_file(tmp_path, PER_ARM), "target.mass",
                                              Scenario())
    assert row["m_T"] == [20.0, 30.0]
    assert row["c_T"] == Scenario().impedance.c_T  # completed from the scenario


@pytest.mark.parametrize("parameter", ["impedance.k_T", "base_pd.kp_T"])
def test_a_gain_cannot_be_swept_with_a_per_arm_file(tmp_path, parameter):
    with pytest.raises(ScenarioError, match=f"--parameter {parameter}"):
        parameter_sweep.fixed_per_arm_gains(_file(tmp_path, PER_ARM), parameter, Scenario())


def test_a_shared_file_or_none_leaves_the_gains_to_the_scenario(tmp_path):
    assert parameter_sweep.fixed_per_arm_gains(_file(tmp_path, SHARED), "impedance.k_T",
                                               Scenario()) is None
    assert parameter_sweep.fixed_per_arm_gains(None, "target.mass", Scenario()) is None


def test_a_bad_value_ends_in_one_line_and_status_2(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["parameter_sweep.py", "--parameter", "target.mass",
                                      "--values", "-5", "--out", str(tmp_path / "out")])
    assert parameter_sweep.main() == 2
    err = capsys.readouterr().err
    assert err.startswith("error: target.mass = -5") and err.count("\n") == 1
