"""SMC with the HMC kernel at loop capacity 2: the attempt plate is found by name, not by size.

Regression for ``FeynmanKac.slot_log_density`` (SMC's HMC density): it used to pick the attempt plate of each
observed site as the plate whose size equals the buffer capacity (``f.size == cap``).  With
``loop.max_attempts = 2`` the finger plate (size 2) matched too, and was taken as the attempt
axis, so the HMC kernel's tempered "prior" (prior x attempts before ``t``) summed finger 0 of
*every* attempt -- the new one included -- instead of both fingers of the earlier attempts.  The
random-walk kernel never uses that trace, so only ``kernel="hmc"`` tempered a wrong target.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro import handlers

from probgrasp.inference.belief import belief_summary
from probgrasp.inference.grid import grid_posterior
from probgrasp.inference.smc import SMCEngine
from probgrasp.inference.studies.comparison import offline_sequence
from probgrasp.models import get_model, load_scenario
from probgrasp.models.grasp_model import joint_model, log_joint_fn

SITES = ("x0", "y0", "theta0")
N_PARTICLES = 1000
N_REP = 8


@pytest.fixture(scope="module")
def case():
    # The precise sensor (noise 0.01): each finger reading pins the pose sharply, so trading
    # finger 1 of attempt 1 for a second copy of finger 0 of attempt 2 moves the posterior by
    # many Monte Carlo errors (at noise 0.05 the same bug moves theta0's sd by only ~8%).
    sc = load_scenario("precise-sensor").replace(**{"loop.max_attempts": 2})
    model = get_model(sc.model)
    obs = offline_sequence(sc, jax.random.key(3))  # the two default offline grasps
    assert obs.capacity == 2 and int(obs.count) == 2
    return sc, model, obs


def test_capacity_two_has_a_second_plate_of_size_two(case):
    """The trap is real: a tactile site sits in the attempt plate and a finger plate, both size 2."""
    sc, model, obs = case
    tr = handlers.trace(handlers.seed(joint_model, 0)).get_trace(model, sc, obs)
    sizes = {f.name: f.size for site in tr.values() if site["type"] == "sample" and site["is_observed"]
             for f in site["cond_indep_stack"]}
    assert sizes.get("attempt") == 2 and sizes.get("finger") == 2, sizes


def test_slot_log_density_splits_by_attempt(case):
    """Exact identity (no Monte Carlo): prior = log_joint(O, upto(0)), slot t = the increment
    log_joint(O, upto(t + 1)) - log_joint(O, upto(t)).  With the plate taken by size, slot 0 held
    finger 0 of both attempts and slot 1 finger 1 of both (measured: the slots off by 0.14, 7.3
    and 1806 nats at the three poses below, the true pose first)."""
    sc, model, obs = case
    eng = SMCEngine(model, sc, kernel="hmc", n_particles=8)
    log_joint = log_joint_fn(model, sc)
    for pose in ((0.0, -0.3, -15.0), (0.05, -0.25, 10.0), (-0.1, -0.32, -14.0)):
        params = {s: jnp.asarray(v, jnp.float32) for s, v in zip(SITES, pose, strict=True)}
        prior, ll = eng.fk.slot_log_density(params, obs)
        lj = [float(log_joint(params, obs.upto(t))) for t in range(3)]
        # float32 sums of a handful of terms (up to ~3e3 nats at the far pose): round-off is
        # ~1e-7 relative per term (measured <= 3e-5 nats), so 1e-3 nats + 1e-5 relative
        assert abs(float(prior) - lj[0]) < 1e-3, pose
        np.testing.assert_allclose(np.asarray(ll), np.diff(lj), rtol=1e-5, atol=1e-3, err_msg=str(pose))


def _run(eng, obs, n_rep):
    """``n_rep`` independent sequential runs over attempts 1 and 2; summaries per attempt."""
    out = {1: [], 2: []}
    for r in range(n_rep):
        key = jax.random.key(100 + r)
        st = eng.init(key)
        for t in (1, 2):
            st, _ = eng.update(jax.random.fold_in(key, t), st, obs.upto(t))
            s = belief_summary(eng.belief(st))
            out[t].append([float(s["mean"][q]) for q in SITES] + [float(s["sd"][q]) for q in SITES]
                          + [float(s["mass_theta0_positive"]), float(s["log_evidence"])])
    return {t: np.asarray(v) for t, v in out.items()}


@pytest.mark.slow  # 43-54 s measured on 2 busy cores (one HMC-SMC compile, 8 x 2 updates, 2 grids)
def test_smc_hmc_at_capacity_two_matches_grid(case):
    sc, model, obs = case
    eng = SMCEngine(model, sc, kernel="hmc", n_particles=N_PARTICLES)
    runs = _run(eng, obs, N_REP)
    grids = {t: grid_posterior(model, sc, obs.upto(t)) for t in (1, 2)}

    # Tolerances from the Monte Carlo spread measured over 8 replicates (N = 1000, seeds
    # 100..107, on the fixed code); "se" is the per-replicate sd / sqrt(8).
    # After attempt 1 (t = 1) the split has no earlier attempt, so the bug could not act there:
    # this checks the setup.  theta0 is bimodal (+-15) and the mode masses freeze early in the
    # tempering (per-replicate sd 0.05, se 0.017): mass within 0.08 (~5 se); the theta0 mean
    # moves with the mass times the mode separation (0.08 x 30 = 2.4).
    a, gp = runs[1], grids[1]
    assert abs(a[:, 6].mean() - gp.mass_theta0_positive) < 0.08
    assert abs(a[:, 2].mean() - gp.mean["theta0"]) < 2.4
    assert abs(a[:, 5].mean() / gp.sd["theta0"] - 1) < 0.05  # per-replicate sd 0.013
    # log-evidence per replicate sd 0.14 -> se 0.05; 0.3 nats
    assert abs(a[:, 7].mean() - gp.log_evidence) < 0.3

    # After attempt 2 the HMC moves target prior x attempt 1 x attempt 2^l.
    # Measured on the fixed code: theta0 mean -0.02 sd (per-replicate sd 0.02), theta0 sd ratio
    # +0.002 (sd 0.02), log Z -0.12 (sd 0.17, se 0.06; SMC's log Z is biased low by ~var/2),
    # x0/y0 means within 0.05 sd (per-replicate sd 0.11, se 0.04), x0/y0 sds -5% (sd 0.07).
    # With the plate taken by size: theta0 mean +0.43 sd, theta0 sd +48%, log Z -0.81.
    a, gp = runs[2], grids[2]
    assert gp.mass_theta0_positive < 1e-6 and np.all(a[:, 6] < 0.01)  # the second grasp picks the mode
    for i, s in enumerate(SITES):
        tol_mean, tol_sd = (0.1, 0.1) if s == "theta0" else (0.2, 0.15)  # theta0: ~5 se; x0/y0: ~4 se
        assert abs(a[:, i].mean() - gp.mean[s]) < tol_mean * gp.sd[s], s
        assert abs(a[:, 3 + i].mean() / gp.sd[s] - 1) < tol_sd, s
    assert abs(a[:, 7].mean() - gp.log_evidence) < 0.4  # ~5 se of the fixed code; the bug: -0.81
