"""What is simulated: the paper's space manipulator, its target, and every open choice.

Everything the paper fixes (Table 1, Section 2.1, Section 4) is a default below with the
paper as its source. Everything the paper leaves open is a named default whose docstring
says why it has that value; all of it can be changed from a TOML file without touching
code (`load_scenario`). Values are SI and radians internally; fields that a person types
in other units say so in their name (`_deg`, `_cm_s`, `_deg_s`).

These dataclasses are static configuration: changing one changes the compiled model.
What varies per batch element (gains, target initial state) lives in `control.Gains` and
`rollout.TargetInitialState`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any


from diffcapture.errors import InvalidGainError, NegativeGainError, ScenarioError


@dataclass(frozen=True)
class Link:
    """One arm link (Table 1). The joint sits at the link's left end.

    `com_from_joint` is open in the paper. Left at None, it is the distance implied by
    Table 1 for a link whose own inertia about its centre of mass is that of a uniform
    slender rod, m L^2 / 12: J_J = m L^2 / 12 + m d^2 gives d = 0.496 m for links 1-2 and
    0.499 m for link 3, close to mid-length, as a tube with a heavier joint end would be.
    """

    mass: float
    length: float
    inertia_about_joint: float
    com_from_joint: float | None = None

    @property
    def com_distance(self) -> float:
        """Joint-to-centre-of-mass distance along the link (m)."""
        if self.com_from_joint is not None:
            return self.com_from_joint
        rod = self.mass * self.length**2 / 12.0
        return math.sqrt(max(self.inertia_about_joint - rod, 0.0) / self.mass)

    @property
    def inertia_about_com(self) -> float:
        """Parallel-axis theorem: J_com = J_J - m d^2 (kg m^2)."""
        return self.inertia_about_joint - self.mass * self.com_distance**2


TABLE1_LINKS = (
    Link(mass=20.00, length=1.10, inertia_about_joint=6.93),
    Link(mass=20.00, length=1.10, inertia_about_joint=6.93),
    Link(mass=19.27, length=1.05, inertia_about_joint=6.56),
)


@dataclass(frozen=True)
class Arms:
    """Both arms: the same links (Table 1), each mounted on the base and deployed.

    Open in the paper, chosen here:
    - `mount_points` (base frame, m): the centres of the upper and lower halves of the
      base's +x face, so the arms are symmetric about the x axis on which both centres of
      mass lie (Section 4) and reach towards the target.
    - `joint_angles_deg` (relative angles, first joint from the base x axis): +-(60, -60,
      0) deg, an elbow shape that leaves each last link pointing along +x, normal to the
      target face it meets, with the plates 1.45 m either side of the x axis, inside the
      4.17 m target face. Arm 1 is the upper arm (+y).
    """

    links: tuple[Link, ...] = TABLE1_LINKS
    mount_points: tuple[tuple[float, float], ...] = ((0.5, 0.5), (0.5, -0.5))
    joint_angles_deg: tuple[tuple[float, ...], ...] = ((60.0, -60.0, 0.0), (-60.0, 60.0, 0.0))

    @property
    def n_links(self) -> int:
        return len(self.links)

    @property
    def n_arms(self) -> int:
        return len(self.mount_points)


@dataclass(frozen=True)
class Base:
    """The SMS base (Section 2.1): a 1 m cube of 500 kg, 83.33 kg m^2 about z."""

    size: float = 1.0
    mass: float = 500.0
    inertia: float = 83.33


@dataclass(frozen=True)
class Plate:
    """The end-effector contact plate (Section 2.1): 0.1 m high, 0.35 kg, 2.95e-4 kg m^2.

    `thickness` is open. Left at None it is the one a uniform rectangle needs to have the
    paper's mass and inertia, sqrt(12 I / m - h^2) = 1.07 cm.
    """

    height: float = 0.1
    mass: float = 0.35
    inertia: float = 2.95e-4
    thickness: float | None = None

    @property
    def plate_thickness(self) -> float:
        if self.thickness is not None:
            return self.thickness
        return math.sqrt(max(12.0 * self.inertia / self.mass - self.height**2, 0.0))


@dataclass(frozen=True)
class Spring:
    """The real end-effector spring-damper (Fig. 3, Section 2.1)."""

    rest_length: float = 0.2
    stiffness: float = 3.0e4
    damping: float = 200.0


@dataclass(frozen=True)
class Target:
    """The target satellite (Section 2.1): 2721 kg, 7895 kg m^2 about z.

    Open in the paper, chosen here:
    - `side`: a square section (a cube seen from above). None means the side a uniform
      square of the paper's mass and inertia has, sqrt(6 I / m) = 4.17 m.
    - `initial_gap`: 2 mm between each plate and the target face at t = 0, "end-effectors
      very close to the target" (Section 4), so contact starts within the first 0.1 s.
    - `com_offset` (target frame, m): where the centre of mass sits relative to the
      square's geometric centre. (0, 0): the paper gives no offset and places both
      centres of mass on the x axis (Section 4); a non-cooperative target's centre of mass
      is known only roughly, which the Monte-Carlo dispersions vary. The target spins
      about its centre of mass and its initial velocity is that of its centre of mass.
    """

    mass: float = 2721.0
    inertia: float = 7895.0
    side: float | None = None
    initial_gap: float = 0.002
    com_offset: tuple[float, float] = (0.0, 0.0)

    @property
    def target_side(self) -> float:
        if self.side is not None:
            return self.side
        return math.sqrt(6.0 * self.inertia / self.mass)


@dataclass(frozen=True)
class TargetMotion:
    """The target's initial velocity (Section 4, nominal case)."""

    vx_cm_s: float = -5.0
    vy_cm_s: float = 0.0
    rate_deg_s: float = 1.0


