"""trajectory.npz of one capture: the logged samples with the t = 0 state in front, named
columns and units, and the check that recomputes the verdicts from that file alone.

The rollout logs a sample after every `log_every` steps (t = 0.1, 0.2, ... s), so the
state at t = 0 is added here from what the scenario fixes: Q = 0 (the deployed pose is
baked into the model), the target's initial velocity, the plates `initial_gap` from the
target with no contact force, and ctrl = 0, the command held before the controller's
first update (the rollout's initial ctrl; the first command, computed from this state, is
applied over the first step and is not logged). `ctrl` is what the actuators delivered
(after delay, saturation and lag), `command` what the controller asked for.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from diffcapture.evaluation import Evaluation, evaluate
from diffcapture.mjcf import ModelBundle
from diffcapture.rollout import RolloutResult
from diffcapture.scenario import Scenario
from diffcapture.signals import (LOAD_PREFIX, SIGNAL_UNITS, accumulators_from_samples,
                                 signal_names,
                                 initial_signals)

TRAJECTORY_FORMAT = 3  # 2: t = 0 sample, names, units; 3: logged qvel and command

_JOINT_UNITS = {int(mujoco.mjtJoint.mjJNT_SLIDE): "m", int(mujoco.mjtJoint.mjJNT_HINGE): "rad"}


def model_columns(bundle: ModelBundle) -> dict[str, list[str]]:
    """Names and units of the qpos / qvel and ctrl columns, from the model itself.

    Every joint of the model has one coordinate (slides and hinges), so qpos and qvel
    columns are the joints in order; ctrl columns are the actuators (base forces along
    the body axes, base torque, one torque per arm joint).
    """
    m = bundle.mj_model
    name = lambda kind, i: mujoco.mj_id2name(m, kind, i)  # noqa: E731
    joints = [name(mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(m.njnt)]
    units = [_JOINT_UNITS[int(m.jnt_type[j])] for j in range(m.njnt)]
    actuators, ctrl_units = [], []
    for a in range(m.nu):
        actuators.append(name(mujoco.mjtObj.mjOBJ_ACTUATOR, a))
        if int(m.actuator_trntype[a]) == int(mujoco.mjtTrn.mjTRN_JOINT):
            joint_type = int(m.jnt_type[m.actuator_trnid[a, 0]])
            ctrl_units.append("N m" if joint_type == int(mujoco.mjtJoint.mjJNT_HINGE) else "N")
        else:  # a site: force if the gear has a force part, else torque
            ctrl_units.append("N" if np.any(m.actuator_gear[a, :3]) else "N m")
    return {"qpos_names": joints, "qpos_units": units, "qvel_names": joints,
            "qvel_units": [f"{u}/s" for u in units], "ctrl_names": actuators,
            "ctrl_units": ctrl_units}


def initial_qvel(bundle: ModelBundle) -> np.ndarray:
    """qvel at t = 0: everything at rest but the target (scenario.target_motion)."""
    tm = bundle.scenario.target_motion
    qvel = np.zeros(bundle.nv)
    qvel[bundle.layout.target_dofs] = [tm.vx_cm_s / 100, tm.vy_cm_s / 100,
                                       np.radians(tm.rate_deg_s)]
    return qvel


def log_from_t0(result: RolloutResult, bundle: ModelBundle, i: int = 0) -> dict[str, Any]:
    """Batch element i's log with the t = 0 sample in front (see the module docstring):
    time (T+1,), signal_time (T+1,), qpos (T+1, nq), ctrl (T+1, nu), signals name -> (T+1,)."""
    log = result.log
    s = bundle.scenario
    dt = s.simulation.dt
    first = initial_signals(s)
    time = np.concatenate([[0.0], np.asarray(log["time"][i], np.float64)])
    qpos, ctrl = np.asarray(log["qpos"][i]), np.asarray(log["ctrl"][i])
    qvel, command = np.asarray(log["qvel"][i]), np.asarray(log["command"][i])
    signals = {name: np.concatenate([[first.get(name, 0.0)], log["signals"][i, :, k]])
               .astype(log["signals"].dtype) for k, name in enumerate(signal_names(s))}
    return {"time": time.astype(log["time"].dtype),
            # a logged signal is evaluated at the state before the step that ends at
            # `time`; the t = 0 sample is the state at 0 itself
            "signal_time": np.concatenate([[0.0], time[1:] - dt]),
            "qpos": np.concatenate([np.zeros_like(qpos[:1]), qpos]),
            "ctrl": np.concatenate([np.zeros_like(ctrl[:1]), ctrl]),
            "command": np.concatenate([np.zeros_like(command[:1]), command]),
            "qvel": np.concatenate([initial_qvel(bundle)[None].astype(qvel.dtype), qvel]),
            "signals": signals}


def write_trajectory(path: str | Path, result: RolloutResult, bundle: ModelBundle,
                     i: int = 0) -> None:
    """trajectory.npz: batch element i's log from t = 0.

    time (T+1,) s; qpos (T+1, nq), qvel (T+1, nv), ctrl (T+1, nu, delivered) and
    command (T+1, nu, asked for) with their column names and units (qpos_names,
    qpos_units, qvel_names, qvel_units, ctrl_names, ctrl_units); each SIGNAL by name
    (T+1,) with signal_names and signal_units, sampled at signal_time; qvel_initial and
    qvel_final (nv,) exact; dt, log_every, duration, the divergence
    flag and format. Row 0 is t = 0 (module docstring). Q is measured from the initial
    pose: base and target x, y in m from their t = 0 positions, angles in rad, each arm
    joint's angle from its deployed angle, each plate slide's displacement along its last
    link from the spring's rest length (negative: the spring compressed).
    """
    s = bundle.scenario
    log = log_from_t0(result, bundle, i)
    cols = model_columns(bundle)
    arrays = {"format": np.asarray(TRAJECTORY_FORMAT), "time": log["time"],
              "signal_time": log["signal_time"], "qpos": log["qpos"], "qvel": log["qvel"],
              "ctrl": log["ctrl"], "command": log["command"],
              "qvel_initial": initial_qvel(bundle),
              "qvel_final": np.asarray(result.final_qvel[i]),
              "dt": np.asarray(s.simulation.dt),
              "log_every": np.asarray(s.simulation.log_every),
              "duration": np.asarray(result.duration),
              "diverged": np.asarray(bool(result.diverged[i])),
              "signal_names": np.asarray(signal_names(s)),
              "signal_units": np.asarray([_unit(n) for n in signal_names(s)]),
              "time_unit": np.asarray("s")}
    arrays.update({k: np.asarray(v) for k, v in cols.items()})
    arrays.update(log["signals"])
    np.savez_compressed(path, **arrays)


def verdicts_from_trajectory(npz_path: str | Path, scenario: Scenario) -> Evaluation:
    """Recomputes the Section 4.1 verdicts (and Eq. 16 terms) from trajectory.npz alone.

    The accumulators are rebuilt from the logged samples after t = 0
    (`accumulators_from_samples`, with the t = 0 row as the initial values the peaks
    include) and scored by the same `evaluation.evaluate` as the rollout, so the only
    difference from summary.json is sampling:
    - contact_force and target_motion use the final values, which are the last logged
      sample when the duration is a whole number of log intervals: the same numbers;
    - distance and base_motion use peaks: a sampled peak is at most the true one, and
      short of it by at most the signal's change over one log interval (log_every * dt);
    - hold (and hold_from, contact-loss times) use instants known to one log interval:
      the sampled hold_from is earlier by less than log_every * dt, so the hold margin
      is larger by less than log_every * dt / hold_time;
    - the Eq. 16 means are rectangle sums over samples (a few per cent in a short run).
    A verdict can therefore differ only where its margin is within those bounds of 0.
    """
    with np.load(npz_path) as z:
        names = signal_names(scenario)
        signals = np.stack([z[name] for name in names], axis=-1)
        sample_dt = float(z["log_every"]) * float(z["dt"])
        initial = {name: float(signals[0, k]) for k, name in enumerate(names)
                   if name in initial_signals(scenario)}
        acc = accumulators_from_samples(signals[1:], z["signal_time"][1:], sample_dt,
                                        scenario, initial)
        qpos = z["qpos"]
        result = RolloutResult(accumulators=acc, diverged=np.asarray([bool(z["diverged"])]),
                               diverged_at=np.asarray([-1.0]), final_qpos=qpos[-1:],
                               final_qvel=z["qvel_final"][None],
                               duration=float(z["duration"]))
    return evaluate(result, scenario)


def _unit(signal: str) -> str:
    """A signal's unit; an actuator load (|command| / limit) has none."""
    return "1" if signal.startswith(LOAD_PREFIX) else SIGNAL_UNITS[signal]
