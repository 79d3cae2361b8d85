"""Alternative grasp models: each is one NumPyro function swapped into the paper's model.

* ``student-t``: heavy-tailed contact noise, robust to outlier contacts.
* ``unknown-size``: the rectangle's length and width are latent (the paper's future work).
* ``per-finger-bias``: a latent calibration offset per finger (``bias1``, ``bias2``).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist

from probgrasp.models.grasp_model import PAPER_MODEL, ObjectState, object_prior, touch_and_distance
from probgrasp.models.scenario import Scenario
from probgrasp.sim.shapes import Rectangle

__all__ = [
    "student_t_tactile_model",
    "unknown_size_prior",
    "STUDENT_T_MODEL",
    "UNKNOWN_SIZE_MODEL",
    "PER_FINGER_BIAS_MODEL",
    "BiasedObject",
    "BIAS_SD_FACTOR",
]


def student_t_tactile_model(scenario: Scenario, obj: ObjectState, obs):
    """``P(T|G,O)`` with ``d ~ StudentT(df, d*, noise_sd)``: one bad contact cannot veto a pose."""
    s = scenario.sensor
    return touch_and_distance(
        scenario, obj, obs, lambda d_star: dist.StudentT(s.student_df, d_star, s.noise_sd)
    )


def unknown_size_prior(scenario: Scenario) -> ObjectState:
    """Pose prior of the paper plus latent ``length`` and ``width`` (truncated Normal, > 0)."""
    pose = object_prior(scenario).pose
    sd_l, sd_w = scenario.prior.size_sd
    length = numpyro.sample(
        "length", dist.TruncatedNormal(scenario.object.length, sd_l, low=0.1 * scenario.object.length)
    )
    width = numpyro.sample(
        "width", dist.TruncatedNormal(scenario.object.width, sd_w, low=0.1 * scenario.object.width)
    )
    return ObjectState(pose, Rectangle(length, width))


STUDENT_T_MODEL = dataclasses.replace(
    PAPER_MODEL, name="student-t", description="Student-t contact noise (robust to outliers).",
    tactile_model=student_t_tactile_model,
)
UNKNOWN_SIZE_MODEL = dataclasses.replace(
    PAPER_MODEL, name="unknown-size",
    description="Rectangle length and width latent, with truncated-Normal priors.",
    object_prior=unknown_size_prior,
)


# --- per-finger calibration offsets -----------------------------------------------------------

BIAS_SD_FACTOR = 3.0  # prior sd of each offset, in units of sensor.noise_sd


class BiasedObject(NamedTuple):
    """:class:`ObjectState` plus the per-finger distance offsets ``bias`` ``(..., 2)``."""

    pose: jax.Array
    shape: object
    bias: jax.Array


def per_finger_bias_prior(scenario: Scenario) -> BiasedObject:
    """The paper's pose prior, then ``bias_k ~ Normal(0, BIAS_SD_FACTOR * noise_sd)``, k = 1, 2.

    The offsets are a calibration error a few noise sds large: with a prior as narrow as the noise
    the model could hardly be told from the paper's, with a wide one the evidence would penalise
    it for the offsets it never needs.
    """
    obj = object_prior(scenario)
    sd = BIAS_SD_FACTOR * scenario.sensor.noise_sd
    bias1 = numpyro.sample("bias1", dist.Normal(0.0, sd))
    bias2 = numpyro.sample("bias2", dist.Normal(0.0, sd))
    return BiasedObject(obj.pose, obj.shape, jnp.stack([bias1, bias2], -1))


def per_finger_bias_tactile_model(scenario: Scenario, obj: BiasedObject, obs):
    """``d_k ~ Normal(d*_k(G, O) + bias_k, noise_sd)`` for each touching finger ``k``."""
    sd = scenario.sensor.noise_sd
    bias = obj.bias[..., None, :]  # (..., 1 attempt, 2 fingers) against d_star (..., A, 2)
    return touch_and_distance(scenario, obj, obs, lambda d_star: dist.Normal(d_star + bias, sd))


PER_FINGER_BIAS_MODEL = dataclasses.replace(
    PAPER_MODEL, name="per-finger-bias",
    description="A latent distance offset per finger (bias1, bias2 ~ N(0, 3 noise_sd)).",
    object_prior=per_finger_bias_prior, tactile_model=per_finger_bias_tactile_model,
)
