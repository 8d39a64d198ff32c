"""A benchmark stopped part-way keeps the rows it finished: throughput.py rewrites its
JSON after every row (GPU calls are time-limited, and a killed run used to lose all).
Also: its controller period follows the scenario's overrides unless --period-steps is
given."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
import throughput  # noqa: E402


def test_rows_finished_before_a_failure_are_on_disk(tmp_path):
    out = tmp_path / "throughput.json"
    # The forward row runs, then the gradient stage stops the run with an error (float64,
    # as the rest of the suite runs).
    with pytest.raises(SystemExit, match="bogus"):
        throughput.main(["--batches", "1", "--steps", "4", "--repeats", "1",
                         "--dtype", "float64", "--gradient-modes", "bogus", "--out", str(out)])
    result = json.loads(out.read_text())
    (run,) = result["runs"]
    assert [row["batch"] for row in run["forward"]] == [1]
    assert run["forward"][0]["finite"] and run["gradient"] == []
    assert result["host"]["device_kind"]
    # Written atomically: no temporary file is left beside it.
    assert [p.name for p in tmp_path.iterdir()] == ["throughput.json"]


@pytest.mark.parametrize("argv, period", [
    ([], 1),
    (["--set", "controller.period_steps=2"], 2),
    (["--period-steps", "3"], 3),
    (["--set", "controller.period_steps=2", "--period-steps", "3"], 3),
])
def test_controller_period_from_set_or_option(argv, period):
    # A `--set controller.period_steps=N` used to be overwritten by --period-steps' default.
    args = throughput.parse_args(argv)
    assert throughput.resolve_scenario(args).controller.period_steps == period
