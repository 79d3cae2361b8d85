"""The names the simulator dispatches on, in a module without JAX: a scenario validates its
``stability.outcome`` against them without importing the simulator (a refusal stays fast)."""

from __future__ import annotations

__all__ = ["OUTCOMES"]

OUTCOMES = ("tolerance", "soft", "plateau")  # the kinds a scenario's stability.outcome accepts
