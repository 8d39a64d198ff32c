"""The directed search over the calibration's choices (calibration_search, cmaes,
experiments/calibration_search.py and calibration_recheck.py).

The unit-cube mapping, the flip distance and the loss are checked on constructed
inputs; the CMA-ES checkpoint by comparing a resumed search with an uninterrupted one;
the script's resume logic with a stand-in for the rollouts (no rollout runs there); one
real generation of two combinations of 0.1 s checks the batch's plumbing (nothing is
expected to pass at 0.1 s: it checks data, not verdicts).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from diffcapture import Scenario
from diffcapture import calibration as cal
from diffcapture import calibration_search as cs
from diffcapture.errors import ScenarioError
from diffcapture.grids import table2_grid

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "experiments"))
import calibration_recheck  # noqa: E402
import calibration_search as script  # noqa: E402

HAS_EVOSAX = __import__("importlib").util.find_spec("evosax") is not None
needs_evosax = pytest.mark.skipif(not HAS_EVOSAX, reason="CMA-ES needs the optional evosax")
DIMS = len(cal.CHOICES)
ROUND_TRIP = 1e-12  # float64 log/exp and affine maps of numbers of order 1e4


def test_unit_points_map_to_the_design_and_back():
    u = np.random.default_rng(3).random((50, DIMS))
    design = cal.design_from_unit(u)
    for j, c in enumerate(cal.CHOICES):
        v = design[c.name]
        assert np.all((v >= c.low) & (v <= c.high)), c.name
        if c.scale == "int":
            # the slice of [0, 1] that u falls in picks the value
            assert np.array_equal(v, c.low + np.floor(u[:, j] * (c.high - c.low + 1)))
    back = cal.unit_from_design(design)
    cont = [j for j, c in enumerate(cal.CHOICES) if c.scale != "int"]
    np.testing.assert_allclose(back[:, cont], u[:, cont], rtol=0, atol=ROUND_TRIP)
    # an integer value maps to the middle of its slice, which maps back to the value
    again = cal.design_from_unit(back)
    for c in cal.CHOICES:
        np.testing.assert_array_equal(again[c.name] if c.scale == "int" else 0,
                                      design[c.name] if c.scale == "int" else 0)
    # the Latin hypercube goes through the same map
    hyper = cal.design_from_unit(cal.latin_hypercube(8, DIMS, 11))
    sample = cal.sample_design(8, 11)
    for c in cal.CHOICES:
        np.testing.assert_array_equal(sample[c.name], hyper[c.name])
    with pytest.raises(ScenarioError, match="one per choice"):
        cal.design_from_unit(np.zeros((2, DIMS - 1)))


def test_the_scenarios_own_choices_are_a_point_of_the_cube():
    s = Scenario()
    u = cal.unit_from_design(cal.scenario_design(s))
    assert u.shape == (1, DIMS) and np.all((u >= 0) & (u <= 1))  # mounts, friction: bounds
    back = cal.design_from_unit(u)
    assert back["hold_steps"][0] == s.controller.period_steps
    assert back["friction"][0] == pytest.approx(s.contact.friction, abs=ROUND_TRIP)
    assert back["base_w_T"][0] == pytest.approx(np.sqrt(s.base_pd.kp_T), rel=ROUND_TRIP)


def test_flip_distance_on_a_constructed_case():
    """Three sets: the paper passes 0 and 1 and fails 2. Combination A fails set 0 on the
    contact force by 0.3 and the hold (-1, left out), passes set 1 (agrees) and passes
    set 2 with a smallest margin of 0.1; combination B agrees everywhere."""
    names = cs.REQUIREMENTS
    paper = np.array([True, True, False])
    margins = {k: np.full((2, 3), 0.5) for k in names}
    margins["contact_force"][0, 0] = -0.3
    margins["hold"][0, 0] = -1.0
    margins["distance"][0, 2] = 0.1
    margins["target_motion"][1, 2] = -5.0  # B fails set 2 as the paper does
    passed = np.array([[False, True, True], [True, True, False]])
    d = cs.flip_distances(margins, passed, paper)
    np.testing.assert_allclose(d, [0.3 + 0.1, 0.0], rtol=0, atol=1e-15)
    # a shortfall counts at most SHORTFALL_CAP
    margins["base_motion"][0, 0] = -40.0
    d = cs.flip_distances(margins, passed, paper)
    assert d[0] == pytest.approx(0.3 + cs.SHORTFALL_CAP + 0.1, abs=1e-15)


def test_fewer_disagreements_always_rank_first():
    agree = np.array([30, 29, 30])
    flip = np.array([1e9, 0.0, 2.0])
    err = np.array([0.9, 0.1, 0.2])
    loss = cs.search_losses(agree, err, flip, 35, "agreement")
    assert loss[0] < loss[1] and loss[2] < loss[0]  # 30 beats 29; then the flip distance
    both = cs.search_losses(agree, err, flip, 35, "agreement+narrative")
    assert np.argmin(both) == 1  # 1/35 more disagreement, 0.1 less narrative error
    with pytest.raises(ScenarioError, match="allowed agreement"):
        cs.search_losses(agree, err, flip, 35, "narrative")
    # "targets": 0 (plus 1 % of the tie-breaker) exactly where all three are met
    ok = np.array([True, True, False])
    agree, err = np.array([32, 33, 35]), np.array([0.2, 0.25, 0.0])
    loss = cs.search_losses(agree, err, np.zeros(3), 35, "targets", ok)
    np.testing.assert_allclose(loss, [0.0, cs.NARRATIVE_WEIGHT * 0.05, 1.0], atol=1e-12)
    assert cs.search_losses(np.array([31]), np.array([0.1]), np.zeros(1), 35,
                            "targets", np.array([True]))[0] == 1.0


@needs_evosax
def test_a_resumed_search_asks_what_an_uninterrupted_one_asks():
    from diffcapture.cmaes import UnitCMAES

    def losses(z):
        return np.sum((z - 0.3) ** 2, axis=1)

    whole = UnitCMAES(DIMS, 6, seed=4, sigma=0.2)
    asked = []
    for _ in range(3):
        z = whole.ask()
        asked.append(z)
        whole.tell(losses(z))
    first = UnitCMAES(DIMS, 6, seed=4, sigma=0.2)
    first.tell(losses(first.ask()))
    saved = first.state_arrays()
    resumed = UnitCMAES(DIMS, 6, seed=4, sigma=0.2)
    resumed.load_state_arrays(saved)
    for k in (1, 2):
        z = resumed.ask()
        np.testing.assert_array_equal(z, asked[k])
        resumed.tell(losses(z))
    np.testing.assert_array_equal(resumed.unit_mean, whole.unit_mean)
    other = UnitCMAES(DIMS, 8, seed=4, sigma=0.2)
    with pytest.raises(ScenarioError, match="does not match"):
        other.load_state_arrays(saved)
    # the injected first point is scored as given
    inj = UnitCMAES(DIMS, 6, seed=4, sigma=0.2).ask(first=np.full(DIMS, 0.25))
    np.testing.assert_array_equal(inj[0], np.full(DIMS, 0.25))


def fake_generation(s, unit, objective, **kw):
    """Scores that depend only on the unit points, as fast as numpy."""
    n = len(unit)
    agree = (35 - np.round(10 * np.abs(unit - 0.3).mean(1))).astype(int)
    err = np.abs(unit[:, 0] - 0.6)
    flip = np.abs(unit).sum(1)
    res = cal.CalibrationResult(
        design=cal.design_from_unit(unit), table2_passed=np.ones((n, 35), bool),
        paper_pass=np.ones(35, bool), agreement=agree, contact_lost=np.full((n, 2), 20.0),
        hold_from=np.full(n, 15.0), narrative_errors=np.tile(err[:, None], (1, 3)),
        narrative_error=err, worst_met={}, worst_case_ok=np.ones(n, bool),
        diverged=np.zeros(n, bool), run=None, duration=60.0)
    return cs.Generation(
        unit=unit, result=res, flip=flip,
        losses=cs.search_losses(agree, err, flip, 35, objective, np.ones(n, bool)),
        wall_s=0.0)


@needs_evosax
def test_the_script_resumes_where_it_stopped(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(script, "run_generation", fake_generation)
    straight, split = tmp_path / "straight", tmp_path / "split"
    base = ["--population", "5", "--seed", "2"]
    script.main(base + ["--generations", "4", "--out", str(straight)])
    script.main(base + ["--generations", "2", "--out", str(split)])
    calls = []

    def crash_in_generation_3(s, unit, objective, **kw):
        calls.append(unit)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return fake_generation(s, unit, objective, **kw)

    monkeypatch.setattr(script, "run_generation", crash_in_generation_3)
    with pytest.raises(KeyboardInterrupt):
        script.main(base + ["--generations", "4", "--out", str(split)])
    monkeypatch.setattr(script, "run_generation", fake_generation)
    script.main(base + ["--generations", "4", "--out", str(split)])

    def rows(out):
        return [json.loads(line) for line in (out / "history.jsonl").read_text().splitlines()]

    a, b = rows(straight), rows(split)
    assert len(a) == len(b) == 20
    for ra, rb in zip(a, b):
        assert ra == rb
    summary = json.loads((split / "summary.json").read_text())
    assert summary["generations"] == 4 and summary["candidates"] == 20
    assert summary["best"]["loss"] == min(r["loss"] for r in a)
    # generation 0's first candidate is the scenario's own choices
    own = cal.unit_from_design(cal.scenario_design(Scenario()))[0]
    np.testing.assert_allclose([a[0][f"u{j}"] for j in range(DIMS)], own, atol=1e-12)
    for name in ("best.toml", "search.png", "history.csv", "checkpoint.npz"):
        assert (split / name).stat().st_size > 0
    with pytest.raises(ScenarioError, match="population"):
        script.main(["--population", "6", "--seed", "2", "--out", str(split)])


@needs_evosax
def test_the_script_refuses_bad_input_in_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit):
        script.parse_args(["--generations", "0"])
    assert "--generations 0" in capsys.readouterr().err
    with pytest.raises(ScenarioError, match="population"):
        script.main(["--population", "1", "--out", str(tmp_path / "x")])


def test_one_real_generation_scores_its_batch():
    """Two combinations, 0.1 s, the hold not judged (the run is shorter than it): the
    verdict strings, the agreement and the flip distance agree with each other. The
    scenario holds its commands for 2 steps with a 1-step delay, as another search's
    best.toml may: the design carries both, and the batch runs."""
    import dataclasses

    s = Scenario()
    s = s.replace(controller=dataclasses.replace(s.controller, period_steps=2,
                                                 delay_steps=1))
    own = cal.scenario_design(s)
    assert own["hold_steps"][0] == 2 and own["delay_steps"][0] == 1
    unit = np.stack([cal.unit_from_design(own)[0], np.full(DIMS, 0.5)])
    gen = cs.run_generation(s, unit, "agreement", duration=0.1, max_batch=40,
                            not_judged=("hold",))
    paper = np.asarray(table2_grid(s).paper_pass)
    res = gen.result
    assert res.table2_passed.shape == (2, 35)
    np.testing.assert_array_equal(res.agreement,
                                  np.sum(res.table2_passed == paper[None], 1))
    assert np.all(np.isfinite(gen.losses))
    np.testing.assert_array_equal(np.floor(gen.losses), 35 - res.agreement)
    rows = gen.rows(0)
    assert [r["table2_agree"] for r in rows] == list(res.agreement)
    assert all(len(r["verdicts"]) == 35 for r in rows)
    assert rows[0]["lever_arm"] == pytest.approx(own["lever_arm"][0], rel=1e-12)
    assert (rows[0]["hold_steps"], rows[0]["delay_steps"]) == (2, 1)


@needs_evosax
def test_the_recheck_reads_a_history_and_picks_its_candidates(tmp_path, monkeypatch):
    """Both history files of a search give the same rows; best, narrative and
    GENERATION:CANDIDATE pick the rows they name; a bad pick is refused by name."""
    monkeypatch.setattr(script, "run_generation", fake_generation)
    out = tmp_path / "search"
    script.main(["--population", "4", "--generations", "2", "--out", str(out)])
    from_csv = calibration_recheck.read_history(out / "history.csv")
    from_jsonl = calibration_recheck.read_history(out / "history.jsonl")
    assert len(from_csv) == len(from_jsonl) == 8
    for a, b in zip(from_csv, from_jsonl):
        assert a.keys() == b.keys()
        for k in a:
            assert a[k] == pytest.approx(b[k], rel=1e-15) if isinstance(b[k], float) \
                else a[k] == b[k], k
    best, narrative, named = calibration_recheck.pick_rows(
        from_jsonl, ["best", "narrative", "1:2"])
    assert best["loss"] == min(r["loss"] for r in from_jsonl)
    assert narrative["narrative_error"] == min(r["narrative_error"] for r in from_jsonl)
    assert (named["generation"], named["candidate"]) == (1, 2)
    for bad in ("1-2", "9:0"):
        with pytest.raises(ScenarioError, match="--pick"):
            calibration_recheck.pick_rows(from_jsonl, [bad])
