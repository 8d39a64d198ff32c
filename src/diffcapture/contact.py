"""Plate-target contact: a smooth penalty law in the plane, and MJX's own contact forces.

The penalty law (Contact.law = "penalty") treats each plate and the target as rectangles
in the x-y plane. Every corner of one that lies inside the other is a contact point; its
penetration d is the distance to the nearest face of the other, the normal that face's
outward normal. The normal force is the Adams-style impact law

    F_n = k d^e + c(d) d',   c(d) = c_max * smoothstep(d / d_max),   F_n >= 0,

so the force is continuous at first touch, and friction is Coulomb smoothed by tanh. The
forces are applied as equal and opposite external wrenches (xfrc_applied) at the contact
point of both bodies, so momentum is exchanged exactly.

All functions are pure and differentiable; square roots are guarded so that their
gradients stay finite at zero.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from diffcapture.jacobians import point_jacobian
from diffcapture.mjcf import ModelBundle
from diffcapture.mjx_compat import constraint_rows, mjx
from diffcapture.smallmath import dot, matvec, pick, place, smallest, total_of


def safe_norm(v: jax.Array, axis: int = -1) -> jax.Array:
    """Euclidean norm whose gradient is 0 (not NaN) at the zero vector."""
    v = jnp.moveaxis(v, axis, -1)
    sq = dot(v, v)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def cross2(a: jax.Array, b: jax.Array) -> jax.Array:
    """z component of a x b for plane vectors."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def box_corners(center: jax.Array, rot: jax.Array, half: jax.Array) -> jax.Array:
    """The four corners (4, 2) of a rectangle with half extents `half` (2,)."""
    signs = jnp.array([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]])
    return center + matvec(rot, signs * half)


def point_box_query(p: jax.Array, center: jax.Array, rot: jax.Array, half: jax.Array):
    """Penetration of point p into a rectangle, the outward normal, and signed distance.

    Returns (depth, normal, signed_distance): depth >= 0 is the distance to the nearest
    face when p is inside (0 outside); normal is that face's outward normal (world);
    signed_distance is the Euclidean distance to the rectangle outside and -depth inside.
    """
    local = matvec(rot.T, p - center)
    to_face = half - jnp.abs(local)  # > 0 on both axes iff inside
    inside = (to_face[0] > 0) & (to_face[1] > 0)
    axis_is_x = to_face[0] < to_face[1]
    depth_inside = jnp.where(axis_is_x, to_face[0], to_face[1])
    sign = jnp.where(axis_is_x, jnp.sign(local[0]), jnp.sign(local[1]))
    sign = jnp.where(sign == 0, 1.0, sign)
    local_normal = jnp.where(axis_is_x, jnp.array([1.0, 0.0]), jnp.array([0.0, 1.0])) * sign
    normal = matvec(rot, local_normal)
    outside_distance = safe_norm(jnp.maximum(-to_face, 0.0))
    depth = jnp.where(inside, depth_inside, 0.0)
    signed = jnp.where(inside, -depth_inside, outside_distance)
    return depth, normal, signed


def impact_normal_force(params, depth: jax.Array, depth_rate: jax.Array) -> jax.Array:
    """F_n = k d^e + c_max * smoothstep(d / d_max) * d', clipped at 0 (no adhesion)."""
    touching = depth > 0
    # d = 1 where not touching keeps d^e and its derivatives in the exponent finite
    # (d^e log d at d = 0 would be NaN); those entries are masked out below.
    d = jnp.where(touching, depth, 1.0)
    x = jnp.clip(d / params.damping_depth, 0.0, 1.0)
    ramp = x * x * (3.0 - 2.0 * x)
    force = params.stiffness * d**params.exponent + params.damping * ramp * depth_rate
    return jnp.where(touching, jnp.maximum(force, 0.0), 0.0)


