"""The static structure of a planar tree, for the fused dynamics of `planar`.

`planar_tree(mj_model)` reads from a MuJoCo model what `planar`'s unrolled arithmetic
loops over (each body's parent, joints and the chain of dofs that move it; the sites;
the motors) and refuses, naming the reason, any model outside what that arithmetic
computes exactly: a joint other than a hinge about z or a slide in the x-y plane, a
frame turned about another axis, a constraint of any kind (MuJoCo's contacts
included), an actuator other than an unlimited motor on a joint or a site, another
integrator than Euler.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from diffcapture.mjx_compat import dense_mass_matrix

_HINGE = int(mujoco.mjtJoint.mjJNT_HINGE)
_SLIDE = int(mujoco.mjtJoint.mjJNT_SLIDE)


@dataclass(frozen=True)
class Joint:
    """One hinge (about +-z) or slide (in the x-y plane) joint of a body."""

    index: int
    hinge: bool
    qpos: int  # address in qpos
    dof: int  # address in qvel


@dataclass(frozen=True)
class Actuator:
    """A motor: on a joint (`dof`) or on a site (`site`, force and torque in its frame)."""

    dof: int | None
    site: int | None


@dataclass(frozen=True)
class PlanarTree:
    """The static structure of a planar model: what the unrolled arithmetic loops over.

    Bodies are in MuJoCo's order (a parent before its children); `chain[b]` lists the
    dofs that move body b, root first and in joint order within a body; `dof_joint[i]`
    is the joint of dof i.
    """

    nbody: int
    nv: int
    parent: tuple[int, ...]
    root: tuple[int, ...]
    joints: tuple[tuple[Joint, ...], ...]
    chain: tuple[tuple[int, ...], ...]
    dof_body: tuple[int, ...]
    dof_joint: tuple[Joint, ...]
    site_body: tuple[int, ...]
    actuators: tuple[Actuator, ...]
    spring_on: bool
    damper_on: bool
    gravity_on: bool
    eulerdamp_on: bool


def _about_z(quats: np.ndarray) -> bool:
    return bool(np.all(np.abs(np.asarray(quats)[:, 1:3]) == 0.0))


def planar_tree(mj_model: mujoco.MjModel) -> PlanarTree:
    """The structure of `mj_model`, or ValueError naming what makes it not a planar tree
    that this module computes exactly (a joint type or axis, a rotated frame, a
    constraint, an actuator kind, an integrator)."""
    m = mj_model

    def refuse(why: str):
        raise ValueError(f"simulation.dynamics = 'fused' needs a planar tree: {why}; "
                         "use simulation.dynamics = 'mjx'")

    if m.opt.integrator != int(mujoco.mjtIntegrator.mjINT_EULER):
        refuse("the integrator is not Euler")
    for j in range(m.njnt):
        t, axis = int(m.jnt_type[j]), np.asarray(m.jnt_axis[j])
        if t == _HINGE and not (axis[0] == 0 and axis[1] == 0 and abs(axis[2]) == 1):
            refuse(f"hinge joint {j} does not turn about z (axis {axis.tolist()})")
        if t == _SLIDE and axis[2] != 0:
            refuse(f"slide joint {j} leaves the x-y plane (axis {axis.tolist()})")
        if t not in (_HINGE, _SLIDE):
            refuse(f"joint {j} is neither a hinge nor a slide")
        if m.jnt_limited[j] or m.jnt_actfrclimited[j]:
            refuse(f"joint {j} has a range or an actuator force limit")
    for name, quats in (("body_quat", m.body_quat), ("body_iquat", m.body_iquat),
                        ("site_quat", m.site_quat)):
        if len(quats) and not _about_z(quats):
            refuse(f"a {name} turns about an axis other than z")
    for name, count in (("equality constraints", m.neq), ("tendons", m.ntendon),
                        ("mocap bodies", m.nmocap), ("activations", m.na)):
        if count:
            refuse(f"the model has {name}")
    if not (m.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_CONTACT)):
        if m.npair or (np.any(m.geom_contype) and np.any(m.geom_conaffinity)):
            refuse("MuJoCo's contacts are on (contact.law = 'mjx')")
    if np.any(m.body_gravcomp != 0):
        refuse("a body has gravity compensation")
    if m.opt.density or m.opt.viscosity:
        refuse("the fluid model is on")
    actuators = []
    for a in range(m.nu):
        trn, target = int(m.actuator_trntype[a]), int(m.actuator_trnid[a, 0])
        motor = (m.actuator_dyntype[a] == int(mujoco.mjtDyn.mjDYN_NONE)
                 and m.actuator_gaintype[a] == int(mujoco.mjtGain.mjGAIN_FIXED)
                 and m.actuator_biastype[a] == int(mujoco.mjtBias.mjBIAS_NONE))
        if not motor or m.actuator_ctrllimited[a] or m.actuator_forcelimited[a]:
            refuse(f"actuator {a} is not an unlimited motor")
        if trn == int(mujoco.mjtTrn.mjTRN_JOINT):
            actuators.append(Actuator(dof=int(m.jnt_dofadr[target]), site=None))
        elif trn == int(mujoco.mjtTrn.mjTRN_SITE) and m.actuator_trnid[a, 1] == -1:
            actuators.append(Actuator(dof=None, site=target))
        else:
            refuse(f"actuator {a} acts neither on a joint nor on one site")
    if not dense_mass_matrix(m):
        refuse("MJX would keep a sparse mass matrix for it")

    joints: list[list[Joint]] = [[] for _ in range(m.nbody)]
    for j in range(m.njnt):
        joints[int(m.jnt_bodyid[j])].append(Joint(
            index=j, hinge=int(m.jnt_type[j]) == _HINGE, qpos=int(m.jnt_qposadr[j]),
            dof=int(m.jnt_dofadr[j])))
    parent = tuple(int(p) for p in m.body_parentid)
    chain: list[tuple[int, ...]] = [()]
    for b in range(1, m.nbody):
        if parent[b] >= b:
            refuse("a body comes before its parent")
        chain.append(chain[parent[b]] + tuple(jt.dof for jt in joints[b]))
    dof_joint = [None] * m.nv
    for body_joints in joints:
        for jt in body_joints:
            dof_joint[jt.dof] = jt
    flags = int(m.opt.disableflags)
    return PlanarTree(
        nbody=int(m.nbody), nv=int(m.nv), parent=parent,
        root=tuple(int(r) for r in m.body_rootid),
        joints=tuple(tuple(js) for js in joints), chain=tuple(chain),
        dof_body=tuple(int(b) for b in m.dof_bodyid), dof_joint=tuple(dof_joint),
        site_body=tuple(int(b) for b in m.site_bodyid), actuators=tuple(actuators),
        spring_on=not flags & int(mujoco.mjtDisableBit.mjDSBL_SPRING),
        damper_on=not flags & int(mujoco.mjtDisableBit.mjDSBL_DAMPER),
        gravity_on=not flags & int(mujoco.mjtDisableBit.mjDSBL_GRAVITY),
        eulerdamp_on=not flags & int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP))
