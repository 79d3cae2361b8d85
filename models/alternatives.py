"""Alternative grasp models: each is one NumPyro function swapped into the paper's model.

* ``student-t``: heavy-tailed contact noise, robust to outlier contacts.
* ``logistic-plateau``: stability is a flat plateau with logistic edges rather than a bump.
* ``unknown-size``: the rectangle's length and width are latent (the paper's future work).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist

from probgrasp.models.grasp_model import PAPER_MODEL, ObjectState, object_prior, touch_and_distance
from probgrasp.models.scenario import Scenario
from probgrasp.sim.geometry import relative_pose
from probgrasp.sim.shapes import Rectangle

__all__ = [
    "student_t_tactile_model",
    "logistic_plateau_stability",
    "unknown_size_prior",
    "STUDENT_T_MODEL",
    "LOGISTIC_PLATEAU_MODEL",
    "UNKNOWN_SIZE_MODEL",
]


def student_t_tactile_model(scenario: Scenario, obj: ObjectState, obs):
    """``P(T|G,O)`` with ``d ~ StudentT(df, d*, noise_sd)``: one bad contact cannot veto a pose."""
    s = scenario.sensor
    return touch_and_distance(
        scenario, obj, obs, lambda d_star: dist.StudentT(s.student_df, d_star, s.noise_sd)
    )


def logistic_plateau_stability(scenario: Scenario, obj: ObjectState, grasp):
    """``log P(S=1|G,O)``: per axis ``sigmoid((half_width - |r|) / softness)``.

    The half-widths are the Gaussian model's ``stability.widths`` so the two models agree on
    where stability is lost; ``stability.softness`` sets how sharply.
    """
    rel = relative_pose(grasp, obj.pose)
    half = jnp.asarray(scenario.stability.widths)
    soft = jnp.asarray(scenario.stability.softness)
    return jnp.sum(jax_log_sigmoid((half - jnp.abs(rel)) / soft), -1)


def jax_log_sigmoid(x):
    return -jnp.logaddexp(0.0, -x)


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
LOGISTIC_PLATEAU_MODEL = dataclasses.replace(
    PAPER_MODEL, name="logistic-plateau",
    description="Stability as a plateau with logistic edges.",
    stability_log_prob=logistic_plateau_stability,
)
UNKNOWN_SIZE_MODEL = dataclasses.replace(
    PAPER_MODEL, name="unknown-size",
    description="Rectangle length and width latent, with truncated-Normal priors.",
    object_prior=unknown_size_prior,
)
