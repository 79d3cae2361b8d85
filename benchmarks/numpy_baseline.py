"""Vectorised pure-NumPy baselines of the contact model and the particle-filter update.

Written for the benchmark only (the package's numerics are JAX): the same definitions as
``sim/contact.py`` and ``models/grasp_model.py``, as a careful NumPy programmer would write
them, so ``benchmarks.run`` can report JAX-vs-NumPy ratios and ``particles_worker`` can run the
``particles`` library on the same likelihood.  No JAX import here: the ``particles`` worker
imports this module inside its own environment (NumPy 1.26).

Contact (architecture doc): with the gripper centre ``c'`` and angle ``phi`` in the object
frame, vertex ``p`` has coordinates ``s`` along the finger line and ``t`` along the closing
axis; the candidates for ``d1 = max t`` and ``d2 = max -t`` over (polygon ∩ strip
``|s| <= w/2``) are the vertices in the strip and the crossings of the edges with the two strip
boundaries.  A finger misses (reads 0) when no candidate exists or the maximum is <= 0; it is
invalid when the maximum exceeds ``max_opening`` (the distance is then clipped).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = [
    "BaselineParams",
    "params_from_scenario",
    "rectangle_vertices",
    "contact",
    "tactile_loglik",
    "log_prior",
    "log_joint",
    "systematic_resample",
    "pf_update",
    "grid_moments",
]

_BIG = 1e6
_LOG_2PI = float(np.log(2 * np.pi))


class BaselineParams(NamedTuple):
    """Every number the baseline needs (plain floats/tuples: JSON-able for the worker)."""

    vertices: tuple  # ((x, y), ...) counter-clockwise, object frame
    finger_width: float
    max_opening: float
    noise_sd: float
    contact_error: float
    prior_mean: tuple  # (x0, y0, theta0_deg)
    prior_sd: tuple
    sigma_1: tuple  # Alg. 1 jitter sd

    def to_json(self) -> dict:
        return {k: (list(map(list, v)) if k == "vertices" else v) for k, v in self._asdict().items()}

    @classmethod
    def from_json(cls, d: dict) -> BaselineParams:
        d = dict(d)
        d["vertices"] = tuple(tuple(map(float, p)) for p in d["vertices"])
        for k in ("prior_mean", "prior_sd", "sigma_1"):
            d[k] = tuple(map(float, d[k]))
        return cls(**d)


def rectangle_vertices(length: float, width: float) -> tuple:
    """The corners in ``sim.shapes.Rectangle.vertices`` order."""
    a, b = length / 2, width / 2
    return ((a, -b), (a, b), (-a, b), (-a, -b))


def params_from_scenario(scenario) -> BaselineParams:
    """Read a ``models.Scenario`` (duck-typed: no import of the JAX package needed)."""
    obj = scenario.object
    if obj.shape == "rectangle":
        verts = rectangle_vertices(obj.length, obj.width)
    else:  # the polygon's vertices in the order sim.shapes.ConvexPolygon sorts them
        verts = tuple(map(tuple, np.asarray(scenario.shape.points, float).tolist()))
    return BaselineParams(
        vertices=tuple((float(x), float(y)) for x, y in verts),
        finger_width=float(scenario.gripper.finger_width),
        max_opening=float(scenario.gripper.max_opening),
        noise_sd=float(scenario.sensor.noise_sd),
        contact_error=float(scenario.sensor.contact_error),
        prior_mean=tuple(map(float, scenario.prior.mean)),
        prior_sd=tuple(map(float, scenario.prior.sigma_init)),
        sigma_1=tuple(map(float, scenario.filter.sigma_1)),
    )


def contact(params: BaselineParams, grasp, pose, dtype=np.float32):
    """``(distance, touched, valid)``, each ``(..., 2)``, of the gripper at ``grasp`` on the
    object at ``pose`` (both ``(..., 3)``, degrees; broadcast)."""
    grasp = np.asarray(grasp, dtype)
    pose = np.asarray(pose, dtype)
    to = np.deg2rad(pose[..., 2])
    co, so = np.cos(to), np.sin(to)
    dx = grasp[..., 0] - pose[..., 0]
    dy = grasp[..., 1] - pose[..., 1]
    cx = co * dx + so * dy
    cy = -so * dx + co * dy
    phi = np.deg2rad(grasp[..., 2] - pose[..., 2])
    cp, sp = np.cos(phi), np.sin(phi)
    verts = np.asarray(params.vertices, dtype)  # (k, 2)
    half_w = dtype(params.finger_width / 2)
    # (..., k): vertex coordinates in the gripper frame, all vertices at once.
    px = verts[:, 0] - cx[..., None]
    py = verts[:, 1] - cy[..., None]
    s = cp[..., None] * px + sp[..., None] * py
    t = -sp[..., None] * px + cp[..., None] * py
    s_next, t_next = np.roll(s, -1, -1), np.roll(t, -1, -1)
    inside = np.abs(s) <= half_w
    cand_hi = [np.where(inside, t, -_BIG)]
    cand_lo = [np.where(inside, t, _BIG)]
    ds = s_next - s
    for bound in (half_w, -half_w):
        crosses = (s - bound) * (s_next - bound) < 0
        safe = np.where(crosses, ds, 1.0)
        tb = t + (bound - s) / safe * (t_next - t)
        cand_hi.append(np.where(crosses, tb, -_BIG))
        cand_lo.append(np.where(crosses, tb, _BIG))
    tmax = np.max(np.concatenate(cand_hi, -1), -1)
    tmin = np.min(np.concatenate(cand_lo, -1), -1)
    meets = tmax > -_BIG / 2
    raw = np.stack([tmax, -tmin], -1)
    touched = meets[..., None] & (raw > 0)
    opening = dtype(params.max_opening)
    valid = ~touched | (raw <= opening)
    distance = np.where(touched, np.minimum(raw, opening), 0).astype(dtype)
    return distance, touched, valid


def tactile_loglik(params: BaselineParams, poses, grasp, distance, touched, dtype=np.float32):
    """``log P(T | G, O)`` of one attempt for object poses ``(N, 3)`` -> ``(N,)``.

    The touch flag of each finger is ``Bernoulli(1 - eps)`` where the geometry predicts a
    contact and ``Bernoulli(eps)`` where it predicts a miss; a finger that reported a contact
    also scores its distance under ``Normal(d*, noise_sd)`` (``models.grasp_model``).
    """
    d_star, c_touched, _ = contact(params, np.asarray(grasp, dtype), poses, dtype)
    eps = params.contact_error
    touched = np.asarray(touched, bool)
    agree = c_touched == touched  # (N, 2)
    lp = np.where(agree, np.log1p(-eps), np.log(eps)).astype(dtype).sum(-1)
    sd = dtype(params.noise_sd)
    z = (np.asarray(distance, dtype) - d_star) / sd
    gauss = -0.5 * z * z - np.log(sd) - dtype(0.5 * _LOG_2PI)
    return lp + np.where(touched, gauss, 0).sum(-1)


def log_prior(params: BaselineParams, poses, dtype=np.float32):
    """Independent Normal prior per axis (Alg. 1 line 1) -> ``(N,)``."""
    mu = np.asarray(params.prior_mean, dtype)
    sd = np.asarray(params.prior_sd, dtype)
    z = (np.asarray(poses, dtype) - mu) / sd
    return np.sum(-0.5 * z * z - np.log(sd) - dtype(0.5 * _LOG_2PI), -1)


def log_joint(params: BaselineParams, poses, grasps, distances, toucheds, dtype=np.float32):
    """``log p(O, T_1:t)``: prior plus every attempt's tactile term -> ``(N,)``."""
    lp = log_prior(params, poses, dtype)
    for g, d, t in zip(grasps, distances, toucheds, strict=True):
        lp = lp + tactile_loglik(params, poses, g, d, t, dtype)
    return lp


