"""Planner: eq. 4 objective against numpy, Alg. 2 against the deterministic optimiser."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from probgrasp.inference.planner import expected_stability, plan_deterministic, plan_relative_motion
from probgrasp.models import get_model, load_scenario

SC = load_scenario("paper")  # its soft score: the oracles below are the paper's eq. 4
MODEL = get_model("paper")
N = 1000


def _cloud(seed, centres, sds, weights=None):
    """A mixture belief: particles around each pose in ``centres`` (equal-size components)."""
    rng = np.random.default_rng(seed)
    k = len(centres)
    parts = np.concatenate([rng.normal(c, s, (N // k, 3)) for c, s in zip(centres, sds, strict=True)])
    lw = np.zeros(N) if weights is None else np.log(np.repeat(weights, N // k))
    return ({s: jnp.asarray(parts[:, i], jnp.float32) for i, s in enumerate(("x0", "y0", "theta0"))},
            jnp.asarray(lw - np.log(np.sum(np.exp(lw))), jnp.float32))


def _numpy_expected_stability(parts, lw, grasp):
    """Independent oracle: the Fig. 3b model written out in numpy (float64)."""
    x0, y0, th0 = (np.asarray(parts[s], np.float64) for s in ("x0", "y0", "theta0"))
    w = np.exp(np.asarray(lw, np.float64))
    w /= w.sum()
    g = np.asarray(grasp, np.float64)[..., None, :]
    t = np.deg2rad(th0)
    dx, dy = g[..., 0] - x0, g[..., 1] - y0
    rx, ry = np.cos(t) * dx + np.sin(t) * dy, -np.sin(t) * dx + np.cos(t) * dy
    rt = np.mod(g[..., 2] - th0 + 90.0, 180.0) - 90.0
    sx, sy, st = SC.stability.widths
    p = np.exp(-0.5 * ((rx / sx) ** 2 + (ry / sy) ** 2 + (rt / st) ** 2))
    return p @ w


@pytest.fixture(scope="module")
def planners():
    alg2 = jax.jit(lambda k, p, lw: plan_relative_motion(k, MODEL, SC, p, lw))
    det = jax.jit(lambda p, lw: plan_deterministic(MODEL, SC, p, lw))
    return alg2, det


def test_expected_stability_matches_numpy():
    parts, lw = _cloud(0, [(0.0, -0.3, -15.0), (0.1, -0.25, 15.0)], [(0.3, 0.05, 2.0)] * 2,
                       weights=[0.3, 0.7])
    grasps = np.random.default_rng(1).normal([0, -0.3, 0], [0.4, 0.2, 20], (7, 5, 3))
    got = expected_stability(MODEL, SC, parts, lw, jnp.asarray(grasps, jnp.float32))
    assert got.shape == (7, 5)
    # float32 against float64: 1e-4 absolute is ~100 float32 ulps at P ~ 0.5
    np.testing.assert_allclose(got, _numpy_expected_stability(parts, lw, grasps), atol=1e-4)


def test_point_belief_plans_the_object_pose(planners):
    """With O known, argmax_G P(S|G,O) is G = O (the stability bump is centred)."""
    alg2, det = planners
    pose = np.array([0.15, -0.3, -15.0])
    parts, lw = _cloud(2, [pose], [(1e-3, 1e-3, 1e-2)])
    d = det(parts, lw)
    assert np.all(np.abs(np.asarray(d.grasp) - pose) <= (0.01, 0.005, 0.1)), d.grasp
    assert float(d.p_stable) > 0.999
    for seed in range(3):
        a = alg2(jax.random.key(seed), parts, lw)
        # P > 0.95 bounds the error to |dx| < 0.16, |dy| < 0.05, |dtheta| < 1.9 (widths x 0.32)
        assert float(a.p_stable) > 0.95
        assert np.all(np.abs(np.asarray(a.grasp) - pose) <= (0.16, 0.05, 1.9)), a.grasp


@pytest.mark.parametrize("case", ["prior", "two_modes", "unequal_modes"])
def test_alg2_reaches_the_deterministic_maximum(planners, case):
    alg2, det = planners
    if case == "prior":
        parts, lw = _cloud(3, [SC.prior.mean], [SC.prior.sigma_init])
    elif case == "two_modes":  # the belief after the paper's first grasp (Fig. 4b)
        parts, lw = _cloud(4, [(0.0, -0.3, -13.0), (0.0, -0.3, 13.0)], [(0.3, 0.05, 1.5)] * 2)
    else:
        parts, lw = _cloud(5, [(0.1, -0.3, -14.0), (-0.1, -0.3, 14.0)], [(0.3, 0.05, 1.5)] * 2,
                           weights=[0.65, 0.35])
    d = det(parts, lw)
    # the reported value is the objective at the reported grasp (checked against numpy)
    assert abs(float(d.p_stable) - float(_numpy_expected_stability(parts, lw, d.grasp))) < 1e-4
    vals = []
    for seed in range(4):
        a = alg2(jax.random.key(10 + seed), parts, lw)
        assert abs(float(a.p_stable) - float(_numpy_expected_stability(parts, lw, a.grasp))) < 1e-4
        vals.append(float(a.p_stable))
        assert a.candidates.shape == (SC.planner.n_particles, 3)
        assert 1 <= int(a.iterations) <= SC.planner.max_iterations
    # Alg. 2 stops once the best value gains < 1e-3 per iteration; 0.02 absolute is the
    # stated tolerance (a few sigma_2 steps from the optimum on these bumps)
    assert min(vals) > float(d.p_stable) - 0.02, (vals, float(d.p_stable))
    # the deterministic optimiser is the better optimiser (up to float32 noise)
    assert max(vals) < float(d.p_stable) + 1e-3
    if case == "unequal_modes":  # it commits to the heavier mode
        assert float(d.grasp[2]) < 0


def test_first_plan_is_a_near_zero_motion(planners):
    """Under the zero-mean prior the best grasp is the nominal one (paper, Fig. 4a)."""
    _, det = planners
    parts, lw = _cloud(6, [SC.prior.mean], [SC.prior.sigma_init])
    g = np.asarray(det(parts, lw).grasp)
    assert np.all(np.abs(g) <= (0.1, 0.05, 1.5)), g  # ~MC error of a 1000-particle prior
