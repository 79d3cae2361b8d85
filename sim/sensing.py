"""Noisy tactile sensing (the simulator's readings; its lift outcome is :mod:`probgrasp.sim.outcome`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from probgrasp.sim.contact import contact

__all__ = ["sense"]


def sense(rng_key, shape, gripper, grasp, pose, noise_sd: float, contact_error: float = 0.0):
    """Close the gripper and read ``(distance, touched)``, each ``(..., 2)``.

    The generative process matches the tactile model: the touch flag is wrong with
    probability ``contact_error``; a touching finger reads ``d* + N(0, noise_sd^2)`` clipped to
    ``[0, max_opening]`` (a reading is a distance inside the stroke); a missed finger reads 0,
    its end of stroke.
    """
    c = contact(shape, gripper, grasp, pose)
    k_flip, k_noise = jax.random.split(rng_key)
    flip = jax.random.bernoulli(k_flip, contact_error, c.touched.shape)
    touched = c.touched ^ flip
    noise = noise_sd * jax.random.normal(k_noise, c.distance.shape, c.distance.dtype)
    # a reading is a distance inside the stroke: clipped to [0, max_opening], as the boundary
    # (models.physics) requires of every reading that comes in
    distance = jnp.where(touched, jnp.clip(c.distance + noise, 0.0, gripper.max_opening), 0.0)
    return distance, touched
