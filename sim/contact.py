"""Contact distances of a parallel-jaw gripper closing on a convex object (paper Sec. IV).

Definition (``docs/architecture.md``): with gripper centre ``c``, closing axis
``u = (-sin theta, cos theta)`` and finger line ``v = (cos theta, sin theta)``, the fingers sweep
the strip ``|(p - c)·v| <= w/2``.  Finger 1 approaches from ``+u`` and stops at
``d1 = max (p - c)·u``, finger 2 from ``-u`` at ``d2 = max -(p - c)·u``, over object points ``p``
in the strip.

Beyond the paper (which excluded them) corners, short sides and misses are handled:

* a finger **misses** when the strip does not meet the object, or when the object lies wholly
  beyond the centre line for that finger (the finger runs its full stroke to the centre).  A miss
  reads distance ``0.0`` (end of stroke), finite, never NaN;
* a grasp is **invalid** when a finger's start position (``max_opening`` from ``c``) already lies
  inside the object (``d > max_opening``); its distance is clipped to ``max_opening``.

Two evaluation paths give the same answer (both are checked against a brute-force oracle in
``tests/test_contact.py``):

* :class:`~sim.shapes.Rectangle`: a closed form.  In the gripper frame the upper boundary of
  the rectangle is ``U(s) = t_top + min(k1/|sin phi|, -k2/|cos phi|) * (s - s_top)`` (two edges
  through the top vertex), concave, so ``d1 = U(clip(s_top, strip ∩ shadow))``; the rectangle's
  central symmetry gives ``d2`` by negating the object centre.  Written relative to the top vertex
  so nothing cancels when an edge is nearly parallel to the closing axis.
* :class:`~sim.shapes.ConvexPolygon`: the maximum of a linear function over (polygon ∩ strip)
  is attained at a vertex inside the strip or where an edge crosses a strip boundary; the
  candidates are enumerated with a Python loop over the static vertices.

Performance (``python -m benchmarks.bench_contact``): XLA:CPU fuses producers into every consumer, so
without care the trigonometry and the whole chain would be recomputed for each of the three
outputs and each finger.  ``optimization_barrier`` materialises ``cos``/``sin`` of the angles and
the raw ``(..., 2)`` distances once; the three outputs are then cheap passes over that array.
Gradients are finite everywhere (guarded divisions, finite sentinels).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from probgrasp.sim.shapes import ConvexPolygon, ParallelJawGripper, Rectangle

__all__ = ["Contact", "contact", "contact_distances", "long_side_distances", "raw_distances"]

_BIG = 1e6
_MISS = -1.0  # raw sentinel of a finger whose strip does not meet the object (any value <= 0)
_EPS = 1e-12  # guards |sin|, |cos| in divisions; 1/_EPS^2 stays finite in float32


class Contact(NamedTuple):
    """Outcome of closing both fingers; every field has shape ``(..., 2)`` (finger axis last)."""

    distance: jax.Array  # contact distance from the gripper centre, 0 on a miss
    touched: jax.Array  # bool, the finger stopped on the object
    valid: jax.Array  # bool, the finger did not start inside the object


def _frame(grasp, pose):
    """Object centre in the gripper frame ``(s0, t0)`` and ``cos/sin`` of ``phi = theta - theta0``.

    Two trig calls per angle; ``phi``'s are formed from them by the angle-difference identities
    (a broadcast grasp's trig is then computed once, not once per pose).
    """
    tg = jnp.deg2rad(grasp[..., 2])
    to = jnp.deg2rad(pose[..., 2])
    # materialise the trig: otherwise each fused consumer (two fingers, three outputs) redoes it
    cg, sg, co, so = jax.lax.optimization_barrier((jnp.cos(tg), jnp.sin(tg), jnp.cos(to), jnp.sin(to)))
    cp = cg * co + sg * so
    sp = sg * co - cg * so
    dx = pose[..., 0] - grasp[..., 0]
    dy = pose[..., 1] - grasp[..., 1]
    s0 = cg * dx + sg * dy
    t0 = cg * dy - sg * dx
    return s0, t0, cp, sp


# compare-and-select: XLA's min/max propagate NaN at ~3 extra vector ops each; the operands here
# are finite whenever the inputs are (a NaN pose still gives NaN through t_c)
def _min(x, y):
    return jnp.where(x < y, x, y)


def _max(x, y):
    return jnp.where(x > y, x, y)


def _rectangle_raw(shape: Rectangle, half_w, s0, t0, cp, sp, dtype):
    a = jnp.asarray(shape.length, dtype) / 2
    b = jnp.asarray(shape.width, dtype) / 2
    acp, asp = jnp.abs(cp), jnp.abs(sp)
    reach = a * acp + b * asp  # half-extent of the rectangle's shadow on the finger line
    # the top vertex (max t) is (x, y) = (-a sgn(sp), b sgn(cp)) in the object frame
    k1 = jnp.where(sp >= 0, cp, -cp)  # sgn(sp) cos(phi)
    k2 = jnp.where(cp >= 0, sp, -sp)  # sgn(cp) sin(phi)
    s_top = b * k2 - a * k1  # relative to the object centre
    t_top = a * asp + b * acp
    slope1 = k1 / jnp.maximum(asp, _EPS)  # edge x = -a sgn(sp), steep when phi ~ 0
    slope2 = -k2 / jnp.maximum(acp, _EPS)  # edge y = b sgn(cp)

    def finger(s_c, t_c):
        # s_c, t_c: object centre in this finger's frame; strip |s| <= w/2 is |s_c + r| <= w/2
        r = _min(_max(s_top, _max(-half_w - s_c, -reach)), _min(half_w - s_c, reach))
        delta = r - s_top
        d = t_c + t_top + _min(slope1 * delta, slope2 * delta)
        return jnp.where(jnp.abs(s_c) <= half_w + reach, d, _MISS)

    # finger 2 sees the centrally symmetric rectangle from the other side: negate the centre
    return jnp.stack([finger(s0, t0), finger(-s0, -t0)], -1)


def _polygon_raw(shape, half_w, s0, t0, cp, sp, dtype):
    verts = jnp.asarray(shape.vertices(), dtype)
    k = verts.shape[0]
    # vertex coordinates in the gripper frame: s along the finger line v, t along closing axis u
    ss = [s0 + cp * verts[i, 0] + sp * verts[i, 1] for i in range(k)]
    ts = [t0 - sp * verts[i, 0] + cp * verts[i, 1] for i in range(k)]
    tmax = jnp.full(jnp.shape(s0), -_BIG, dtype)
    tmin = jnp.full(jnp.shape(s0), _BIG, dtype)
    for i in range(k):
        si, ti = ss[i], ts[i]
        inside = jnp.abs(si) <= half_w
        tmax = jnp.where(inside, jnp.maximum(tmax, ti), tmax)
        tmin = jnp.where(inside, jnp.minimum(tmin, ti), tmin)
        sj, tj = ss[(i + 1) % k], ts[(i + 1) % k]
        ds = sj - si
        for bound in (half_w, -half_w):
            crosses = (si - bound) * (sj - bound) < 0
            safe_ds = jnp.where(crosses, ds, 1.0)
            tb = ti + (bound - si) / safe_ds * (tj - ti)
            tmax = jnp.where(crosses, jnp.maximum(tmax, tb), tmax)
            tmin = jnp.where(crosses, jnp.minimum(tmin, tb), tmin)
    meets = tmax > -_BIG / 2
    return jnp.stack([jnp.where(meets, tmax, _MISS), jnp.where(meets, -tmin, _MISS)], -1)


def raw_distances(shape, gripper: ParallelJawGripper, grasp, pose):
    """Unclipped ``(d1, d2)`` ``(..., 2)``; ``<= 0`` for a finger that meets nothing before the centre.

    ``> max_opening`` means the finger started inside the object.  Prefer :func:`contact`.
    """
    grasp = jnp.asarray(grasp)
    pose = jnp.asarray(pose)
    dtype = jnp.result_type(grasp, pose, float)
    grasp, pose = grasp.astype(dtype), pose.astype(dtype)
    half_w = jnp.asarray(gripper.finger_width, dtype) / 2
    frame = _frame(grasp, pose)
    if isinstance(shape, Rectangle):
        return _rectangle_raw(shape, half_w, *frame, dtype)
    if isinstance(shape, ConvexPolygon):
        return _polygon_raw(shape, half_w, *frame, dtype)
    raise TypeError(f"shape: expected Rectangle or ConvexPolygon, got {type(shape).__name__}")


def contact(shape, gripper: ParallelJawGripper, grasp, pose) -> Contact:
    """Close the gripper at world pose ``grasp`` on ``shape`` at world pose ``pose``.

    Parameters
    ----------
    shape : Rectangle or ConvexPolygon
    gripper : ParallelJawGripper
    grasp, pose : array_like, shape ``(..., 3)``
        ``(x, y, theta_deg)``; leading axes broadcast against each other.

    Returns
    -------
    Contact
        ``distance`` (0 on a miss, clipped to ``max_opening``), ``touched``, ``valid``.
    """
    # one materialised (..., 2) array; the three outputs are cheap elementwise passes over it
    raw = jax.lax.optimization_barrier(raw_distances(shape, gripper, grasp, pose))
    opening = jnp.asarray(gripper.max_opening, raw.dtype)
    return Contact(jnp.clip(raw, 0.0, opening), raw > 0, raw <= opening)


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
