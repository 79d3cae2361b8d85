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
        pts = np.asarray(self.points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 3:
            raise ValueError(f"ConvexPolygon.points: need at least 3 (x, y) pairs, got {pts.shape}")
        if not np.all(np.isfinite(pts)):
            raise ValueError("ConvexPolygon.points: vertices must be finite")
        c = pts.mean(0)
        order = np.argsort(np.arctan2(pts[:, 1] - c[1], pts[:, 0] - c[0]))
        pts = pts[order]
        e = np.roll(pts, -1, 0) - pts
        cross = e[:, 0] * np.roll(e, -1, 0)[:, 1] - e[:, 1] * np.roll(e, -1, 0)[:, 0]
        if np.any(cross <= 0):
            raise ValueError("ConvexPolygon.points: vertices are not strictly convex")
        object.__setattr__(self, "points", tuple(map(tuple, pts.tolist())))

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
