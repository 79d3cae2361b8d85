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
from probgrasp.sim.outcome import OUTCOMES, inside_tolerance, lift_outcome, stable_prob
from probgrasp.sim.sensing import sense
from probgrasp.sim.shapes import ConvexPolygon, ParallelJawGripper, Rectangle

__all__ = [
    "Contact", "contact", "contact_distances", "long_side_distances", "compose", "inverse",
    "relative_pose", "rotation", "transform_points", "wrap_deg", "wrap_half_turn",
    "OUTCOMES", "inside_tolerance", "lift_outcome", "stable_prob", "sense", "ConvexPolygon",
    "ParallelJawGripper",
    "Rectangle",
]