def _point_contacts(params, points, point_twist, box, box_twist):
    """Forces on `points` (n, 2) of one body from a rectangle `box` of another body.

    Twists are (v_com (2,), omega, com (2,)). Returns per-point forces (n, 2) on the
    point's body (the box's body receives the opposite) and signed distances (n,).
    """
    center, rot, half = box

    def one(p):
        depth, normal, signed = point_box_query(p, center, rot, half)
        v_p = point_twist[0] + point_twist[1] * jnp.array([-(p - point_twist[2])[1],
                                                           (p - point_twist[2])[0]])
        v_b = box_twist[0] + box_twist[1] * jnp.array([-(p - box_twist[2])[1],
                                                       (p - box_twist[2])[0]])
        v_rel = v_p - v_b
        tangent = jnp.array([-normal[1], normal[0]])
        f_n = impact_normal_force(params, depth, -dot(v_rel, normal))
        v_t = dot(v_rel, tangent)
        f_t = -params.friction * f_n * jnp.tanh(v_t / params.friction_velocity)
        return f_n * normal + f_t * tangent, signed

    return jax.vmap(one)(points)


def _planar_pose(d: mjx.Data, body: int):
    """Centre and orientation of a body's box: its frame's origin (the geometric centre;
    the centre of mass may sit elsewhere, `target.com_offset`)."""
    return d.xpos[body, :2], d.xmat[body, :2, :2]


def _planar_twist(m, d: mjx.Data, body: int):
    """(v_com, omega_z, com) of a body from its Jacobian at the centre of mass."""
    com = d.xipos[body]
    jacp, jacr = point_jacobian(m, d, com, body)
    return matvec(jacp[:, :2].T, d.qvel), dot(jacr[:, 2], d.qvel), com[:2]


def penalty_contact(bundle: ModelBundle, d: mjx.Data, params=None):
    """Penalty contact between each plate and the target, with the law's parameters
    `params` (a scenario.Contact or a physics.ContactParams; default the scenario's).

    Returns (xfrc_applied (nbody, 6), plate_forces (n_arms, 2) on each plate in the world
    frame, gaps (n_arms,) the signed plate-target distance, negative in penetration).
    """
    s, lay, m = bundle.scenario, bundle.layout, bundle.mj_model
    params = s.contact if params is None else params
    n = s.arms.n_arms
    plates = [int(b) for b in lay.plate_bodies]
    t_center, t_rot = _planar_pose(d, lay.target_body)
    t_half = jnp.full((2,), s.target.target_side / 2)
    t_twist = _planar_twist(m, d, lay.target_body)
    p_half = jnp.array([s.plate.plate_thickness / 2, s.plate.height / 2])
    poses = [_planar_pose(d, b) for b in plates]
    p_twists = [_planar_twist(m, d, b) for b in plates]
    # Every arm's 2 x 4 corner queries in one batch (one fused program rather than one
    # per arm and direction): the plate's corners against the target, the target's
    # corners against the plate, each point with its own body's and the box's twist.
    rows = []
    for k in range(n):
        p_center, p_rot = poses[k]
        plate_pts = box_corners(p_center, p_rot, p_half)
        target_pts = box_corners(t_center, t_rot, t_half)
        for pts, own, box in ((plate_pts, p_twists[k], (t_center, t_rot, t_half, *t_twist)),
                              (target_pts, t_twist, (p_center, p_rot, p_half, *p_twists[k]))):
            rows.append((pts, *(jnp.broadcast_to(x, (4,) + jnp.shape(x)) for x in
                                (*own, *box))))
    batch = [jnp.concatenate([r[i] for r in rows]) for i in range(len(rows[0]))]
    f_pts, signed = jax.vmap(
        lambda p, v, w, c, bc, br, bh, bv, bw, bcom: _point_contacts(
            params, p[None], (v, w, c), (bc, br, bh), (bv, bw, bcom)))(*batch)
    f_pts, signed = f_pts[:, 0].reshape(n, 2, 4, 2), signed[:, 0].reshape(n, 2, 4)
    # Each body's wrench (f_x, f_y, 0, 0, 0, tau_z) about its centre of mass, equal and
    # opposite at each point, summed here and placed once (no scatter into xfrc).
    wrenches, forces, gaps = {}, [], []
    target_body = int(lay.target_body)
    out_of_plane = jnp.zeros(3, d.qpos.dtype)  # f_z, tau_x, tau_y
    t_com = t_twist[2]
    for k in range(n):
        body, p_com = plates[k], p_twists[k][2]
        pts = batch[0].reshape(n, 8, 2)[k]
        # The forces on the plate at its own corners, then at the target's (kept as two
        # parts: a GPU would launch their concatenation as a kernel of its own).
        on_plate = (f_pts[k, 0], -f_pts[k, 1])
        corners = (pts[:4], pts[4:])
        f_total = total_of(on_plate)
        # Torques about each body's centre of mass, where MuJoCo applies xfrc_applied:
        # the target's may sit away from its box's centre (target.com_offset).
        tau_plate = total_of([cross2(p - p_com, f) for p, f in zip(corners, on_plate)])
        tau_target = total_of([cross2(p - t_com, -f) for p, f in zip(corners, on_plate)])
        for b, w in ((body, jnp.concatenate([f_total, out_of_plane, tau_plate[None]])),
                     (target_body,
                      jnp.concatenate([-f_total, out_of_plane, tau_target[None]]))):
            wrenches[b] = wrenches[b] + w if b in wrenches else w
        forces.append(f_total)
        gaps.append(smallest(signed[k]))
    bodies = sorted(wrenches)
    xfrc = place(jnp.stack([wrenches[b] for b in bodies]).astype(d.qpos.dtype), bodies,
                 m.nbody)
    return xfrc, jnp.stack(forces), jnp.stack(gaps)


