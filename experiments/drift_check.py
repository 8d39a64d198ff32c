"""Where the target's final velocity comes from: the contact impulse along its turning
face, integrated from a `diffcapture nominal` run's logged samples.

    diffcapture nominal --gains <set.toml> --set actuators.limits=true \\
        --set target_motion.vx_cm_s=-10 --set target_motion.rate_deg_s=2.5 --out RUN
    python experiments/drift_check.py RUN

The plates touch the target's face that looks towards the SMS; at t = 0 its outward
normal is -x, so a plate's push on the target is along +x. Frictionless contact can only
push along that face's normal, which turns with the target: at rotation theta the push
points along (cos theta, sin theta). If that is all that acts on the target, its velocity
change is

    dv = (1/m) * integral of (F_1 + F_2)(t) * (cos theta(t), sin theta(t)) dt,

F_k the plates' contact force magnitudes (the `contact_force_arm<k>` signals). The script
sums that on the logged samples (rectangle rule at the log interval) and compares it with
the velocity change from the run's own initial and final state. Agreement says the
sideways (y) velocity the target ends with is the face-normal push's own y component, not
friction or a contact on another face. Written: drift_check.json in the run's folder.
This assumes the head-on layout (target approaching along -x, the layout's direction 180).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def face_normal_impulse(trajectory: dict, mass: float) -> dict:
    """The velocity change (m/s) that the plates' pushes along the turning face normal
    give, and the one the run shows; the target is the last three coordinates."""
    ts = np.asarray(trajectory["signal_time"], float)
    force = (np.asarray(trajectory["contact_force_arm1"], float)
             + np.asarray(trajectory["contact_force_arm2"], float))
    theta = np.interp(ts, trajectory["time"], np.asarray(trajectory["qpos"])[:, -1])
    dt = float(np.mean(np.diff(ts)))
    predicted = np.array([np.sum(force * np.cos(theta)), np.sum(force * np.sin(theta))])
    predicted *= dt / mass
    v0 = np.asarray(trajectory["qvel_initial"], float)[-3:-1]
    v1 = np.asarray(trajectory["qvel_final"], float)[-3:-1]
    return {"predicted_dv_cm_s": (100 * predicted).tolist(),
            "actual_dv_cm_s": (100 * (v1 - v0)).tolist(),
            "final_velocity_cm_s": (100 * v1).tolist(),
            "largest_rotation_deg": float(np.degrees(np.max(np.abs(theta)))),
            "sample_interval_s": dt, "target_mass_kg": mass}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="a `diffcapture nominal` output folder")
    args = ap.parse_args(argv)
    run = Path(args.run)
    for name in ("trajectory.npz", "summary.json"):
        if not (run / name).exists():
            raise SystemExit(f"run: {run / name} is missing: give a `diffcapture nominal` "
                             "output folder")
    trajectory = dict(np.load(run / "trajectory.npz"))
    summary = json.loads((run / "summary.json").read_text())
    out = face_normal_impulse(trajectory, float(summary["scenario"]["target"]["mass"]))
    out["run"] = run.name
    (run / "drift_check.json").write_text(json.dumps(out, indent=1))
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
