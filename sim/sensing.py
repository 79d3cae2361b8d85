"""Noisy tactile sensing and the ground-truth outcome of a grasp (the simulator's truth)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from probgrasp.sim.contact import contact
from probgrasp.sim.geometry import relative_pose

__all__ = ["sense", "grasp_outcome", "stability_tolerance"]


def sense(rng_key, shape, gripper, grasp, pose, noise_sd: float, contact_error: float = 0.0):
    """Close the gripper and read ``(distance, touched)``, each ``(..., 2)``.

    The generative process matches the tactile model: the touch flag is wrong with
    probability ``contact_error``; a touching finger reads ``d* + N(0, noise_sd^2)`` clipped at
    0 (a reading is a distance); a missed finger reads 0, its end of stroke.
    """
    c = contact(shape, gripper, grasp, pose)
    k_flip, k_noise = jax.random.split(rng_key)
    flip = jax.random.bernoulli(k_flip, contact_error, c.touched.shape)
    touched = c.touched ^ flip
    noise = noise_sd * jax.random.normal(k_noise, c.distance.shape, c.distance.dtype)
    distance = jnp.where(touched, jnp.maximum(c.distance + noise, 0.0), 0.0)
    return distance, touched


def stability_tolerance(widths, threshold: float = 0.5):
    """Per-axis tolerance at which the Gaussian stability model reaches ``threshold``.

    ``exp(-r^2 / 2 s^2) = threshold`` gives ``r = s sqrt(-2 ln threshold)``.
    """
    return tuple(w * math.sqrt(-2.0 * math.log(threshold)) for w in widths)


def grasp_outcome(shape, gripper, grasp, pose, tolerance):
    """Ground truth: is the grasp at the *true* object pose stable?

    Stable when both fingers touch, neither started inside the object, and the gripper pose in
    the object frame lies within the ellipsoid ``sum((r_i / tol_i)^2) <= 1`` (angle taken
    modulo 180 degrees).  Returns a boolean array of the batch shape.
    """
    c = contact(shape, gripper, grasp, pose)
    rel = relative_pose(grasp, pose)
    inside = jnp.sum(jnp.square(rel / jnp.asarray(tolerance)), -1) <= 1.0
    return inside & jnp.all(c.touched, -1) & jnp.all(c.valid, -1)
