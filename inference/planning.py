"""Planners that also learn, and stop rules: choose the next grasp by what its touch will teach.

The paper's Alg. 2 (:func:`planner.plan_relative_motion`) maximises the expected stability of
the next grasp only.  This module adds, on the same NumPyro models:

``info-gain``
    Score each candidate grasp by the expected information its touch carries about the object
    pose, ``EIG(G) = I(O; T | G)`` (the expected reduction of the belief's entropy), estimated
    from ``K`` posterior-predictive touches per candidate (``numpyro.infer.Predictive`` on
    :func:`models.joint_model`) and importance re-weighting of the belief's particles by each
    simulated touch (the model's own :func:`models.log_likelihood_fn`).  The grasp chosen
    maximises ``P(S|G) + planner.info_weight * EIG(G)`` (nats): stability still counts, a
    touch that separates hypotheses (the theta0 = +-15 modes) earns a bonus.
``lookahead``
    Two steps: ``V(G) = P(S|G) + (1 - P(S|G)) E_T[max_G' P(S|G', O | T at G)]`` -- succeed now,
    or at the best grasp after this grasp's touch (the failure of ``G`` treated as independent
    of its reading).  A grasp that is likely stable *and* informative wins.
``paper``
    Alg. 2, unchanged (the default).

Candidates (both new planners): Alg. 2's best grasp plus ``planner.n_candidates - 1`` draws from
its G1 proposal (:func:`planner.search_box`), so the paper's choice is always on the list.  The
predictive computations use ``planner.belief_particles`` equally weighted particles resampled
from the belief (systematic), so their cost does not grow with the engine's population; every
candidate x touch x particle term is one batched array expression (no Python loops).

Stop rules (``stability.stop``), :func:`stop_rule` (the one implementation the loop and the
sessions call; :func:`lift_decision` lets an observed lift outcome override it): ``threshold`` is
the paper's ``P(S) > stability.threshold``.
``decision`` lifts when the expected value of lifting now, ``EV(p) = reward p - cost_fail (1-p)``,
is positive and at least that of one more attempt, ``EV(p_next) - cost_attempt``, where
``p_next = E_T[max_G' P(S|G', O | T)]`` is the expected best stability after one more touch at
the planner's best grasp (the same predictive machinery).  With ``reward = cost_fail`` the first
condition is the paper's ``p > 0.5``; the second keeps going while one more touch is expected to
raise ``P(S)`` by more than ``cost_attempt / (reward + cost_fail)``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from numpyro.infer import Predictive

from probgrasp.inference.belief import normalise_log_weights
from probgrasp.inference.planner import PlanResult, plan_relative_motion, search_box
from probgrasp.inference.resampling import get_resampler
from probgrasp.models import stability_prob_matrix
from probgrasp.models.grasp_model import joint_model, log_likelihood_fn
from probgrasp.models.observations import Observations

__all__ = [
    "plan_grasp",
    "plan_info_gain",
    "plan_lookahead",
    "candidate_grasps",
    "planning_particles",
    "simulate_touches",
    "touch_log_likelihoods",
    "expected_information_gain",
    "expected_best_stability",
    "lookahead_value",
    "decision_stop",
    "expected_next_stability",
    "stop_rule",
    "lift_decision",
    "STOP_KEY",
]

STOP_KEY = 7  # fold_in of the update key: the decision stop's touches (threshold runs unchanged)


def planning_particles(rng_key, scenario, particles: dict, log_weights) -> dict:
    """``planner.belief_particles`` equally weighted draws from the belief (systematic)."""
    n = scenario.planner.belief_particles
    w = jnp.exp(normalise_log_weights(log_weights))
    idx = get_resampler("systematic")(rng_key, w, n)
    return {k: v[idx] for k, v in particles.items()}


def candidate_grasps(rng_key, scenario, particles: dict, log_weights, best_grasp):
    """``(C, 3)``: Alg. 2's best grasp, then ``C - 1`` draws from its G1 proposal."""
    c = scenario.planner.n_candidates
    centre, sd = search_box(scenario, particles, log_weights)
    draws = centre + sd * jax.random.normal(rng_key, (c - 1, 3), centre.dtype)
    return jnp.concatenate([best_grasp[None], draws])


def simulate_touches(rng_key, model, scenario, particles: dict, grasps, k: int):
    """``K`` posterior-predictive touches per grasp from equally weighted ``particles``.

    For each grasp ``(C, 3)`` the object is drawn from the particles (``idx (C, K)``) and the
    reading from the tactile model by ``Predictive`` on :func:`models.joint_model`.
    Returns ``(idx, distance (C, K, 2), touched (C, K, 2) bool)``.
    """
    n = jnp.shape(next(iter(particles.values())))[0]
    c = grasps.shape[0]
    k_idx, k_pred = jax.random.split(rng_key)
    idx = jax.random.randint(k_idx, (c, k), 0, n)

    def one(key, grasp, ix):
        obs = Observations.empty(1, grasp.dtype)._replace(
            grasp=grasp[None], mask=jnp.ones((1,), bool), distance=None, touched=None,
            outcome=None, outcome_mask=None)
        samples = {s: v[ix] for s, v in particles.items()}
        pred = Predictive(functools.partial(joint_model, model, scenario), posterior_samples=samples,
                          return_sites=["touched", "distance"])
        out = pred(key, obs)
        return out["distance"][:, 0], out["touched"][:, 0] > 0.5

    distance, touched = jax.vmap(one)(jax.random.split(k_pred, c), grasps, idx)
    return idx, distance, touched


