"""The NumPyro models against hand computations (scipy.stats), simulation and the paper's story."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist
import pytest
from jax.scipy.special import logsumexp
from scipy import stats

from probgrasp.models import (
    Observations,
    Scenario,
    get_model,
    latent_sites,
    load_scenario,
    log_joint_fn,
    posterior_predictive,
    prior_predictive,
    register,
    stability_prob_fn,
    stability_prob_matrix,
    touch_and_distance,
)
from probgrasp.models.grasp_model import PAPER_MODEL, POSE_SITES
from probgrasp.sim import sense

SC = Scenario()
PARAMS = {"x0": 0.05, "y0": -0.25, "theta0": -12.0}
# two grasps on the long sides, one clean miss (gripper 10 away), one long-side grasp whose
# finger 2 reports no contact (a wrong touch flag, probability contact_error)
GRASPS = np.array([[0.0, 0.0, 0.0], [0.1, -0.3, -14.0], [10.0, 0.0, 0.0], [0.2, 0.1, 5.0]])
DIST = np.array([[1.1, 1.9], [0.95, 1.2], [0.0, 0.0], [0.8, 0.0]])
TOUCH = np.array([[1, 1], [1, 1], [0, 0], [1, 0]], bool)
GEOM_TOUCH = np.array([[1, 1], [1, 1], [0, 0], [1, 1]], bool)


def obs_for(n=4, capacity=6):
    return Observations.from_arrays(GRASPS[:n], DIST[:n], TOUCH[:n], capacity=capacity)


# --- hand computations, independent of sim/ ----------------------------------------------


def long_side_np(width, w, grasp, pose):
    """Architecture doc: d1 = (b - c'_y)/cos(phi) + (w/2)|tan(phi)|, d2 with +c'_y."""
    to = np.deg2rad(pose[2])
    cy = -np.sin(to) * (grasp[..., 0] - pose[0]) + np.cos(to) * (grasp[..., 1] - pose[1])
    phi = np.deg2rad(grasp[..., 2] - pose[2])
    b = width / 2
    extra = w / 2 * np.abs(np.tan(phi))
    return np.stack([(b - cy) / np.cos(phi) + extra, (b + cy) / np.cos(phi) + extra], -1)


def d_star_np(params, width=2.0):
    pose = np.array([params["x0"], params["y0"], params["theta0"]])
    d = long_side_np(width, SC.gripper.finger_width, GRASPS, pose)
    return np.where(GEOM_TOUCH, d, 0.0)  # attempt 3 is a clean miss: d* = 0


def rel_pose_np(grasp, pose):
    def mat(p):
        t = np.deg2rad(p[2])
        return np.array([[np.cos(t), -np.sin(t), p[0]], [np.sin(t), np.cos(t), p[1]], [0, 0, 1.0]])

    m = np.linalg.inv(mat(pose)) @ mat(grasp)
    ang = np.rad2deg(np.arctan2(m[1, 0], m[0, 0]))
    return np.array([m[0, 2], m[1, 2], (ang + 90) % 180 - 90])


def hand_log_joint(params, n, noise_logpdf, prior_extra=0.0, width=2.0, stability=None):
    eps = SC.sensor.contact_error
    mu, sd = SC.prior.mean, SC.prior.sigma_init
    lp = sum(stats.norm.logpdf(params[k], mu[i], sd[i]) for i, k in enumerate(("x0", "y0", "theta0")))
    lp += prior_extra
    dstar = d_star_np(params, width)
    for a in range(n):
        for f in range(2):
            p_touch = 1 - eps if GEOM_TOUCH[a, f] else eps
            lp += stats.bernoulli.logpmf(TOUCH[a, f], p_touch)
            if TOUCH[a, f]:
                lp += noise_logpdf(DIST[a, f], dstar[a, f])
    if stability is not None:
        pose = np.array([params["x0"], params["y0"], params["theta0"]])
        for a, outcome, logp in stability:
            p = np.clip(np.exp(logp(rel_pose_np(GRASPS[a], pose))), 1e-6, 1 - 1e-6)
            lp += stats.bernoulli.logpmf(outcome, p)
    return lp


def gauss_stab(rel):
    return -0.5 * np.sum((rel / np.asarray(SC.stability.widths)) ** 2)


def plateau_stab(rel):
    half, soft = np.asarray(SC.stability.widths), np.asarray(SC.stability.softness)
    return np.sum(-np.logaddexp(0.0, -(half - np.abs(rel)) / soft))


def tolerance_stab(rel):
    # inside the soft bump's half-maximum ellipsoid: 1 - slip; outside: slip
    inside = np.sum((rel / np.asarray(SC.stability.widths)) ** 2) <= 2 * np.log(2)
    return np.log(1 - SC.stability.slip if inside else SC.stability.slip)


HAND_STABILITY = {"soft": gauss_stab, "plateau": plateau_stab, "tolerance": tolerance_stab}


@functools.cache
def _jitted_log_joint(name, scenario):
    return jax.jit(log_joint_fn(get_model(name), scenario))  # one compile per model, shared


def model_log_joint(name, params, obs, scenario=SC):
    p = {k: jnp.asarray(v, jnp.float32) for k, v in params.items()}
    return float(_jitted_log_joint(name, scenario)(p, obs))


# log-densities of O(10..100) in float32: 1e-4 relative is a few ulps of accumulated rounding
RTOL = 1e-4


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_paper_log_joint_matches_scipy(n):
    sd = SC.sensor.noise_sd
    want = hand_log_joint(PARAMS, n, lambda d, m: stats.norm.logpdf(d, m, sd))
    got = model_log_joint("paper", PARAMS, obs_for(n))
    assert got == pytest.approx(want, rel=RTOL)


def test_empty_observations_give_the_prior():
    sds = SC.prior.sigma_init
    want = sum(stats.norm.logpdf(PARAMS[k], 0, s) for k, s in zip(POSE_SITES, sds, strict=True))
    assert model_log_joint("paper", PARAMS, Observations.empty(6)) == pytest.approx(want, rel=RTOL)


def test_student_t_log_joint_matches_scipy():
    s = SC.sensor
    want = hand_log_joint(PARAMS, 4, lambda d, m: stats.t.logpdf(d, s.student_df, m, s.noise_sd))
    got = model_log_joint("student-t", PARAMS, obs_for(4), load_scenario("student-t"))
    assert got == pytest.approx(want, rel=RTOL)


@pytest.mark.parametrize("outcome", sorted(HAND_STABILITY))
def test_observed_stability_outcome_of_every_declared_model(outcome):
    sd = SC.sensor.noise_sd
    sc = SC.replace(**{"stability.outcome": outcome})
    obs = obs_for(4).with_outcome(0, False).with_outcome(1, True)
    logp = HAND_STABILITY[outcome]
    want = hand_log_joint(PARAMS, 4, lambda d, m: stats.norm.logpdf(d, m, sd),
                          stability=[(0, 0, logp), (1, 1, logp)])
    assert model_log_joint("paper", PARAMS, obs, sc) == pytest.approx(want, rel=RTOL)


def test_unknown_size_log_joint_matches_scipy():
    sc = load_scenario("unknown-size")
    params = dict(PARAMS, length=6.3, width=2.1)
    (sl, sw), L0, W0 = sc.prior.size_sd, sc.object.length, sc.object.width
    extra = stats.truncnorm.logpdf(6.3, (0.1 * L0 - L0) / sl, np.inf, L0, sl)
    extra += stats.truncnorm.logpdf(2.1, (0.1 * W0 - W0) / sw, np.inf, W0, sw)
    sd = sc.sensor.noise_sd
    want = hand_log_joint(params, 4, lambda d, m: stats.norm.logpdf(d, m, sd), prior_extra=extra, width=2.1)
    assert model_log_joint("unknown-size", params, obs_for(4), sc) == pytest.approx(want, rel=RTOL)
    assert latent_sites(get_model("unknown-size"), sc) == ("x0", "y0", "theta0", "length", "width")


@pytest.mark.parametrize("outcome", sorted(HAND_STABILITY))
@pytest.mark.parametrize("g", [[0.3, -0.1, -10.0], [0.1, -0.1, -5.0]])  # outside, inside the tolerance
def test_stability_prob_matches_hand_formula(outcome, g):
    g = np.asarray(g)
    sc = SC.replace(**{"stability.outcome": outcome})
    pose = np.array([PARAMS["x0"], PARAMS["y0"], PARAMS["theta0"]])
    prob = stability_prob_fn(get_model("paper"), sc)
    p = prob({k: jnp.asarray(v) for k, v in PARAMS.items()}, jnp.asarray(g))
    assert float(p) == pytest.approx(np.exp(HAND_STABILITY[outcome](rel_pose_np(g, pose))), rel=1e-5)
    # the 180-degree grasp symmetry
    p2 = stability_prob_fn(get_model("paper"), sc)(PARAMS, jnp.asarray(g + [0, 0, 180.0]))
    assert float(p2) == pytest.approx(float(p), rel=1e-4)


@pytest.mark.parametrize("name,scenario", [("paper", "paper"), ("paper", "logistic-plateau"),
                                           ("paper", "tolerance"), ("unknown-size", "unknown-size")])
def test_stability_prob_matrix_matches_per_pair_model(name, scenario):
    """The planner's broadcast evaluation equals the per-particle, per-grasp NumPyro query."""
    model = get_model(name)
    sc = load_scenario(scenario)
    draws = prior_predictive(model, sc, jnp.zeros((1, 3)), jax.random.key(3), num_samples=64)
    params = {k: jnp.asarray(draws[k]) for k in latent_sites(model, sc)}
    grasps = jnp.asarray(np.random.default_rng(4).normal(0, [0.4, 0.4, 15.0], (2, 5, 3)), jnp.float32)
    got = stability_prob_matrix(model, sc, params, grasps)
    assert got.shape == (2, 5, 64)
    f = jax.vmap(jax.vmap(stability_prob_fn(model, sc), (0, None)), (None, 0))  # (G, N)
    want = f(params, grasps.reshape(-1, 3)).reshape(2, 5, 64)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-7)
    assert float(jnp.max(want)) > 1e-3  # the grasps reach the stable region of some particles


