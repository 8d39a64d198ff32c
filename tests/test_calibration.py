"""Calibration of the open modelling choices (calibration, reports.calibration,
plots.calibration, cli.calibrate).

The design, the pose and gain parametrisations, the scores, the Pareto front and the
sensitivity are checked on constructed inputs; one command-line run of two combinations
of 0.1 s (74 rollouts in two chunks of 37, one compiled shape) checks the batch's
plumbing, the outputs and the resumable cache. At 0.1 s nothing is expected to pass:
the run checks data, not verdicts.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from diffcapture import Scenario, cli
from diffcapture import calibration as cal
from diffcapture import calibration_analysis as ana
from diffcapture.grids import table2_grid
from diffcapture.physics import default_physics

DURATION = 0.1  # s
MAX_BATCH = 40  # 2 combinations x 37 elements -> 2 chunks of 37


def test_design_is_in_its_ranges_stratified_and_deterministic():
    n = 64
    d = cal.sample_design(n, seed=3)
    assert set(d) == set(cal.CHOICE_NAMES)
    for c in cal.CHOICES:
        x = d[c.name]
        assert x.shape == (n,)
        assert np.all((x >= c.low) & (x <= c.high)), c.name
        if c.scale == "int":
            assert x.dtype.kind == "i"
            # every integer of the range is drawn, each about equally often
            counts = np.bincount(x - int(c.low), minlength=int(c.high - c.low + 1))
            assert counts.min() >= n // (c.high - c.low + 1) - 1
        elif c.scale in ("lin", "log"):
            u = (x - c.low) / (c.high - c.low) if c.scale == "lin" else \
                np.log(x / c.low) / math.log(c.high / c.low)
            # a Latin hypercube: exactly one point in each of the n strata of the axis
            assert sorted(np.floor(u * n).astype(int).tolist()) == list(range(n)), c.name
    again = cal.sample_design(n, seed=3)
    assert all(np.array_equal(d[k], again[k]) for k in d)
    other = cal.sample_design(n, seed=4)
    assert not np.array_equal(d["lever_arm"], other["lever_arm"])


def test_scenario_design_maps_back_to_the_scenarios_own_physics_and_gains():
    """The parametrisations (pose from lever arm, stiffness from k10, PD from bandwidth)
    invert the scenario's values: arcsin, powers and square roots in float64 lose a few
    ulps, so 1e-12 relative is a generous bound."""
    s = Scenario()
    d = cal.scenario_design(s)
    p = cal.physics_element(cal.design_physics(s, d), 0)
    ref = default_physics(s)
    np.testing.assert_allclose(p.joint_angles, ref.joint_angles, rtol=0, atol=1e-12)
    np.testing.assert_allclose(p.mount_points, ref.mount_points, rtol=0, atol=1e-15)
    np.testing.assert_allclose(float(p.contact.stiffness), s.contact.stiffness, rtol=1e-12)
    assert float(p.contact.exponent) == s.contact.exponent
    assert int(p.hold_steps) == s.controller.period_steps
    assert int(p.delay_steps) == s.controller.delay_steps
    pd = cal.design_base_pd(d)
    np.testing.assert_allclose(pd["kp_T"], s.base_pd.kp_T, rtol=1e-12)
    np.testing.assert_allclose(pd["kd_R"], s.base_pd.kd_R, rtol=1e-12)
    # plates at the lever arm: mount + sum L sin(phi)
    lengths = np.array([link.length for link in s.arms.links])
    y = p.mount_points[:, 1] + np.sum(lengths * np.sin(np.cumsum(p.joint_angles, -1)), -1)
    np.testing.assert_allclose(y, [d["lever_arm"][0], -d["lever_arm"][0]], atol=1e-12)


def test_arm_pose_puts_the_plates_at_the_lever_arm_with_the_last_link_along_x():
    s = Scenario()
    d = cal.sample_design(50, seed=1)
    angles, mounts = cal.arm_pose(s, d["lever_arm"], d["mount_y"], d["elbow_deg"])
    lengths = np.array([link.length for link in s.arms.links])
    phi = np.cumsum(angles, -1)
    y = mounts[..., 1] + np.sum(lengths * np.sin(phi), -1)
    np.testing.assert_allclose(y[:, 0], d["lever_arm"], atol=1e-12)
    np.testing.assert_allclose(y[:, 1], -d["lever_arm"], atol=1e-12)
    np.testing.assert_allclose(phi[..., -1], 0.0, atol=1e-12)
    np.testing.assert_allclose(-np.rad2deg(angles[:, 0, 1]), d["elbow_deg"], atol=1e-10)
    with pytest.raises(cal.ScenarioError, match="reach"):
        cal.arm_pose(s, [4.0], [0.5], [60.0])


def test_contact_stiffness_has_the_sampled_local_stiffness_at_the_reference_load():
    k10, e = np.array([5e3, 2e4, 5e4]), np.array([1.0, 1.5, 2.2])
    k = cal.contact_stiffness(k10, e)
    depth = (cal.CONTACT_REFERENCE_LOAD / k) ** (1 / e)
    np.testing.assert_allclose(k * depth**e, cal.CONTACT_REFERENCE_LOAD, rtol=1e-12)
    np.testing.assert_allclose(e * k * depth ** (e - 1), k10, rtol=1e-12)
    kp, kd = cal.base_pd_from_bandwidth([2.0], [0.5])
    assert kp[0] == 4.0 and kd[0] == 2.0


def test_agreement_count_on_a_hand_made_case():
    paper = [True, False, True, False]
    passed = np.array([[True, False, True, False],    # all four agree
                       [False, True, False, True],    # none
                       [True, True, True, True]])     # the two passes
    assert cal.agreement_count(passed, paper).tolist() == [4, 0, 2]


def test_pareto_front_on_a_constructed_case():
    agree = np.array([30, 30, 28, 33, 25, 33, 28])
    error = np.array([0.5, 0.3, 0.1, 0.9, 0.05, 0.9, 0.2])
    # 0 is dominated by 1; 6 by 2; 3 and 5 tie (neither dominates the other)
    front = ana.pareto_front(agree, error)
    assert front.tolist() == [3, 5, 1, 2, 4]


def test_narrative_errors_and_worst_case_pattern_on_constructed_inputs():
    lost = np.array([[29.7, 19.2], [35.64, 9.6], [np.nan, 19.2]])
    hold = np.array([20.0, 12.0, np.nan])
    err = cal.narrative_errors(lost, hold)
    np.testing.assert_allclose(err[0], 0.0, atol=1e-15)
    np.testing.assert_allclose(err[1], [0.2, 0.5, 0.4], rtol=1e-12)
    assert err[2].tolist() == [cal.MISSING_ERROR, 0.0, cal.MISSING_ERROR]
    met = {"contact_force": np.array([True, True, False]),
           "distance": np.array([False, True, False]),
           "base_motion": np.array([False, False, False]),
           "target_motion": np.array([False, False, False]),
           "hold": np.array([False, False, False])}
    assert cal.worst_case_matches(met).tolist() == [True, False, False]


def test_rank_correlation_and_binned_means():
    x = np.arange(10.0)
    assert ana.rank_correlation(x, x**3) == pytest.approx(1.0, abs=1e-15)
    assert ana.rank_correlation(x, -x) == pytest.approx(-1.0, abs=1e-15)
    assert math.isnan(ana.rank_correlation(x, np.ones(10)))
    # ties share their mean rank: y's ranks are (2, 2, 2, 5, 5, 5)... ->
    y = np.array([0, 0, 0, 1, 1, 1], float)
    r = ana.average_ranks(y)
    assert r.tolist() == [2.0, 2.0, 2.0, 5.0, 5.0, 5.0]
    # a 0/1 outcome split at the median of x correlates by rho = sqrt(3)/2 * ... computed
    # directly: Pearson of ranks (1..6) and (2,2,2,5,5,5)
    rx = np.arange(1, 7) - 3.5
    ry = r - r.mean()
    assert ana.rank_correlation(np.arange(6.0), y) == pytest.approx(
        rx @ ry / math.sqrt((rx @ rx) * (ry @ ry)), rel=1e-14)
    centres, means = ana.binned_means(np.arange(10.0), np.arange(10.0) * 2, bins=5)
    assert centres.tolist() == [0.5, 2.5, 4.5, 6.5, 8.5]
    assert means.tolist() == [1.0, 5.0, 9.0, 13.0, 17.0]


def test_element_rows_reuse_the_table2_row_of_the_nominal_gains():
    s = Scenario()
    rows, d, v, w, i_nominal, i_worst = cal.element_rows(s)
    assert len(rows) == 36  # the default impedance gains are Table 2's set 8
    assert i_nominal == 7 and i_worst == 35
    assert (v[i_worst], w[i_worst]) == cal.WORST_CASE
    assert v[i_nominal] == 5.0 and w[i_nominal] == 1.0 and d[i_nominal] == 180.0
    other = s.replace(impedance=s.impedance.__class__(m_T=11.0))
    rows, *_, i_nominal, i_worst = cal.element_rows(other)
    assert len(rows) == 37 and i_nominal == 35 and rows[35]["m_T"] == 11.0


@pytest.fixture(scope="module")
def calibrate_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("calibrate")
    args = ["calibrate", "--n", "2", "--seed", "5", "--duration", str(DURATION),
            "--allow-short", "--max-batch", str(MAX_BATCH), "--out", str(out), "--quiet"]
    assert cli.main(args) == 0
    return out, args


def test_calibrate_writes_every_output(calibrate_run):
    out, _ = calibrate_run
    for name in ("calibration.csv", "calibration.md", "sensitivity.csv", "summary.json",
                 "chosen.toml", "pareto.png", "sensitivity.png", "binned_means.png"):
        assert (out / name).stat().st_size > 0, name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["combinations"] == 2 and summary["elements"] == 2 * 36
    assert summary["computed_chunks"] == 2
    lines = (out / "calibration.csv").read_text().splitlines()
    assert len(lines) == 3
    header = lines[0].split(",")
    verdicts = lines[1].split(",")[header.index("table2_verdicts")]
    assert len(verdicts) == 35 and set(verdicts) <= {"P", "F"}
    # the agreement column is the count of verdicts equal to the paper's
    paper = table2_grid(Scenario()).paper_pass
    agree = int(lines[1].split(",")[header.index("table2_agree")])
    assert agree == sum((c == "P") == p for c, p in zip(verdicts, paper))
    # the chosen scenario file loads and carries the chosen combination's pose
    from diffcapture.scenario_io import load_scenario

    chosen = load_scenario(out / "chosen.toml")
    row = summary["chosen"]
    assert chosen.arms.mount_points[0][1] == pytest.approx(row["mount_y"], rel=1e-12)
    assert chosen.base_pd.kp_T == pytest.approx(row["kp_T"], rel=1e-12)


def test_calibrate_resumes_without_computing(calibrate_run, capsys):
    out, args = calibrate_run
    before = (out / "calibration.csv").read_text()
    chunks = sorted((out / "chunks").rglob("chunk_*.npz"))
    assert len(chunks) == 2
    assert cli.main(args + ["--no-figures"]) == 0
    assert json.loads((out / "summary.json").read_text())["computed_chunks"] == 0
    assert (out / "calibration.csv").read_text() == before
    chunks[1].unlink()  # an interrupted run: the last chunk missing
    assert cli.main(args + ["--no-figures"]) == 0
    assert json.loads((out / "summary.json").read_text())["computed_chunks"] == 1
    assert (out / "calibration.csv").read_text() == before


@pytest.mark.parametrize("flag, value", [("--n", "0"), ("--duration", "-1"),
                                         ("--duration", "inf"), ("--duration", "1e9"),
                                         ("--max-batch", "0"), ("--seed", "-1")])
def test_calibrate_refuses_bad_input_in_one_line(flag, value, tmp_path, capsys):
    rc = cli.main(["calibrate", flag, value, "--out", str(tmp_path), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and flag in err[0] and "allowed" in err[0]


def test_calibrate_checks_its_run_and_its_folder_before_any_work(tmp_path, capsys):
    """As the other batch jobs do: a run too short to judge the hold needs
    --allow-short, and a file in --out that the tool did not write is left alone unless
    --force."""
    out = tmp_path / "cal"
    out.mkdir()
    (out / "calibration.csv").write_text("mine")
    base = ["calibrate", "--n", "1", "--narrative-only", "--out", str(out), "--quiet"]
    assert cli.main(base + ["--duration", str(DURATION)]) == 2
    assert "--allow-short" in capsys.readouterr().err
    assert cli.main(base + ["--duration", str(DURATION), "--allow-short"]) == 2
    err = capsys.readouterr().err
    assert str(out / "calibration.csv") in err and "--force" in err
    assert (out / "calibration.csv").read_text() == "mine"
    assert sorted(p.name for p in out.iterdir()) == ["calibration.csv"]


def test_score_reads_each_combinations_own_nominal_and_worst_elements():
    """A constructed evaluation of 3 combinations x 37 elements (Table 2, a separate
    nominal element, the worst case) whose values encode (combination, element)."""
    from diffcapture.evaluation import Evaluation
    from diffcapture.requirements import REQUIREMENTS

    n, m, i_nominal, i_worst = 3, 37, 35, 36
    comb = np.repeat(np.arange(n), m)
    elem = np.tile(np.arange(m), n)
    paper = np.asarray(table2_grid(Scenario()).paper_pass)
    # combination c passes exactly the first 10 c sets of Table 2, fails the rest
    passed = (elem < 35) & (elem < 10 * comb)
    lost = np.stack([100.0 * comb + elem, 200.0 * comb + elem], 1)
    hold = 300.0 * comb + elem
    met = {k: np.zeros(n * m, bool) for k in REQUIREMENTS}
    met["contact_force"] = (elem == i_worst) & (comb != 1)
    ev = Evaluation(met=met, margins={}, passed=passed, hold_from=hold,
                    contact_lost_at=lost, diverged=np.zeros(n * m, bool),
                    terms=np.zeros((n * m, 7)), J=np.zeros(n * m))
    design = cal.sample_design(n, seed=0)
    res = cal.score(ev, n, paper, i_nominal, i_worst, design, None, 60.0)
    expected = [int(np.sum((np.arange(35) < 10 * c) == paper)) for c in range(n)]
    assert res.agreement.tolist() == expected
    assert res.contact_lost[:, 0].tolist() == [100.0 * c + i_nominal for c in range(n)]
    assert res.contact_lost[:, 1].tolist() == [200.0 * c + i_nominal for c in range(n)]
    assert res.hold_from.tolist() == [300.0 * c + i_nominal for c in range(n)]
    assert res.worst_case_ok.tolist() == [True, False, True]
    assert res.table2_passed.shape == (n, 35)
