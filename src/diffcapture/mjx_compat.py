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
  contact forces by plate;
- `position_stage(name)`: one sub-stage of `mjx.fwd_position` (POSITION_STAGES, MJX's
  order), so the step can leave out the mass-matrix factorisation where Euler's implicit
  damping factorises M + dt D anyway, and the profiler can time each sub-stage;
- `euler_factorises(m)`: whether `mjx.euler` factorises M + dt D itself (implicit joint
  damping on), decided from the model's flags at trace time;
- `dense_mass_matrix(mj_model)` and `with_mass_matrix(d, M)`: whether MJX keeps the
  model's joint-space inertia dense, and the data with that dense matrix written where
  `mjx.full_m` and MJX's stages read it (the fused planar dynamics, `planar`).
"""

from __future__ import annotations

import contextlib
import io

# mujoco.mjx prints a line on import when its optional Warp backend is absent; the JAX
# backend used here does not need it.
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401  (re-exported)
    from mujoco.mjx._src import collision_driver as _collision_driver
    from mujoco.mjx._src import constraint as _constraint
    from mujoco.mjx._src import smooth as _smooth
    from mujoco.mjx._src import support as _support

__all__ = ["mjx", "solve_m", "has_constraint_rows", "constraint_rows", "check_mjx",
           "POSITION_STAGES", "position_stage", "euler_factorises", "dense_mass_matrix",
           "with_mass_matrix"]

# mjx.fwd_position, stage by stage, in MJX's order: (name, module, attribute).
_POSITION_SOURCES = (
    ("kinematics", _smooth, "kinematics"), ("com_pos", _smooth, "com_pos"),
    ("camlight", _smooth, "camlight"), ("tendon", _smooth, "tendon"),
    ("crb", _smooth, "crb"), ("tendon_armature", _smooth, "tendon_armature"),
    ("factor_m", _smooth, "factor_m"), ("collision", _collision_driver, "collision"),
    ("make_constraint", _constraint, "make_constraint"),
    ("transmission", _smooth, "transmission"),
)
POSITION_STAGES = tuple(name for name, _, _ in _POSITION_SOURCES)


def solve_m(m: mjx.Model, d: mjx.Data, x):
    """M^-1 x from the mass-matrix factorisation in `d` (after `mjx.fwd_position`)."""
    return _smooth.solve_m(m, d, x)


def position_stage(name: str):
    """The sub-stage `name` of mjx.fwd_position (one of POSITION_STAGES): f(m, d) -> d.
    Running all of them in order is mjx.fwd_position."""
    for stage, module, attr in _POSITION_SOURCES:
        if stage == name:
            return getattr(module, attr)
    raise ValueError(f"position stage {name!r}: allowed {', '.join(POSITION_STAGES)}")


def euler_factorises(m: mjx.Model) -> bool:
    """True when mjx.euler integrates joint damping implicitly, i.e. factorises
    M + dt D and solves qfrc_smooth + qfrc_constraint with it (so it never reads d.qacc
    nor the factorisation of M from the position stage)."""
    return not (int(m.opt.disableflags) & int(mjx.DisableBit.EULERDAMP))


def dense_mass_matrix(mj_model) -> bool:
    """True when MJX stores this model's mass matrix as a dense (nv, nv) array."""
    return not _support.is_sparse(mj_model)


def with_mass_matrix(d: mjx.Data, M) -> mjx.Data:
    """d with the dense mass matrix M (nv, nv) where MJX keeps it (dense models only)."""
    return d.tree_replace({"_impl.M": M})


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
    for stage, module, attr in _POSITION_SOURCES:
        if not callable(getattr(module, attr, None)):
            raise RuntimeError(f"{where}: {module.__name__}.{attr} is gone; "
                               f"diffcapture.mjx_compat.position_stage({stage!r}) needs "
                               "a new source")
    import inspect
    import re

    from mujoco.mjx._src import forward as _forward
    calls = re.findall(r"\.(\w+)\(m, d\)", inspect.getsource(_forward.fwd_position))
    if tuple(calls) != POSITION_STAGES:
        raise RuntimeError(f"{where}: mjx.fwd_position's stages are {calls}, not "
                           f"{list(POSITION_STAGES)}; diffcapture.mjx_compat."
                           "POSITION_STAGES needs updating")
    euler_src = inspect.getsource(_forward.euler)
    if "factor_m" not in euler_src or "EULERDAMP" not in euler_src:
        raise RuntimeError(f"{where}: mjx.euler no longer factorises M + dt D under "
                           "EULERDAMP; diffcapture.mjx_compat.euler_factorises needs "
                           "a new rule")
    if not callable(getattr(_support, "is_sparse", None)):
        raise RuntimeError(f"{where}: mujoco.mjx._src.support.is_sparse is gone; "
                           "diffcapture.mjx_compat.dense_mass_matrix needs a new source")
    impl = getattr(d, "_impl", None)
    if not hasattr(impl, "M"):
        raise RuntimeError(f"{where}: mjx.Data._impl.M is gone; "
                           "diffcapture.mjx_compat.with_mass_matrix needs a new source")
    for name in ("efc_J", "efc_force", "contact"):
        if not hasattr(impl, name):
            raise RuntimeError(f"{where}: mjx.Data._impl.{name} is gone; "
                               "diffcapture.mjx_compat needs a new source for it")
    for name in ("geom", "dim", "efc_address"):
        if not hasattr(impl.contact, name):
            raise RuntimeError(f"{where}: mjx.Data._impl.contact.{name} is gone; "
                               "diffcapture.mjx_compat needs a new source for it")
