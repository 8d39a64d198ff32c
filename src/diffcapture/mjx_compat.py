"""The one place that touches MuJoCo MJX beyond its documented API.

Everything else imports `mjx` from here. What MJX does not (yet) expose publicly, and
this package needs, is wrapped below behind a name that says what it is for; when an MJX
release moves or renames one of these, `check_mjx()` (and the test that calls it) says
which one, instead of an AttributeError from inside a jitted step.

Relied on, beyond the public API:
- `solve_m(m, d, x)`: M^-1 x with the factorised mass matrix that MJX's position stage
  already computed (used to form the smooth acceleration without MJX's pass over every
  body in `fwd_acceleration`);
- `has_constraint_rows(d)`: whether the model has any constraint row (contacts, limits),
  decided at trace time from array shapes, so a contact-free step skips the solver;
- `constraint_rows(d)`: the constraint Jacobian, forces and contact list, to split MJX's
  contact forces by plate.
"""

from __future__ import annotations

import contextlib
import io

# mujoco.mjx prints a line on import when its optional Warp backend is absent; the JAX
# backend used here does not need it.
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401  (re-exported)
    from mujoco.mjx._src import smooth as _smooth

__all__ = ["mjx", "solve_m", "has_constraint_rows", "constraint_rows", "check_mjx"]


def solve_m(m: mjx.Model, d: mjx.Data, x):
    """M^-1 x from the mass-matrix factorisation in `d` (after `mjx.fwd_position`)."""
    return _smooth.solve_m(m, d, x)


def _impl(d: mjx.Data):
    return d._impl


def has_constraint_rows(d: mjx.Data) -> bool:
    """True when the model produces constraint rows (static: from array shapes)."""
    return _impl(d).efc_J.size != 0


def constraint_rows(d: mjx.Data):
    """(efc_J (rows, nv), efc_force (rows,), contact) of the constraint solver's output."""
    impl = _impl(d)
    return impl.efc_J, impl.efc_force, impl.contact


def check_mjx(m: mjx.Model, d: mjx.Data) -> None:
    """Raises RuntimeError naming the first internal this package relies on that the
    installed MJX no longer provides."""
    import mujoco

    where = f"mujoco {mujoco.__version__}"
    if not callable(getattr(_smooth, "solve_m", None)):
        raise RuntimeError(f"{where}: mujoco.mjx._src.smooth.solve_m is gone; "
                           "diffcapture.mjx_compat.solve_m needs a new source")
    impl = getattr(d, "_impl", None)
    for name in ("efc_J", "efc_force", "contact"):
        if not hasattr(impl, name):
            raise RuntimeError(f"{where}: mjx.Data._impl.{name} is gone; "
                               "diffcapture.mjx_compat needs a new source for it")
    for name in ("geom", "dim", "efc_address"):
        if not hasattr(impl.contact, name):
            raise RuntimeError(f"{where}: mjx.Data._impl.contact.{name} is gone; "
                               "diffcapture.mjx_compat needs a new source for it")
