"""Measurement history as a fixed-capacity buffer.

Every engine receives the whole history ``(G_1:t, T_1:t)`` as one :class:`Observations`
pytree of constant shape ``(capacity, ...)`` with a boolean ``mask`` marking the attempts made
so far, so appending an attempt changes only array *values*: nothing recompiles.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from probgrasp.models.physics import MeasurementError

__all__ = ["Observations", "check_measurement", "validate_buffer"]


class Observations(NamedTuple):
    """Grasp attempts ``G_t`` and tactile readings ``T_t``; leading axis = attempt slot."""

    grasp: jax.Array  # (A, 3) world gripper pose (x, y, theta_deg)
    distance: jax.Array  # (A, 2) measured contact distances d1, d2 (0 on a miss)
    touched: jax.Array  # (A, 2) bool: the finger reported a contact
    mask: jax.Array  # (A,) bool: slot holds a real attempt
    outcome: jax.Array  # (A,) float: observed stability outcome S (0/1) where known
    outcome_mask: jax.Array  # (A,) bool: S was observed for this attempt

    @property
    def capacity(self) -> int:
        return self.mask.shape[-1]

    @property
    def count(self):
        """Number of attempts recorded (traced-friendly)."""
        return jnp.sum(self.mask, axis=-1)

    @classmethod
    def empty(cls, capacity: int, dtype=None) -> Observations:
        dtype = dtype or jnp.zeros(()).dtype
        return cls(
            grasp=jnp.zeros((capacity, 3), dtype),
            distance=jnp.zeros((capacity, 2), dtype),
            touched=jnp.zeros((capacity, 2), bool),
            mask=jnp.zeros((capacity,), bool),
            outcome=jnp.zeros((capacity,), dtype),
            outcome_mask=jnp.zeros((capacity,), bool),
        )

    @classmethod
    def from_arrays(cls, grasp, distance, touched, capacity: int | None = None,
                    stable=None) -> Observations:
        """Build a buffer from ``(t, 3)``, ``(t, 2)``, ``(t, 2)`` arrays, validating them;
        ``stable``: ``t`` observed outcomes, NaN where none was observed.

        Rows are validated one at a time (ragged input names the field, not a numpy error), as
        :meth:`append` validates them; the buffer is filled in NumPy and put on the device once
        (appending eagerly runs a few executables per attempt).  The same arrays as
        :meth:`empty`, :meth:`append` and :meth:`with_outcome` give.
        """
        rows = []
        for name, value in (("grasp", grasp), ("distance", distance), ("touched", touched)):
            try:
                rows.append(list(value))
            except TypeError:
                raise MeasurementError(f"{name}: expected one row per attempt, got {value!r}") from None
        t = len(rows[0])
        if len(rows[1]) != t or len(rows[2]) != t:
            raise MeasurementError(
                f"observations: grasp, distance, touched need one row per attempt; got {t}, "
                f"{len(rows[1])}, {len(rows[2])} rows"
            )
        capacity = t if capacity is None else capacity
        if t > capacity:
            raise MeasurementError(f"observations: {t} attempts exceed the capacity {capacity}")
        real = jax.dtypes.canonicalize_dtype(float)  # as empty(): float32 unless x64
        buf = {"grasp": np.zeros((capacity, 3), real), "distance": np.zeros((capacity, 2), real),
               "touched": np.zeros((capacity, 2), bool), "mask": np.zeros(capacity, bool),
               "outcome": np.zeros(capacity, real), "outcome_mask": np.zeros(capacity, bool)}
        for i in range(t):
            buf["grasp"][i], buf["distance"][i], buf["touched"][i] = _checked(*(r[i] for r in rows))
        buf["mask"][:t] = True
        if stable is not None:
            for i, v in enumerate(np.asarray(stable, float)):
                if np.isfinite(v):
                    buf["outcome"][i], buf["outcome_mask"][i] = v, True
        return cls(**jax.device_put(buf))

    def append(self, grasp, distance, touched, *, check: bool = True) -> Observations:
        """Record one attempt in the first free slot (jittable when ``check=False``).

        Appending past capacity leaves the buffer unchanged under ``jit``; in eager use it
        raises :class:`MeasurementError`.
        """
        if check:
            grasp, distance, touched = check_measurement(grasp, distance, touched)
            if int(self.count) >= self.capacity:
                raise MeasurementError(
                    f"observations: buffer full ({self.capacity} attempts); raise loop.max_attempts"
                )
        i = self.count
        ok = i < self.capacity
        j = jnp.minimum(i, self.capacity - 1)
        return self._replace(
            grasp=jnp.where(ok, self.grasp.at[j].set(grasp), self.grasp),
            distance=jnp.where(ok, self.distance.at[j].set(distance), self.distance),
            touched=jnp.where(ok, self.touched.at[j].set(touched), self.touched),
            mask=jnp.where(ok, self.mask.at[j].set(True), self.mask),
        )

    def with_outcome(self, index, stable) -> Observations:
        """Record an observed stability outcome ``S`` for attempt ``index``."""
        return self._replace(
            outcome=self.outcome.at[index].set(jnp.asarray(stable, self.outcome.dtype)),
            outcome_mask=self.outcome_mask.at[index].set(True),
        )

    def upto(self, t) -> Observations:
        """The same buffer with only the first ``t`` attempts marked present."""
        keep = jnp.arange(self.capacity) < t
        return self._replace(mask=self.mask & keep, outcome_mask=self.outcome_mask & keep)

    def only(self, t) -> Observations:
        """The same buffer with only attempt ``t`` marked present (one likelihood term)."""
        keep = jnp.arange(self.capacity) == t
        return self._replace(mask=self.mask & keep, outcome_mask=self.outcome_mask & keep)


def check_measurement(grasp, distance, touched):
    """Validate one attempt at the Python boundary; raise :class:`MeasurementError`."""
    return tuple(jnp.asarray(a) for a in _checked(grasp, distance, touched))


def _checked(grasp, distance, touched):
    """:func:`check_measurement`'s checks; the attempt as NumPy arrays."""
    grasp = _as_array("grasp", grasp, float)
    distance = _as_array("distance", distance, float)
    touched = _as_array("touched", touched, None)
    if grasp.shape != (3,):
        raise MeasurementError(f"grasp: expected shape (3,) (x, y, theta), got {grasp.shape}")
    if distance.shape != (2,):
        raise MeasurementError(f"distance: expected shape (2,) (d1, d2), got {distance.shape}")
    if touched.shape != (2,):
        raise MeasurementError(f"touched: expected shape (2,), got {touched.shape}")
    _check_values(grasp, distance)
    numeric = np.issubdtype(touched.dtype, np.number)
    if touched.dtype != bool and not (numeric and np.all(np.isin(touched, (0, 1)))):
        raise MeasurementError(f"touched: must be booleans, got {touched.tolist()}")
    return grasp, distance, touched.astype(bool)


def _check_values(grasp, distance):
    """Grasps finite, distances finite and non-negative (any leading shape)."""
    if not np.all(np.isfinite(grasp)):
        raise MeasurementError(f"grasp: must be finite, got {grasp.tolist()}")
    if not np.all(np.isfinite(distance)):
        raise MeasurementError(f"distance: must be finite, got {distance.tolist()}")
    if np.any(distance < 0):
        raise MeasurementError(f"distance: must be >= 0, got {distance.tolist()}")


def _as_array(name, value, dtype):
    try:
        return np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as e:  # ragged lists, strings, objects
        raise MeasurementError(f"{name}: expected numbers, got {value!r} ({e})") from None


def validate_buffer(obs: Observations) -> None:
    """Validate the recorded attempts of a concrete buffer at an engine's Python boundary.

    Traced buffers (inside ``jit``/``vmap``) pass unchecked; engines report bad values there
    through their ``collapsed`` fields instead.
    """
    leaves = (obs.grasp, obs.distance, obs.mask)
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        return
    mask = np.asarray(obs.mask, bool)
    grasp, distance = np.asarray(obs.grasp)[mask], np.asarray(obs.distance)[mask]
    _check_values(grasp, distance)