# --- predictive vs the simulator --------------------------------------------------------------

PRED_GRASPS = jnp.asarray([[0.0, 0.0, 0.0], [2.6, 0.0, 30.0], [10.0, 0.0, 0.0]])  # side, corner, miss


def test_predictive_matches_sim_sense():
    """At a fixed pose, Predictive's T and sim.sense are the same process (the tactile model
    *is* the sensor model).  n = 40000 draws each: touch rates have sd <= sqrt(.25/n) = 0.0025 and
    a difference of two rates <= 0.0035, so 0.015 is > 4 sd; reading means have sd <=
    sqrt(var / n) with var <= 0.012 (a 1% chance of a zero reading at d* ~ 1), difference of
    two means <= 0.0008, tolerance 0.004 (5 sd); sds within 0.004 likewise."""
    n = 40_000
    model = get_model("paper")
    true = jnp.asarray(SC.object.true_pose)
    post = {"x0": jnp.full(n, true[0]), "y0": jnp.full(n, true[1]), "theta0": jnp.full(n, true[2])}
    pred = posterior_predictive(model, SC, PRED_GRASPS, post, jax.random.key(1))
    keys = jax.random.split(jax.random.key(2), n)
    d_sim, t_sim = jax.vmap(lambda k: sense(k, SC.shape, SC.gripper_model, PRED_GRASPS, true,
                                            SC.sensor.noise_sd, SC.sensor.contact_error))(keys)
    assert pred["reading"].shape == d_sim.shape == (n, 3, 2)
    t_pred, r_pred = np.asarray(pred["touched"]), np.asarray(pred["reading"])
    t_sim, d_sim = np.asarray(t_sim), np.asarray(d_sim)
    np.testing.assert_allclose(t_pred.mean(0), t_sim.mean(0), atol=0.015)
    np.testing.assert_allclose(r_pred.mean(0), d_sim.mean(0), atol=0.004)
    # given a touch (side and corner grasps), the reading is d* + noise: sd = noise_sd, and the
    # sds of n ~ 39600 draws have se ~ 0.05 / sqrt(2n) = 1.8e-4 each: tolerance 0.0015
    for a in range(2):
        for f in range(2):
            rp, rs = r_pred[t_pred[:, a, f], a, f], d_sim[t_sim[:, a, f], a, f]
            assert abs(rp.std() - rs.std()) < 0.0015 and abs(rp.std() - SC.sensor.noise_sd) < 0.0015
            assert abs(rp.mean() - rs.mean()) < 0.0015  # se of the difference ~3.6e-4
    # the geometric miss: touch rate = contact_error, and a missed finger reads exactly 0
    assert abs(float(pred["touched"][:, 2].mean()) - SC.sensor.contact_error) < 0.003
    assert bool(jnp.all(jnp.where(pred["touched"], True, pred["reading"] == 0)))
    np.testing.assert_allclose(pred["d_star"][0, 2], 0.0)