def touch_log_likelihoods(model, scenario, particles: dict, grasps, distance, touched):
    """``log p(T_ck | G_c, O_j)``, ``(C, K, N)``: the model's likelihood of each simulated touch."""
    loglik = log_likelihood_fn(model, scenario)

    def one(grasp, d, t):
        obs = Observations(grasp[None], d[None], t[None], jnp.ones((1,), bool), None, None)
        return jax.vmap(loglik, in_axes=(0, None))(particles, obs)

    per_grasp = jax.vmap(jax.vmap(one, in_axes=(None, 0, 0)))
    return per_grasp(grasps, distance, touched)


def _posterior_weights(ll):
    """Re-weighted equal-weight particles: ``softmax`` over the particle axis."""
    return jax.nn.softmax(ll, axis=-1)


def expected_information_gain(rng_key, model, scenario, particles: dict, log_weights, grasps):
    """``EIG(G_c) = I(O; T | G_c)`` in nats, ``(C,)``.

    Nested Monte Carlo over the planning particles ``O_j`` (equal weights): with touch ``T_ck``
    simulated from particle ``i = idx_ck``, ``EIG = mean_k [log p(T_ck|O_i) - log mean_j
    p(T_ck|O_j)]``, i.e. the expected KL from the belief to the belief re-weighted by the touch
    (the expected entropy reduction); ``0 <= EIG <= log N`` up to Monte Carlo error.
    """
    k_sub, k_touch = jax.random.split(rng_key)
    parts = planning_particles(k_sub, scenario, particles, log_weights)
    idx, d, t = simulate_touches(k_touch, model, scenario, parts, grasps, scenario.planner.n_touches)
    ll = touch_log_likelihoods(model, scenario, parts, grasps, d, t)  # (C, K, N)
    own = jnp.take_along_axis(ll, idx[..., None], -1)[..., 0]
    n = ll.shape[-1]
    marg = jax.nn.logsumexp(ll, -1) - jnp.log(n)
    return jnp.maximum(jnp.mean(own - marg, -1), 0.0)


def expected_best_stability(rng_key, model, scenario, particles: dict, log_weights, touch_grasps,
                            targets):
    """``E_T[max_G' P(S|G', O | T at G_c)]`` over ``G' in targets``, for each ``G_c``: ``(C,)``.

    Also returns ``P(S|G_c)`` under the planning particles (the myopic value, same particles).
    """
    k_sub, k_touch = jax.random.split(rng_key)
    parts = planning_particles(k_sub, scenario, particles, log_weights)
    _, d, t = simulate_touches(k_touch, model, scenario, parts, touch_grasps,
                               scenario.planner.n_touches)
    ll = touch_log_likelihoods(model, scenario, parts, touch_grasps, d, t)  # (C, K, N)
    w = _posterior_weights(ll)
    ps = stability_prob_matrix(model, scenario, parts, targets)  # (T, N)
    best = jnp.max(jnp.einsum("ckn,tn->ckt", w, ps), -1)  # (C, K)
    myopic = stability_prob_matrix(model, scenario, parts, touch_grasps).mean(-1)
    return jnp.clip(jnp.mean(best, -1), 0.0, 1.0), jnp.clip(myopic, 0.0, 1.0)


def lookahead_value(rng_key, model, scenario, particles: dict, log_weights, grasps):
    """Two-step value ``P(S|G) + (1 - P(S|G)) E_T[max_G' P(S|G' | T at G)]``, ``(C,)``; also
    the myopic ``P(S|G)`` and the expected best ``P(S)`` after the touch."""
    after, myopic = expected_best_stability(rng_key, model, scenario, particles, log_weights,
                                            grasps, grasps)
    return myopic + (1.0 - myopic) * after, myopic, after


def _choose(plan: PlanResult, model, scenario, particles, log_weights, cands, score):
    j = jnp.argmax(score)
    g = cands[j]
    w = jnp.exp(normalise_log_weights(log_weights))
    p = jnp.clip(jnp.sum(stability_prob_matrix(model, scenario, particles, cands) * w, -1), 0, 1)
    return PlanResult(g, p[j], plan.iterations, cands, p)


