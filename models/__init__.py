"""Declarative NumPyro models of the paper's Section III: prior, P(T|G,O), P(S|G,O).

The names in ``__all__`` are imported lazily, so that the scenario (and its validation) loads
without JAX or NumPyro: a refusal of a bad option or file stays fast.
"""

from __future__ import annotations

from probgrasp._lazy import keep_exports_over_submodules, lazy_exports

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

_WHERE = {
    "FeynmanKac": "feynman_kac", "attempt_slice": "feynman_kac", "feynman_kac": "feynman_kac",
    "PAPER_MODEL": "grasp_model", "POSE_SITES": "grasp_model", "GraspModel": "grasp_model",
    "ObjectState": "grasp_model", "joint_model": "grasp_model", "latent_sites": "grasp_model",
    "likelihood_model": "grasp_model", "log_joint": "grasp_model", "log_joint_fn": "grasp_model",
    "log_likelihood": "grasp_model", "log_likelihood_fn": "grasp_model",
    "object_from_params": "grasp_model", "object_prior": "grasp_model",
    "stability_log_prob": "grasp_model", "stability_model": "grasp_model",
    "stability_prob_fn": "grasp_model", "stability_prob_matrix": "grasp_model",
    "tactile_model": "grasp_model", "touch_and_distance": "grasp_model",
    "MeasurementError": "physics", "Observations": "observations",
    "posterior_predictive": "predictive", "prior_predictive": "predictive",
    "ObservationFileError": "recorded", "Recording": "recorded", "read_observations": "recorded",
    "write_observations": "recorded",
    "available_models": "registry", "get_model": "registry", "register": "registry",
    "Scenario": "scenario", "ScenarioError": "scenario", "load_scenario": "scenario",
}

__getattr__, __dir__ = lazy_exports(__name__, _WHERE, globals())
keep_exports_over_submodules(__name__, _WHERE)
