"""The 2D world of the paper's Section IV, in pure JAX."""

from probgrasp.sim.contact import Contact, contact, contact_distances, long_side_distances
from probgrasp.sim.geometry import (
    compose,
    inverse,
    relative_pose,
    rotation,
    transform_points,
    wrap_deg,
    wrap_half_turn,
)
from probgrasp.sim.sensing import grasp_outcome, sense, stability_tolerance
from probgrasp.sim.shapes import ConvexPolygon, ParallelJawGripper, Rectangle

__all__ = [
    "Contact", "contact", "contact_distances", "long_side_distances", "compose", "inverse",
    "relative_pose", "rotation", "transform_points", "wrap_deg", "wrap_half_turn",
    "grasp_outcome", "sense", "stability_tolerance", "ConvexPolygon", "ParallelJawGripper",
    "Rectangle",
]
