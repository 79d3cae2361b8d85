"""What the studies share: resolving an engine argument, and the clock of JAX compilation time.

A study's wall time is split into ``compile_s`` (JAX tracing, lowering and XLA compilation or
persistent-cache loads, read from JAX's monitoring events by :func:`compile_clock`) and
``run_s`` (the rest), both in the single-machine commands and in the sweep's units.
"""

from __future__ import annotations

import functools

__all__ = ["resolve_engine", "CompileClock", "compile_clock"]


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
