"""Alg. 1 line 11: jitter every particle with ``N(0, sigma^2)`` per site.

Scales: ``filter.sigma_1`` for the pose sites ``x0, y0, theta0``; for any other latent site
(``length``, ``width`` of the unknown-size model) ``0.1 x`` its prior sd, estimated once from
4096 prior draws when the engine is built.

The normals are drawn from 16-bit uniforms, two from each 32-bit threefry word (half the
hashing of ``jax.random.normal``, which was a fifth of an Alg. 1 iteration): ``sqrt(2)
erfinv(u)`` on the midpoints of 65,536 equal cells of ``(-1, 1)``, so the draws are the
normal's quantiles at a resolution of ``2^-16``, truncated at ``|z| <= 4.17`` (the normal mass
beyond it is ``3e-5``) -- a jitter kernel indistinguishable from ``N(0, 1)`` at any particle
count the filter runs.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from probgrasp.models import POSE_SITES, feynman_kac

__all__ = ["jitter", "jitter_scales", "normals16"]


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


def normals16(rng_key, shape, dtype=jnp.float32):
    """Standard normals of ``shape`` from 16-bit uniforms (see the module docstring)."""
    size = int(np.prod(shape))
    bits = jax.random.bits(rng_key, ((size + 1) // 2,), jnp.uint32)
    half = jnp.concatenate([bits >> 16, bits & 0xFFFF])[:size].astype(dtype)
    u = (half + 0.5) * (2.0 / 65536) - 1.0
    return (np.sqrt(2.0) * jax.scipy.special.erfinv(u)).reshape(shape)


def jitter(rng_key, particles: dict, scales: dict, sites):
    """``particles + scales * z``, ``z`` standard normal (:func:`normals16`, one draw for all sites)."""
    first = particles[sites[0]]
    # materialised once: without the barrier XLA fused the draw into every site's add and
    # computed all of it once per site (3x the hashing; 165 against 48 ms at N = 1e6)
    z = jax.lax.optimization_barrier(normals16(rng_key, (len(sites),) + first.shape, first.dtype))
    return {s: particles[s] + scales[s] * z[i] for i, s in enumerate(sites)}
