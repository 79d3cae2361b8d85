"""Declarative NumPyro models of the paper's Section III: prior, P(T|G,O), P(S|G,O)."""

from probgrasp.models.feynman_kac import FeynmanKac, attempt_slice, feynman_kac
from probgrasp.models.grasp_model import (
    PAPER_MODEL,
    POSE_SITES,
    GraspModel,
    ObjectState,
    joint_model,
    latent_sites,
    likelihood_model,
    log_joint,
    log_joint_fn,
    log_likelihood,
    log_likelihood_fn,
    object_from_params,
    object_prior,
    stability_log_prob,
    stability_model,
    stability_prob_fn,
    stability_prob_matrix,
    tactile_model,
    touch_and_distance,
)
from probgrasp.models.observations import MeasurementError, Observations
from probgrasp.models.predictive import posterior_predictive, prior_predictive
from probgrasp.models.recorded import (
    ObservationFileError,
    Recording,
    read_observations,
    write_observations,
)
from probgrasp.models.registry import available_models, get_model, register
from probgrasp.models.scenario import Scenario, ScenarioError, load_scenario

__all__ = [
    "FeynmanKac", "feynman_kac", "attempt_slice", "POSE_SITES",
    "PAPER_MODEL", "GraspModel", "ObjectState", "joint_model", "latent_sites", "likelihood_model",
    "log_joint", "log_joint_fn", "log_likelihood", "log_likelihood_fn", "object_from_params",
    "object_prior", "stability_log_prob", "stability_model", "stability_prob_fn",
    "stability_prob_matrix", "tactile_model", "touch_and_distance", "MeasurementError",
    "Observations", "available_models", "get_model", "register", "Scenario", "ScenarioError",
    "load_scenario", "prior_predictive", "posterior_predictive", "ObservationFileError", "Recording",
    "read_observations", "write_observations",
]