def plan_info_gain(rng_key, model, scenario, particles: dict, log_weights) -> PlanResult:
    """``argmax_G P(S|G) + info_weight * EIG(G)`` over the candidates (module docstring)."""
    k_plan, k_cand, k_eig = jax.random.split(rng_key, 3)
    plan = plan_relative_motion(k_plan, model, scenario, particles, log_weights)
    cands = candidate_grasps(k_cand, scenario, particles, log_weights, plan.grasp)
    eig = expected_information_gain(k_eig, model, scenario, particles, log_weights, cands)
    w = jnp.exp(normalise_log_weights(log_weights))
    p = jnp.sum(stability_prob_matrix(model, scenario, particles, cands) * w, -1)
    return _choose(plan, model, scenario, particles, log_weights, cands,
                   p + scenario.planner.info_weight * eig)


def plan_lookahead(rng_key, model, scenario, particles: dict, log_weights) -> PlanResult:
    """``argmax_G`` of the two-step value :func:`lookahead_value` over the candidates."""
    k_plan, k_cand, k_val = jax.random.split(rng_key, 3)
    plan = plan_relative_motion(k_plan, model, scenario, particles, log_weights)
    cands = candidate_grasps(k_cand, scenario, particles, log_weights, plan.grasp)
    value, _, _ = lookahead_value(k_val, model, scenario, particles, log_weights, cands)
    return _choose(plan, model, scenario, particles, log_weights, cands, value)


# one planner per name of models.scenario.PLANNER_KINDS (the scenario validates the name)
_DISPATCH = {"paper": plan_relative_motion, "info-gain": plan_info_gain, "lookahead": plan_lookahead}


def plan_grasp(rng_key, model, scenario, particles: dict, log_weights) -> PlanResult:
    """The planner ``scenario.planner.kind`` names (``paper``: Alg. 2 exactly)."""
    return _DISPATCH[scenario.planner.kind](rng_key, model, scenario, particles, log_weights)


def expected_next_stability(rng_key, model, scenario, particles: dict, log_weights, grasp):
    """``p_next``: the expected best ``P(S)`` after one more touch (the decision stop's input).

    The candidates are ``grasp`` (the grasp just made) and ``planner.n_candidates - 1`` draws from
    the G1 proposal; the touch is simulated at the most stable of them (what a P(S) planner would
    try next) and the best ``P(S)`` over the candidates taken under each re-weighted belief.
    No Alg. 2 search: this runs after every attempt.
    """
    k_cand, k_sub, k_val = jax.random.split(rng_key, 3)
    cands = candidate_grasps(k_cand, scenario, particles, log_weights, grasp)
    parts = planning_particles(k_sub, scenario, particles, log_weights)
    best = cands[jnp.argmax(stability_prob_matrix(model, scenario, parts, cands).mean(-1))]
    after, now = expected_best_stability(k_val, model, scenario, particles, log_weights,
                                         best[None], cands)
    return jnp.maximum(after[0], now[0])


def _decision_values(scenario, p_stable, p_next):
    """``(EV of lifting now, EV of one more attempt)`` for ``P(S)`` now and ``p_next``."""
    st = scenario.stability

    def ev(p):
        return st.reward * p - st.cost_fail * (1.0 - p)

    return ev(p_stable), ev(p_next) - st.cost_attempt


def decision_stop(scenario, p_stable, p_next):
    """The decision rule on ``P(S)`` now and ``p_next`` (arrays broadcast; costs from the scenario)."""
    now, again = _decision_values(scenario, p_stable, p_next)
    return (now > 0) & (now >= again)


def stop_rule(update_key, model, scenario, particles: dict, log_weights, p_stable, grasp):
    """The stop test after an attempt at ``grasp`` with ``P(S) = p_stable`` under the updated
    belief; returns ``(stop, p_next)``.

    ``stability.stop = "threshold"``: ``p_stable > threshold`` (Alg. 1 line 14), ``p_next``
    NaN; ``"decision"``: lifting now is worth more than nothing and than one more attempt, with
    ``p_next`` from :func:`expected_next_stability` under ``fold_in(update_key, STOP_KEY)``
    (``update_key``: the key of the attempt's engine update).  Traceable (the rule is static).
    This is the belief's verdict; an observed lift outcome overrides it (:func:`lift_decision`).
    """
    if scenario.stability.stop == "threshold":
        return p_stable > scenario.stability.threshold, jnp.full_like(p_stable, jnp.nan)
    p_next = expected_next_stability(jax.random.fold_in(update_key, STOP_KEY), model, scenario,
                                     particles, log_weights, grasp)
    return decision_stop(scenario, p_stable, p_next), p_next


def lift_decision(believed_stable: bool, observed_stable) -> tuple[bool, str | None]:
    """``(stop, reason)`` after an attempt: the belief's verdict (:func:`stop_rule`) unless the
    lift was observed there, which is a fact and overrides it.

    ``observed_stable``: 1 (the lift held: stop, ``"observed-stable"``), 0 (it failed: never stop
    at this grasp, ``"observed-failure"``; the next plan comes from the belief conditioned on the
    failure) or ``None`` (not lifted: stop when ``believed_stable``, ``"believed-stable"``).
    """
    if observed_stable is not None:
        return (True, "observed-stable") if int(observed_stable) == 1 else (False, "observed-failure")
    return (True, "believed-stable") if believed_stable else (False, None)
