"""SE(2) poses ``(x, y, theta_deg)`` with batch shape ``(..., 3)``.

Angles are in degrees at every public boundary (paper convention); radians are used only
inside a function.
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = [
    "wrap_deg",
    "wrap_half_turn",
    "rotation",
    "compose",
    "inverse",
    "transform_points",
    "relative_pose",
]


def wrap_deg(angle):
    """Wrap an angle in degrees to ``[-180, 180)``.

    ``angle - 360 floor((angle + 180) / 360)``: a multiply, a floor and a fused multiply-add
    instead of ``jnp.mod``'s remainder and sign fix-ups (15 % faster over the planner's
    grasp x particle pairs, where the stability model wraps every pair's angle).
    """
    angle = jnp.asarray(angle)
    return angle - 360.0 * jnp.floor((angle + 180.0) * (1.0 / 360.0))


def wrap_half_turn(angle):
    """Wrap an angle in degrees to ``[-90, 90)``.

    A parallel-jaw grasp is unchanged by a 180-degree turn (the fingers swap), so grasp
    orientations relative to an object are only defined modulo 180 degrees.
    """
    angle = jnp.asarray(angle)
    return angle - 180.0 * jnp.floor((angle + 90.0) * (1.0 / 180.0))


def rotation(theta_deg):
    """Rotation matrices ``(..., 2, 2)`` for angles in degrees."""
    t = jnp.deg2rad(theta_deg)
    c, s = jnp.cos(t), jnp.sin(t)
    return jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)


def compose(a, b):
    """Pose composition ``a ∘ b``: pose ``b`` expressed in frame ``a``, mapped to the world."""
    a, b = jnp.broadcast_arrays(jnp.asarray(a), jnp.asarray(b))
    t = jnp.deg2rad(a[..., 2])
    c, s = jnp.cos(t), jnp.sin(t)
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return jnp.stack([x, y, wrap_deg(a[..., 2] + b[..., 2])], -1)


def inverse(p):
    """Inverse pose: ``compose(p, inverse(p)) == identity``."""
    p = jnp.asarray(p)
    t = jnp.deg2rad(p[..., 2])
    c, s = jnp.cos(t), jnp.sin(t)
    x = -(c * p[..., 0] + s * p[..., 1])
    y = -(-s * p[..., 0] + c * p[..., 1])
    return jnp.stack([x, y, wrap_deg(-p[..., 2])], -1)


def transform_points(pose, points):
    """Map points ``(..., 2)`` given in the frame ``pose`` ``(..., 3)`` to the world frame.

    Leading axes broadcast (add an axis to ``pose`` to map many points per pose).
    """
    pose, points = jnp.asarray(pose), jnp.asarray(points)
    t = jnp.deg2rad(pose[..., 2])
    c, s = jnp.cos(t), jnp.sin(t)
    x = pose[..., 0] + c * points[..., 0] - s * points[..., 1]
    y = pose[..., 1] + s * points[..., 0] + c * points[..., 1]
    return jnp.stack([x, y], -1)


def relative_pose(grasp, obj):
    """Gripper pose expressed in the object frame (``inverse(obj) ∘ grasp``).

    The angle is wrapped to ``[-90, 90)``: the 180-degree symmetry of a parallel-jaw grasp.
    This is the argument of the stability model ``P(S|G,O)``.  Written out rather than as
    ``compose(inverse(obj), grasp)`` so that the rotation of ``obj`` is computed at the
    shape of ``obj``: with grasps ``(M, 1, 3)`` against particles ``(N, 3)`` the cosines are
    taken ``N`` times, not ``M x N`` (3x faster for the planner's objective).
    """
    grasp, obj = jnp.asarray(grasp), jnp.asarray(obj)
    t = jnp.deg2rad(obj[..., 2])
    c, s = jnp.cos(t), jnp.sin(t)
    dx = grasp[..., 0] - obj[..., 0]
    dy = grasp[..., 1] - obj[..., 1]
    x = c * dx + s * dy
    y = -s * dx + c * dy
    return jnp.stack([x, y, wrap_half_turn(grasp[..., 2] - obj[..., 2])], -1)
