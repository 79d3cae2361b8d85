"""Alg. 1 line 11: jitter every particle with ``N(0, sigma^2)`` per site.

Scales: ``filter.sigma_1`` for the pose sites ``x0, y0, theta0``; for any other latent site
(``length``, ``width`` of the unknown-size model) ``0.1 x`` its prior sd, estimated once from
4096 prior draws when the engine is built.
"""

from __future__ import annotations

import functools

import jax
import numpy as np

from probgrasp.models import POSE_SITES, feynman_kac

__all__ = ["jitter", "jitter_scales"]


def jitter_scales(model, scenario, sites=None) -> dict:
    """Per-site jitter sd: ``filter.sigma_1`` for poses, ``0.1 x`` prior sd for other sites."""
    return dict(_jitter_scales(model, scenario, tuple(sites or feynman_kac(model, scenario).sites)))


@functools.cache  # model and scenario are frozen: one prior draw (and its compile) per pair
def _jitter_scales(model, scenario, sites) -> tuple:
    fk = feynman_kac(model, scenario)
    out = {}
    others = [s for s in sites if s not in POSE_SITES]
    if others:
        draws = fk.prior_draw(jax.random.key(12345), 4096)
        prior_sd = {s: float(np.std(np.asarray(draws[s]))) for s in others}
    for s in sites:
        if s in POSE_SITES:
            out[s] = float(scenario.filter.sigma_1[POSE_SITES.index(s)])
        else:
            out[s] = 0.1 * prior_sd[s]
    return tuple(out.items())


def jitter(rng_key, particles: dict, scales: dict, sites):
    """``particles + scales * N(0, 1)``, one key per site (split in ``sites`` order)."""
    keys = jax.random.split(rng_key, len(sites))
    return {
        s: particles[s] + scales[s] * jax.random.normal(k, particles[s].shape, particles[s].dtype)
        for s, k in zip(sites, keys, strict=True)
    }
