"""The 2D world of the paper's Section IV, in pure JAX.

The names in ``__all__`` are imported lazily, so that importing a light module of the package
(:mod:`~probgrasp.sim.kinds`, for the scenario's validation) does not import JAX.
"""

from __future__ import annotations

from probgrasp._lazy import keep_exports_over_submodules, lazy_exports

__all__ = [
    "Contact", "contact", "contact_distances", "long_side_distances", "compose", "inverse",
    "relative_pose", "rotation", "transform_points", "wrap_deg", "wrap_half_turn",
    "OUTCOMES", "inside_tolerance", "lift_outcome", "stable_prob", "sense", "ConvexPolygon",
    "ParallelJawGripper",
    "Rectangle",
]

_WHERE = {
    "Contact": "contact", "contact": "contact", "contact_distances": "contact",
    "long_side_distances": "contact",
    "compose": "geometry", "inverse": "geometry", "relative_pose": "geometry", "rotation": "geometry",
    "transform_points": "geometry", "wrap_deg": "geometry", "wrap_half_turn": "geometry",
    "OUTCOMES": "kinds",
    "inside_tolerance": "outcome", "lift_outcome": "outcome", "stable_prob": "outcome",
    "sense": "sensing",
    "ConvexPolygon": "shapes", "ParallelJawGripper": "shapes", "Rectangle": "shapes",
}

__getattr__, __dir__ = lazy_exports(__name__, _WHERE, globals())
keep_exports_over_submodules(__name__, _WHERE)
