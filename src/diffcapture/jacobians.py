"""Point Jacobians with their dof masks built once in numpy.

MJX's `jac` and `jac_dot` find the dofs that move a body with a scan over the body tree
on every call; on a GPU at batch 1 those sequential scans are a large share of a step.
The masks depend on the model only, so here they are numpy constants and the Jacobians
are a few fused array operations. Same formulas as MJX (support.jac, support.jac_dot) for
hinge and slide joints, which are all this model has.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from diffcapture.mjx_compat import mjx
from diffcapture.smallmath import matvec


@functools.lru_cache(maxsize=None)
def _ancestor_dofs_cached(parent: tuple, dof_body: tuple, body: int) -> np.ndarray:
    chain = set()
    b = body
    while b > 0:
        chain.add(b)
        b = parent[b]
    return np.array([db in chain for db in dof_body], dtype=bool)


def ancestor_dofs(mj_model: mujoco.MjModel, body: int) -> np.ndarray:
    """(nv,) bool: the dofs whose motion moves `body` (its own and its ancestors')."""
    return _ancestor_dofs_cached(tuple(int(p) for p in mj_model.body_parentid),
                                 tuple(int(b) for b in mj_model.dof_bodyid), int(body))


def _check_joint_types(mj_model: mujoco.MjModel) -> None:
    allowed = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
    if not all(int(t) in allowed for t in mj_model.jnt_type):
        raise ValueError("jacobians.py handles hinge and slide joints only")


def point_jacobian(mj_model: mujoco.MjModel, d: mjx.Data, point: jax.Array, body: int):
    """(jacp, jacr), each (nv, 3): world velocity of `point` fixed to `body` is jacp^T q'."""
    _check_joint_types(mj_model)
    mask = jnp.asarray(ancestor_dofs(mj_model, body), d.qpos.dtype)[:, None]
    root = int(mj_model.body_rootid[body])
    offset = point - d.subtree_com[root]
    ang, lin = d.cdof[:, :3], d.cdof[:, 3:]
    return (lin + jnp.cross(ang, offset)) * mask, ang * mask


def point_jacobian_dot(mj_model: mujoco.MjModel, d: mjx.Data, point: jax.Array, body: int):
    """Time derivatives (jacp', jacr') of `point_jacobian`, from cdof_dot (after com_vel)."""
    _check_joint_types(mj_model)
    mask = jnp.asarray(ancestor_dofs(mj_model, body), d.qpos.dtype)[:, None]
    root = int(mj_model.body_rootid[body])
    offset = point - d.subtree_com[root]
    point_vel = d.cvel[body, 3:] - jnp.cross(offset, d.cvel[body, :3])
    ang_dot, lin_dot = d.cdof_dot[:, :3], d.cdof_dot[:, 3:]
    jacp = lin_dot + jnp.cross(ang_dot, offset) + jnp.cross(d.cdof[:, :3], point_vel)
    return jacp * mask, ang_dot * mask


def wrench_to_qfrc(mj_model: mujoco.MjModel, d: mjx.Data, body: int, force: jax.Array,
                   torque: jax.Array) -> jax.Array:
    """Generalized force (nv,) of a force (3,) through the body's centre of mass and a
    torque (3,): what MuJoCo does with one row of xfrc_applied."""
    jacp, jacr = point_jacobian(mj_model, d, d.xipos[body], body)
    return matvec(jacp, force) + matvec(jacr, torque)