def test_prior_predictive_shapes_and_spread():
    model = get_model("paper")
    obs = obs_for(2)
    out = prior_predictive(model, SC, obs, jax.random.key(0), 4000)
    assert out["distance"].shape == (4000, obs.capacity, 2) and out["x0"].shape == (4000,)
    assert out["touched"].dtype == bool
    # prior sd of theta0 is 6 (paper): sample sd within 5% (n = 4000, se ~1.1%)
    assert float(out["theta0"].std()) == pytest.approx(6.0, rel=0.05)
    # prior predictive of the first grasp: both fingers touch the long sides almost always
    assert float(out["touched"][:, 0].mean()) > 0.95
    with pytest.raises(ValueError, match="grasps"):
        prior_predictive(model, SC, jnp.zeros((2, 2)), jax.random.key(0), 3)


# --- the alternative-model recipe --------------------------------------------------------------

FINGER_BIAS = jnp.asarray([0.06, -0.04])


def biased_tactile_model(scenario, obj, obs):
    """P(T|G,O) with a known per-finger calibration offset: d ~ Normal(d* + bias_f, noise_sd)."""
    sd = scenario.sensor.noise_sd
    return touch_and_distance(scenario, obj, obs, lambda d_star: dist.Normal(d_star + FINGER_BIAS, sd))