@dataclass(frozen=True)
class Contact:
    """The plate-target contact law (open in the paper; Adams uses an impact function).

    `law = "penalty"` (default): normal force k d^e + c(d) d', where d is the penetration
    and c(d) ramps the damping in smoothly from 0 to `damping` over `damping_depth`, so
    the force is continuous at first touch (the Adams IMPACT law), with Coulomb friction
    smoothed as mu F_n tanh(v_t / `friction_velocity`). Computed in JAX and applied as
    external forces, so it is differentiable and needs no constraint solver.
    - `stiffness` 1e6 N/m^1.5 with `exponent` 1.5 (Hertz-like): 0.2 mm of penetration
      carries 3 N, and the nominal impact peak (about 36 N) 1.1 mm, where the contact's
      local stiffness (5e4 N/m) is above the plate spring's 3e4 N/m; stiffer contacts need
      a shorter time step for the 0.35 kg plate (rerun benchmarks/convergence.py).
    - `damping` 100 N s/m reached at `damping_depth` 0.1 mm: a weakly lossy impact.
    - `friction` 0: Adams contacts have no friction unless one is defined, and the paper
      gives none; with 0.1 the plates drag the spinning target's face sideways and leave
      it three times faster at the end of the nominal case (docs/calibration.md).
      `friction_velocity` 1 mm/s is the tanh smoothing once a coefficient is set.

    `law = "mjx"`: MuJoCo's own soft contact between the plate and target boxes, through
    explicit contact pairs, with `solref` and `solimp`, and `solver_iterations` fixed so
    reverse-mode gradients work. `solref` 0.02 s keeps the contact time constant ten steps
    long, as MuJoCo advises (at least two). MJX at one iteration follows converged C
    MuJoCo within a few per cent (tests/test_model.py); C MuJoCo itself needs about 5
    iterations on this model (at 1 it throws the light plate), so raise
    `solver_iterations` for a model meant for plain MuJoCo. The penalty law lives in JAX,
    not in MJCF: its exported model has MuJoCo's contacts switched off.
    """

    law: str = "penalty"
    stiffness: float = 1.0e6
    exponent: float = 1.5
    damping: float = 100.0
    damping_depth: float = 1.0e-4
    friction: float = 0.0
    friction_velocity: float = 1.0e-3
    solref: tuple[float, float] = (0.02, 1.0)
    solimp: tuple[float, float, float] = (0.9, 0.95, 0.001)
    solver_iterations: int = 1


@dataclass(frozen=True)
class BasePD:
    """Base PD gains (Eqs. 7-8). The paper takes them from its ref. [8] without values.

    Designed as an acceleration-level loop e'' + K_d e' + K_p e = 0 from a bandwidth w
    and a damping ratio zeta (K_p = w^2, K_d = 2 zeta w), the same for translation and
    rotation:
    - w = 1.58 rad/s (K_p = 2.5 s^-2, a 4 s period): slow beside the impact and fast
      enough to keep the base of the nominal case within a few centimetres and a degree
      while the arms take the target's momentum; 1 rad/s left the m_T = 100 rows at
      2.9-3.0 deg of attitude and 0.3 rad/s (0.1 / 0.6) let the base drift 20 cm in an
      independent run of the same law.
    - zeta = 0.7 (K_d = 2.2136 s^-1): the textbook second-order design point (about 5 %
      overshoot, the fastest settling to within 5 % for its bandwidth), and an
      underdamped loop, as the "periodic-like behaviour" of the base's displacement and
      attitude in the paper's Figs. 7-8 suggests; a critically damped loop (zeta = 1,
      K_d = 3.16, the earlier default) has no oscillation of its own. Measured
      (docs/calibration.md, float32, 60 s): Table 2's verdicts unchanged (24 of 35),
      the nominal narrative unchanged to 0.2 s, and the worst case (12.5 cm/s, 3 deg/s)
      now exceeds requirement 3 slightly (5.3 cm, 2.1 deg), as the paper reports,
      where zeta = 1 kept it inside (4.4 cm, 1.8 deg).
    """

    kp_T: float = 2.5
    kp_R: float = 2.5
    kd_T: float = 2.2136
    kd_R: float = 2.2136


