"""What the studies share: resolving an engine argument, i.i.d. draws from a weighted belief, and
the clock of JAX compilation time.

A study's wall time is split into ``compile_s`` (JAX tracing, lowering and XLA compilation or
persistent-cache loads, read from JAX's monitoring events by :func:`compile_clock`) and
``run_s`` (the rest), both in the single-machine commands and in the sweep's units.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

__all__ = ["resolve_engine", "iid_draws", "CompileClock", "compile_clock"]


def resolve_engine(spec, model, scenario):
    """An engine from a registry name, an engine instance or a factory ``(model, scenario)``."""
    if isinstance(spec, str):
        from probgrasp.inference.engines import make_engine

        return make_engine(spec, model, scenario)
    if hasattr(spec, "init") and hasattr(spec, "update") and hasattr(spec, "belief"):
        return spec
    if callable(spec):
        return spec(model, scenario)
    raise ValueError(f"engine: expected a name, an Engine or a factory, got {spec!r}")


def iid_draws(rng_key, belief, n: int) -> dict:
    """``(C, n)`` equally weighted draws per chain: i.i.d. multinomial draws of each row.

    Not systematic resampling: its indices are sorted, so the draws would follow the particles'
    storage order (copies side by side) and R-hat / bulk ESS would read that order as
    autocorrelation -- the same reason the DataTree conversion draws i.i.d.
    """
    keys = jax.random.split(rng_key, belief.log_weights.shape[0])
    idx = jax.vmap(lambda k, lw: jax.random.categorical(k, lw, shape=(n,)))(keys, belief.log_weights)
    return {s: jnp.take_along_axis(v, idx, 1) for s, v in belief.particles.items()}


class CompileClock:
    """Seconds JAX spends tracing, lowering and compiling (or loading from the persistent
    cache), from its monitoring events, and the persistent-cache hits; one per process
    (:func:`compile_clock`)."""

    EVENTS = ("/jax/core/compile/jaxpr_trace_duration",
              "/jax/core/compile/jaxpr_to_mlir_module_duration",
              "/jax/core/compile/backend_compile_duration")

    def __init__(self):
        self.seconds = 0.0
        self.cache_hits = 0
        import jax.monitoring as mon

        mon.register_event_duration_secs_listener(self._duration)
        mon.register_event_listener(self._event)

    def _duration(self, event, duration, **_):
        if event in self.EVENTS:
            self.seconds += float(duration)

    def _event(self, event, **_):
        if event == "/jax/compilation_cache/cache_hits":
            self.cache_hits += 1


@functools.cache
def compile_clock() -> CompileClock:
    """This process's :class:`CompileClock` (JAX listeners cannot be removed: register once)."""
    return CompileClock()
