"""benchmarks/convergence.py: the comparison it accepts a step or a period by, and its
controller-period mode end to end on a short horizon."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest

from conftest import SHORT_DURATION

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
import convergence  # noqa: E402


def test_compare_skips_undefined_and_zero_quantities_and_judges_the_rest():
    coarse = {"a": 1.02, "b": 0.0, "c": math.nan, "d": -2.0, "e": 5.0}
    fine = {"a": 1.0, "b": 0.0, "c": 1.0, "d": -2.1, "e": math.inf}
    c = convergence.compare(coarse, fine, tolerance=0.03)
    assert sorted(c["skipped"]) == ["b", "c", "e"]
    assert c["relative_difference"] == pytest.approx({"a": 0.02, "d": 0.1 / 2.1}, rel=1e-12)
    assert c["worst"] == "d" and not c["accepted"]
    assert convergence.compare(coarse, fine, tolerance=0.05)["accepted"]


@pytest.mark.parametrize("text", ["1", "0,1", "1,x", "1,-2"])
def test_periods_refused_by_name(text):
    with pytest.raises(SystemExit, match="--periods"):
        convergence.main(["--periods", text])


def test_period_study_compares_each_period_with_the_first(tmp_path):
    out = convergence.main(["--dt", "0.002", "--periods", "1,2", "--duration",
                            str(SHORT_DURATION), "--out", str(tmp_path)])
    assert out["benchmark"].startswith("controller-period")
    assert [r["period_steps"] for r in out["runs"]] == [1, 2]
    assert all(r["dt"] == 0.002 for r in out["runs"])
    (c,) = out["comparisons"]
    assert (c["period_steps"], c["reference_period_steps"]) == (2, 1)
    ref, held = out["runs"][0]["quantities"], out["runs"][1]["quantities"]
    for k, r in c["relative_difference"].items():
        assert r == pytest.approx(abs(held[k] - ref[k]) / abs(ref[k]), rel=1e-12)
    # a held command changes the capture after first touch (about 0.04 s in)
    assert max(c["relative_difference"].values()) > 0
    assert c["accepted"] == all(r <= out["tolerance"] for r in c["relative_difference"].values())
    assert (tmp_path / f"convergence-periods-{out['platform']}-{out['date']}.json").exists()