def test_alternative_model_recipe():
    """One NumPyro function swapped in, registered, and the whole API works unchanged."""
    biased = dataclasses.replace(PAPER_MODEL, name="test-finger-bias", description="per-finger bias",
                                 tactile_model=biased_tactile_model)
    register(biased, replace=True)
    model = get_model("test-finger-bias")
    sc = SC.replace(model="test-finger-bias")
    sd = sc.sensor.noise_sd
    bias = np.asarray(FINGER_BIAS)
    # log_joint: scipy with the bias (the finger index is the column of DIST)
    eps = sc.sensor.contact_error
    lp = sum(stats.norm.logpdf(PARAMS[k], 0, s) for k, s in zip(POSE_SITES, sc.prior.sigma_init, strict=True))
    dstar = d_star_np(PARAMS)
    for a in range(4):
        for f in range(2):
            lp += stats.bernoulli.logpmf(TOUCH[a, f], 1 - eps if GEOM_TOUCH[a, f] else eps)
            if TOUCH[a, f]:
                lp += stats.norm.logpdf(DIST[a, f], dstar[a, f] + bias[f], sd)
    want = lp
    assert model_log_joint("test-finger-bias", PARAMS, obs_for(4), sc) == pytest.approx(want, rel=RTOL)
    # vmapped over particles, as every engine uses it
    lj = jax.jit(jax.vmap(log_joint_fn(model, sc), in_axes=(0, None)))
    batch = {k: jnp.full(5, v) for k, v in PARAMS.items()}
    np.testing.assert_allclose(lj(batch, obs_for(4)), want, rtol=RTOL)
    # Predictive: readings shifted by the bias (n = 20000, reading sd ~0.05 -> se 4e-4; tol 3e-3)
    n = 20_000
    true = jnp.asarray(sc.object.true_pose)
    post = {"x0": jnp.full(n, true[0]), "y0": jnp.full(n, true[1]), "theta0": jnp.full(n, true[2])}
    pred = posterior_predictive(model, sc, PRED_GRASPS[:1], post, jax.random.key(3))
    touched = np.asarray(pred["touched"][:, 0])
    resid = np.asarray(pred["distance"][:, 0]) - np.asarray(pred["d_star"][:, 0])
    shift = np.array([resid[touched[:, f], f].mean() for f in range(2)])
    np.testing.assert_allclose(shift, bias, atol=3e-3)


