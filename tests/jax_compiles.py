"""Test helper: collect JAX's compilation log messages inside a ``with`` block."""

import contextlib
import logging

import jax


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