def systematic_resample(rng: np.random.Generator, log_weights, n: int | None = None):
    """Systematic resampling indices from unnormalised log-weights."""
    lw = np.asarray(log_weights, np.float64)
    n = lw.shape[0] if n is None else n
    w = np.exp(lw - lw.max())
    cdf = np.cumsum(w)
    cdf /= cdf[-1]
    u = (rng.uniform() + np.arange(n)) / n
    return np.minimum(np.searchsorted(cdf, u), lw.shape[0] - 1)


def pf_update(rng: np.random.Generator, params: BaselineParams, poses, grasp, distance, touched,
              dtype=np.float32):
    """One Alg. 1 inner iteration (lines 8-11): weigh, resample, jitter.

    Returns ``(new_poses (N, 3), log_weights (N,))``; the log-weights are the tactile
    log-likelihood of the newest attempt (``w1 ∝ p(d | d*)``), before resampling.
    """
    lw = tactile_loglik(params, poses, grasp, distance, touched, dtype)
    idx = systematic_resample(rng, lw)
    jitter = rng.standard_normal((idx.shape[0], 3)).astype(dtype) * np.asarray(params.sigma_1, dtype)
    return np.asarray(poses, dtype)[idx] + jitter, lw


def grid_moments(params: BaselineParams, grasps, distances, toucheds, n=(61, 61, 121), half_width=5.0):
    """Posterior mean and sd per axis on a dense lattice over prior mean ± ``half_width`` sd.

    A brute-force reference (float64) used when ``inference.grid`` is not available.
    """
    mu, sd = np.asarray(params.prior_mean), np.asarray(params.prior_sd)
    axes = [np.linspace(m - half_width * s, m + half_width * s, k) for m, s, k in zip(mu, sd, n, strict=True)]
    mesh = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    lp = log_joint(params, mesh, grasps, distances, toucheds, np.float64)
    w = np.exp(lp - lp.max())
    w /= w.sum()
    mean = w @ mesh
    var = w @ (mesh - mean) ** 2
    return {"mean": mean.tolist(), "sd": np.sqrt(var).tolist(),
            "mass_theta0_positive": float(w[mesh[:, 2] > 0].sum())}
