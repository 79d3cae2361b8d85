"""The paper's two probabilistic models (Sec. III, Fig. 3) as declarative NumPyro functions.

A :class:`GraspModel` bundles three NumPyro functions:

``object_prior(scenario) -> ObjectState``
    samples the object attributes ``O`` (sites ``x0``, ``y0``, ``theta0`` in degrees; the
    unknown-size model adds ``length`` and ``width``).
``tactile_model(scenario, obj, obs)``
    ``P(T|G,O)``: per attempt (``plate("attempt")``) and finger (``plate("finger")``), a touch
    flag and a contact distance around the simulated ``d*(G, O)``.
``stability_model(scenario, obj, grasp, outcome=None, mask=None)``
    ``P(S|G,O)``: ``S ~ Bernoulli(p(G, O))`` with ``p`` the scenario's declared outcome model
    (:mod:`probgrasp.sim.outcome`, also the simulator's truth); observed when outcomes are known.

:func:`joint_model` composes them; it is the single model every engine uses (PF weights, NUTS,
SMC, grid).  Treatment of misses (beyond the paper): the touch flag ``touched`` is observed for
every finger, ``Bernoulli(1 - eps)`` when the geometry predicts a contact and ``Bernoulli(eps)``
when it predicts a miss (``eps = sensor.contact_error``); the distance is scored only for fingers
that reported a contact, since a missed finger's reading is its end of stroke (0) and carries no
further information.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist
from numpyro import handlers
from numpyro.infer.util import log_density

from probgrasp.models.observations import Observations
from probgrasp.models.scenario import Scenario
from probgrasp.sim.contact import contact
from probgrasp.sim.geometry import relative_pose
from probgrasp.sim.outcome import stable_log_prob

__all__ = [
    "ATTEMPT_PLATES",
    "POSE_SITES",
    "ObjectState",
    "GraspModel",
    "object_prior",
    "tactile_model",
    "touch_and_distance",
    "stability_model",
    "declared_stability_log_prob",
    "joint_model",
    "PAPER_MODEL",
    "log_joint",
    "log_joint_fn",
    "likelihood_model",
    "log_likelihood",
    "log_likelihood_fn",
    "stability_log_prob",
    "stability_prob_fn",
    "stability_prob_matrix",
    "latent_sites",
    "object_from_params",
]

POSE_SITES = ("x0", "y0", "theta0")  # the pose sites every model has; engines and reports read them here


class ObjectState(NamedTuple):
    """Object attributes ``O``: world pose ``(x0, y0, theta0)`` and the shape at that pose."""

    pose: jax.Array
    shape: object


# --- the paper's components --------------------------------------------------------------


def object_prior(scenario: Scenario) -> ObjectState:
    """``O ~ N(mean, sigma_init^2)`` per axis (Alg. 1 line 1)."""
    mu, sd = scenario.prior.mean, scenario.prior.sigma_init
    x0 = numpyro.sample("x0", dist.Normal(mu[0], sd[0]))
    y0 = numpyro.sample("y0", dist.Normal(mu[1], sd[1]))
    theta0 = numpyro.sample("theta0", dist.Normal(mu[2], sd[2]))
    return ObjectState(jnp.stack([x0, y0, theta0], -1), scenario.shape)


def touch_and_distance(scenario, obj, obs, distance_dist):
    """Shared body of the tactile models: touch flags and scored distances in the plates.

    ``distance_dist(d_star) -> Distribution`` is the only part a new tactile model changes:
    ``d_star`` is the simulated contact distance ``(A, 2)`` (0 for a geometric miss).
    """
    c = contact(obj.shape, scenario.gripper_model, obs.grasp, obj.pose[..., None, :])
    eps = scenario.sensor.contact_error
    p_touch = jnp.where(c.touched, 1.0 - eps, eps)
    n_attempts = obs.mask.shape[-1]
    with numpyro.plate("attempt", n_attempts, dim=-2), numpyro.plate("finger", 2, dim=-1):
        with handlers.mask(mask=obs.mask[..., None]):
            touched = numpyro.sample(
                "touched", dist.Bernoulli(probs=p_touch), obs=_maybe(obs.touched, float)
            )
            scored = obs.mask[..., None] & (touched > 0.5)
            with handlers.mask(mask=scored):
                d = numpyro.sample("distance", distance_dist(c.distance), obs=obs.distance)
    numpyro.deterministic("d_star", c.distance)
    return d, touched



def _maybe(x, dtype):
    return None if x is None else jnp.asarray(x, dtype)


def tactile_model(scenario: Scenario, obj: ObjectState, obs: Observations):
    """``P(T|G,O)``: ``d ~ Normal(d*(G,O), noise_sd)`` per touching finger (Fig. 3a)."""
    sd = scenario.sensor.noise_sd
    return touch_and_distance(scenario, obj, obs, lambda d_star: dist.Normal(d_star, sd))


def declared_stability_log_prob(scenario: Scenario, obj: ObjectState, grasp):
    """``log P(S=1|G,O)`` of the scenario's declared outcome model (``stability.outcome``).

    The one definition of "stable" (:mod:`probgrasp.sim.outcome`), shared with the simulator's
    truth; the argument is the gripper pose in the object frame (angle wrapped with the
    180-degree grasp symmetry).
    """
    return stable_log_prob(scenario.stability, relative_pose(grasp, obj.pose))


def _bernoulli_from_logp(logp):
    # probs kept inside (0, 1) so an observed failure at a perfect pose stays finite
    p = jnp.clip(jnp.exp(logp), 1e-6, 1 - 1e-6)
    return dist.Bernoulli(probs=p)


def stability_model(scenario: Scenario, obj: ObjectState, grasp, outcome=None, mask=None):
    """``S ~ Bernoulli(P(S|G,O))`` of the declared outcome model; one ``S`` per grasp ``(..., 3)``."""
    logp = declared_stability_log_prob(scenario, obj, grasp)
    with handlers.mask(mask=True if mask is None else mask):
        return numpyro.sample("stable", _bernoulli_from_logp(logp), obs=outcome)


@dataclasses.dataclass(frozen=True)
class GraspModel:
    """A named grasp model: the three NumPyro components plus documentation.

    To define an alternative model, write one NumPyro function for the component you change
    and ``dataclasses.replace(PAPER_MODEL, name=..., tactile_model=...)``; register it with
    :func:`models.registry.register` (before a scenario naming it is built).  A new noise model
    is one line through :func:`touch_and_distance`::

        def biased(scenario, obj, obs):  # per-finger calibration offset
            sd = scenario.sensor.noise_sd
            return touch_and_distance(scenario, obj, obs,
                                      lambda d_star: dist.Normal(d_star + BIAS, sd))

    The components: ``object_prior(scenario) -> ObjectState`` (latent sites, e.g. the size) and
    ``tactile_model(scenario, obj, obs)``.  ``P(S|G,O)`` is not a model component: it is the
    scenario's declared outcome model (``stability.outcome``, :func:`stability_model`), the same
    for every model and for the simulator's truth, so that a stated ``P(S)`` always predicts the
    event that is scored.
    """

    name: str
    description: str
    object_prior: Callable = object_prior
    tactile_model: Callable = tactile_model

    def latent_sites(self, scenario: Scenario) -> tuple[str, ...]:
        return latent_sites(self, scenario)


# Plates indexed by attempt slot: a model's per-attempt observed sites live in one of these
# (engines that split the likelihood by attempt, e.g. SMC's HMC kernel, select them by name)
ATTEMPT_PLATES = ("attempt", "outcome")

PAPER_MODEL = GraspModel(
    "paper", "The paper's models: Gaussian contact noise, factorised Gaussian stability."
)


def likelihood_model(model: GraspModel, scenario: Scenario, obj: ObjectState, obs: Observations):
    """``P(T|G,O)`` over all recorded attempts x observed stability outcomes, given ``obj``."""
    model.tactile_model(scenario, obj, obs)
    if obs.outcome is not None:
        with numpyro.plate("outcome", obs.mask.shape[-1]):
            stability_model(scenario, obj, obs.grasp, outcome=obs.outcome, mask=obs.outcome_mask)


def joint_model(model: GraspModel, scenario: Scenario, obs: Observations):
    """Prior x tactile likelihood over all recorded attempts x observed stability outcomes."""
    obj = model.object_prior(scenario)
    likelihood_model(model, scenario, obj, obs)
    return obj


# --- evaluation helpers used by every engine -------------------------------------------------


def latent_sites(model: GraspModel, scenario: Scenario) -> tuple[str, ...]:
    """Names of the latent sample sites of ``model.object_prior``, in model order (traced once
    per model and scenario: a demo asked 24 times, 6 ms a trace)."""
    try:
        hash((model, scenario))
    except TypeError:  # a model with an unhashable field: traced every time
        return _latent_sites(model, scenario)
    return _latent_sites_memo(model, scenario)


def _latent_sites(model: GraspModel, scenario: Scenario) -> tuple[str, ...]:
    names = []

    def trace():  # abstract (eval_shape): only the site names are wanted, not op-by-op compiles
        tr = handlers.trace(handlers.seed(model.object_prior, 0)).get_trace(scenario)
        names.extend(k for k, v in tr.items() if v["type"] == "sample" and not v["is_observed"])

    jax.eval_shape(trace)
    return tuple(names)


_latent_sites_memo = functools.lru_cache(maxsize=128)(_latent_sites)


def object_from_params(model: GraspModel, scenario: Scenario, params: dict) -> ObjectState:
    """The ``ObjectState`` the prior produces when its sites take the values ``params``."""
    return handlers.substitute(handlers.seed(model.object_prior, 0), data=params)(scenario)


def log_joint(model: GraspModel, scenario: Scenario, params: dict, obs: Observations):
    """``log p(O = params, T_obs)`` of :func:`joint_model` for one particle (vmap for many)."""
    lp, _ = log_density(joint_model, (model, scenario, obs), {}, params)
    return lp


def log_joint_fn(model: GraspModel, scenario: Scenario):
    """``fn(params, obs) -> log p`` with model and scenario closed over (jit/vmap-friendly)."""

    def fn(params, obs):
        return log_joint(model, scenario, params, obs)

    return fn


def log_likelihood(model: GraspModel, scenario: Scenario, params: dict, obs: Observations):
    """``log p(T_obs | O = params)`` of :func:`likelihood_model` for one particle.

    ``log_joint(params, obs) - log_joint(params, empty)`` without evaluating the prior twice
    (the particle filter's weighing step); the prior's support is not checked here.
    """
    obj = object_from_params(model, scenario, params)
    lp, _ = log_density(likelihood_model, (model, scenario, obj, obs), {}, {})
    return lp


def log_likelihood_fn(model: GraspModel, scenario: Scenario):
    """``fn(params, obs) -> log p(T_obs | O)`` with model and scenario closed over."""

    def fn(params, obs):
        return log_likelihood(model, scenario, params, obs)

    return fn


def stability_log_prob(model: GraspModel, scenario: Scenario, params: dict, grasp):
    """``log P(S=1 | G=grasp, O=params)``, read off the NumPyro stability model's ``stable`` site."""

    def query(scenario, grasp):
        obj = model.object_prior(scenario)
        stability_model(scenario, obj, grasp)

    seeded = handlers.seed(handlers.substitute(query, data=params), 0)
    site = handlers.trace(seeded).get_trace(scenario, grasp)["stable"]
    return site["fn"].log_prob(jnp.ones_like(site["value"]))


def stability_prob_matrix(model: GraspModel, scenario: Scenario, params: dict, grasp):
    """``P(S=1 | G_j, O_i)`` for grasps ``(..., 3)`` and particles ``params`` (site -> ``(N,)``).

    Returns ``(..., N)``.  One trace of the NumPyro stability model with the particles as a
    batch and the grasps broadcast against them (the mean of the ``stable`` site's Bernoulli),
    instead of ``vmap(vmap(stability_prob_fn))``: the per-particle parts (the rotation of
    ``O_i``) are computed once per particle, not once per pair, and nothing is sampled.
    """
    grasp = jnp.asarray(grasp)

    def query(scenario, grasp):
        obj = model.object_prior(scenario)
        stability_model(scenario, obj, grasp)

    seeded = handlers.seed(handlers.substitute(query, data=params), 0)
    site = handlers.trace(seeded).get_trace(scenario, grasp[..., None, :])["stable"]
    n = jnp.shape(next(iter(params.values())))[-1]
    return jnp.broadcast_to(site["fn"].mean, grasp.shape[:-1] + (n,))


def stability_prob_fn(model: GraspModel, scenario: Scenario):
    """``fn(params, grasp) -> P(S=1|G,O)`` for one particle and one grasp ``(3,)``."""

    def fn(params, grasp):
        return jnp.exp(stability_log_prob(model, scenario, params, grasp))

    return fn
