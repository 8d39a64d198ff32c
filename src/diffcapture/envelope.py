"""The impulse bound of a capture by one-sided contact: which target initial states no
controller at all could bring within Section 4.1's final target motion.

The plates can only push on the target's face. Let P_k >= 0 be the normal impulse plate k
delivers over the manoeuvre, y_k the plate's offset along the face from the target's
centre of mass, d the distance from the centre of mass to the face, and mu the contact
friction. Then

- the normal impulses slow the approach: the target's final velocity along the face
  normal is v_n0 - sum P_k / m, so keeping it within the speed limit v_max needs
  sum P_k <= m (v_n0 + v_max), v_n0 being the approach speed (towards the arms);
- each plate's moment about the centre of mass is at most (|y_k| + h/2 + mu d) P_k (the
  normal force anywhere on the plate's face of height h, centred at y_k; the friction
  force, at most mu P_k, at lever arm d), so the angular impulse that takes spin out is
  at most (L + mu d) m (v_n0 + v_max) with L the largest |y_k| + h/2 on the side that
  opposes the spin.

Bringing the rate from |w0| to w_max needs an angular impulse I (|w0| - w_max). A target
state with I (|w0| - w_max) > (L + mu d) m (v_n0 + v_max) cannot be captured in the sense
of requirement 4 by any gains, any base controller, any time. That is a necessary
condition, not a sufficient one: it uses the geometry at t = 0 (the face turns under the
plates as the target spins, which changes L and d) and ignores the tangential velocity
that friction would also have to remove.

With the paper's target (2721 kg, 7895 kg m^2) and the default pose (plate centres 1.45 m
off the axis, their outer edges 1.50 m; no friction), the largest initial rate is 0.94,
1.68, 2.42, 3.17 and 3.91 deg/s at Table 3's five speeds, so 20 of its 30 cells are
feasible. This is the "lever arm" mechanism of docs/calibration.md, in numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import numpy as np

from diffcapture.conditions import ApplicabilityLayout, table3_layout, target_states
from diffcapture.mjcf import arm_plates
from diffcapture.physics import default_physics
from diffcapture.scenario import Scenario


@dataclass(frozen=True)
class ImpulseBound:
    """What the bound reads from a scenario, SI: the target's mass (kg) and inertia about
    its centre of mass (kg m^2); `lever_arms` (n_arms,) the plates' signed offsets along
    the face from the centre of mass at t = 0 (m, + on the +y side), of their centres;
    `plate_half_height` (m): contact may sit anywhere on a plate's face, so a plate's
    moment arm reaches its outer edge, |y_k| + half height; `face_distance` the
    centre of mass's distance from the contacted face (m); `friction` the Coulomb
    coefficient; the final-motion limits of requirement 4 (m/s, rad/s)."""

    mass: float
    inertia: float
    lever_arms: tuple[float, ...]
    plate_half_height: float
    face_distance: float
    friction: float
    max_speed: float
    max_rate: float

    @staticmethod
    def of(s: Scenario) -> "ImpulseBound":
        """The bound of the scenario's own target, pose and contact."""
        return ImpulseBound.of_physics(s, default_physics(s))

    @staticmethod
    def of_physics(s: Scenario, physics) -> "ImpulseBound":
        """The bound of one (unbatched, numpy) `physics.Physics` element: its target mass,
        inertia and centre of mass, its pose and its contact friction, on the scenario's
        geometry and requirements (the plates' offsets from the same forward kinematics
        as the model, `mjcf.arm_plates`)."""
        plate_y = arm_plates(s, np.asarray(physics.joint_angles, np.float64),
                             np.asarray(physics.mount_points, np.float64))["centre_y"]
        com_x, com_y = (float(v) for v in np.asarray(physics.target_com))
        return ImpulseBound(
            mass=float(physics.target_mass), inertia=float(physics.target_inertia),
            lever_arms=tuple(float(y) - com_y for y in plate_y),
            plate_half_height=s.plate.height / 2,
            face_distance=s.target.target_side / 2 + com_x,
            friction=float(physics.contact.friction),
            max_speed=s.requirements.max_target_speed_cm_s / 100,
            max_rate=math.radians(s.requirements.max_target_rate_deg_s))

    def moment_arm(self, spin_sign: float) -> float:
        """Largest moment per unit normal impulse against a spin of this sign (m): a plate
        at +y turns the target clockwise (negative z), one at -y counter-clockwise."""
        arms = np.asarray(self.lever_arms)
        opposing = arms[arms * spin_sign > 0]
        if not opposing.size:
            return self.friction * self.face_distance
        return (float(np.max(np.abs(opposing))) + self.plate_half_height
                + self.friction * self.face_distance)

    def feasible(self, vx, vy, rate) -> np.ndarray:
        """True where the impulse bound does not rule the target state out (SI arrays of
        one shape; vx < 0 approaches the arms). vy is carried along by friction only and
        does not enter this necessary condition."""
        vx, _, rate = np.broadcast_arrays(np.asarray(vx, np.float64),
                                          np.asarray(vy, np.float64),
                                          np.asarray(rate, np.float64))
        approach = -vx
        impulse = self.mass * np.maximum(approach + self.max_speed, 0.0)
        # A positive (counter-clockwise) spin is slowed by the plates at +y.
        moment = np.where(rate >= 0, self.moment_arm(1.0), self.moment_arm(-1.0)) * impulse
        needed = self.inertia * np.maximum(np.abs(rate) - self.max_rate, 0.0)
        return needed <= moment

    def rate_limit_deg_s(self, speed_cm_s, spin_sign: float = 1.0) -> np.ndarray:
        """The largest head-on initial rate (deg/s) the bound allows at each initial
        speed (cm/s): the boundary drawn on applicability maps."""
        impulse = self.mass * np.maximum(np.asarray(speed_cm_s, np.float64) / 100
                                         + self.max_speed, 0.0)
        return np.rad2deg(self.max_rate + self.moment_arm(spin_sign) * impulse
                          / self.inertia)


def layout_feasible(s: Scenario, layout: ApplicabilityLayout | None = None) -> np.ndarray:
    """(n_directions, n_speeds, n_rates) bool: the layout's states (default Table 3's)
    that the impulse bound allows."""
    layout = layout or table3_layout()
    state = target_states(*layout.states())
    return ImpulseBound.of(s).feasible(state.vx, state.vy, state.rate).reshape(layout.shape)


def batch_feasible(s: Scenario, physics, ics) -> np.ndarray:
    """(n,) bool for a batch of Physics elements (leading axis n, numpy) and their target
    initial states (TargetInitialState, (n,)): each element's own bound."""
    vx, vy, rate = (np.asarray(a, np.float64) for a in (ics.vx, ics.vy, ics.rate))
    out = np.empty(vx.shape[0], bool)
    for i in range(vx.shape[0]):
        element = jax.tree_util.tree_map(lambda a: np.asarray(a)[i], physics)
        out[i] = bool(ImpulseBound.of_physics(s, element).feasible(vx[i], vy[i], rate[i]))
    return out
