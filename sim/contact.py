"""Contact distances of a parallel-jaw gripper closing on a convex object (paper Sec. IV).

Definition (``docs/architecture.md``): with gripper centre ``c``, closing axis
``u = (-sin theta, cos theta)`` and finger line ``v = (cos theta, sin theta)``, the fingers sweep
the strip ``|(p - c)·v| <= w/2``.  Finger 1 approaches from ``+u`` and stops at
``d1 = max (p - c)·u``, finger 2 from ``-u`` at ``d2 = max -(p - c)·u``, over object points ``p``
in the strip.

Beyond the paper (which excluded them) corners, short sides and misses are handled:

* the maximum of a linear function over (polygon ∩ strip) is attained at a polygon vertex inside
  the strip or where an edge crosses a strip boundary, so those candidates are enumerated;
* a finger **misses** when the strip does not meet the object, or when the object lies wholly
  beyond the centre line for that finger (the finger runs its full stroke to the centre).  A miss
  reads distance ``0.0`` (end of stroke), finite, never NaN;
* a grasp is **invalid** when a finger's start position (``max_opening`` from ``c``) already lies
  inside the object (``d > max_opening``); its distance is clipped to ``max_opening``.

The candidates are written as a Python loop over the (static) vertices with elementwise
``jnp`` operations only, so XLA fuses the whole evaluation into one pass over the batch.
Gradients are finite everywhere (guarded divisions, finite sentinels).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from sim.shapes import ParallelJawGripper

__all__ = ["Contact", "contact", "contact_distances", "long_side_distances"]

_BIG = 1e6


class Contact(NamedTuple):
    """Outcome of closing both fingers; every field has shape ``(..., 2)`` (finger axis last)."""

    distance: jax.Array  # contact distance from the gripper centre, 0 on a miss
    touched: jax.Array  # bool, the finger stopped on the object
    valid: jax.Array  # bool, the finger did not start inside the object


def contact(shape, gripper: ParallelJawGripper, grasp, pose) -> Contact:
    """Close the gripper at world pose ``grasp`` on ``shape`` at world pose ``pose``.

    Parameters
    ----------
    shape : Rectangle or ConvexPolygon
    gripper : ParallelJawGripper
    grasp, pose : array_like, shape ``(..., 3)``
        ``(x, y, theta_deg)``; leading axes broadcast against each other.
    """
    grasp = jnp.asarray(grasp)
    pose = jnp.asarray(pose)
    dtype = jnp.result_type(grasp, pose, float)
    # Gripper centre and axes in the object frame (work relative to the object: fewer ops).
    to = jnp.deg2rad(pose[..., 2])
    co, so = jnp.cos(to), jnp.sin(to)
    dx = grasp[..., 0] - pose[..., 0]
    dy = grasp[..., 1] - pose[..., 1]
    cx = co * dx + so * dy
    cy = -so * dx + co * dy
    phi = jnp.deg2rad(grasp[..., 2] - pose[..., 2])
    cp, sp = jnp.cos(phi), jnp.sin(phi)
    half_w = jnp.asarray(gripper.finger_width, dtype) / 2
    verts = shape.vertices()
    k = verts.shape[0]

    # Vertex coordinates in the gripper frame: s along the finger line v, t along closing axis u.
    s_list, t_list = [], []
    for i in range(k):
        px = verts[i, 0] - cx
        py = verts[i, 1] - cy
        s_list.append(cp * px + sp * py)
        t_list.append(-sp * px + cp * py)

    tmax = jnp.full(jnp.shape(cx), -_BIG, dtype)
    tmin = jnp.full(jnp.shape(cx), _BIG, dtype)
    for i in range(k):
        si, ti = s_list[i], t_list[i]
        inside = jnp.abs(si) <= half_w
        tmax = jnp.where(inside, jnp.maximum(tmax, ti), tmax)
        tmin = jnp.where(inside, jnp.minimum(tmin, ti), tmin)
        sj, tj = s_list[(i + 1) % k], t_list[(i + 1) % k]
        ds = sj - si
        for bound in (half_w, -half_w):
            crosses = (si - bound) * (sj - bound) < 0
            safe_ds = jnp.where(crosses, ds, 1.0)
            tb = ti + (bound - si) / safe_ds * (tj - ti)
            tmax = jnp.where(crosses, jnp.maximum(tmax, tb), tmax)
            tmin = jnp.where(crosses, jnp.minimum(tmin, tb), tmin)

    meets = tmax > -_BIG / 2
    raw = jnp.stack([tmax, -tmin], -1)  # finger 1 along +u, finger 2 along -u
    touched = meets[..., None] & (raw > 0)
    opening = jnp.asarray(gripper.max_opening, dtype)
    valid = ~touched | (raw <= opening)
    distance = jnp.where(touched, jnp.minimum(raw, opening), 0.0)
    return Contact(distance.astype(dtype), touched, valid)


def contact_distances(shape, gripper: ParallelJawGripper, grasp, pose):
    """``(distances, touched)``, each ``(..., 2)``: see :func:`contact`."""
    c = contact(shape, gripper, grasp, pose)
    return c.distance, c.touched


def long_side_distances(rectangle, gripper: ParallelJawGripper, grasp, pose):
    """Closed form for a strip that lies wholly on both long sides of a rectangle.

    ``d1 = (b - c'_y)/cos(phi) + (w/2)|tan(phi)|`` and ``d2 = (b + c'_y)/cos(phi) + (w/2)|tan(phi)|``
    with ``b`` the half-width, ``c'`` the gripper centre in the object frame and
    ``phi = theta - theta0`` (architecture doc).  A test oracle, valid only in that regime.
    """
    grasp, pose = jnp.asarray(grasp), jnp.asarray(pose)
    to = jnp.deg2rad(pose[..., 2])
    dx = grasp[..., 0] - pose[..., 0]
    dy = grasp[..., 1] - pose[..., 1]
    cy = -jnp.sin(to) * dx + jnp.cos(to) * dy
    phi = jnp.deg2rad(grasp[..., 2] - pose[..., 2])
    b = rectangle.width / 2
    extra = gripper.finger_width / 2 * jnp.abs(jnp.tan(phi))
    return jnp.stack([(b - cy) / jnp.cos(phi) + extra, (b + cy) / jnp.cos(phi) + extra], -1)
