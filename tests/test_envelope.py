"""The impulse bound of one-sided capture (diffcapture.envelope): its geometry against C
MuJoCo's placement of the plates, its algebra on hand-computed cases, and the impulse
that a real rollout's contacts deliver against the moment arm it assumes."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import jax
import mujoco
import numpy as np
import pytest

from diffcapture.conditions import TargetInitialState, table3_layout
from diffcapture.control import make_gains
from diffcapture.envelope import ImpulseBound, batch_feasible, layout_feasible
from diffcapture.physics import (default_physics, replace_physics, scenario_with_physics,
                                stack_physics)
from diffcapture.scenario import Scenario


def test_lever_arms_match_the_compiled_model(scenario, bundle):
    """The plates' offsets from the target's centre of mass equal C MuJoCo's placement at
    t = 0 (forward kinematics of the same numbers: rounding only, 1e-12 m)."""
    m = bundle.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    target_com_y = d.xipos[bundle.layout.target_body, 1]
    plates = [d.xpos[int(b), 1] - target_com_y for b in bundle.layout.plate_bodies]
    bound = ImpulseBound.of(scenario)
    np.testing.assert_allclose(bound.lever_arms, plates, atol=1e-12)
    tb = bundle.layout.target_body
    geom = int(np.flatnonzero(m.geom_bodyid == tb)[0])
    face_x = d.geom_xpos[geom, 0] - m.geom_size[geom, 0]  # the target box's -x face
    assert bound.face_distance == pytest.approx(d.xipos[tb, 0] - face_x, abs=1e-12)


def test_bound_by_hand():
    """A symmetric pose: feasible exactly up to I (w0 - w_max) = (L + mu d) m (v0 + v_max),
    for either spin sign, and friction adds mu d to the moment arm."""
    b = ImpulseBound(mass=100.0, inertia=50.0, lever_arms=(0.9, -0.9), plate_half_height=0.1,
                     face_distance=2.0, friction=0.0, max_speed=0.01, max_rate=0.001)
    v0 = 0.04  # approach speed, m/s
    limit = b.max_rate + 1.0 * b.mass * (v0 + b.max_speed) / b.inertia  # 0.101 rad/s
    assert b.feasible(-v0, 0.0, limit * (1 - 1e-9))
    assert not b.feasible(-v0, 0.0, limit * (1 + 1e-9))
    assert b.feasible(-v0, 0.0, -limit * (1 - 1e-9))
    assert not b.feasible(-v0, 0.0, -limit * (1 + 1e-9))
    assert math.degrees(limit) == pytest.approx(float(b.rate_limit_deg_s(v0 * 100)), rel=1e-12)
    rough = dataclasses.replace(b, friction=0.25)
    assert rough.moment_arm(1.0) == pytest.approx(1.0 + 0.25 * 2.0)
    assert rough.feasible(-v0, 0.0, limit * 1.4)
    # A receding target gets no impulse: only a spin already within w_max is feasible.
    assert b.feasible(0.02, 0.0, 0.0009) and not b.feasible(0.02, 0.0, 0.0011)


def test_one_sided_pose_stops_only_one_spin_sign():
    """With both plates on the +y side nothing can slow a negative spin."""
    b = ImpulseBound(mass=100.0, inertia=50.0, lever_arms=(1.0, 0.5), plate_half_height=0.0,
                     face_distance=2.0, friction=0.0, max_speed=0.01, max_rate=0.001)
    assert b.feasible(-0.04, 0.0, 0.05)
    assert not b.feasible(-0.04, 0.0, -0.05)


def test_table3_cells_of_the_default_scenario():
    """Default pose, no friction: the rows' rate limits are 0.94, 1.68, 2.42, 3.17 and
    3.91 deg/s, so 1 + 3 + 4 + 6 + 6 = 20 of the 30 cells are feasible; a lever arm made
    longer or a rougher plate only adds cells."""
    s = Scenario()
    feasible = layout_feasible(s, table3_layout())
    assert feasible.shape == (1, 5, 6)
    assert feasible.sum(axis=-1).tolist() == [[1, 3, 4, 6, 6]]
    rough = s.replace(contact=dataclasses.replace(s.contact, friction=0.2))
    assert layout_feasible(rough).sum() > 20
    assert np.all(layout_feasible(rough) >= feasible)


def test_contact_impulses_respect_the_moment_arm(bundle, simulate_short, scenario):
    """Through the impact of a fast-spinning target (5 cm/s, 3 deg/s), the target's change
    of angular momentum is at most the normal impulse times the bound's moment arm
    (widened by how far the face turns over the horizon); the normal impulse is > 0.
    The rollout reaches the arm: the contact sits at the plate's outer edge here."""
    ic = TargetInitialState.from_speed_rate(5.0, 3.0, dtype=np.float64)
    _, state = simulate_short(make_gains(scenario), ic)
    v = np.asarray(state.qvel)[np.asarray(bundle.layout.target_dofs)]
    m, inertia = scenario.target.mass, scenario.target.inertia
    normal_impulse = m * (v[0] - float(ic.vx))
    spin_impulse = inertia * (v[2] - float(ic.rate))
    assert normal_impulse > 1.0  # the impact happened (about 35 N for tenths of a second)
    bound = ImpulseBound.of(scenario)
    turn = abs(float(ic.rate)) * 0.3 * scenario.target.target_side  # face travel, m
    arm = max(bound.moment_arm(1.0), bound.moment_arm(-1.0))
    assert abs(spin_impulse) <= (arm + turn) * normal_impulse
    # The edge of the plate is reached (so the half height belongs in the bound).
    assert abs(spin_impulse) > (arm - scenario.plate.height / 2) * normal_impulse


