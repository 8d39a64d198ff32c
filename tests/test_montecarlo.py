"""Monte-Carlo dispersions (dispersions.py, montecarlo.py, the command and the benchmark):
the sampler's moments against the distributions' formulas, determinism under a seed, the
intervals against hand-computed cases, bad specs refused naming the field, a zero
dispersion equal to the nominal path, and a worst sample's scenario file reproducing that
sample through the nominal path.

Float64 (conftest). Rollouts last DURATION = 0.2 s (past first contact at ~0.04 s) and
share one compiled batch program of two elements of the default scenario (the module's
samples, the command's and the benchmark's smoke runs all have that shape); the nominal
path compiles its own (twice: the default scenario and the worst sample's file).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
import re
from pathlib import Path

import jax
import numpy as np
import pytest
from scipy import special

from diffcapture.cli import main as cli_main
from diffcapture.dispersions import (Samples, draw_samples, load_spec, noise_seeds,
                                     spec_from_dict)
from diffcapture.errors import ScenarioError
from diffcapture.gains_io import default_gain_tables, read_gain_tables
from diffcapture.montecarlo import (Z95, half_width_table, paired_difference_interval,
                                    run_montecarlo, wilson_interval)
from diffcapture.nominal import run_nominal
from diffcapture.reports.montecarlo import write_worst
from diffcapture.requirements import REQUIREMENTS
from diffcapture.scenario import Scenario
from diffcapture.envelope import ImpulseBound
from diffcapture.scenario_io import load_scenario

DURATION = 0.2  # s
N_MOMENTS = 20000
# Sample means (and standard deviations) land within 5 standard errors of the formulas'
# values with probability 1 - 6e-7 each: a failure is a wrong sampler, not bad luck.
N_SE = 5.0
# The batched physics element and the model built from the matching scenario agree to
# 1e-10 relative (tests/test_physics.py, BATCH_VS_SCENARIO_RTOL). A margin is a measured
# value over its threshold minus one: its error is that relative error times the ratio
# measured / threshold, below ~1e2 here (contact forces of ~36 N against 1 N), so 1e-8.
J_RTOL = 1e-10
MARGIN_ATOL = 1e-8


@pytest.fixture(scope="module")
def scenario():
    return Scenario()


def _spec(scenario, **tables):
    data = {"seed": 7}
    for name, table in tables.items():
        section, key = name.split("__")
        data.setdefault(section, {})[key] = table
    return spec_from_dict(data, scenario, "test")


# ---------------------------------------------------------------------------------------
# The sampler


def test_sampler_moments_match_the_distributions(scenario):
    spec = _spec(
        scenario,
        target__mass={"distribution": "normal", "mean": 2721.0, "std": 136.0},
        contact__friction={"distribution": "uniform", "low": 0.02, "high": 0.1},
        contact__stiffness={"distribution": "log_uniform", "low": 5e5, "high": 2e6},
        target__com_x={"distribution": "truncated_normal", "mean": 0.01, "std": 0.03,
                       "low": -0.02, "high": 0.05},
        # a window entirely above the mean (the sampler's mirrored branch)
        motion__speed_cm_s={"distribution": "truncated_normal", "mean": 5.0, "std": 0.5,
                            "low": 5.5, "high": 7.0},
        controller__delay_steps={"distribution": "uniform", "low": 0, "high": 2})
    s = draw_samples(spec, scenario, N_MOMENTS)
    n = N_MOMENTS
    m = s.values["target.mass"]
    assert abs(m.mean() - 2721.0) < N_SE * 136.0 / math.sqrt(n)
    assert abs(m.std() - 136.0) < N_SE * 136.0 / math.sqrt(2 * n)  # normal: SE(s) = s/sqrt(2n)
    f = s.values["contact.friction"]
    assert f.min() >= 0.02 and f.max() <= 0.1
    assert abs(f.mean() - 0.06) < N_SE * 0.08 / math.sqrt(12 * n)
    logk = np.log(s.values["contact.stiffness"])
    lo, hi = math.log(5e5), math.log(2e6)
    assert logk.min() >= lo and logk.max() <= hi
    assert abs(logk.mean() - (lo + hi) / 2) < N_SE * (hi - lo) / math.sqrt(12 * n)
    for name, (mu, sd, a, b) in {"target.com_x": (0.01, 0.03, -0.02, 0.05),
                                 "motion.speed_cm_s": (5.0, 0.5, 5.5, 7.0)}.items():
        x = s.values[name]
        al, be = (a - mu) / sd, (b - mu) / sd
        z = special.ndtr(be) - special.ndtr(al)
        pdf = lambda t: math.exp(-t * t / 2) / math.sqrt(2 * math.pi)  # noqa: E731
        mean = mu + sd * (pdf(al) - pdf(be)) / z
        var = sd**2 * (1 + (al * pdf(al) - be * pdf(be)) / z - ((pdf(al) - pdf(be)) / z)**2)
        assert x.min() >= a and x.max() <= b, name
        assert abs(x.mean() - mean) < N_SE * math.sqrt(var / n), name
    d = s.values["controller.delay_steps"]
    assert d.dtype == np.int32 and set(np.unique(d)) == {0, 1, 2}
    for k in range(3):
        assert abs(np.mean(d == k) - 1 / 3) < N_SE * math.sqrt(2 / 9 / n)
    # the batch carries the draws
    np.testing.assert_array_equal(np.asarray(s.physics.target_mass), m)
    np.testing.assert_array_equal(np.asarray(s.physics.delay_steps), d)
    np.testing.assert_allclose(np.hypot(s.ics.vx, s.ics.vy) * 100,
                               s.values["motion.speed_cm_s"], rtol=1e-15)


@pytest.mark.parametrize("low, high", [(5000.0, 6000.0), (2000.0, 2100.0)])
def test_truncated_normal_far_in_a_tail_stays_at_its_near_end(scenario, low, high):
    """A window tens of standard deviations from the mean (here 228 above, 62 below: the
    mean defaults to the scenario's 2721 kg), where the normal CDF underflows: the draws
    crowd the end nearer the mean, as the truncated normal does. There its excess over
    that end is nearly exponential: E = sd (1/c - 2/c^3 + 10/c^5) at c standard
    deviations (Mills' ratio; the next term, 74/c^7, is below 1e-11 here), with a
    standard error of about sd / (c sqrt(n))."""
    mu, sd = 2721.0, 10.0
    spec = _spec(scenario, target__mass={"distribution": "truncated_normal", "std": sd,
                                         "low": low, "high": high})
    x = draw_samples(spec, scenario, N_MOMENTS).values["target.mass"]
    assert x.min() >= low and x.max() <= high
    near = low if low > mu else high
    c = abs(near - mu) / sd
    excess = np.abs(x - near)
    expected = sd * (1 / c - 2 / c**3 + 10 / c**5)
    assert abs(excess.mean() - expected) < N_SE * sd / (c * math.sqrt(N_MOMENTS))


def test_same_seed_same_samples_and_streams_per_parameter(scenario):
    mass = {"distribution": "normal", "std": 100.0}
    friction = {"distribution": "uniform", "low": 0.0, "high": 0.1}
    a = draw_samples(_spec(scenario, target__mass=mass, contact__friction=friction),
                     scenario, 50)
    b = draw_samples(_spec(scenario, target__mass=mass, contact__friction=friction),
                     scenario, 50)
    for k in a.values:
        np.testing.assert_array_equal(a.values[k], b.values[k])
    # a parameter's draws do not depend on what else is dispersed
    c = draw_samples(_spec(scenario, target__mass=mass), scenario, 50)
    np.testing.assert_array_equal(a.values["target.mass"], c.values["target.mass"])
    other = spec_from_dict({"seed": 8, "target": {"mass": mass}}, scenario)
    assert not np.array_equal(draw_samples(other, scenario, 50).values["target.mass"],
                              a.values["target.mass"])


def test_noise_seeds_are_a_function_of_seed_and_sample(scenario):
    """Sample i's noise seed depends on (spec seed, i) alone: not on N, nor on what the
    spec disperses; samples get different seeds, other spec seeds other ones."""
    mass = {"distribution": "normal", "std": 100.0}
    a = draw_samples(_spec(scenario, target__mass=mass), scenario, 50)
    b = draw_samples(spec_from_dict({"seed": 7}, scenario), scenario, 20)
    seeds = np.asarray(a.physics.noise.seed)
    assert seeds.dtype == np.int32 and np.all(seeds >= 0)
    np.testing.assert_array_equal(seeds, noise_seeds(7, 50))
    np.testing.assert_array_equal(np.asarray(b.physics.noise.seed), seeds[:20])
    assert len(np.unique(seeds)) == 50
    assert not np.array_equal(noise_seeds(8, 50), seeds)


BAD_SPECS = [
    ({"target": {"mass": {"distribution": "normal", "std": 1.0}}}, "seed: missing"),
    ({"seed": -1}, "seed = -1"),
    ({"seed": 1, "target": {"colour": {"distribution": "fixed"}}},
     "target.colour: unknown parameter"),
    ({"seed": 1, "target": {"mass": {"distribution": "gamma"}}},
     "target.mass.distribution = 'gamma'"),
    ({"seed": 1, "target": {"mass": {"distribution": "normal", "std": -1.0}}},
     "target.mass.std = -1"),
    ({"seed": 1, "target": {"mass": {"distribution": "uniform", "low": 3.0, "high": 2.0}}},
     "target.mass.low = 3"),
    ({"seed": 1, "contact": {"stiffness": {"distribution": "log_uniform", "low": 0.0,
                                           "high": 1.0}}}, "contact.stiffness.low = 0"),
    ({"seed": 1, "target": {"mass": {"distribution": "uniform", "low": 1.0}}},
     "target.mass.high: missing"),
    ({"seed": 1, "target": {"mass": {"distribution": "normal", "std": 1.0, "sd": 2.0}}},
     "target.mass.sd: not a field"),
    ({"seed": 1, "controller": {"delay_steps": {"distribution": "normal", "std": 1.0}}},
     "controller.delay_steps.distribution = 'normal'"),
    ({"seed": 1, "controller": {"delay_steps": {"distribution": "uniform", "low": 0,
                                                "high": 1.5}}},
     "controller.delay_steps.high = 1.5"),
    ({"seed": 1, "target": {"mass": {"distribution": "normal", "std": "big"}}},
     "target.mass.std = 'big'"),
    # numbers beyond what the scenario accepts, refused before numpy overflows on them
    ({"seed": 1, "target": {"mass": {"distribution": "uniform", "low": -1e308,
                                     "high": 1.7e308}}}, "target.mass.low = -1e+308"),
    ({"seed": 1, "controller": {"delay_steps": {"distribution": "fixed", "value": 1e10}}},
     "controller.delay_steps.value = 1e+10"),
    ({"seed": 1, "controller": {"delay_steps": {"distribution": "uniform", "low": 0,
                                                "high": 50000}}},
     "controller.delay_steps.high = 50000"),
]


@pytest.mark.parametrize("data,message", BAD_SPECS, ids=[m for _, m in BAD_SPECS])
def test_bad_specs_are_refused_naming_the_field(scenario, data, message):
    with pytest.raises(ScenarioError, match=re.escape(message)):
        spec_from_dict(data, scenario, "spec.toml")


def test_draws_outside_the_plant_are_refused(scenario):
    spec = _spec(scenario, target__mass={"distribution": "normal", "std": 5000.0})
    with pytest.raises(ScenarioError, match="target.mass: drew"):
        draw_samples(spec, scenario, 200)
    spec = _spec(scenario, target__com_x={"distribution": "uniform", "low": 1.0,
                                          "high": 3.0})
    with pytest.raises(ScenarioError, match="target.com_x: drew a value outside"):
        draw_samples(spec, scenario, 5)
    # the scenario's bounds: positives >= MIN_POSITIVE, every value |x| <= MAX_MAGNITUDE
    spec = _spec(scenario, target__mass={"distribution": "fixed", "value": 1e-30})
    with pytest.raises(ScenarioError, match="target.mass: drew 1e-30, allowed >= 1e-12"):
        draw_samples(spec, scenario, 5)
    spec = _spec(scenario, noise__base_x_std_m={"distribution": "normal", "mean": 0.0,
                                                 "std": 1e12})  # 50 draws: |x| > std
    with pytest.raises(ScenarioError, match=r"noise.base_x_std_m: drew .*\|x\| <= 1e\+12"):
        draw_samples(spec, scenario, 50)


def test_the_command_refuses_a_bad_spec_with_one_line(tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text('seed = 3\n[target.mass]\ndistribution = "normal"\nstd = -2.0\n')
    assert cli_main(["montecarlo", "--spec", str(path), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "target.mass.std = -2" in err[0] and "allowed >= 0" in err[0]
    assert cli_main(["montecarlo", "--spec", str(tmp_path / "missing.toml")]) == 2


def test_the_shipped_spec_loads(scenario):
    from diffcapture.dispersions import default_spec_path

    spec = load_spec(default_spec_path(), scenario)
    assert len(spec.dispersed()) == 28
    s = draw_samples(spec, scenario, 100)
    assert np.all(np.asarray(s.physics.target_mass) > 0)


# ---------------------------------------------------------------------------------------
# Intervals


def test_wilson_interval_hand_computed():
    # k = 8, n = 10, z = 1.96: p = 0.8, centre (0.8 + 0.19208) / 1.38415 = 0.71674,
    # half-width (1.96 / 1.38415) sqrt(0.016 + 0.0096040) = 0.22658: (0.4902, 0.9433).
    lo, hi = wilson_interval(8, 10)
    assert abs(lo - 0.4902) < 5e-5 and abs(hi - 0.9433) < 5e-5
    # k = 0: (0, z^2 / (n + z^2)) = (0, 3.84146 / 13.84146) = (0, 0.27753)
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and abs(hi - 0.27753) < 5e-6
    lo, hi = wilson_interval(10, 10)  # the mirror image: (1 - 0.27753, 1)
    assert hi == 1.0 and abs(lo - (1 - 0.27753)) < 5e-6
    # the half-width table: at p = 1/2 Wilson's half-width is exactly the Wald
    # z sqrt(p(1-p)/N) (~1/sqrt(N)) over sqrt(1 + z^2/N)
    t = half_width_table(0.5)
    assert [r["N"] for r in t] == [100, 1000, 10000]
    for r in t:
        wald = Z95 * 0.5 / math.sqrt(r["N"])
        assert abs(r["half_width"] * math.sqrt(1 + Z95**2 / r["N"]) - wald) < 1e-15
        assert abs(r["wald_half_width"] - wald) < 1e-15


def test_paired_difference_hand_computed():
    # n = 100: both succeed 40, only the first 8, only the second 2, neither 50.
    # p1 = 0.48 (Wilson 0.38465-0.57683), p2 = 0.42 (0.32798-0.51794),
    # phi = (40 * 50 - 8 * 2) / sqrt(48 * 52 * 42 * 58) = 1984 / 2465.85 = 0.80460,
    # L = 0.06 - sqrt(0.09535^2 - 2 phi 0.09535 0.09794 + 0.09794^2) = -0.00047,
    # U = 0.06 + sqrt(0.09683^2 - 2 phi 0.09683 0.09202 + 0.09202^2) = 0.11921.
    a = np.array([1] * 40 + [1] * 8 + [0] * 2 + [0] * 50, bool)
    b = np.array([1] * 40 + [0] * 8 + [1] * 2 + [0] * 50, bool)
    d = paired_difference_interval(a, b)
    assert (d["both"], d["only_first"], d["only_second"], d["neither"]) == (40, 8, 2, 50)
    assert abs(d["difference"] - 0.06) < 1e-15
    assert abs(d["phi"] - 0.80460) < 5e-6
    assert abs(d["low"] - (-0.00047)) < 5e-6 and abs(d["high"] - 0.11921) < 5e-6
    # swapping the sets mirrors the interval; pairing narrows it (phi > 0)
    r = paired_difference_interval(b, a)
    assert abs(r["low"] + d["high"]) < 1e-15 and abs(r["high"] + d["low"]) < 1e-15
    unpaired_half = math.hypot(0.48 - 0.38465, 0.51794 - 0.42)
    assert d["difference"] - d["low"] < 0.5 * unpaired_half
    # identical outcomes: a difference of zero inside its interval
    same = paired_difference_interval(a, a)
    assert same["difference"] == 0 and same["low"] <= 0 <= same["high"]


# ---------------------------------------------------------------------------------------
# Rollouts: a zero dispersion equals nominal; a worst sample's file reproduces it


def _concat(a: Samples, b: Samples) -> Samples:
    cat = lambda x, y: jax.tree_util.tree_map(  # noqa: E731
        lambda u, v: np.concatenate([np.asarray(u), np.asarray(v)]), x, y)
    return Samples(n=a.n + b.n, seed=a.seed, values=cat(a.values, b.values),
                   physics=cat(a.physics, b.physics), ics=cat(a.ics, b.ics),
                   dispersed=b.dispersed)


# A sample far from nominal in every parameter the spec can change, as fixed values, so
# the scenario file must carry each of them for the nominal path to reproduce it.
OFF_NOMINAL = {
    "target": {"mass": 2450.0, "inertia": 7000.0, "com_x": 0.04, "com_y": -0.03},
    "motion": {"speed_cm_s": 6.0, "direction_deg": 177.0, "rate_deg_s": 1.3},
    "contact": {"friction": 0.05, "stiffness": 8.0e5},
    "noise": {"base_x_m": 0.004, "base_y_m": -0.003, "base_attitude_deg": 0.03,
              "endpoint_x_m": 0.001, "endpoint_y_m": -0.0015, "endpoint_angle_deg": 0.05,
              "base_x_std_m": 0.002, "base_y_std_m": 0.001, "base_attitude_std_deg": 0.02,
              "base_vx_std_m_s": 0.002, "base_vy_std_m_s": 0.001,
              "base_rate_std_deg_s": 0.01, "endpoint_x_std_m": 0.002,
              "endpoint_y_std_m": 0.001, "endpoint_angle_std_deg": 0.2,
              "endpoint_vx_std_m_s": 0.002, "endpoint_vy_std_m_s": 0.001,
              "endpoint_rate_std_deg_s": 0.2},
    "controller": {"delay_steps": 1},
}


@pytest.fixture(scope="module")
def short_scenario(scenario):
    """The default scenario over DURATION: what `nominal` runs."""
    return scenario.replace(simulation=dataclasses.replace(scenario.simulation,
                                                           duration=DURATION))


@pytest.fixture(scope="module")
def mc(scenario):
    """Sample 0: zero dispersion; sample 1: OFF_NOMINAL. One batch of two, DURATION long
    (the default scenario's batch program, which the command and benchmark runs reuse)."""
    zero = draw_samples(spec_from_dict({"seed": 1}, scenario), scenario, 1)
    data = {"seed": 1, **{sec: {k: {"distribution": "fixed", "value": v}
                                for k, v in table.items()}
                          for sec, table in OFF_NOMINAL.items()}}
    off = draw_samples(spec_from_dict(data, scenario), scenario, 1)
    tables = default_gain_tables(scenario)
    return run_montecarlo(scenario, _concat(zero, off), [("scenario", tables)],
                          duration=DURATION)


def _assert_same(ev_a, i, ev_b, j):
    for r in REQUIREMENTS:
        assert bool(ev_a.met[r][i]) == bool(ev_b.met[r][j]), r
        np.testing.assert_allclose(ev_a.margins[r][i], ev_b.margins[r][j], rtol=0,
                                   atol=MARGIN_ATOL, err_msg=r)
    assert bool(ev_a.passed[i]) == bool(ev_b.passed[j])
    np.testing.assert_allclose(ev_a.J[i], ev_b.J[j], rtol=J_RTOL)


def test_zero_dispersion_equals_nominal(mc, short_scenario):
    _, _, ev, _ = run_nominal(short_scenario, default_gain_tables(short_scenario))
    _assert_same(mc.evaluations[0], 0, ev, 0)


def test_worst_sample_file_reproduces_the_sample(mc, tmp_path, short_scenario):
    ev = mc.evaluations[0]
    # the off-nominal sample differs from the nominal one
    assert abs(ev.J[1] - ev.J[0]) > 1e-3 * abs(ev.J[0])
    listing = write_worst(tmp_path, mc, k=2)["scenario"]
    entry = next(e for e in listing if e["sample"] == 1)
    folder = tmp_path / "worst" / "scenario"
    s = load_scenario(folder / entry["file"])
    assert s.simulation.duration == DURATION
    assert s.controller.delay_steps == 1 and s.controller.base_measurement_bias[0] == 0.004
    # the sample's white noise: its standard deviations (SI) and its own seed
    assert s.controller.base_pose_noise[:2] == (0.002, 0.001)
    assert s.controller.endpoint_rate_noise[2] == pytest.approx(math.radians(0.2), rel=1e-15)
    assert s.controller.noise_seed == int(mc.samples.physics.noise.seed[1])
    _, _, ev_file, _ = run_nominal(s, read_gain_tables(folder / "gains.toml", s))
    _assert_same(ev, 1, ev_file, 0)
    expected = json.loads((folder / "expected.json").read_text())
    assert {e["sample"] for e in expected} == {0, 1}


def test_summary_counts(mc):
    s = mc.summary()["gain_sets"]["scenario"]
    ev = mc.evaluations[0]
    assert s["success"]["k"] == int(ev.passed.sum()) and s["success"]["n"] == 2
    for r in REQUIREMENTS:
        assert s["failure_rates"][r]["k"] == int((~ev.met[r]).sum())
    assert s["J"]["n_finite"] + s["J"]["n_not_finite"] == 2
    # The impulse bound per sample, from the batch's physics, equals the bound of the
    # sample's own scenario (the file `nominal` reproduces it from).
    for i in range(2):
        own = mc.sample_scenario(i)
        bound = ImpulseBound.of(own)
        assert bound == ImpulseBound.of_physics(
            mc.scenario, jax.tree_util.tree_map(lambda a: np.asarray(a)[i],
                                                mc.samples.physics))
        tm = own.target_motion
        assert bool(mc.feasible[i]) == bool(bound.feasible(
            tm.vx_cm_s / 100, tm.vy_cm_s / 100, math.radians(tm.rate_deg_s)))
    assert mc.feasible.tolist() == [True, True]
    assert s["passed_outside_bound"] == 0
    assert s["success_if_feasible"]["n"] == 2
    assert mc.summary()["impulse_bound_feasible"]["k"] == 2


def test_two_gain_sets_share_the_samples(scenario, mc):
    """Common random numbers: the second set's run of each sample is that sample (the
    first set again here, so the paired difference is exactly zero)."""
    tables = default_gain_tables(scenario)
    two = run_montecarlo(scenario, mc.samples,
                         [("a", tables), ("b", tables)], duration=DURATION,
                         max_batch=2)  # two chunks of two: the module's compiled shape
    np.testing.assert_array_equal(two.evaluations[0].J, two.evaluations[1].J)
    np.testing.assert_array_equal(two.evaluations[0].J, mc.evaluations[0].J)
    d = two.summary()["differences"][0]
    assert d["difference"] == 0 and d["only_first"] == d["only_second"] == 0


def test_command_writes_every_file(tmp_path, mc):
    out = tmp_path / "mc"
    assert cli_main(["montecarlo", "-n", "2", "--duration", str(DURATION), "--allow-short",
                     "--quiet",
                     "--worst", "1", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_samples"] == 2 and summary["seed"] == 16
    assert summary["spec"]["seed"] == 16 and summary["device"]["backend"] == "cpu"
    rows = (out / "samples.csv").read_text().splitlines()
    header = rows[0].split(",")
    assert len(rows) == 3 and "target.mass" in header and "J" in header
    assert "noise.endpoint_rate_std_deg_s" in header and "noise_seed" in header
    assert len(list((out / "worst" / "scenario").glob("rank1_sample*.toml"))) == 1
    for name in ("README.md", "spec.toml", "histograms.png", "success_vs_parameters.png"):
        assert (out / name).stat().st_size > 0, name
    # --allow-short: the hold is not judged, nor are the actuators (not limited here), so
    # a sample passes on the other requirements alone (as in grid, range and nominal),
    # and neither has a failure rate.
    stats = summary["gain_sets"]["scenario"]
    assert stats["not_judged"] == ["hold", "actuators"]
    assert "hold" not in stats["failure_rates"] and "actuators" not in stats["failure_rates"]
    table = [dict(zip(header, r.split(","))) for r in rows[1:]]
    assert all(row[f"{r}_met"] == "not judged" and row[f"{r}_margin"] == "nan"
               for row in table for r in ("hold", "actuators"))
    others = [r for r in REQUIREMENTS if r not in ("hold", "actuators")]
    assert {row["passed"] for row in table} <= {"true", "false"}
    expected = [all(row[f"{r}_met"] == "true" for r in others) for row in table]
    assert [row["passed"] == "true" for row in table] == expected
    assert stats["success"]["k"] == sum(expected)


def test_benchmark_cpu_scale(tmp_path, mc):
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "montecarlo_speed.py"
    spec = importlib.util.spec_from_file_location("montecarlo_speed", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    written = bench.main(["-n", "2", "--duration", str(DURATION), "--label", "test",
                          "--out", str(tmp_path)])
    out = json.loads(written.read_text())
    assert out["n_samples"] == 2 and out["device"] == jax.devices()[0].device_kind
    assert out["run_s"] > 0 and out["success"]["n"] == 2
