"""The declared outcome model: ``P(S=1 | G, O)``, the one meaning of "stable".

A scenario declares one outcome model (``stability.outcome``); everything that predicts, observes
or scores a lift reads it here: the NumPyro stability model (:func:`probgrasp.models.stability_model`,
hence the planner's objective, eq. 4, the stop rules and the belief's ``P(S)``), and the simulator's
truth (:func:`lift_outcome`, the outcome of a lift at the *true* pose, drawn with this same
probability).  So a stated ``P(S)`` and the event it is scored against are the same event: if the
belief is the posterior, the share of lifts that hold equals the mean stated ``P(S)``.

The argument is the gripper pose in the object frame, ``r = (x, y, theta)`` (angle wrapped to
``[-90, 90)``, :func:`probgrasp.sim.relative_pose`), with per-axis scales ``w = stability.widths``:

``tolerance`` (the default: a real gripper's lift is close to deterministic given the pose)
    The lift holds when the grasp lies inside the tolerance ellipsoid
    ``q2 = sum((r_i / w_i)^2) <= 2 ln 2`` (the half-maximum of the paper's bump, so
    ``r_i = 1.177 w_i`` on each axis), except for a slip probability ``eps = stability.slip``
    either way: ``P(S=1) = eps + (1 - 2 eps) 1[inside]``.  ``P(S)`` of a belief is then
    ``eps + (1 - 2 eps)`` times its mass inside the region, and an observed failure removes
    (all but ``eps / (1 - eps)`` of) that region from the belief.
``soft`` (the paper's Fig. 3b, kept to reproduce the paper)
    ``P(S=1) = prod_i exp(-r_i^2 / 2 w_i^2)``: a lift is a coin with that heads probability.
``plateau``
    ``P(S=1) = prod_i sigmoid((w_i - |r_i|) / s_i)`` with ``s = stability.softness``: a flat
    plateau of half-widths ``w`` with logistic edges (differentiable everywhere).

Pure JAX; every function broadcasts over leading axes.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from probgrasp.sim.geometry import relative_pose
from probgrasp.sim.kinds import OUTCOMES

__all__ = ["HALF_MAXIMUM_Q2", "stable_log_prob", "stable_prob", "lift_outcome",
           "inside_tolerance"]

HALF_MAXIMUM_Q2 = 2.0 * math.log(2.0)  # q2 at which the soft bump is 1/2: the tolerance boundary


def _q2(rel, widths):
    wx, wy, wt = widths
    # three named terms rather than a reduction over the stacked axis: XLA fuses them into one
    # elementwise loop (1.8x faster over the planner's grasp x particle pairs)
    return (jnp.square(rel[..., 0] / wx) + jnp.square(rel[..., 1] / wy)
            + jnp.square(rel[..., 2] / wt))


def inside_tolerance(rel, widths):
    """``True`` where the relative pose ``rel`` lies inside the tolerance ellipsoid."""
    return _q2(rel, widths) <= HALF_MAXIMUM_Q2


def stable_log_prob(spec, rel):
    """``log P(S=1 | r)`` of the outcome model declared by ``spec`` (a scenario's ``stability``).

    ``spec`` needs ``outcome``, ``widths``, ``softness`` and ``slip``; ``rel`` is ``(..., 3)``.
    """
    if spec.outcome == "soft":
        return -0.5 * _q2(rel, spec.widths)
    if spec.outcome == "tolerance":
        eps = spec.slip
        return jnp.where(inside_tolerance(rel, spec.widths), math.log1p(-eps), math.log(eps))
    if spec.outcome == "plateau":
        half, soft = jnp.asarray(spec.widths), jnp.asarray(spec.softness)
        return jnp.sum(-jnp.logaddexp(0.0, -(half - jnp.abs(rel)) / soft), -1)
    raise ValueError(f"stability.outcome: expected one of {', '.join(OUTCOMES)}, got {spec.outcome!r}")


def stable_prob(spec, grasp, pose):
    """``P(S=1 | G=grasp, O=pose)`` (world poses, broadcast against each other)."""
    return jnp.exp(stable_log_prob(spec, relative_pose(grasp, pose)))


def lift_outcome(rng_key, spec, grasp, pose):
    """The simulator's truth: does a lift at ``grasp`` hold when the object is at ``pose``?

    Drawn with the declared probability :func:`stable_prob` at the true pose (seeded by
    ``rng_key``), so the simulated event is the one every stated ``P(S)`` predicts.  Returns a
    boolean array of the broadcast batch shape.
    """
    p = stable_prob(spec, grasp, pose)
    return jax.random.uniform(rng_key, jnp.shape(p), p.dtype) < p