@dataclass(frozen=True)
class Impedance:
    """Default Impedance Control gains (Eq. 4), one set for both arms.

    The Table 2 row m_T = 10, c_T = 500, k_T = 0.5 (1:50:0.05) until the grid picks the
    best set.
    """

    m_T: float = 10.0
    c_T: float = 500.0
    k_T: float = 0.5
    m_R: float = 100.0
    c_R: float = 5000.0
    k_R: float = 5.0


@dataclass(frozen=True)
class Controller:
    """Which form of the control law runs, and how often.

    - `variant = "paper"`: Eqs. 6, 9 and 11-13 as printed (minimum-norm Q'' over all of Q,
      u = B^+(H Q'' + bias - F')). `"reaction_aware"`: both arms' torques solved through
      the full dynamics so that Eq. 5 holds (Umetani-Yoshida generalized Jacobian).
    - `pinv_damping`: lambda of the damped pseudo-inverse A^T (A A^T + lambda^2 I)^-1; 1e-6
      in the units of M_i J (kg m) leaves the regular solution unchanged to 1e-10 and caps
      the gain near singular configurations at 1 / (2 lambda).
    - `period_steps`: the controller runs every this many physics steps (zero-order hold).
      1 by default. On the nominal capture, 2 and 4 (a 4 and an 8 ms hold) keep every
      Section 4.1 quantity within 0.5 % and 1.2 % of 1, and give the same verdict on
      every requirement of Table 2's 35 sets and the Table 3 layout's 30 cells; on an
      earlier commit, 5 moved the peak contact force by 2.3 % (benchmarks/convergence.py
      --periods, docs/benchmarks.md).
    - `delay_steps`: a command reaches the actuators this many physics steps after the
      state it was computed from. 0: the paper does not state a delay; a co-simulation's
      exchange (Adams <-> Simulink) adds one, which calibration and Monte-Carlo vary.
    - `base_thrusters`: True (the paper's free-flying base under PD control, Eqs. 7-9,
      13). False makes the base free-floating: its three actuators stay silent, the arms
      keep their Impedance law unchanged, and nothing outside base, arms, plates and
      target acts, so the system's momentum is conserved (the momentum test's setting).
    - `base_measurement_bias` (x m, y m, attitude rad) and `endpoint_measurement_bias`
      (one (x m, y m, angle rad) per arm): constant errors of the base and last-link
      endpoint poses the controller measures (its position errors and the attitude that
      maps base forces to the body frame read true value + bias; velocities (but for the
      noise below), H and J are the true ones). Zero: the paper's perfect measurements;
      a calibration or navigation error is constant over a 60 s capture, which the
      Monte-Carlo dispersions draw.
    - `base_pose_noise` (x m, y m, attitude rad), `base_rate_noise` (m/s, m/s, rad/s),
      `endpoint_pose_noise` (x m, y m, angle rad) and `endpoint_rate_noise` (m/s, m/s,
      rad/s): standard deviations of zero-mean Gaussian white noise on the measured base
      pose and velocity and on each arm's measured last-link endpoint pose and velocity,
      drawn afresh at every controller update and added on top of the biases (the
      endpoint values are shared by both arms, whose draws are independent). The
      measured attitude, noise included, is also the one that maps base forces to the
      body frame; H, J and the plates' spring force stay the true ones. The draw is a
      pure function of (`noise_seed`, step index): a rollout is deterministic, does not
      depend on how it is cut into chunks, and its gradient passes through the additive
      noise unchanged. Zero (the default): the paper's perfect measurements, and the
      step's program is the one without noise. For scale, not from the paper: relative
      navigation with a camera or lidar at ~1 m range estimates positions to the
      millimetre and angles to ~0.1 deg; star trackers fused with gyros give the base
      attitude to ~0.01 deg and its rate to ~0.001-0.01 deg/s; filtered velocity
      estimates are good to mm/s.
    - `noise_seed`: the integer in [0, 2^31 - 1] that keys the noise.
    """

    variant: str = "paper"
    pinv_damping: float = 1.0e-6
    period_steps: int = 1
    delay_steps: int = 0
    base_thrusters: bool = True
    base_measurement_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    endpoint_measurement_bias: tuple[tuple[float, float, float], ...] = (
        (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    base_pose_noise: tuple[float, float, float] = (0.0, 0.0, 0.0)
    base_rate_noise: tuple[float, float, float] = (0.0, 0.0, 0.0)
    endpoint_pose_noise: tuple[float, float, float] = (0.0, 0.0, 0.0)
    endpoint_rate_noise: tuple[float, float, float] = (0.0, 0.0, 0.0)
    noise_seed: int = 0


@dataclass(frozen=True)
class Actuators:
    """Limits and lag of the Section 3.1 actuators (open in the paper, which prices the
    actions in Eq. 15 but limits none of them).

    - `limits`: True clips every command at its limit inside the step (a smooth
      saturation when gradients are taken, see `actuation`) and judges requirement 6.
      False (the default) leaves them unlimited, the paper's idealisation: Section 3.1
      gives no limits, and Table 2's sets ask for up to 3.8 times the limits below
      (28 of its 35 sets exceed them on the 60 s grid,
      docs/results/table2-actuator-limits-cpu/), so a reproduction of the paper runs without them and the jobs
      that ask what flight hardware can do (`--set actuators.limits=true`: robust
      tuning, Monte-Carlo dispersions) switch them on.
    - `base_force_limit` 100 N per body axis and `base_torque_limit` 100 N m: a
      reaction-control system of 25 N-class hydrazine thrusters (the usual attitude and
      translation size on spacecraft of a few hundred kg), four per axis for force
      (4 x 25 N) and eight in couples at the corners of the 1 m base for torque
      (8 x 25 N x 0.5 m, Section 2.1's base half-width as lever arm).
    - `joint_torque_limit` 100 N m: the rated torque class of harmonic-drive joint
      actuators of small space manipulators (roughly 50-200 N m for arms of 20 kg links,
      Table 1).
    The nominal capture of Section 4 (float32, 60 s) demands at most 39 N of base
    force, 50 N m of base torque and 67 N m at arm 1's first joint, all at the impact,
    so the limits bind only for gain sets or initial states that ask for more than such
    hardware gives.
    - `base_lag`, `joint_lag` (s): time constants of a first-order lag between command
      and delivered force or torque; 0 (none) by default, as thruster valves (a few ms)
      and joint current loops (sub-ms) are fast beside the 2 ms step.
    """

    limits: bool = False
    base_force_limit: float = 100.0
    base_torque_limit: float = 100.0
    joint_torque_limit: float = 100.0
    base_lag: float = 0.0
    joint_lag: float = 0.0


@dataclass(frozen=True)
class Simulation:
    """Time integration (open in the paper).

    - `dt` 2 ms, chosen by the convergence study (benchmarks/convergence.py,
      docs/convergence.md): on the nominal capture every Section 4.1 quantity at 2 ms is
      within 1.3 % of its value at 1 ms, and 1 ms within 0.6 % of 0.5 ms (float64, CPU).
    - `duration` 60 s (Section 4).
    - `chunk_steps`: steps per jitted chunk; memory is bounded by one chunk.
    - `log_every`: steps between logged samples when signals are logged for figures.
    - `dynamics`: which implementation computes the smooth dynamics of a step.
      "mjx" (default): MJX's own stages (kinematics, com_pos, crb, com_vel, passive,
      rne, Euler), the reference that the gradients of this package are taken
      through. "fused": the same quantities for this planar tree written as scalar
      arithmetic unrolled over its bodies (`diffcapture.planar`), without MJX's
      gathers, scatters and level-by-level passes, which make a GPU step a chain of
      about 120 kernels; equal to MJX's at float64 rounding. On one H200 a batch-1
      step takes 57 % of MJX's time, a batch of 65 536 a third, the Table 2 grid
      45 % (2026-12-20; after the kernel-count work of 2026-12-21: 0.080 against
      0.212 ms a batch-1 step, the grid 2.48 against 7.53 s, docs/benchmarks.md); on
      a CPU it is no faster a step, slower to compile, and 14 times slower for
      reverse-mode gradients. So use it for forward sweeps
      and forward-mode tuning on a GPU. It stays an option, not the default: MJX's
      stages are the reference the package's gradients go through and the better
      choice on a CPU. It refuses models it does not cover (MuJoCo's contacts,
      `contact.law = "mjx"`).
    - `scan_unroll`: controller periods a scan iteration runs (`lax.scan`'s unroll), 1 to
      MAX_SCAN_UNROLL. The same arithmetic whatever its value, so the same results to
      rounding (the compiler may contract operations across unrolled steps). On a GPU
      at small batch each iteration of the time loop costs a fixed overhead (about 16 us
      for an empty step on one H200, docs/benchmarks.md), which unrolling divides; a
      larger value compiles a longer program. 1 (default): on one H200 (2026-12-24,
      fused dynamics) 4 took the batch-1 step from 0.079 to 0.077 ms and the Table 2
      grid from 2.48 to 2.34 s, for 2.7 times the grid's compile time (74 against 27 s)
      and a forward-mode gradient that did not compile within 240 s.
    """

    dt: float = 2.0e-3
    duration: float = 60.0
    chunk_steps: int = 2000
    log_every: int = 50
    dynamics: str = "mjx"
    scan_unroll: int = 1


@dataclass(frozen=True)
class Requirements:
    """Section 4.1 thresholds (the paper's example values) and how they are judged.

    `judge_actuators`: requirement 6, "every actuator command within its limit"
    (`actuators`), is judged and counts towards the verdict; False reports it as not
    judged. It is not one of the paper's five; it makes a gain set that needs more than
    the hardware gives fail instead of passing on forces it could not deliver.
    """

    max_contact_force: float = 1.0
    distance_tolerance: float = 0.05
    max_base_displacement: float = 0.05
    max_base_attitude_deg: float = 2.0
    max_target_speed_cm_s: float = 0.5
    max_target_rate_deg_s: float = 0.05
    hold_time: float = 10.0
    judge_actuators: bool = True


@dataclass(frozen=True)
class CostWeights:
    """Eq. 15 weights P_i = P_i1 P_i2 for the seven terms of Eq. 16.

    P_i2 are the paper's (1, 10, 1, 1, 10, 1, 1). The non-dimensionalisation coefficients
    P_i1 are open: each is the inverse of a reference scale of its term, here the Section
    4.1 threshold for e_T, e_R, e_Tt, e_Rt and the base actions that hold the base's
    500 kg against the nominal target's momentum for u_T, u_R, u_J (see docs/calibration).
    """

    reference_scales: tuple[float, ...] = (0.05, math.radians(2.0), 10.0, 10.0, 10.0, 0.005,
                                           math.radians(0.05))
    relevance: tuple[float, ...] = (1.0, 10.0, 1.0, 1.0, 10.0, 1.0, 1.0)


@dataclass(frozen=True)
class Scenario:
    """Everything that defines one capture problem."""

    base: Base = field(default_factory=Base)
    arms: Arms = field(default_factory=Arms)
    plate: Plate = field(default_factory=Plate)
    spring: Spring = field(default_factory=Spring)
    target: Target = field(default_factory=Target)
    target_motion: TargetMotion = field(default_factory=TargetMotion)
    contact: Contact = field(default_factory=Contact)
    base_pd: BasePD = field(default_factory=BasePD)
    impedance: Impedance = field(default_factory=Impedance)
    controller: Controller = field(default_factory=Controller)
    actuators: Actuators = field(default_factory=Actuators)
    simulation: Simulation = field(default_factory=Simulation)
    requirements: Requirements = field(default_factory=Requirements)
    cost: CostWeights = field(default_factory=CostWeights)

    def __post_init__(self):
        validate(self)

    def replace(self, **sections: Any) -> "Scenario":
        return dataclasses.replace(self, **sections)

    @property
    def n_steps(self) -> int:
        return int(round(self.simulation.duration / self.simulation.dt))


# ---------------------------------------------------------------------------------------
# Validation

# Bounds that every number of a scenario, a gains file or a grid must respect, so that
# what is simulated stays finite in float32 (the default dtype, largest value 3.4e38):
# any value is at most MAX_MAGNITUDE in size, so a product of two values (a gain times
# an error, a stiffness times a displacement) stays below 1e24 and a sum of squares over
# even MAX_STEPS_HARD steps below 1e33. A quantity that must be > 0 is at least
# MIN_POSITIVE, so its inverse (Eq. 6 divides by a virtual mass, MuJoCo inverts masses
# and inertias) is at most 1e12; MuJoCo itself refuses masses and inertias below
# mjMINVAL = 1e-15 with an error, which this bound keeps well away from.
MAX_MAGNITUDE = 1.0e12
MIN_POSITIVE = 1.0e-12
# The longest exchange delay (physics steps): 20 s at the default 2 ms step.
MAX_DELAY_STEPS = 10000
# Time step bounds: below 1 microsecond a 60 s run is 6e7 steps (see the step budget of
# the command line); above 10 ms the explicit integrator misses the plate spring's 21 ms
# period (Spring defaults).
MIN_DT, MAX_DT = 1.0e-6, 1.0e-2
# Integer settings: a period, a log interval or a chunk longer than this many steps (at
# 2 ms, 33 minutes) describes nothing the paper's 60 s manoeuvre needs and would be
# planned as one enormous compiled loop.
MAX_STEP_COUNT = 10**6
# Scan unroll: each unrolled period is a copy of the step in the compiled program, whose
# compilation takes tens of seconds already at 1; beyond 16 the program's size, not the
# loop's overhead, would set the time.
MAX_SCAN_UNROLL = 16
# MuJoCo's constraint solver converges in a few iterations on this model (Contact doc);
# more than this is a typo.
MAX_SOLVER_ITERATIONS = 1000
# Longest simulated time a scenario may ask for (a day): longer runs are refused here,
# and the command line's step budget refuses far shorter ones unless asked.
MAX_DURATION = 86400.0
# The measurement noise is keyed by jax.random.key of an int32 (Physics.noise.seed).
MAX_NOISE_SEED = 2**31 - 1

# The virtual masses divide Eq. 6, so they must be > 0; every damping, stiffness and PD
# gain may be 0 (that term switched off) but not negative.
POSITIVE_GAINS = ("m_T", "m_R")


def is_number(v: Any) -> bool:
    """A real number that is not a bool (TOML's true would otherwise pass as 1)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def is_finite(v: Any) -> bool:
    """A number that is finite as a float (an integer too large for one is not)."""
    try:
        return is_number(v) and math.isfinite(v)
    except OverflowError:
        return False


def short_repr(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 5] + " ...)"


def check_gain(name: str, value: Any, where: str = "", n_arms: int | None = None):
    """The one validator of gain values (scenario sections, gains files, grids, --gain).

    `name` is the gain's key, optionally with its table (`impedance.m_T`); a value is a
    finite number of at most MAX_MAGNITUDE, >= MIN_POSITIVE for a virtual mass and >= 0
    otherwise; with `n_arms`, a list of one value per arm is allowed too. Returns the
    value as float (or list of floats); raises NegativeGainError or InvalidGainError
    whose message starts with `where` (the file or the grid row) and names the field and
    its allowed range.
    """
    key = name.rsplit(".", 1)[-1]
    allowed = (f"a finite number > 0 (in [{MIN_POSITIVE:g}, {MAX_MAGNITUDE:g}])"
               if key in POSITIVE_GAINS else f"a finite number >= 0 (at most {MAX_MAGNITUDE:g})")
    if n_arms is not None:
        allowed += f" (or a list of {n_arms}, one per arm)"
    prefix = f"{where}: " if where else ""
    message = f"{prefix}{name} = {short_repr(value)} is out of range: allowed {allowed}"
    is_list = isinstance(value, (list, tuple))
    if is_list and (n_arms is None or len(value) != n_arms):
        raise InvalidGainError(message)
    checked = []
    for v in (value if is_list else [value]):
        if not is_finite(v) or abs(v) > MAX_MAGNITUDE:
            raise InvalidGainError(message)
        if v < 0:
            raise NegativeGainError(message)
        if key in POSITIVE_GAINS and v < MIN_POSITIVE:
            raise InvalidGainError(message + " (Eq. 6 divides by a virtual mass)")
        checked.append(float(v))
    return checked if is_list else checked[0]


def require(ok: bool, name: str, allowed: str, value: Any) -> None:
    if not ok:
        raise ScenarioError(f"{name} = {short_repr(value)} is out of range: allowed {allowed}")


def _sequence_of(value: Any, n: int) -> bool:
    """A tuple or list of n entries (checked before its entries are read)."""
    return isinstance(value, (tuple, list)) and len(value) == n


def _finite(name: str, value: Any) -> None:
    require(is_finite(value) and abs(value) <= MAX_MAGNITUDE,
            name, f"a finite number (|x| <= {MAX_MAGNITUDE:g})", value)


def _positive(name: str, value: Any) -> None:
    require(is_finite(value)
            and MIN_POSITIVE <= value <= MAX_MAGNITUDE,
            name, f"a finite number > 0 (in [{MIN_POSITIVE:g}, {MAX_MAGNITUDE:g}])", value)


def _non_negative(name: str, value: Any) -> None:
    require(is_finite(value) and 0 <= value <= MAX_MAGNITUDE,
            name, f"a finite number >= 0 (at most {MAX_MAGNITUDE:g})", value)


def _integer(name: str, value: Any, lo: int, hi: int) -> None:
    require(isinstance(value, int) and not isinstance(value, bool) and lo <= value <= hi,
            name, f"an integer in [{lo}, {hi}]", value)


def _choice(name: str, value: Any, allowed: tuple[str, ...]) -> None:
    require(isinstance(value, str) and value in allowed, name,
            " or ".join(repr(a) for a in allowed), value)


def _numbers(name: str, value: Any, n: int | None, what: str) -> None:
    """A tuple of `n` numbers (any length >= 1 when n is None), each then checked."""
    ok = isinstance(value, (tuple, list)) and (len(value) == n if n else len(value) >= 1)
    require(ok and all(is_number(v) for v in value), name, what, value)


def validate(s: Scenario) -> None:
    """Refuses values that cannot describe the physical system, naming the field.

    Types are checked before any arithmetic, so a string, a bool or a list where a number
    goes is refused by name rather than failing later in a formula.
    """
    for name in ("size", "mass", "inertia"):
        _positive(f"base.{name}", getattr(s.base, name))
    arms = s.arms
    require(isinstance(arms.links, tuple) and len(arms.links) >= 1
            and all(isinstance(l, Link) for l in arms.links), "arms.links",
            "at least one [[arms.links]] table", arms.links)
    require(len(arms.links) <= 10, "arms.links", "at most 10 links", len(arms.links))
    require(isinstance(arms.mount_points, tuple) and len(arms.mount_points) == 2,
            "arms.mount_points", "exactly two arms: [[x1, y1], [x2, y2]] (m)", arms.mount_points)
    for i, link in enumerate(arms.links):
        p = f"arms.links[{i}]"
        _positive(f"{p}.mass", link.mass)
        _positive(f"{p}.length", link.length)
        _positive(f"{p}.inertia_about_joint", link.inertia_about_joint)
        if link.com_from_joint is not None:
            _non_negative(f"{p}.com_from_joint", link.com_from_joint)
            require(link.com_from_joint <= link.length, f"{p}.com_from_joint",
                     f"<= the link length {link.length}", link.com_from_joint)
        bound = link.mass * link.com_distance**2
        require(link.inertia_about_joint > bound, f"{p}.inertia_about_joint",
                 f"> m d^2 = {bound:.4g} kg m^2 for its centre of mass at "
                 f"d = {link.com_distance:.4g} m", link.inertia_about_joint)
        require(link.inertia_about_com >= MIN_POSITIVE, f"{p}.inertia_about_joint",
                f"at least {MIN_POSITIVE:g} kg m^2 above m d^2 (MuJoCo refuses a body "
                "without inertia)", link.inertia_about_joint)
    for k, point in enumerate(arms.mount_points):
        _numbers(f"arms.mount_points[{k}]", point, 2, "an [x, y] pair of numbers (m)")
        for v in point:
            _finite(f"arms.mount_points[{k}]", v)
    require(isinstance(arms.joint_angles_deg, tuple)
            and len(arms.joint_angles_deg) == arms.n_arms, "arms.joint_angles_deg",
            f"one list per arm ({arms.n_arms})", arms.joint_angles_deg)
    for k, angles in enumerate(arms.joint_angles_deg):
        _numbers(f"arms.joint_angles_deg[{k}]", angles, arms.n_links,
                 f"{arms.n_links} angles (one per link, deg)")
        for v in angles:
            _finite(f"arms.joint_angles_deg[{k}]", v)
    for name in ("height", "mass", "inertia"):
        _positive(f"plate.{name}", getattr(s.plate, name))
    if s.plate.thickness is not None:
        _positive("plate.thickness", s.plate.thickness)
    require(s.plate.plate_thickness >= MIN_POSITIVE, "plate.inertia",
             f"> m h^2 / 12 = {s.plate.mass * s.plate.height**2 / 12:.4g} kg m^2 "
             "(or give plate.thickness)", s.plate.inertia)
    _positive("spring.rest_length", s.spring.rest_length)
    _positive("spring.stiffness", s.spring.stiffness)
    _non_negative("spring.damping", s.spring.damping)
    _positive("target.mass", s.target.mass)
    _positive("target.inertia", s.target.inertia)
    if s.target.side is not None:
        _positive("target.side", s.target.side)
    require(s.target.target_side >= MIN_POSITIVE, "target.inertia",
            "a value that gives the target a side > 0", s.target.inertia)
    _non_negative("target.initial_gap", s.target.initial_gap)
    require(len(s.target.com_offset) == 2, "target.com_offset", "an (x, y) pair",
            s.target.com_offset)
    for v in s.target.com_offset:
        _finite("target.com_offset", v)
        require(abs(v) < s.target.target_side / 2, "target.com_offset",
                f"inside the target (|x|, |y| < {s.target.target_side / 2:.4g} m)", v)
    for name in ("vx_cm_s", "vy_cm_s", "rate_deg_s"):
        _finite(f"target_motion.{name}", getattr(s.target_motion, name))
    c = s.contact
    _choice("contact.law", c.law, ("penalty", "mjx"))
    _positive("contact.stiffness", c.stiffness)
    _finite("contact.exponent", c.exponent)
    require(1.0 <= c.exponent <= 3.0, "contact.exponent", "[1, 3]", c.exponent)
    _non_negative("contact.damping", c.damping)
    _positive("contact.damping_depth", c.damping_depth)
    _non_negative("contact.friction", c.friction)
    _positive("contact.friction_velocity", c.friction_velocity)
    # MuJoCo's standard solref form (timeconst, dampratio), both > 0 (the negative
    # "direct" form is not supported here), and solimp (dmin, dmax, width) with the
    # impedances inside (0, 1) and a width > 0 (MuJoCo's documented ranges).
    solref_form = "[timeconst, dampratio], both numbers > 0 (s, -)"
    _numbers("contact.solref", c.solref, 2, solref_form)
    for v in c.solref:
        require(is_finite(v) and MIN_POSITIVE <= v <= MAX_MAGNITUDE, "contact.solref",
                solref_form, c.solref)
    solimp_form = "[dmin, dmax, width] with 0 < dmin, dmax < 1 and width > 0 (m)"
    _numbers("contact.solimp", c.solimp, 3, solimp_form)
    require(all(is_finite(v) for v in c.solimp) and 0 < c.solimp[0] < 1
            and 0 < c.solimp[1] < 1 and MIN_POSITIVE <= c.solimp[2] <= MAX_MAGNITUDE,
            "contact.solimp", solimp_form, c.solimp)
    _integer("contact.solver_iterations", c.solver_iterations, 1, MAX_SOLVER_ITERATIONS)
    for section in ("impedance", "base_pd"):
        values = getattr(s, section)
        for f_ in dataclasses.fields(values):
            check_gain(f"{section}.{f_.name}", getattr(values, f_.name))
    ctl = s.controller
    _choice("controller.variant", ctl.variant, ("paper", "reaction_aware"))
    _non_negative("controller.pinv_damping", ctl.pinv_damping)
    _integer("controller.period_steps", ctl.period_steps, 1, MAX_STEP_COUNT)
    _integer("controller.delay_steps", ctl.delay_steps, 0, MAX_DELAY_STEPS)
    act = s.actuators
    require(isinstance(act.limits, bool), "actuators.limits", "true or false", act.limits)
    for name in ("base_force_limit", "base_torque_limit", "joint_torque_limit"):
        _positive(f"actuators.{name}", getattr(act, name))
    for name in ("base_lag", "joint_lag"):
        _non_negative(f"actuators.{name}", getattr(act, name))
    require(isinstance(ctl.base_thrusters, bool), "controller.base_thrusters",
             "true or false", ctl.base_thrusters)
    require(_sequence_of(ctl.base_measurement_bias, 3), "controller.base_measurement_bias",
            "three numbers (x m, y m, attitude rad)", ctl.base_measurement_bias)
    for v in ctl.base_measurement_bias:
        _finite("controller.base_measurement_bias", v)
    require(_sequence_of(ctl.endpoint_measurement_bias, arms.n_arms)
            and all(_sequence_of(row, 3) for row in ctl.endpoint_measurement_bias),
            "controller.endpoint_measurement_bias",
            f"one (x m, y m, angle rad) triple per arm ({arms.n_arms})",
            ctl.endpoint_measurement_bias)
    for row in ctl.endpoint_measurement_bias:
        for v in row:
            _finite("controller.endpoint_measurement_bias", v)
    noise_units = {"base_pose_noise": "x m, y m, attitude rad",
                   "base_rate_noise": "m/s, m/s, rad/s",
                   "endpoint_pose_noise": "x m, y m, angle rad",
                   "endpoint_rate_noise": "m/s, m/s, rad/s"}
    for name, units in noise_units.items():
        value = getattr(ctl, name)
        _numbers(f"controller.{name}", value, 3,
                 f"three standard deviations >= 0 ({units})")
        for v in value:
            _non_negative(f"controller.{name}", v)
    _integer("controller.noise_seed", ctl.noise_seed, 0, MAX_NOISE_SEED)
    sim = s.simulation
    require(is_finite(sim.dt) and MIN_DT <= sim.dt <= MAX_DT,
            "simulation.dt", f"a number in [{MIN_DT:g}, {MAX_DT:g}] s (the plate spring's "
            "period is 21 ms)", sim.dt)
    check_duration("simulation.duration", sim.duration, sim.dt)
    for name in ("chunk_steps", "log_every"):
        _integer(f"simulation.{name}", getattr(sim, name), 1, MAX_STEP_COUNT)
    _choice("simulation.dynamics", sim.dynamics, ("mjx", "fused"))
    _integer("simulation.scan_unroll", sim.scan_unroll, 1, MAX_SCAN_UNROLL)
    require(not (sim.dynamics == "fused" and s.contact.law == "mjx"), "simulation.dynamics",
            '"mjx" while contact.law = "mjx" (the fused dynamics has no MuJoCo contacts)',
            sim.dynamics)
    r = s.requirements
    for f_ in dataclasses.fields(r):
        if f_.name == "judge_actuators":
            require(isinstance(r.judge_actuators, bool), "requirements.judge_actuators",
                    "true or false", r.judge_actuators)
        else:
            _positive(f"requirements.{f_.name}", getattr(r, f_.name))
    # Requirement 3 bounds a small attitude error; beyond half a turn a threshold is a
    # typing slip (degrees for something else), not a requirement.
    require(r.max_base_attitude_deg <= 180.0, "requirements.max_base_attitude_deg",
            "a number of degrees in (0, 180]", r.max_base_attitude_deg)
    _numbers("cost.reference_scales", s.cost.reference_scales, 7, "seven numbers (Eq. 16)")
    _numbers("cost.relevance", s.cost.relevance, 7, "seven numbers (Eq. 16)")
    for i, v in enumerate(s.cost.reference_scales):
        _positive(f"cost.reference_scales[{i}]", v)
    for i, v in enumerate(s.cost.relevance):
        _non_negative(f"cost.relevance[{i}]", v)


def check_duration(name: str, value: Any, dt: float) -> float:
    """A simulated duration: finite, at least one time step `dt`, at most MAX_DURATION."""
    require(is_finite(value) and dt <= value <= MAX_DURATION,
            name, f"a number of seconds in [{dt:g} (one time step), {MAX_DURATION:g}]", value)
    return float(value)
