"""Scenario files: TOML load and dump, and the `section.key=value` overrides of the
command line. The dataclasses, their defaults and their validation are in `scenario`."""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from pathlib import Path
from typing import Any, Iterable, Mapping

from diffcapture.errors import ScenarioError
from diffcapture.scenario import Link, Scenario, short_repr, is_finite


def _build(cls: type, data: Mapping[str, Any], where: str) -> Any:
    """Builds dataclass `cls` from a TOML table, refusing unknown keys by name."""
    if not isinstance(data, Mapping):
        raise ScenarioError(f"{where} must be a table, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ScenarioError(f"unknown key {where}.{unknown[0]}: allowed keys are "
                            f"{', '.join(sorted(known))}")
    kwargs = {}
    for key, value in data.items():
        name = f"{where}.{key}"
        hint = hints[key]
        if key == "links":
            if not isinstance(value, list):
                raise ScenarioError(f"{name} must be an array of tables")
            value = tuple(_build(Link, v, f"{name}[{i}]") for i, v in enumerate(value))
        elif typing.get_origin(hint) is tuple or "tuple" in str(hint):
            value = _as_tuple(value, name)
        elif hint in (float, "float") or str(hint) in ("float", "float | None"):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ScenarioError(f"{name} = {value!r} has the wrong type: expected a "
                                    f"number (float), got {_type_name(value)}")
            if not is_finite(value):
                raise ScenarioError(f"{name} = {short_repr(value)} is out of range: allowed a "
                                    "finite number")
            value = float(value)
        kwargs[key] = value
    required = [f.name for f in dataclasses.fields(cls)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    missing = [k for k in required if k not in kwargs]
    if missing:
        raise ScenarioError(f"{where}: missing key {missing[0]}: a table here needs "
                            f"{', '.join(required)}")
    return cls(**kwargs)


def _type_name(value: Any) -> str:
    """A TOML value's type in TOML's words."""
    names = {bool: "a boolean", str: "a string", int: "an integer", float: "a float",
             list: "an array", dict: "a table"}
    return names.get(type(value), type(value).__name__)


def _as_tuple(value: Any, name: str) -> tuple:
    if not isinstance(value, list):
        raise ScenarioError(f"{name} = {short_repr(value)} has the wrong type: expected an array, "
                            f"got {_type_name(value)}")
    return tuple(_as_tuple(v, name) if isinstance(v, list) else
                 (float(v) if isinstance(v, int) and is_finite(v) else v)
                 for v in value)


_SECTIONS = {f.name: f for f in dataclasses.fields(Scenario)}


def scenario_from_dict(data: Mapping[str, Any], base: Scenario | None = None) -> Scenario:
    """A scenario from nested tables; missing keys keep the values of `base`."""
    base = base or Scenario()
    unknown = sorted(set(data) - set(_SECTIONS))
    if unknown:
        raise ScenarioError(f"unknown section [{unknown[0]}]: allowed sections are "
                            f"{', '.join(_SECTIONS)}")
    sections = {}
    for key, table in data.items():
        current = getattr(base, key)
        if not isinstance(table, Mapping):
            raise ScenarioError(f"[{key}] must be a table")
        merged = {f.name: getattr(current, f.name) for f in dataclasses.fields(current)}
        built = _build(type(current), table, key)
        merged.update({k: getattr(built, k) for k in table})
        sections[key] = type(current)(**merged)
    try:
        return dataclasses.replace(base, **sections)
    except TypeError as err:  # a wrong type deep in a value
        raise ScenarioError(str(err)) from None


def load_scenario(path: str | Path, base: Scenario | None = None) -> Scenario:
    """Reads a scenario TOML file: sections named as the fields of `Scenario`."""
    return scenario_from_dict(read_toml_file(path), base)


def read_toml_file(path: str | Path) -> dict[str, Any]:
    """A TOML file's tables; unreadable or invalid files raise ScenarioError naming it."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text("utf-8"))
    except UnicodeDecodeError as err:
        raise ScenarioError(f"{path}: not a UTF-8 text file (byte {err.start}): a TOML "
                            "file is UTF-8 text") from None
    except ValueError as err:  # TOMLDecodeError, or a value Python cannot hold
        raise ScenarioError(f"{path}: not valid TOML: {err}") from None
    except OSError as err:
        raise ScenarioError(f"{path}: cannot read: {err.strerror or err}") from None


def parse_override(text: str) -> dict[str, Any]:
    """`section.key=value` (value in TOML syntax) as a nested dict for scenario_from_dict."""
    form = "expected section.key=value on one line, the value in TOML syntax"
    if "=" not in text or "." not in text.split("=", 1)[0]:
        raise ScenarioError(f"--set {text!r}: {form}")
    if any(ch in text for ch in "\n\r\x00"):
        raise ScenarioError(f"--set {text!r}: a value spans several lines: {form}")
    dotted, raw = text.split("=", 1)
    section, key = (part.strip() for part in dotted.strip().split(".", 1))
    raw = raw.strip()
    if not section or not key or not raw:
        raise ScenarioError(f"--set {text!r}: {form}")
    try:
        parsed = tomllib.loads(f"v = {raw}")
        value = parsed["v"]
    except ValueError:  # not TOML (or a number Python cannot hold)
        value = raw  # a bare word: the fields that take names (contact.law) accept it
    else:
        if set(parsed) != {"v"}:
            raise ScenarioError(f"--set {text!r}: {form}")
    return {section: {key: value}}


def apply_overrides(s: Scenario, texts: Iterable[str]) -> Scenario:
    """`s` with every `section.key=value` of `texts` applied in order (a later one wins):
    what each command's and script's repeatable --set does. A bad one raises
    ScenarioError naming its field."""
    for text in texts:
        s = scenario_from_dict(parse_override(text), s)
    return s


def scenario_to_dict(s: Scenario) -> dict[str, Any]:
    """Plain nested dict of every value (for summary.json and TOML export)."""
    return dataclasses.asdict(s)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if math.isnan(v) else
                                                 ("inf" if v > 0 else "-inf"))
    return str(v)


# ---------------------------------------------------------------------------------------
# The commented scenario file

# Every key's unit, meaning and where its default comes from: the one table that the
# comments of `scenario_to_toml` are made from. "choice" marks a value the paper leaves
# open; the dataclass docstring in `scenario` (named in brackets) gives the reason.
FIELD_DOCS: dict[str, tuple[str, str, str]] = {
    "base.size": ("m", "edge of the cubic base", "paper, Section 2.1"),
    "base.mass": ("kg", "base mass", "paper, Section 2.1"),
    "base.inertia": ("kg m^2", "base inertia about z", "paper, Section 2.1"),
    "arms.mount_points": ("m, base frame", "shoulder of each arm (one [x, y] per arm)",
                          "choice: centres of the halves of the +x face [Arms]"),
    "arms.joint_angles_deg": ("deg", "initial relative joint angles, first from the base x "
                              "axis (one list per arm)",
                              "choice: +-(60, -60, 0), last link along +x [Arms]"),
    "arms.links.mass": ("kg", "link mass", "paper, Table 1"),
    "arms.links.length": ("m", "link length", "paper, Table 1"),
    "arms.links.inertia_about_joint": ("kg m^2", "link inertia about its joint",
                                       "paper, Table 1"),
    "arms.links.com_from_joint": ("m", "joint-to-centre-of-mass distance",
                                  "derived: a uniform rod's own inertia m L^2 / 12 [Link]"),
    "plate.height": ("m", "contact plate height", "paper, Section 2.1"),
    "plate.mass": ("kg", "contact plate mass", "paper, Section 2.1"),
    "plate.inertia": ("kg m^2", "contact plate inertia about z", "paper, Section 2.1"),
    "plate.thickness": ("m", "contact plate thickness",
                        "derived: sqrt(12 I / m - h^2) of a uniform rectangle [Plate]"),
    "spring.rest_length": ("m", "end-effector spring rest length", "paper, Fig. 3"),
    "spring.stiffness": ("N/m", "end-effector spring stiffness", "paper, Section 2.1"),
    "spring.damping": ("N s/m", "end-effector spring damping", "paper, Section 2.1"),
    "target.mass": ("kg", "target mass", "paper, Section 2.1"),
    "target.inertia": ("kg m^2", "target inertia about z", "paper, Section 2.1"),
    "target.side": ("m", "side of the target's square section",
                    "derived: sqrt(6 I / m) of a uniform square [Target]"),
    "target.initial_gap": ("m", "plate-to-target gap at t = 0",
                           "choice: 'very close' of Section 4 [Target]"),
    "target.com_offset": ("m", "centre of mass from the geometric centre, target frame",
                          "choice: none given, both centres on the x axis [Target]"),
    "target_motion.vx_cm_s": ("cm/s", "target initial velocity along x (negative: towards "
                              "the base)", "paper, Section 4 (nominal case)"),
    "target_motion.vy_cm_s": ("cm/s", "target initial velocity along y",
                              "paper, Section 4 (nominal case)"),
    "target_motion.rate_deg_s": ("deg/s", "target initial spin rate",
                                 "paper, Section 4 (nominal case)"),
    "contact.law": ("-", "contact law: \"penalty\" (k d^e in JAX) or \"mjx\" (MuJoCo soft "
                    "contact)", "choice: the Adams IMPACT form [Contact]"),
    "contact.stiffness": ("N/m^exponent", "penalty law stiffness k",
                          "choice: 0.2 mm carries 3 N [Contact]"),
    "contact.exponent": ("-", "penalty law exponent e", "choice: Hertz-like 1.5 [Contact]"),
    "contact.damping": ("N s/m", "penalty law damping at full depth",
                        "choice: a weakly lossy impact [Contact]"),
    "contact.damping_depth": ("m", "penetration over which the damping ramps in",
                              "choice [Contact]"),
    "contact.friction": ("-", "Coulomb friction coefficient",
                         "choice: none, as Adams without one [Contact]"),
    "contact.friction_velocity": ("m/s", "tanh smoothing velocity of friction",
                                  "choice [Contact]"),
    "contact.solref": ("s, -", "MuJoCo solref (time constant, damping ratio), law \"mjx\"",
                       "choice: ten steps [Contact]"),
    "contact.solimp": ("-, -, m", "MuJoCo solimp, law \"mjx\"", "MuJoCo's default"),
    "contact.solver_iterations": ("-", "MJX constraint-solver iterations, law \"mjx\"",
                                  "choice: fixed so gradients work [Contact]"),
    "base_pd.kp_T": ("s^-2", "base PD position gain K_pT (Eq. 8)",
                     "choice: 1.58 rad/s loop, K_p = w^2 [BasePD]"),
    "base_pd.kp_R": ("s^-2", "base PD attitude gain K_pR (Eq. 8)",
                     "choice: 1.58 rad/s loop, K_p = w^2 [BasePD]"),
    "base_pd.kd_T": ("s^-1", "base PD velocity gain K_dT (Eq. 8)",
                     "choice: damping ratio 0.7, K_d = 2 zeta w [BasePD]"),
    "base_pd.kd_R": ("s^-1", "base PD rate gain K_dR (Eq. 8)",
                     "choice: damping ratio 0.7, K_d = 2 zeta w [BasePD]"),
    "impedance.m_T": ("kg", "translational virtual mass (Eq. 4)", "paper, Table 2 row 1:50:0.05"),
    "impedance.c_T": ("N s/m", "translational damping (Eq. 4)", "paper, Table 2 row 1:50:0.05"),
    "impedance.k_T": ("N/m", "translational stiffness (Eq. 4)", "paper, Table 2 row 1:50:0.05"),
    "impedance.m_R": ("kg m^2", "rotational virtual inertia (Eq. 4)",
                      "paper, Table 2 row 1:50:0.05"),
    "impedance.c_R": ("N m s/rad", "rotational damping (Eq. 4)",
                      "paper, Table 2 row 1:50:0.05"),
    "impedance.k_R": ("N m/rad", "rotational stiffness (Eq. 4)",
                      "paper, Table 2 row 1:50:0.05"),
    "controller.variant": ("-", "\"paper\" (Eqs. 6, 9, 11-13 as printed) or "
                           "\"reaction_aware\"", "paper [Controller]"),
    "controller.pinv_damping": ("kg m", "damped pseudo-inverse lambda",
                                "choice: regular solution unchanged to 1e-10 [Controller]"),
    "controller.period_steps": ("steps", "physics steps per controller update",
                                "choice: every step [Controller]"),
    "controller.delay_steps": ("steps", "delay from a command to the actuators",
                               "choice: none stated in the paper [Controller]"),
    "controller.base_thrusters": ("-", "base under PD control (false: free-floating base)",
                                  "paper, Section 3.1"),
    "controller.base_measurement_bias": ("m, m, rad", "constant error of the measured base "
                                         "pose (x, y, attitude)",
                                         "choice: none (perfect sensing) [Controller]"),
    "controller.endpoint_measurement_bias": ("m, m, rad", "constant error of each measured "
                                             "endpoint pose (x, y, angle), per arm",
                                             "choice: none (perfect sensing) [Controller]"),
    "controller.base_pose_noise": ("m, m, rad", "std of the white noise on the measured "
                                   "base pose (x, y, attitude), per controller update",
                                   "choice: none (perfect sensing) [Controller]"),
    "controller.base_rate_noise": ("m/s, m/s, rad/s", "std of the white noise on the "
                                   "measured base velocity (x, y, attitude rate)",
                                   "choice: none (perfect sensing) [Controller]"),
    "controller.endpoint_pose_noise": ("m, m, rad", "std of the white noise on each "
                                       "measured endpoint pose (x, y, angle), both arms",
                                       "choice: none (perfect sensing) [Controller]"),
    "controller.endpoint_rate_noise": ("m/s, m/s, rad/s", "std of the white noise on each "
                                       "measured endpoint velocity (x, y, angle rate)",
                                       "choice: none (perfect sensing) [Controller]"),
    "controller.noise_seed": ("-", "key of the measurement noise (a pure function of seed "
                              "and step)", "choice: 0 [Controller]"),
    "actuators.limits": ("-", "commands saturate at the limits below (false: unlimited)",
                         "choice: off, as in the paper [Actuators]"),
    "actuators.base_force_limit": ("N", "base thrust per body axis",
                                   "choice: 4 x 25 N hydrazine thrusters [Actuators]"),
    "actuators.base_torque_limit": ("N m", "base torque",
                                    "choice: 8 x 25 N thrusters at 0.5 m [Actuators]"),
    "actuators.joint_torque_limit": ("N m", "torque of each arm joint",
                                     "choice: harmonic-drive joint class [Actuators]"),
    "actuators.base_lag": ("s", "time constant of the base actuators' lag (0: none)",
                           "choice: fast valves [Actuators]"),
    "actuators.joint_lag": ("s", "time constant of the joint motors' lag (0: none)",
                            "choice: fast current loops [Actuators]"),
    "simulation.dt": ("s", "time step", "choice: convergence study [Simulation]"),
    "simulation.duration": ("s", "simulated time of a capture", "paper, Section 4"),
    "simulation.chunk_steps": ("steps", "steps per jitted chunk (memory bound)",
                               "choice [Simulation]"),
    "simulation.log_every": ("steps", "steps between logged samples (figures)",
                             "choice: 0.1 s at 2 ms [Simulation]"),
    "simulation.dynamics": ("-", "smooth dynamics: \"mjx\" (MJX's stages) or \"fused\" "
                            "(the same for this planar tree, fused)",
                            "choice: MJX, the gradients' reference; \"fused\" is "
                            "faster for forward runs on a GPU [Simulation]"),
    "simulation.scan_unroll": ("periods", "controller periods a time-loop iteration "
                               "runs (same results; a compile-time choice)",
                               "choice: 1; 4 saved 2 % of a GPU step for 2.7x the compile "
                               "time [Simulation]"),
    "requirements.max_contact_force": ("N", "requirement 1: final contact force at most",
                                       "paper, Section 4.1"),
    "requirements.distance_tolerance": ("m", "requirement 2: plate-target gap at most",
                                        "paper, Section 4.1"),
    "requirements.max_base_displacement": ("m", "requirement 3: base displacement at most",
                                           "paper, Section 4.1"),
    "requirements.max_base_attitude_deg": ("deg", "requirement 3: base attitude at most",
                                           "paper, Section 4.1"),
    "requirements.max_target_speed_cm_s": ("cm/s", "requirement 4: final target speed at "
                                           "most", "paper, Section 4.1"),
    "requirements.max_target_rate_deg_s": ("deg/s", "requirement 4: final target rate at "
                                           "most", "paper, Section 4.1"),
    "requirements.hold_time": ("s", "requirement 5: 1 and 4 held for at least",
                               "paper, Section 4.1"),
    "requirements.judge_actuators": ("-", "requirement 6: every command within its limit",
                                     "choice: not one of the paper's five [Requirements]"),
    "cost.reference_scales": ("m, rad, N, N m, N m, m/s, rad/s",
                              "Eq. 15 P_i1 = 1 / scale for e_T, e_R, u_T, u_R, u_J, e_Tt, "
                              "e_Rt", "choice: Section 4.1 thresholds and holding "
                              "actions [CostWeights]"),
    "cost.relevance": ("-", "Eq. 15 relevance weights P_i2 for e_T, e_R, u_T, u_R, u_J, "
                       "e_Tt, e_Rt", "paper, Section 4.2.1 (Eq. 15)"),
}

# Values that are derived when left unset, and the property that gives the derived one.
_DERIVED = {"arms.links.com_from_joint": "com_distance", "plate.thickness": "plate_thickness",
            "target.side": "target_side"}


def _comment(key: str) -> str:
    unit, meaning, source = FIELD_DOCS[key]
    return f"# {meaning} [{unit}]; {source}"


def _key_lines(key: str, name: str, value: Any, owner: Any) -> list[str]:
    """One key as TOML, with its comment; an unset derived value as a commented line."""
    lines = [_comment(key)]
    if value is None:
        derived = getattr(owner, _DERIVED[key])
        lines.append(f"# {name} = {_toml_value(float(derived))}  "
                     "# unset: derived from the values above; uncomment to fix it")
    else:
        lines.append(f"{name} = {_toml_value(value)}")
    return lines


def scenario_to_toml(s: Scenario) -> str:
    """The scenario as a commented TOML file that `load_scenario` reads back unchanged.

    Every key is written, each after a comment giving its meaning, unit and where its
    default comes from (`FIELD_DOCS`). A derived value left unset (link centre of mass,
    plate thickness, target side) is written as a commented-out line showing the value it
    currently derives to: read back, it stays unset, so it keeps following the masses and
    inertias it derives from; uncommenting the line fixes it.
    """
    lines = ["# diffcapture scenario: every key, with [unit]; where its default comes from.",
             "# 'choice' marks a value the paper leaves open; the docstring of the named",
             "# class in diffcapture/scenario.py gives the reason. Read it back with",
             "# --scenario FILE.", ""]
    for section in dataclasses.fields(s):
        value = getattr(s, section.name)
        lines.append(f"[{section.name}]")
        for f_ in dataclasses.fields(value):
            if f_.name == "links":
                continue
            lines += _key_lines(f"{section.name}.{f_.name}", f_.name,
                                getattr(value, f_.name), value)
        if section.name == "arms":
            for i, link in enumerate(value.links):
                lines += ["", f"[[arms.links]]  # link {i + 1}, from the shoulder"]
                for f_ in dataclasses.fields(link):
                    lines += _key_lines(f"arms.links.{f_.name}", f_.name,
                                        getattr(link, f_.name), link)
        lines.append("")
    return "\n".join(lines)
