"""Planners that also learn (inference/planning.py): info-gain, lookahead, the decision stop.

Beliefs are constructed: the paper's ambiguity after its first grasp is two theta0 modes at
+-15 with x0, y0 near 0.  Fixed seeds; tolerances are stated where Monte Carlo enters.
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from probgrasp.cli import main
from probgrasp.inference import planning
from probgrasp.inference.planner import expected_stability
from probgrasp.models import Scenario, ScenarioError, load_scenario
from probgrasp.models.registry import get_model
from probgrasp.models.scenario import PLANNER_KINDS

SC = load_scenario("paper")  # the paper's graded soft score: the planners' trade-offs are visible
MODEL = get_model("paper")


def bimodal(n=1000, seed=0):
    k1, k2, k3, k4 = jax.random.split(jax.random.PRNGKey(seed), 4)
    sign = jnp.where(jax.random.uniform(k1, (n,)) < 0.5, -1.0, 1.0)
    parts = {"x0": 0.05 * jax.random.normal(k2, (n,)), "y0": 0.02 * jax.random.normal(k3, (n,)),
             "theta0": 15.0 * sign + jax.random.normal(k4, (n,))}
    return parts, jnp.zeros(n)


@pytest.mark.parametrize("kind", PLANNER_KINDS)
def test_each_planner_returns_a_valid_grasp_under_jit(kind):
    sc = SC.replace(**{"planner.kind": kind, "planner.n_particles": 100})
    parts, lw = bimodal(400)
    res = jax.jit(lambda k, p, w: planning.plan_grasp(k, MODEL, sc, p, w))(jax.random.PRNGKey(1), parts, lw)
    g = np.asarray(res.grasp)
    assert g.shape == (3,) and np.all(np.isfinite(g))
    assert 0.0 <= float(res.p_stable) <= 1.0
    # the grasp stays in the planner's search region: within 5 sd of the G1 proposal
    centre, sd = planning.search_box(sc, parts, lw)
    assert np.all(np.abs(g - np.asarray(centre)) <= 5 * np.asarray(sd))


def test_info_gain_prefers_the_grasp_that_separates_the_modes():
    # theta = 0 sits between the +-15 modes: both give the same d1 + d2, the touch cannot tell
    # them apart; theta = 40 meets them at 25 and 55 degrees, which read differently.  The
    # uninformative grasp is the *more* stable one, so a P(S)-only planner would pick it.
    sc = SC.replace(**{"planner.n_touches": 32, "planner.info_weight": 1.0})
    parts, lw = bimodal()
    cands = jnp.asarray([[0.0, 0.0, 0.0], [0.0, 0.0, 40.0]])
    eig = np.asarray(planning.expected_information_gain(jax.random.PRNGKey(2), MODEL, sc, parts, lw, cands))
    p = np.asarray(expected_stability(MODEL, sc, parts, lw, cands))
    assert p[0] > p[1]
    # the sign of theta0 is one bit, log 2 = 0.69 nats; 32 touches x 1000 particles estimate
    # each EIG to ~0.1, so a gap of 0.35 fails only if the informative grasp learns < half a bit
    assert eig[1] > eig[0] + 0.35, eig
    score = p + sc.planner.info_weight * eig
    assert np.argmax(score) == 1


def test_lookahead_value_is_at_least_the_myopic_stability():
    sc = SC.replace(**{"planner.n_touches": 16})
    parts, lw = bimodal()
    # on one mode (a gamble that resolves the modes), between them (uninformative), far off
    cands = jnp.asarray([[0.0, 0.0, 15.0], [0.0, 0.0, 0.0], [0.0, 0.0, 40.0]])
    value, myopic, after = map(np.asarray, planning.lookahead_value(
        jax.random.PRNGKey(3), MODEL, sc, parts, lw, cands))
    assert np.all(value >= myopic - 1e-6)
    # martingale: the expected best P(S) after any touch is >= the best P(S) now (up to Monte
    # Carlo error of 16 touches x 1000 particles, ~0.03)
    assert np.all(after >= myopic.max() - 0.05), (after, myopic)
    # the gamble is both likely stable (~0.43) and informative: it wins
    assert np.argmax(value) == 0
    assert value[0] > value[1] + 0.2


def test_decision_stop_is_monotone_in_its_costs():
    parts, lw = bimodal(600)
    key = jax.random.PRNGKey(4)
    # step 0.005: finer than the 0.0125 by which cost_fail = 3 moves the stop below, whatever
    # the Monte Carlo p_next of this key
    ps = np.linspace(0.05, 0.95, 181)

    def stops(**costs):
        sc = SC.replace(**{"stability.stop": "decision", **{f"stability.{k}": v for k, v in costs.items()}})
        g = jnp.asarray([0.0, 0.0, 15.0])
        f = jax.jit(jax.vmap(lambda p: planning.stop_rule(key, MODEL, sc, parts, lw, p, g)[0]))
        return np.asarray(f(jnp.asarray(ps, jnp.float32)))

    base = stops()
    assert np.all(np.diff(base.astype(int)) >= 0)  # monotone in P(S): once it stops, it stays
    cheap, dear = stops(cost_attempt=0.0), stops(cost_attempt=0.5)
    assert np.all(cheap <= base) and np.all(base <= dear) and dear.sum() > cheap.sum()
    risky = stops(cost_fail=3.0)
    assert np.all(risky <= base) and risky.sum() < base.sum()
    # reward = cost_fail: lifting needs EV > 0, i.e. P(S) > 0.5, as the paper's threshold
    assert not np.any(dear[ps <= 0.5])


def test_scenario_fields_are_validated_and_old_files_load_defaults():
    with pytest.raises(ScenarioError, match=r"^planner\.kind: must be one of paper, info-gain, lookahead"):
        SC.replace(**{"planner.kind": "greedy"})
    with pytest.raises(ScenarioError, match=r"^stability\.stop: must be one of threshold, decision"):
        SC.replace(**{"stability.stop": "never"})
    with pytest.raises(ScenarioError, match=r"^stability\.cost_attempt: must be >= 0"):
        SC.replace(**{"stability.cost_attempt": -0.1})
    with pytest.raises(ScenarioError, match=r"^planner\.n_touches: must be an integer >= 1"):
        SC.replace(**{"planner.n_touches": 0})
    new = ("kind", "n_candidates", "n_touches", "belief_particles", "info_weight", "stop", "reward",
           "cost_fail", "cost_attempt")
    old = "\n".join(ln for ln in SC.to_toml().splitlines() if ln.split(" = ")[0] not in new)
    loaded = Scenario.from_toml(old)
    assert loaded == SC and loaded.planner.kind == "paper" and loaded.stability.stop == "threshold"


@pytest.mark.slow
@pytest.mark.parametrize("planner", ["info-gain", "lookahead"])
def test_demo_with_a_planner_end_to_end(tmp_path, planner):
    out = tmp_path / "run"
    rc = main(["demo", "--planner", planner, "--out", str(out), "--particles", "300", "--seed", "1"])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["planner"] == planner and summary["stop_rule"] == "threshold"
    assert summary["n_attempts"] >= 1
    assert planner in (out / "report.html").read_text()


def test_demo_rejects_an_unknown_planner(tmp_path, capsys):
    rc = main(["demo", "--planner", "greedy", "--out", str(tmp_path / "run")])
    assert rc != 0
    err = capsys.readouterr().err
    assert "--planner" in err and "greedy" in err


def test_a_session_plans_and_stops_with_the_scenarios_planner():
    from probgrasp import sim
    from probgrasp.session import GraspSession

    sc = SC.replace(**{"planner.kind": "lookahead", "stability.stop": "decision",
                       "filter.n_particles": 500, "planner.n_particles": 200})
    s = GraspSession(sc, "pf-paper", seed=2)
    reasons = []
    for t in range(sc.loop.max_attempts):
        p = s.plan()
        if p["stop"]:
            break
        d, touched = sim.sense(jax.random.PRNGKey(100 + t), sc.shape, sc.gripper_model,
                               jnp.asarray(p["grasp"], jnp.float32), jnp.asarray(sc.object.true_pose),
                               sc.sensor.noise_sd, sc.sensor.contact_error)
        s.observe(float(d[0]), float(d[1]), touched1=bool(touched[0]), touched2=bool(touched[1]))
        reasons.append(s.status()["reason"])
    # the decision stop fires only on a grasp it believes stable (P(S) > cost_fail / (reward +
    # cost_fail) = 0.5), or the cap is reached
    last = s.history[-1]
    assert reasons[-1] in ("believed-stable", "attempt-cap")
    if reasons[-1] == "believed-stable":
        assert last["p_stable"] > 0.5
    assert all(r is None for r in reasons[:-1])
