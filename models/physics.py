"""What a reading can physically be, given the scenario's gripper: the one validator that every
way in (``probgrasp infer``, a grasp session, the Python API, the server) applies.

The finger geometry (:mod:`probgrasp.sim.contact`): each finger starts ``gripper.max_opening``
from the gripper centre and closes towards it, so

* a finger that touched reads a distance in ``[0, max_opening]`` (its stroke);
* a finger that reported no contact ran its whole stroke and reads ``0`` (any other distance
  contradicts the touch flag; it would be silently dropped by the tactile model).

Angles are in degrees.  A set of grasps whose every ``|theta|`` is at most ``pi`` with some
nonzero looks like radians: :func:`radians_warning` says so (a warning, not a refusal: small
angles in degrees are possible).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["MeasurementError", "stroke", "check_reading", "check_observations", "looks_like_radians",
           "radians_warning"]

_RADIAN_BOUND = math.pi + 0.01  # |theta| at most pi (as written, e.g. 3.1416) for every grasp


class MeasurementError(ValueError):
    """A measurement passed through the Python API is malformed (shape, NaN, negative ...) or
    physically impossible.  Defined here, in a module without JAX, so that a refusal of a bad
    reading or recording imports nothing heavy."""


def stroke(scenario) -> float:
    """The largest distance a touching finger can read: the finger's start distance."""
    return float(scenario.gripper.max_opening)


def check_reading(distance, touched, max_distance: float, *, names=("d1", "d2"),
                  flags=("touched1", "touched2")) -> None:
    """Refuse a reading that cannot be true; :class:`MeasurementError` ``<field>: <what>``.

    ``distance`` ``(2,)`` and ``touched`` ``(2,)`` are one attempt's finger readings (already
    finite and non-negative, :func:`probgrasp.models.observations.check_measurement`);
    ``max_distance`` is :func:`stroke` of the scenario.  ``names`` / ``flags`` are the fields
    as the caller's user spells them.
    """
    d = np.asarray(distance, float).reshape(2)
    t = np.asarray(touched, bool).reshape(2)
    for k in range(2):
        if not t[k] and d[k] != 0:
            raise MeasurementError(
                f"{names[k]}: {d[k]:g} with {flags[k]} = 0: a finger that reported no contact ran its "
                f"whole stroke and reads 0; give {names[k]} = 0, or {flags[k]} = 1 if it touched")
        if t[k] and not 0 <= d[k] <= max_distance:
            raise MeasurementError(
                f"{names[k]}: {d[k]:g} is beyond the gripper's stroke: a touching finger reads a "
                f"distance in [0, {max_distance:g}] (gripper.max_opening, its start distance)")


def check_observations(obs, max_distance: float) -> None:
    """:func:`check_reading` on every recorded attempt of a concrete buffer
    (``observations: attempt <n>: <field>: <what>``)."""
    mask = np.asarray(obs.mask, bool)
    distance, touched = np.asarray(obs.distance)[mask], np.asarray(obs.touched)[mask]
    for t in range(distance.shape[0]):
        try:
            check_reading(distance[t], touched[t], max_distance)
        except MeasurementError as e:
            raise MeasurementError(f"observations: attempt {t + 1}: {e}") from None


def looks_like_radians(theta) -> bool:
    """Every ``|theta|`` at most ``pi`` and some nonzero (an empty set does not)."""
    th = np.abs(np.asarray(theta, float).reshape(-1))
    return bool(th.size and np.all(th <= _RADIAN_BOUND) and np.any(th > 0))


def radians_warning(theta, where: str, column: str = "theta") -> str | None:
    """``"<where>: <column>: ..."`` when :func:`looks_like_radians`, else ``None``."""
    if not looks_like_radians(theta):
        return None
    top = float(np.max(np.abs(np.asarray(theta, float))))
    return (f"{where}: {column}: every value lies within [-pi, pi] (largest |{column}| {top:g}) and "
            f"some are nonzero: {column} is read in degrees; if these are radians, convert them "
            "(degrees = radians * 180 / pi)")