def test_batch_bound_follows_each_elements_physics(scenario):
    """A physics batch: element 0 the scenario's own, element 1 a heavier-spinning target
    (inertia x 1.3) with friction 0.1, each at one state inside and one outside its own
    bound (at 5 cm/s the heavy target's limit is 1.48 deg/s with the friction, 1.30
    without, so 1.4 deg/s needs it). Each element's verdict equals the bound of the
    scenario it stands for."""
    base = default_physics(scenario)
    heavy = replace_physics(base, target_inertia=np.asarray(1.3 * scenario.target.inertia),
                            contact_friction=np.asarray(0.1))
    physics = stack_physics([base, base, heavy, heavy])
    ics = TargetInitialState.from_speed_rate(np.array([5.0, 2.5, 5.0, 2.5]),
                                             np.array([1.0, 3.0, 1.4, 1.0]),
                                             dtype=np.float64)
    got = batch_feasible(scenario, physics, ics)
    for i in range(4):
        element = jax.tree_util.tree_map(lambda a: np.asarray(a)[i], physics)
        ref = ImpulseBound.of(scenario_with_physics(scenario, element))
        assert got[i] == ref.feasible(float(ics.vx[i]), 0.0, float(ics.rate[i]))
    assert got.tolist() == [True, False, True, False]


def test_drift_check_integrates_the_push_along_the_turning_face():
    """experiments/drift_check.py on a constructed log: a constant push F for T seconds
    while the target's face has turned by a constant theta gives dv = F T (cos, sin) / m;
    the rectangle rule is exact for constant signals, so the match is to rounding."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "experiments"))
    import drift_check

    n, dt, force, theta, mass = 101, 0.1, 3.0, math.radians(7.0), 2721.0
    ts = np.arange(n) * dt
    qpos = np.zeros((n, 14))
    qpos[:, -1] = theta
    qvel0, qvel1 = np.zeros(14), np.zeros(14)
    qvel1[-3:-1] = force * n * dt * np.array([math.cos(theta), math.sin(theta)]) / mass
    log = {"signal_time": ts, "time": ts, "qpos": qpos, "qvel_initial": qvel0,
           "qvel_final": qvel1, "contact_force_arm1": np.full(n, force / 2),
           "contact_force_arm2": np.full(n, force / 2)}
    out = drift_check.face_normal_impulse(log, mass)
    np.testing.assert_allclose(out["predicted_dv_cm_s"], out["actual_dv_cm_s"],
                               rtol=1e-12)
    assert out["predicted_dv_cm_s"][1] > 0 and abs(out["largest_rotation_deg"] - 7) < 1e-12


def test_drift_sensitivity_steps_each_gain_once_and_differences_centrally(tmp_path):
    """experiments/drift_sensitivity.py: row 1 + 2j and 2 + 2j differ from the set by +-h
    in gain j alone; a tiny run of the script reports, for every gain of the per-arm+pd
    space, the central difference of its own up and down rollouts."""
    import json
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "experiments"))
    import drift_sensitivity

    flat = np.log(np.array([2.0, 30.0, 0.5]))
    cand = drift_sensitivity.stepped_sets(flat, 0.1)
    assert cand.shape == (7, 3)
    np.testing.assert_array_equal(cand[0], flat)
    for j in range(3):
        for row, sign in ((1 + 2 * j, 1.0), (2 + 2 * j, -1.0)):
            delta = cand[row] - flat
            assert np.count_nonzero(delta) == 1
            assert abs(delta[j] - sign * 0.1) <= 8 * np.finfo(float).eps * 4

    gains = tmp_path / "set.toml"
    gains.write_text("[impedance]\nm_T = [40.0, 60.0]\n")
    out = tmp_path / "sens.json"
    result = drift_sensitivity.main([str(gains), "--speed", "10", "--rate", "2",
                                     "--duration", "0.02", "--step", "0.2",
                                     "--out", str(out)])
    saved = json.loads(out.read_text())
    assert saved["device"] == result["device"] and saved["rollouts"] == 33
    rows = saved["gains_by_effect_on_drift"]
    assert len({r["gain"] for r in rows}) == 16
    by_name = {r["gain"]: r for r in rows}
    assert by_name["m_T_arm1"]["value"] == pytest.approx(40.0, rel=1e-12)
    assert by_name["m_T_arm2"]["value"] == pytest.approx(60.0, rel=1e-12)
    for r in rows:
        expected = (r["up"]["vy_end_cm_s"] - r["down"]["vy_end_cm_s"]) / 0.4
        assert r["dvy_dlog_cm_s"] == pytest.approx(expected, rel=1e-12, abs=1e-15)
    with pytest.raises(SystemExit):
        drift_sensitivity.main([str(gains), "--speed", "10", "--rate", "2", "--step", "0"])