def plate_target_gaps(bundle: ModelBundle, d: mjx.Data) -> jax.Array:
    """Signed plate-target distance per arm (m) from the geometry alone."""
    s, lay = bundle.scenario, bundle.layout
    t_center, t_rot = _planar_pose(d, lay.target_body)
    t_half = jnp.full((2,), s.target.target_side / 2)
    p_half = jnp.array([s.plate.plate_thickness / 2, s.plate.height / 2])
    gaps = []
    for k in range(s.arms.n_arms):
        p_center, p_rot = _planar_pose(d, int(lay.plate_bodies[k]))
        sd1 = jax.vmap(lambda p: point_box_query(p, t_center, t_rot, t_half)[2])(
            box_corners(p_center, p_rot, p_half))
        sd2 = jax.vmap(lambda p: point_box_query(p, p_center, p_rot, p_half)[2])(
            box_corners(t_center, t_rot, t_half))
        gaps.append(jnp.minimum(sd1.min(), sd2.min()))
    return jnp.stack(gaps)


def mjx_contact_plate_forces(bundle: ModelBundle, d: mjx.Data) -> jax.Array:
    """Contact force on each plate (n_arms, 2), world frame, from MJX's constraint solver.

    Each pair's constraint rows, weighted by their forces, give its generalized force;
    the target's x and y rows of it are the force on the target, the plate gets the
    opposite.
    """
    lay = bundle.layout
    efc_J, efc_force, contact = constraint_rows(d)
    n_rows = efc_J.shape[0]
    rows = jnp.arange(n_rows)
    out = []
    for k in range(bundle.scenario.arms.n_arms):
        geom = int(lay.plate_geoms[k])
        mine = (contact.geom[:, 0] == geom) | (contact.geom[:, 1] == geom)
        # Each contact owns the rows [efc_address, efc_address + width): one for a
        # frictionless contact (condim 1), 2 (condim - 1) for a pyramidal cone.
        width = jnp.where(contact.dim == 1, 1, 2 * (contact.dim - 1))
        start = contact.efc_address
        in_rows = (rows[None, :] >= start[:, None]) & (rows[None, :] < (start + width)[:, None])
        row_mask = jnp.any(in_rows & mine[:, None] & (start[:, None] >= 0), axis=0)
        qfrc = (efc_J * (efc_force * row_mask)[:, None]).sum(0)
        out.append(-pick(qfrc, lay.target_dofs[:2]))
    return jnp.stack(out)
