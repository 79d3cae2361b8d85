"""Errors of the inference layer that light callers catch: this module imports nothing heavy, so
the command line can refuse a bad session before JAX is imported."""

from __future__ import annotations

__all__ = ["SessionError"]


class SessionError(RuntimeError):
    """A session directory is missing, corrupt, full, or used out of order; the message says why."""
