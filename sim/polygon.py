"""A convex polygon's vertices, validated and ordered, in a module without JAX: a scenario
checks its ``object.vertices`` here without importing the simulator (a refusal stays fast)."""

from __future__ import annotations

import numpy as np

__all__ = ["convex_vertices"]


def convex_vertices(points) -> tuple:
    """``points`` sorted counter-clockwise around their centroid, as a tuple of ``(x, y)``
    tuples; ``ValueError`` ``ConvexPolygon.points: <what>`` unless at least 3 finite vertices
    form a strictly convex polygon."""
    pts = np.asarray(points, dtype=float)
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
    return tuple(map(tuple, pts.tolist()))
