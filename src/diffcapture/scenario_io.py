"""Scenario files: TOML load and dump, and the `section.key=value` overrides of the
command line. The dataclasses, their defaults and their validation are in `scenario`."""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from pathlib import Path
from typing import Any, Mapping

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


def _as_tuple(value: Any, name: str) -> tuple:
    if not isinstance(value, list):
        raise ScenarioError(f"{name} = {short_repr(value)} is out of range: allowed an array")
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


def scenario_to_toml(s: Scenario) -> str:
    """The scenario as a TOML file that `load_scenario` reads back to the same values.

    Derived defaults left at None (link centres of mass, plate thickness, target side)
    are omitted, so they stay derived when masses or inertias are edited.
    """
    lines = []
    for section in dataclasses.fields(s):
        value = getattr(s, section.name)
        lines.append(f"[{section.name}]")
        for f_ in dataclasses.fields(value):
            v = getattr(value, f_.name)
            if v is None or f_.name == "links":
                continue
            lines.append(f"{f_.name} = {_toml_value(v)}")
        if section.name == "arms":
            for link in value.links:
                lines.append("[[arms.links]]")
                for f_ in dataclasses.fields(link):
                    v = getattr(link, f_.name)
                    if v is not None:
                        lines.append(f"{f_.name} = {_toml_value(v)}")
        lines.append("")
    return "\n".join(lines)
