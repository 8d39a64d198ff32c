"""`diffcapture nominal`: gains files, the outputs of one short run, and the verdicts
recomputed from trajectory.npz. One 2 s run (40 logged samples) is shared by the module."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import json  # noqa: E402
import math  # noqa: E402

import matplotlib.image as mpimg  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from PIL import Image  # noqa: E402

from diffcapture import cli, gains_io, signals  # noqa: E402
from diffcapture.reports import nominal as nominal_files  # noqa: E402
from diffcapture.control import make_gains  # noqa: E402
from diffcapture.cost import COST_TERMS  # noqa: E402
from diffcapture.plots.style import ANIMATION_FILE, FIGURE_NAMES, figure_file  # noqa: E402
from diffcapture.requirements import MARGIN_DEFINITIONS, REQUIREMENTS  # noqa: E402
from diffcapture.signals import SIGNAL_INDEX, SIGNALS  # noqa: E402
from diffcapture.errors import ScenarioError  # noqa: E402
from diffcapture.scenario_io import scenario_to_dict  # noqa: E402

DURATION = 2.0
LOG_EVERY = 25  # steps: 40 samples over 2 s at the default dt = 2 ms


# ---------------------------------------------------------------------------------------
# Gains files and overrides (no rollout)


def _write(tmp_path, text):
    path = tmp_path / "gains.toml"
    path.write_text(text)
    return path


def test_gains_file_with_per_arm_values_and_defaults(tmp_path, scenario):
    path = _write(tmp_path, "[impedance]\nm_T = 20\nc_T = [400.0, 600.0]\n"
                            "[base_pd]\nkp_T = 2.0\n")
    gains = gains_io.load_gains(path, scenario)
    expected = make_gains(scenario, impedance={"m_T": 20.0, "c_T": [400.0, 600.0]},
                          base_pd={"kp_T": 2.0})
    for part in ("impedance", "base_pd"):
        for f, v in vars(getattr(expected, part)).items():
            np.testing.assert_array_equal(np.asarray(getattr(getattr(gains, part), f)),
                                          np.asarray(v), err_msg=f"{part}.{f}")


def test_gains_toml_round_trip(tmp_path, scenario):
    tables = gains_io.default_gain_tables(scenario)
    tables["impedance"]["k_R"] = [5.0, 7.5]
    path = _write(tmp_path, gains_io.gains_toml_text(tables, "a comment\non two lines"))
    assert gains_io.read_gain_tables(path, scenario) == tables


@pytest.mark.parametrize("text, field, allowed", [
    ("[impedance]\nc_T = -1.0\n", "impedance.c_T", ">= 0"),
    ("[impedance]\nm_T = 0.0\n", "impedance.m_T", "> 0"),
    ("[impedance]\nk_T = nan\n", "impedance.k_T", "finite"),
    ("[impedance]\nm_R = inf\n", "impedance.m_R", "finite"),
    ("[impedance]\nc_R = [1.0, -2.0]\n", "impedance.c_R", ">= 0"),
    ("[impedance]\nc_R = [1.0, 2.0, 3.0]\n", "impedance.c_R", "list of 2"),
    ("[impedance]\n[base_pd]\nkd_T = -0.5\n", "base_pd.kd_T", ">= 0"),
    ("[impedance]\n[base_pd]\nkd_T = [1.0, 2.0]\n", "base_pd.kd_T", "a finite number"),
    ("[impedance]\nm_T = true\n", "impedance.m_T", "a finite number"),
])
def test_gains_file_refuses_out_of_range_values_by_name(tmp_path, scenario, text, field,
                                                        allowed):
    with pytest.raises(ScenarioError, match="out of range") as err:
        gains_io.load_gains(_write(tmp_path, text), scenario)
    assert field in str(err.value) and allowed in str(err.value)


@pytest.mark.parametrize("text, message", [
    ("[impedance]\nm_t = 1.0\n", "unknown key impedance.m_t"),
    ("[impedance]\n[impedence]\n", "unknown table [impedence]"),
    ("[base_pd]\nkp_T = 1.0\n", "needs an [impedance] table"),
    ("[impedance\n", "not valid TOML"),
])
def test_gains_file_refuses_malformed_files(tmp_path, scenario, text, message):
    with pytest.raises(ScenarioError, match=message.replace("[", r"\[").replace("]", r"\]")):
        gains_io.load_gains(_write(tmp_path, text), scenario)


def test_gain_overrides_find_their_table():
    assert gains_io.parse_gain_override("m_T=20") == {"impedance": {"m_T": 20}}
    assert gains_io.parse_gain_override("kp_R = 0.5") == {"base_pd": {"kp_R": 0.5}}
    assert gains_io.parse_gain_override("impedance.c_T=[1, 2]") == {
        "impedance": {"c_T": [1, 2]}}
    for bad in ("x_T=1", "m_T", "m_T=abc"):
        with pytest.raises(ScenarioError):
            gains_io.parse_gain_override(bad)


def test_cli_refuses_a_bad_gain_before_simulating(tmp_path, capsys):
    out = tmp_path / "never"
    assert cli.main(["nominal", "--out", str(out), "--gain", "c_T=-3"]) == 2
    assert "impedance.c_T" in capsys.readouterr().err
    assert not out.exists()


# ---------------------------------------------------------------------------------------
# Accumulators from samples, on hand-made signals


def test_accumulators_from_samples_known_answers(scenario):
    """Force above 1 N until 1.0 s then 0; speed falling; one sample every 0.1 s."""
    t = 0.1 * np.arange(1, 21)
    sig = np.zeros((20, len(signals.signal_names(scenario))))
    sig[:, SIGNAL_INDEX["contact_force_arm1"]] = np.where(t <= 1.0 + 1e-9, 5.0, 0.0)
    sig[:, SIGNAL_INDEX["target_speed"]] = 0.01 / t
    acc = signals.accumulators_from_samples(sig, t, 0.1, scenario,
                                            {"gap_arm1": 0.002, "target_speed": 0.05})
    k_f, k_v = SIGNAL_INDEX["contact_force_arm1"], SIGNAL_INDEX["target_speed"]
    assert acc["peak"].shape == (1, len(signals.signal_names(scenario)))
    assert acc["last_exceed"][0, k_f] == pytest.approx(1.0)
    assert acc["last_exceed"][0, k_v] == pytest.approx(1.9)  # 0.01 / t > 0.005 m/s
    assert acc["last_exceed"][0, SIGNAL_INDEX["contact_force_arm2"]] == -1.0
    assert acc["first_contact"][0, 0] == pytest.approx(0.1)
    assert acc["last_contact"][0, 0] == pytest.approx(1.0)
    assert acc["first_contact"][0, 1] == -1.0 and acc["last_contact"][0, 1] == -1.0
    assert acc["integral"][0, k_f] == pytest.approx(10 * 5.0 * 0.1)
    assert acc["peak"][0, k_v] == pytest.approx(0.1)  # the sample beats the initial value
    assert acc["peak"][0, SIGNAL_INDEX["gap_arm1"]] == pytest.approx(0.002)  # t = 0 wins
    assert acc["final"][0, k_v] == pytest.approx(0.01 / 2.0)


# ---------------------------------------------------------------------------------------
# One short nominal run, shared


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("nominal")
    import contextlib
    import io

    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        rc = cli.main(["nominal", "--out", str(out), "--duration", str(DURATION), "--allow-short",
                       "--set", f"simulation.log_every={LOG_EVERY}"])
    assert rc == 0
    summary = json.loads((out / nominal_files.SUMMARY_FILE).read_text())
    return out, summary, stdout.getvalue()


def test_run_writes_every_file(run):
    out, _, _ = run
    names = [figure_file(5 + i, name) for i, name in enumerate(FIGURE_NAMES)]
    names += [ANIMATION_FILE, nominal_files.SUMMARY_FILE, nominal_files.TRAJECTORY_FILE,
              nominal_files.GAINS_FILE, nominal_files.VERDICT_FILE]
    for name in names:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name


def test_verdict_file_is_the_table_printed(run):
    """verdict.txt holds the table the job printed on stdout, line for line."""
    out, summary, stdout = run
    table = (out / nominal_files.VERDICT_FILE).read_text().splitlines()
    printed = stdout.splitlines()
    start = printed.index(table[0])
    assert printed[start:start + len(table)] == table
    assert table[-1] == f"Eq. 15 cost J = {summary['cost']['J']:.5g}"


@pytest.mark.parametrize("number, name", [(5 + i, n) for i, n in enumerate(FIGURE_NAMES)])
def test_figures_are_real_images(run, number, name):
    image = mpimg.imread(run[0] / figure_file(number, name))
    assert image.ndim == 3 and image.shape[0] > 300 and image.shape[1] > 500
    colours = np.unique(image.reshape(-1, image.shape[-1]), axis=0)
    assert len(colours) > 10  # lines, labels and fills, not a blank canvas


def test_animation_has_moving_frames(run):
    with Image.open(run[0] / ANIMATION_FILE) as im:
        assert im.n_frames >= 10
        first = np.asarray(im.convert("RGB"))
        im.seek(im.n_frames - 1)
        assert np.any(first != np.asarray(im.convert("RGB")))


def test_summary_records_verdicts_costs_scenario_and_run(run, scenario):
    _, summary, stdout = run
    assert set(summary["requirements"]) == set(REQUIREMENTS)
    for name, req in summary["requirements"].items():
        if name == "actuators":  # limits off by default: requirement 6 is not judged
            assert req["margin"] is None and req["value"] == "not judged"
            assert req["met"] is None
            line = next(t for t in stdout.splitlines() if t.startswith("actuators"))
            assert line.split()[-3:] == ["-", "not", "judged"]  # no margin printed
            continue
        assert name in stdout and math.isfinite(req["margin"])
        if name == "hold":  # DURATION is shorter than the hold time (--allow-short)
            assert req["met"] is None and "not judged" in stdout
            continue
        assert isinstance(req["met"], bool)
        assert req["met"] == (req["margin"] >= 0)
    assert summary["passed"] == all(r["met"] for r in summary["requirements"].values()
                                    if r["met"] is not None)
    assert set(summary["cost"]["terms"]) == set(COST_TERMS)
    weights = np.asarray(scenario.cost.relevance) / np.asarray(scenario.cost.reference_scales)
    terms = np.array([summary["cost"]["terms"][t] for t in COST_TERMS])
    assert summary["cost"]["J"] == pytest.approx(float(weights @ terms), rel=1e-9)
    assert f"J = {summary['cost']['J']:.5g}" in stdout
    assert len(summary["contact_lost_at_s"]) == scenario.arms.n_arms
    assert summary["diverged"] is False and summary["duration_s"] == DURATION
    assert summary["device"]["platform"] == "cpu"
    assert summary["steps"] == round(DURATION / scenario.simulation.dt)
    assert summary["gains"] == gains_io.default_gain_tables(scenario)
    expected = scenario_to_dict(scenario)
    expected["simulation"].update(duration=DURATION, log_every=LOG_EVERY)
    assert summary["scenario"] == json.loads(json.dumps(expected))
    assert summary["wall_time_s"]["total_s"] > summary["wall_time_s"]["simulate_s"] > 0


def test_trajectory_holds_every_signal_sampled_to_the_end(run, scenario, bundle):
    z = np.load(run[0] / nominal_files.TRAJECTORY_FILE)
    n = round(DURATION / (LOG_EVERY * scenario.simulation.dt)) + 1  # and the t = 0 row
    for name in SIGNALS:
        assert z[name].shape == (n,), name
    np.testing.assert_allclose(z["time"], LOG_EVERY * scenario.simulation.dt
                               * np.arange(n), rtol=0, atol=1e-9)
    assert z["qpos"].shape == (n, bundle.mj_model.nq)
    assert z["ctrl"].shape == (n, bundle.mj_model.nu)
    assert z["signal_time"][0] == 0.0
    # One float64 subtraction of instants below 1 s: at most 1.1e-16 s of rounding, and
    # the logged instants are themselves step * dt (one rounding each); 1e-12 bounds both.
    np.testing.assert_allclose(z["signal_time"][1:], z["time"][1:] - scenario.simulation.dt,
                               atol=1e-12)
    # Signals are taken one step before the logged Q: the base displacement from qpos
    # agrees to within one step of base motion (< 5 cm/s * 2 ms).
    bx, by, _ = bundle.layout.base_dofs
    disp = np.hypot(z["qpos"][:, bx], z["qpos"][:, by])
    np.testing.assert_allclose(z["base_displacement"], disp, rtol=0, atol=1e-4)


def test_trajectory_names_its_columns_and_starts_at_t0(run, scenario, bundle):
    z = np.load(run[0] / nominal_files.TRAJECTORY_FILE)
    m = bundle.mj_model
    assert list(z["qpos_names"]) == [m.joint(j).name for j in range(m.njnt)]
    assert list(z["ctrl_names"]) == [m.actuator(a).name for a in range(m.nu)]
    lay = bundle.layout
    units = list(z["qpos_units"])
    assert [units[i] for i in lay.base_dofs] == ["m", "m", "rad"]
    assert all(units[i] == "m" for i in lay.plate_dofs)
    ctrl_units = list(z["ctrl_units"])
    assert [ctrl_units[a] for a in lay.base_actuators] == ["N", "N", "N m"]
    assert all(ctrl_units[a] == "N m" for a in lay.joint_actuators.ravel())
    assert list(z["signal_names"]) == list(signals.signal_names(scenario))
    assert dict(zip(z["signal_names"], z["signal_units"]))["target_speed"] == "m/s"
    # Row 0 is the initial state the scenario fixes: Q = 0, zero command, the target's
    # initial speed and rate, the plates initial_gap away with no force (exact values).
    assert z["time"][0] == 0.0 and not z["qpos"][0].any() and not z["ctrl"][0].any()
    tm = scenario.target_motion
    assert z["target_speed"][0] == pytest.approx(abs(tm.vx_cm_s) / 100, rel=1e-6)  # float32
    assert z["target_rate"][0] == pytest.approx(math.radians(tm.rate_deg_s), rel=1e-6)
    assert z["contact_force_arm1"][0] == 0.0
    assert z["gap_arm1"][0] == pytest.approx(scenario.target.initial_gap, rel=1e-6)
    q0 = z["qvel_initial"]
    assert list(q0[lay.target_dofs]) == pytest.approx(
        [tm.vx_cm_s / 100, tm.vy_cm_s / 100, math.radians(tm.rate_deg_s)], rel=1e-12)
    assert z["qvel_final"].shape == (bundle.nv,) and np.isfinite(z["qvel_final"]).all()


def test_summary_and_readme_explain_themselves(run, scenario):
    out, summary, _ = run
    for name, req in summary["requirements"].items():
        assert req["margin_definition"] == MARGIN_DEFINITIONS[name]
    forces = summary["requirements"]["contact_force"]["measured"]["final_contact_force_N"]
    assert set(forces) == {"arm1", "arm2"}
    assert "arm 1" in summary["requirements"]["contact_force"]["value"]
    assert set(summary["contact_lost_at_s"]) == {"arm1", "arm2"}
    coeff = summary["cost"]["coefficients"]
    assert list(coeff) == list(COST_TERMS)
    for j, t in enumerate(COST_TERMS):
        c = coeff[t]
        assert c["reference_scale"] == scenario.cost.reference_scales[j]
        assert c["P_i2"] == scenario.cost.relevance[j] and c["unit"]
        assert c["weighted"] == pytest.approx(c["P_i"] * c["value"], rel=1e-12)
    # J is the sum of the weighted terms (float64 sums of 7 terms: rounding ~1e-15).
    assert sum(c["weighted"] for c in coeff.values()) == pytest.approx(summary["cost"]["J"],
                                                                      rel=1e-9)
    readme = (out / "README.md").read_text()
    for path in out.iterdir():
        if path.name != "README.md":
            assert f"`{path.name}`" in readme, path.name
    assert (out / "actuators.png").exists() and (out / "plate_springs.png").exists()


def test_verdicts_recomputed_from_trajectory_agree_with_summary(run, scenario):
    out, summary, _ = run
    s = nominal_scenario(scenario)
    ev = nominal_files.verdicts_from_trajectory(out / nominal_files.TRAJECTORY_FILE, s)
    z = np.load(out / nominal_files.TRAJECTORY_FILE)
    r = s.requirements
    interval = LOG_EVERY * s.simulation.dt
    for name in REQUIREMENTS:
        met = summary["requirements"][name]["met"]
        if met is None:  # not judged: DURATION is shorter than the hold time
            continue
        assert bool(ev.met[name][0]) == met, name
    margin = {k: float(ev.margins[k][0]) for k in REQUIREMENTS}
    ref = {k: summary["requirements"][k]["margin"] for k in REQUIREMENTS}
    # Final values: the last sample is the last step, so the same numbers.
    for name in ("contact_force", "target_motion"):
        assert margin[name] == pytest.approx(ref[name], abs=1e-9), name
    # Peaks: a sampled peak is short of the true one by at most a step of the signal
    # between samples, so the sampled margin is larger by at most that over the threshold.
    # (The t = 0 gap is the scenario's initial_gap, exact to the model's 10-digit MJCF.)
    gap_step = max(np.abs(np.diff(z[f"gap_arm{k + 1}"])).max() for k in range(2))
    assert -1e-6 <= margin["distance"] - ref["distance"] <= gap_step / r.distance_tolerance
    base_step = max(np.abs(np.diff(z["base_displacement"])).max() / r.max_base_displacement,
                    np.abs(np.diff(z["base_attitude"])).max()
                    / math.radians(r.max_base_attitude_deg))
    # 1e-12: both margins are (threshold - peak) / threshold of float64 numbers below
    # 1 in size, a few roundings of 1.1e-16 each; 1e-12 bounds that with a wide margin.
    assert -1e-12 <= margin["base_motion"] - ref["base_motion"] <= base_step + 1e-12
    # Instants known to one log interval.
    assert 0 <= margin["hold"] - ref["hold"] <= interval / r.hold_time + 1e-9
    lost = [summary["contact_lost_at_s"][f"arm{k + 1}"] for k in range(2)]
    assert np.array_equal(np.isnan(ev.contact_lost_at[0]), np.isnan(np.array(lost, float)))


def nominal_scenario(scenario):
    """The scenario of the shared run (its duration and log interval)."""
    from dataclasses import replace

    return scenario.replace(simulation=replace(scenario.simulation, duration=DURATION,
                                               log_every=LOG_EVERY))
