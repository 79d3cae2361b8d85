"""Object shapes and the parallel-jaw gripper, as hashable frozen dataclasses.

Every dataclass here is also a JAX pytree whose numeric fields are leaves, so the same object
can be closed over as static configuration or passed through ``jit``/``vmap`` with traced
fields (the unknown-size model makes ``length`` and ``width`` latent).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from probgrasp.sim.polygon import convex_vertices

__all__ = ["Rectangle", "ConvexPolygon", "ParallelJawGripper", "Shape"]


def _pytree(cls):
    fields = [f.name for f in dataclasses.fields(cls)]
    return jax.tree_util.register_dataclass(cls, data_fields=fields, meta_fields=[])


def _static_pytree(cls):
    fields = [f.name for f in dataclasses.fields(cls)]
    return jax.tree_util.register_dataclass(cls, data_fields=[], meta_fields=fields)


@_pytree
@dataclasses.dataclass(frozen=True)
class Rectangle:
    """The paper's object: ``length`` along its own x axis, ``width`` along its own y axis."""

    length: float = 6.0
    width: float = 2.0

    def vertices(self):
        """Counter-clockwise corners ``(4, 2)`` in the object frame."""
        a = jnp.asarray(self.length) / 2
        b = jnp.asarray(self.width) / 2
        return jnp.stack(
            [jnp.stack([a, -b]), jnp.stack([a, b]), jnp.stack([-a, b]), jnp.stack([-a, -b])]
        )

    @property
    def circumradius(self):
        return float(np.hypot(self.length, self.width) / 2)


@_static_pytree
@dataclasses.dataclass(frozen=True)
class ConvexPolygon:
    """A convex polygon given by its vertices in the object frame (any orientation order).

    ``points`` is a tuple of ``(x, y)`` tuples so the object stays hashable; the vertices are
    sorted counter-clockwise around their centroid on construction.
    """

    points: tuple = ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))

    def __post_init__(self):
        object.__setattr__(self, "points", convex_vertices(self.points))

    def vertices(self):
        return jnp.asarray(self.points)

    @property
    def circumradius(self):
        return float(np.max(np.linalg.norm(np.asarray(self.points), axis=1)))


Shape = Rectangle | ConvexPolygon


@_pytree
@dataclasses.dataclass(frozen=True)
class ParallelJawGripper:
    """Two independently closing fingers of width ``finger_width`` (the paper's ``l_finger``).

    Each finger starts ``max_opening`` from the gripper centre and closes towards it; a finger
    stops at its first contact or at the centre line (end of stroke, a miss).
    """

    finger_width: float = 1.0
    max_opening: float = 4.0
