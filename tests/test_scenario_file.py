"""`diffcapture scenario` writes a file that explains itself and reads back unchanged:
every key, each with its unit, meaning and source, derived values as commented lines."""

from __future__ import annotations

import dataclasses
import re

import pytest

from diffcapture import cli
from diffcapture.errors import ScenarioError
from diffcapture.scenario import Link, Plate, Scenario, Target
from diffcapture.scenario_io import (FIELD_DOCS, apply_overrides, load_scenario,
                                     parse_override, scenario_from_dict, scenario_to_toml)


def _all_keys(s: Scenario) -> set[str]:
    keys = set()
    for section in dataclasses.fields(s):
        for f in dataclasses.fields(getattr(s, section.name)):
            if f.name != "links":
                keys.add(f"{section.name}.{f.name}")
    keys.update(f"arms.links.{f.name}" for f in dataclasses.fields(Link))
    return keys


def test_every_key_has_unit_meaning_and_source():
    keys = _all_keys(Scenario())
    assert set(FIELD_DOCS) == keys  # no key undocumented, no stale entry
    for key, (unit, meaning, source) in FIELD_DOCS.items():
        assert unit and meaning and source, key
        assert source.startswith(("paper", "choice", "derived", "MuJoCo")), (key, source)


def test_every_key_is_written_after_its_comment():
    text = scenario_to_toml(Scenario())
    lines = text.splitlines()
    written = {}
    section = None
    for i, line in enumerate(lines):
        m = re.match(r"^\[\[?([a-z_.]+)\]\]?", line)
        if m:
            section = m.group(1)
            continue
        m = re.match(r"^(?:# )?([a-z_A-Z]+) = ", line)
        if m and section:
            key = f"{section}.{m.group(1)}"
            written[key] = line
            unit, meaning, source = FIELD_DOCS[key]
            assert lines[i - 1] == f"# {meaning} [{unit}]; {source}", key
    assert set(written) == _all_keys(Scenario())
    # The three derived values are commented out, showing what they derive to.
    for key in ("plate.thickness", "target.side", "arms.links.com_from_joint"):
        assert written[key].startswith("# ") and "unset: derived" in written[key]
    assert "# side = 4.1" in text  # sqrt(6 I / m) = 4.17 m


@pytest.mark.parametrize("variant", ["defaults", "edited"])
def test_written_file_reads_back_unchanged(tmp_path, variant):
    s = Scenario()
    if variant == "edited":  # derived values fixed, a two-link arm, other sections edited
        s = s.replace(
            plate=Plate(thickness=0.02), target=Target(mass=3000.0, side=4.0),
            arms=dataclasses.replace(
                s.arms, links=(Link(10.0, 1.0, 3.5), Link(8.0, 0.9, 2.2, com_from_joint=0.45)),
                joint_angles_deg=((45.0, -45.0), (-45.0, 45.0))))
        s = scenario_from_dict(parse_override('contact.law="mjx"'), s)
    path = tmp_path / "s.toml"
    path.write_text(scenario_to_toml(s))
    back = load_scenario(path)
    assert back == s  # dataclass equality: every value, None where derived
    assert scenario_to_toml(back) == scenario_to_toml(s)


def test_cli_writes_the_file_that_it_reads(tmp_path, capsys):
    path = tmp_path / "mine.toml"
    assert cli.main(["scenario", "--set", "target.mass=3000", "--write", str(path)]) == 0
    assert load_scenario(path) == scenario_from_dict(parse_override("target.mass=3000"))


def test_overrides_apply_in_order_and_a_bad_one_is_named():
    s = apply_overrides(Scenario(), ["target.mass=3000", "actuators.limits=true",
                                     "target.mass=2500"])
    assert s.target.mass == 2500.0  # the later one wins
    assert s.actuators.limits is True
    assert s.replace(target=Scenario().target, actuators=Scenario().actuators) == Scenario()
    assert apply_overrides(Scenario(), []) == Scenario()
    with pytest.raises(ScenarioError, match="actuators.base_torque_limit"):
        apply_overrides(Scenario(), ["actuators.base_torque_limit=-1"])


@pytest.mark.parametrize("text, expected", [
    ("[target]\nmass = 'abc'\n", "target.mass = 'abc' has the wrong type: expected a number "
                                 "(float), got a string"),
    ("[target]\nmass = true\n", "target.mass = True has the wrong type: expected a number "
                                "(float), got a boolean"),
    ("[contact]\nsolref = 0.02\n", "contact.solref = 0.02 has the wrong type: expected an "
                                   "array, got a float"),
])
def test_wrong_type_reads_as_a_type_error(tmp_path, text, expected):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    assert str(err.value) == expected
