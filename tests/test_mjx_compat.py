"""The MJX internals this package relies on (`diffcapture.mjx_compat`) are still there in
the installed MJX release, and the installed mujoco and mujoco-mjx are one release."""

from __future__ import annotations

from importlib import metadata

import pytest

from diffcapture import mjx_compat
from diffcapture.mjcf import build_model
from diffcapture.scenario import Contact, Scenario


def test_mujoco_and_mjx_are_one_release():
    assert metadata.version("mujoco") == metadata.version("mujoco-mjx"), (
        "mujoco and mujoco-mjx must be pinned to the same release (pyproject.toml)")


@pytest.mark.parametrize("law", ["penalty", "mjx"])
def test_relied_on_internals_exist(law):
    """check_mjx names the first missing internal; with MJX's own contact the model has
    constraint rows, with the penalty law it has none (so the solver is skipped)."""
    s = Scenario()
    s = s.replace(contact=Contact(law=law))
    bundle = build_model(s)
    d = mjx_compat.mjx.make_data(bundle.mjx_model)
    mjx_compat.check_mjx(bundle.mjx_model, d)
    assert mjx_compat.has_constraint_rows(d) == (law == "mjx")
    efc_J, efc_force, _ = mjx_compat.constraint_rows(d)
    assert efc_J.shape == (efc_force.shape[0], bundle.nv)


def test_check_names_what_is_missing(monkeypatch):
    bundle = build_model(Scenario())
    d = mjx_compat.mjx.make_data(bundle.mjx_model)
    monkeypatch.delattr(mjx_compat._smooth, "solve_m")
    with pytest.raises(RuntimeError, match="solve_m"):
        mjx_compat.check_mjx(bundle.mjx_model, d)


def test_position_stages_are_fwd_position(monkeypatch):
    """The sub-stages the step runs one by one are mjx.fwd_position's, in its order, and
    a stage that disappears from MJX is named."""
    bundle = build_model(Scenario())
    m = bundle.mjx_model
    d = mjx_compat.mjx.make_data(m)
    assert mjx_compat.euler_factorises(m)  # the scenario keeps Euler's implicit damping
    staged = d
    for name in mjx_compat.POSITION_STAGES:
        staged = mjx_compat.position_stage(name)(m, staged)
    whole = mjx_compat.mjx.fwd_position(m, d)
    for field in ("xpos", "xmat", "cdof", "subtree_com", "site_xpos"):
        assert (getattr(staged, field) == getattr(whole, field)).all(), field
    monkeypatch.delattr(mjx_compat._smooth, "crb")
    with pytest.raises(RuntimeError, match="crb"):
        mjx_compat.check_mjx(m, d)
