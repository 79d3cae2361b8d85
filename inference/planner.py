"""Grasp planning: maximise ``P(S|G) = sum_i w_i P(S|G, O_i)`` (paper eq. 4, Alg. 2).

Frames.  A planned grasp is an **absolute gripper pose** ``(x, y, theta_deg)`` in the nominal
(world) frame, the frame in which the prior mean of the object pose is the origin.  The paper's
"relative (corrective) motion" is this pose relative to the nominal frame: applying it to the
gripper at the nominal grasp (the origin) moves it to ``grasp``.  The first plan under the
zero-mean prior is therefore a near-zero motion, as in the paper.

:func:`plan_relative_motion` is Alg. 2: a particle set ``G1`` of grasps drawn from
``N(belief mean, spread * sigma_O^2)`` (``sigma_O`` the weighted sd of the belief per pose axis,
floored at ``sigma_2`` so a converged belief still searches), weighed by ``w2 ∝ P(S|G)``, the
best tracked, resampled and jittered with ``N(0, sigma_2^2)`` until the best ``P(S|G)`` gains
less than ``planner.convergence_tol`` or ``planner.max_iterations``.
:func:`plan_deterministic` is a reference optimiser on the same objective (dense grid over the
same box, then multi-start gradient ascent with ``jax.grad``), used by the tests to check that
Alg. 2 finds the maximum.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from probgrasp.inference.belief import normalise_log_weights
from probgrasp.inference.resampling import get_resampler
from probgrasp.models import POSE_SITES, stability_prob_matrix

__all__ = [
    "PlanResult",
    "expected_stability",
    "plan_relative_motion",
    "plan_deterministic",
    "search_box",
]

BOX_HALF_WIDTH_SD = 3.0  # the box is mean +- 3 sd of the G1 proposal (sqrt(spread) * sigma_O)


class PlanResult(NamedTuple):
    """Outcome of a planner call."""

    grasp: jax.Array  # (3,) absolute gripper pose in the nominal frame
    p_stable: jax.Array  # () P(S|G) of ``grasp`` under the belief (eq. 4)
    iterations: jax.Array  # () planner iterations
    candidates: jax.Array  # (M, 3) the last candidate set (Alg. 2: G1; deterministic: starts)
    candidate_p: jax.Array  # (M,) P(S|G) of each candidate


def _objective(model, scenario, particles, w, grasp):
    """``sum_i w_i P(S|G, O_i)`` as one fused multiply-reduce (no ``(M, N)`` matrix in memory:
    1.4x faster than a matrix-vector product on the CPU)."""
    return jnp.sum(stability_prob_matrix(model, scenario, particles, grasp) * w, -1)


def expected_stability(model, scenario, particles: dict, log_weights, grasp):
    """``sum_i w_i P(S|G, O_i)`` (eq. 4; Alg. 1 line 13), for grasps ``(..., 3)``."""
    grasp = jnp.asarray(grasp)
    w = jnp.exp(normalise_log_weights(log_weights))
    return jnp.clip(_objective(model, scenario, particles, w, grasp), 0.0, 1.0)


def _pose_moments(particles, log_weights):
    # the matrix-vector form, not belief.weighted_moments' elementwise sum: the two round
    # differently in float32, and every planned grasp of every recorded run depends on these
    w = jnp.exp(normalise_log_weights(log_weights))
    x = jnp.stack([particles[s] for s in POSE_SITES], -1)
    mean = w @ x
    sd = jnp.sqrt(jnp.maximum(w @ jnp.square(x - mean), 0.0))
    return mean, sd


def search_box(scenario, particles, log_weights):
    """``(centre (3,), proposal sd (3,))`` of the G1 proposal: belief mean and
    ``sqrt(spread) * max(sigma_O, sigma_2)``; the deterministic planner searches
    ``centre +- BOX_HALF_WIDTH_SD * sd``."""
    mean, sd = _pose_moments(particles, log_weights)
    sd = jnp.maximum(sd, jnp.asarray(scenario.sigma_2))
    return mean, jnp.sqrt(scenario.planner.spread) * sd


def plan_relative_motion(rng_key, model, scenario, particles: dict, log_weights) -> PlanResult:
    """Alg. 2 ``find best relative motion``: a particle search for ``argmax_G P(S|G)``.

    Parameters
    ----------
    rng_key : PRNG key
    model, scenario : GraspModel, Scenario (static)
    particles : dict site -> (N,)
        Belief over ``O`` (pose sites are used for the proposal; every site enters ``P(S|G,O)``).
    log_weights : (N,)

    Returns
    -------
    PlanResult
        ``grasp`` is the best candidate seen in any iteration (Alg. 2 line 4).
    """
    ps = scenario.planner
    m = ps.n_particles
    resampler = get_resampler(scenario.filter.resampler)
    sigma_2 = jnp.asarray(scenario.sigma_2)
    w = jnp.exp(normalise_log_weights(log_weights))
    centre, sd = search_box(scenario, particles, log_weights)

    def objective(g):
        return jnp.clip(_objective(model, scenario, particles, w, g), 0.0, 1.0)

    k0, k_loop = jax.random.split(rng_key)
    g = centre + sd * jax.random.normal(k0, (m, 3), centre.dtype)  # Alg. 2 line 1
    p = objective(g)  # line 3
    j = jnp.argmax(p)
    best_g, best_p = g[j], p[j]  # line 4

    def cond(c):
        k, _, _, _, _, gain = c
        return (k < ps.max_iterations) & (gain >= ps.convergence_tol)

    def body(c):
        k, g, p, best_g, best_p, _ = c
        k_res, k_jit = jax.random.split(jax.random.fold_in(k_loop, k))
        # line 5: importance filtering by w2 ∝ P(S|G); an all-zero objective keeps the set
        w2 = jnp.where(jnp.sum(p) > 0, p / jnp.maximum(jnp.sum(p), 1e-30), jnp.full_like(p, 1.0 / m))
        idx = resampler(k_res, w2, m)
        g = g[idx] + sigma_2 * jax.random.normal(k_jit, (m, 3), g.dtype)  # line 6
        p = objective(g)  # line 3
        j = jnp.argmax(p)
        better = p[j] > best_p
        gain = jnp.where(better, p[j] - best_p, 0.0)
        return (k + 1, g, p, jnp.where(better, g[j], best_g), jnp.where(better, p[j], best_p), gain)

    init = (jnp.ones((), jnp.int32), g, p, best_g, best_p, jnp.asarray(jnp.inf, p.dtype))
    k, g, p, best_g, best_p, _ = jax.lax.while_loop(cond, body, init)
    return PlanResult(best_g, best_p, k, g, p)


def plan_deterministic(model, scenario, particles: dict, log_weights, *, grid_points=(25, 25, 41),
                       n_starts: int = 8, ascent_steps: int = 300) -> PlanResult:
    """Reference optimiser of eq. 4: dense grid over the Alg. 2 box, then gradient ascent.

    The grid covers ``centre +- BOX_HALF_WIDTH_SD * sd`` (see :func:`search_box`) with
    ``grid_points`` points per axis; the ``n_starts`` best grid points start an Adam ascent on
    ``log P(S|G)`` (steps scaled per axis by the grid spacing) using ``jax.grad``.  Deterministic
    (no PRNG key).  ``candidates`` holds the ascent end points.
    """
    w = jnp.exp(normalise_log_weights(log_weights))
    centre, sd = search_box(scenario, particles, log_weights)
    half = BOX_HALF_WIDTH_SD * sd

    def objective(g):
        return _objective(model, scenario, particles, w, g)

    axes = [jnp.linspace(centre[i] - half[i], centre[i] + half[i], n) for i, n in enumerate(grid_points)]
    mesh = jnp.stack(jnp.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    chunk = 512
    pad = (-mesh.shape[0]) % chunk
    padded = jnp.concatenate([mesh, jnp.broadcast_to(centre, (pad, 3))]).reshape(-1, chunk, 3)
    p_grid = jax.lax.map(objective, padded).reshape(-1)[: mesh.shape[0]]
    top = jnp.argsort(-p_grid)[:n_starts]
    starts = mesh[top]
    step = 2 * half / (jnp.asarray(grid_points) - 1)

    def log_obj(g):
        return jnp.log(jnp.maximum(objective(g[None])[0], 1e-30))

    grad = jax.grad(log_obj)

    def adam(g0):
        lr = 0.05 * step

        def body(i, c):
            g, m1, m2 = c
            d = grad(g)
            d = jnp.where(jnp.isfinite(d), d, 0.0)
            m1 = 0.9 * m1 + 0.1 * d
            m2 = 0.999 * m2 + 0.001 * d * d
            mh = m1 / (1 - 0.9 ** (i + 1.0))
            vh = m2 / (1 - 0.999 ** (i + 1.0))
            return g + lr * mh / (jnp.sqrt(vh) + 1e-12), m1, m2

        g, _, _ = jax.lax.fori_loop(0, ascent_steps, body, (g0, jnp.zeros(3), jnp.zeros(3)))
        return g

    ends = jax.vmap(adam)(starts)
    p_ends = objective(ends)
    # keep a start when the ascent made it worse (cannot happen for a smooth maximum)
    p_starts = p_grid[top]
    ends = jnp.where((p_ends >= p_starts)[:, None], ends, starts)
    p_ends = jnp.maximum(p_ends, p_starts)
    j = jnp.argmax(p_ends)
    return PlanResult(ends[j], jnp.clip(p_ends[j], 0.0, 1.0), jnp.asarray(ascent_steps, jnp.int32),
                      ends, p_ends)
