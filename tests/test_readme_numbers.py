"""README.md quotes the nominal case from the files it cites: its generated block is
exactly what experiments/readme_numbers.py renders from docs/results/nominal-cpu/
summary.json, that run is of the default scenario, and the folder holds every file its
own README.md lists."""

from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path

from diffcapture.scenario import Scenario
from diffcapture.scenario_io import scenario_to_dict

ROOT = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location("readme_numbers",
                                                  ROOT / "experiments" / "readme_numbers.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_readme_block_matches_the_summary_it_cites():
    m = _script()
    summary = json.loads((ROOT / m.RESULTS / "summary.json").read_text())
    readme = (ROOT / "README.md").read_text("utf-8")
    assert m.readme_block(readme) == m.render_block(summary), (
        "README.md's nominal numbers are stale: run experiments/readme_numbers.py")


def test_cited_run_is_the_default_scenario():
    m = _script()
    summary = json.loads((ROOT / m.RESULTS / "summary.json").read_text())
    expected = json.loads(json.dumps(scenario_to_dict(Scenario())))
    assert summary["scenario"] == expected
    assert summary["gains"]["impedance"] == expected["impedance"]


def test_results_folder_holds_every_file_its_readme_lists():
    m = _script()
    folder = ROOT / m.RESULTS
    listed = re.findall(r"^- `([^`]+)`:", (folder / "README.md").read_text(), re.M)
    assert "fig10_target_rate.png" in listed and "actuators.png" in listed
    # The animation and the trajectory are large and not kept in the repository.
    missing = [n for n in listed if not (folder / n).exists()
               and n not in ("capture.gif", "trajectory.npz")]
    assert not missing, f"{folder} lacks {missing}"
