"""A deliberately miscalibrated engine for the SBC tests (it checks the test's power)."""

from __future__ import annotations

import jax.numpy as jnp

from probgrasp.inference.belief import Belief


class MiscalibratedEngine:
    """Wraps an engine and scales its belief's spread about the weighted mean by ``sd_factor``.

    ``sd_factor = 0.5`` halves every posterior sd: an over-confident belief whose SBC ranks must
    be rejected.  Used to show the SBC test has power, never for inference.
    """

    def __init__(self, engine, sd_factor: float = 0.5):
        self.engine = engine
        self.sd_factor = float(sd_factor)
        self.name = f"{engine.name}-sdx{sd_factor:g}"
        # the rest of the contract is the wrapped engine's
        for attr in ("jittable", "has_evidence", "kind", "records", "extra_dims"):
            setattr(self, attr, getattr(engine, attr))

    def init(self, rng_key):
        return self.engine.init(rng_key)

    def update(self, rng_key, state, obs):
        return self.engine.update(rng_key, state, obs)

    def belief(self, state) -> Belief:
        b = self.engine.belief(state)
        w = jnp.exp(b.log_weights)
        parts = {}
        for k, v in b.particles.items():
            m = jnp.sum(w * v, -1, keepdims=True)
            parts[k] = m + self.sd_factor * (v - m)
        return b._replace(particles=parts)
