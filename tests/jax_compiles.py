"""Test helpers: collect JAX's compilation log messages, and count XLA compilations."""

import contextlib
import functools
import logging

import jax
import jax.monitoring

# Fired once per executable JAX asks XLA for, whether XLA then compiles it or the persistent
# compilation cache supplies it (then ``CACHE_HIT`` fires too).
BACKEND_COMPILE = "/jax/core/compile/backend_compile_duration"
CACHE_HIT = "/jax/compilation_cache/cache_hits"


@contextlib.contextmanager
def logged_compiles():
    """Yield a list that fills with the ``jax`` logger's messages under ``jax.log_compiles``."""
    messages = []
    handler = logging.Handler()
    handler.emit = lambda record: messages.append(record.getMessage())
    logger = logging.getLogger("jax")
    logger.addHandler(handler)
    try:
        with jax.log_compiles(True):
            yield messages
    finally:
        logger.removeHandler(handler)


class CompileCounter:
    """Running totals of this process's XLA compilations (JAX's monitoring events).

    ``executables`` counts every executable requested from the backend, cache hit or not: it
    is what a fresh clone with an empty compilation cache has to compile, and it does not
    depend on what an earlier run left in the cache.  ``cache_hits`` counts those the
    persistent cache supplied; ``seconds`` is the wall time spent in backend compilation.
    """

    def __init__(self):
        self.executables = 0
        self.cache_hits = 0
        self.seconds = 0.0
        self.names: list[str] = []
        jax.monitoring.register_event_duration_secs_listener(self._duration)
        jax.monitoring.register_event_listener(self._event)

    def _duration(self, event, duration, **kwargs):
        if event == BACKEND_COMPILE:
            self.executables += 1
            self.seconds += float(duration)
            self.names.append(str(kwargs.get("fun_name", "?")))

    def _event(self, event, **_):
        if event == CACHE_HIT:
            self.cache_hits += 1

    def snapshot(self) -> tuple[int, int, float, int]:
        return self.executables, self.cache_hits, self.seconds, len(self.names)


@functools.cache
def compile_counter() -> CompileCounter:
    """The process's one counter (JAX offers no way to unregister a listener)."""
    return CompileCounter()