# --- the paper's narrative with the shipped numbers (Sec. IV-2, Fig. 4b) ------------------------


@pytest.fixture(scope="module")
def first_grasp_posterior():
    """Importance sample of the posterior after one simulated grasp at G = 0 (true pose
    (0, -0.3, -15)): 200k prior particles weighted by the tactile likelihood, fixed seeds."""
    model = get_model("paper")
    n = 200_000
    kp, ks = jax.random.split(jax.random.key(0))
    z = jax.random.normal(kp, (n, 3)) * jnp.asarray(SC.prior.sigma_init) + jnp.asarray(SC.prior.mean)
    params = {"x0": z[:, 0], "y0": z[:, 1], "theta0": z[:, 2]}
    g0 = jnp.zeros(3)
    d, t = sense(ks, SC.shape, SC.gripper_model, g0, jnp.asarray(SC.object.true_pose),
                 SC.sensor.noise_sd, SC.sensor.contact_error)
    obs = Observations.empty(SC.loop.max_attempts).append(g0, d, t)
    lj = log_joint_fn(model, SC)
    lw = jax.jit(jax.vmap(lambda p: lj(p, obs) - lj(p, obs.upto(0))))(params)
    w = np.asarray(jnp.exp(lw - logsumexp(lw)))
    p_stable = jax.jit(jax.vmap(stability_prob_fn(model, SC), in_axes=(0, None)))
    return params, w, functools.partial(p_stable, params)


def test_narrative_two_modes_after_first_grasp(first_grasp_posterior):
    params, w, _ = first_grasp_posterior
    th = np.asarray(params["theta0"])
    ess = 1 / np.sum(w**2)
    assert ess > 300  # enough for the tolerances below
    pos = w[th > 0].sum()
    # the two modes are mirror images (exact symmetry of the setup), so each holds 0.5 up to
    # Monte Carlo error sd = sqrt(0.25 / ESS) <= 0.03: tolerance 0.12 (4 sd)
    assert abs(pos - 0.5) < 0.12
    m_pos = np.sum(w * th * (th > 0)) / pos
    m_neg = np.sum(w * th * (th < 0)) / (1 - pos)
    # near +-15: one grasp pins |theta0| to ~1.5 deg (likelihood sd) and the N(0, 6) prior pulls
    # the modes ~1 deg towards 0, so +-3.5 deg covers ~2 sd of the reading's noise
    assert abs(m_pos - 15) < 3.5 and abs(m_neg + 15) < 3.5
    # theta0 = 0 (the prior mode) is ruled out
    assert w[np.abs(th) < 5].sum() < 0.01


def test_narrative_first_grasp_unstable_corrected_grasp_stable(first_grasp_posterior):
    params, w, p_stable = first_grasp_posterior
    th = np.asarray(params["theta0"])
    p0 = np.sum(w * np.asarray(p_stable(jnp.zeros(3))))
    assert p0 < 0.5  # the first, uncorrected grasp fails the paper's threshold
    aligned = np.asarray(p_stable(jnp.asarray([0.0, -0.3, -15.0])))
    one_mode = w * (th < 0) / np.sum(w * (th < 0))
    assert np.sum(one_mode * aligned) > 0.5  # ... a grasp on the correct mode passes it
    assert np.sum(w * aligned) < 0.5  # ... but not while the mirror mode is still alive
