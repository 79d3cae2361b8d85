"""The closed loop (Fig. 2 / Alg. 1): the paper's narrative over many seeds, bookkeeping."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from probgrasp import sim
from probgrasp.inference.engines import make_engine
from probgrasp.inference.loop import find_stable_grasp, narrative_stats, run_episodes
from probgrasp.inference.planner import expected_stability
from probgrasp.models import Scenario, get_model

# Test-sized filter and planner (the paper's N = 2000 / 500 are measured in benchmarks and in
# the slow test below): 500 / 200 keep the compiled episode cheap on two CPU cores.
SC = Scenario().replace(**{"filter.n_particles": 500, "planner.n_particles": 200})
MODEL = get_model("paper")
A = SC.loop.max_attempts
N_PAPER, N_MIRROR = 200, 56
MIRROR = (0.0, 0.3, 15.0)  # the paper's pose reflected through the nominal frame


@pytest.fixture(scope="module")
def engine():
    return make_engine("pf-paper", MODEL, SC)


@pytest.fixture(scope="module")
def batch(engine):
    keys = jax.random.split(jax.random.key(2026), N_PAPER + N_MIRROR)
    poses = np.array([SC.object.true_pose] * N_PAPER + [MIRROR] * N_MIRROR, np.float32)
    ep = run_episodes(keys, engine, MODEL, SC, poses, keep_beliefs=True)
    return ep, poses, keys


def _take(ep, sl):
    return jax.tree.map(lambda a: np.asarray(a)[sl], ep)


def test_paper_narrative_over_seeds(batch):
    ep = batch[0]._replace(beliefs=None)
    paper = narrative_stats(_take(ep, slice(0, N_PAPER)))
    mirror = narrative_stats(_take(ep, slice(N_PAPER, None)))
    print("paper pose", paper, "\nmirrored pose", mirror)
    # Measured at this configuration (200 seeds): first attempt unstable 1.00, 2-3 attempts
    # ~0.9, stopped on P(S) > 0.5 ~1.0, truly stable ~0.95.  Binomial sd at 200 seeds is
    # <= 0.035, so the bounds sit 3-4 sd below the measured values, and the paper's claim
    # ("usually two or three grasps") is what is asserted.
    assert paper["share_first_unstable"] > 0.95
    assert paper["share_2_or_3"] > 0.75
    assert paper["share_1"] < 0.05
    assert paper["share_believed_stable"] > 0.9
    assert paper["share_truly_stable"] > 0.85
    # the mirrored pose is the same problem reflected: same narrative (56 seeds: sd <= 0.07)
    assert mirror["share_2_or_3"] > 0.6 and mirror["share_truly_stable"] > 0.7


def test_episode_bookkeeping(batch, engine):
    ep, poses, _ = batch
    ep = ep._replace(beliefs=None)
    ep = jax.tree.map(np.asarray, ep)
    made = ep.made
    n = ep.n_attempts
    # made is a prefix of the attempt slots, counted by n_attempts and the history
    assert np.all(made == (np.arange(A)[None] < n[:, None]))
    np.testing.assert_array_equal(ep.obs.mask, made)
    last = np.maximum(n - 1, 0)
    rows = np.arange(n.size)
    thr = SC.stability.threshold
    np.testing.assert_array_equal(ep.believed_stable, ep.p_stable[rows, last] > thr)
    # the loop stops at the first P(S) > threshold, else runs to the cap
    for i in range(n.size):
        assert np.all(ep.p_stable[i, : n[i] - 1] <= thr)
        assert ep.believed_stable[i] or n[i] == A
    # NaN only where the contract says "not recorded" (engine.records), never a numerical failure
    recorded = ep.info._replace(**{f: None for f in ep.info._fields
                                   if f != "extra" and f not in engine.records})
    # p_next is the decision stop's input: NaN ("not computed") under the threshold rule
    assert np.all(np.isnan(ep.p_next[made]))
    for leaf in jax.tree.leaves(ep._replace(info=recorded, p_next=None)):
        assert not np.any(np.isnan(np.asarray(leaf, np.float64)[made] if np.shape(leaf)[:2] == made.shape
                                   else np.asarray(leaf, np.float64)))
    # paper mode can lose the true theta0 mode to repeated weighing; the next reading then
    # collapses the weights (reported, recovered by tempering).  Measured: ~2 % of attempts.
    assert np.mean(ep.info.unexplained[made]) < 0.1
    # degeneracy (ESS before resampling or distinct ancestors below the threshold) is part of
    # the reported flag: collapsed is at least the unexplained readings
    assert np.all(ep.collapsed[made] >= ep.info.unexplained[made])


def test_recorded_truth_and_readings_match_the_simulator(batch):
    ep, poses, _ = batch
    ep = jax.tree.map(np.asarray, ep._replace(beliefs=None))
    made = ep.made
    pose = jnp.asarray(poses)[:, None, :]
    # the lift is drawn from the declared (tolerance) outcome: it agrees with the tolerance region
    # except for slips, each with probability `slip` (bound: 4 binomial se above the expected count)
    inside = np.asarray(sim.inside_tolerance(sim.relative_pose(jnp.asarray(ep.grasp), pose),
                                             SC.stability.widths))[made]
    slips, n, eps = np.sum(inside != ep.true_outcome[made]), inside.size, SC.stability.slip
    assert SC.stability.outcome == "tolerance" and inside.any() and (~inside).any()
    assert slips <= n * eps + 4 * np.sqrt(n * eps * (1 - eps)) + 1
    c = sim.contact(SC.shape, SC.gripper_model, jnp.asarray(ep.grasp), pose)
    both = made[..., None] & ep.touched & np.asarray(c.touched)
    err = np.abs(ep.distance - np.asarray(c.distance))[both]
    # readings are d* + N(0, 0.05^2): 5 sd over ~1500 readings is a 1e-3 false-alarm chance
    assert err.max() < 5 * SC.sensor.noise_sd
    # the final belief mean sits near the true pose in y and theta (x0 is unobservable)
    ok = ep.truly_stable
    assert np.median(np.abs(ep.final_pose_error[ok, 1])) < 0.05
    assert np.median(np.abs(ep.final_pose_error[ok, 2])) < 2.0


def test_episode_records_beliefs(batch):
    ep_all, _, _ = batch
    ep = jax.tree.map(lambda a: a[0], ep_all._replace(beliefs=None))
    bb = ep_all.beliefs
    b = bb._replace(particles={k: v[0] for k, v in bb.particles.items()}, log_weights=bb.log_weights[0],
                    log_evidence=bb.log_evidence[0], collapsed=bb.collapsed[0])
    assert b.log_weights.shape == (A + 1, 1, SC.filter.n_particles)
    n = int(ep.n_attempts)
    for t in range(n):
        # p_stable of attempt t is eq. 4 at its grasp under the belief after its update
        parts = {k: v[t + 1, 0] for k, v in b.particles.items()}
        p = expected_stability(MODEL, SC, parts, b.log_weights[t + 1, 0], ep.grasp[t])
        assert abs(float(p) - float(ep.p_stable[t])) < 1e-5
    # initial belief = the prior: mean 0, sd sigma_init (MC error of 500 draws: ~5 %)
    th0 = np.asarray(b.particles["theta0"][0, 0])
    assert abs(th0.mean()) < 1.0 and abs(th0.std() / SC.prior.sigma_init[2] - 1) < 0.15
    # Fig. 4b: after the first grasp two theta0 modes near +-15
    th1 = np.asarray(b.particles["theta0"][1, 0])
    assert np.mean((np.abs(th1) > 8) & (np.abs(th1) < 22)) > 0.9
    assert ep.plans.candidates.shape == (A, SC.planner.n_particles, 3)


class _EagerWrapper:
    """The same filter presented as a non-jittable engine: drives the eager loop."""

    jittable = False
    name = "pf-paper-eager"

    def __init__(self, inner):
        self.inner = inner
        self._update = jax.jit(inner.update)
        # the rest of the contract is the wrapped engine's (checked where the loop meets it)
        self.kind, self.has_evidence = inner.kind, inner.has_evidence
        self.records, self.extra_dims = inner.records, inner.extra_dims

    def init(self, key):
        return self.inner.init(key)

    def update(self, key, state, obs):
        return self._update(key, state, obs)

    def belief(self, state):
        return self.inner.belief(state)


@pytest.mark.slow  # four more compilations (~2-3 min on a loaded 2-core machine)
def test_single_episode_scan_and_eager_paths(engine, batch):
    """find_stable_grasp (scan, and eager for non-jittable engines) runs the batched step."""
    ep_batch, poses, keys = batch
    scan = find_stable_grasp(keys[0], engine, MODEL, SC)
    assert scan.beliefs.log_weights.shape == (A + 1, 1, SC.filter.n_particles)
    eager = find_stable_grasp(keys[0], _EagerWrapper(engine), MODEL, SC, keep_beliefs=False)
    # same key, same initial belief, same planner: the first grasp agrees to float32 noise
    for ep in (scan, eager):
        np.testing.assert_allclose(ep.grasp[0], ep_batch.grasp[0, 0], atol=1e-3)
        np.testing.assert_allclose(ep.distance[0], ep_batch.distance[0, 0], atol=1e-3)
    assert eager.beliefs is None
    # the one-vmap batch (the accelerator default) runs the same episodes as lax.map
    vm = run_episodes(keys[:2], engine, MODEL, SC, poses[:2], batch_size=None)
    np.testing.assert_allclose(vm.grasp[:, 0], ep_batch.grasp[:2, 0], atol=1e-3)
    np.testing.assert_allclose(vm.distance[:, 0], ep_batch.distance[:2, 0], atol=1e-3)
    # one device, no shard_map (the batch above ran on every host device, padded to a multiple)
    assert len(jax.local_devices()) == 2  # tests/conftest.py
    one = run_episodes(keys[:3], engine, MODEL, SC, poses[:3], devices=1, keep_beliefs=True)
    ref = _take(ep_batch._replace(beliefs=None), slice(0, 3))
    for a, b in zip(jax.tree.leaves(one._replace(beliefs=None)), jax.tree.leaves(ref), strict=True):
        np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), atol=1e-5)
    np.testing.assert_allclose(one.beliefs.particles["theta0"], ep_batch.beliefs.particles["theta0"][:3],
                               atol=1e-4)
    with pytest.raises(ValueError, match="devices"):
        run_episodes(keys[:2], engine, MODEL, SC, devices=3)
    n = int(eager.n_attempts)
    assert np.all(np.asarray(eager.made) == (np.arange(A) < n))
    assert bool(eager.believed_stable) == bool(eager.p_stable[n - 1] > SC.stability.threshold)


def test_boundary_errors(engine):
    with pytest.raises(ValueError, match="true_pose"):
        find_stable_grasp(jax.random.key(0), engine, MODEL, SC, true_pose=(0.0, 1.0))
    with pytest.raises(ValueError, match="engine"):
        run_episodes(jax.random.split(jax.random.key(0), 2), _EagerWrapper(engine), MODEL, SC)
    with pytest.raises(ValueError, match="true_poses"):
        run_episodes(jax.random.split(jax.random.key(0), 2), engine, MODEL, SC, np.zeros((3, 3)))


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["paper", "bayes"])
def test_narrative_at_paper_size(mode):
    """The paper's N = 2000 filter and 500 planner particles, 200 seeds, both modes."""
    sc = Scenario()
    eng = make_engine(f"pf-{mode}", MODEL, sc)
    ep = run_episodes(jax.random.split(jax.random.key(99), 200), eng, MODEL, sc)
    s = narrative_stats(ep)
    print(mode, s)
    assert s["share_first_unstable"] > 0.95
    assert s["share_2_or_3"] > 0.7
    assert s["share_truly_stable"] > 0.85
