"""The declared outcome model: one meaning of "stable" for the model, the simulator and the studies."""

import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from probgrasp import sim
from probgrasp.models import get_model, load_scenario, stability_prob_fn
from probgrasp.models.scenario import builtin_scenarios
from probgrasp.sim.kinds import OUTCOMES
from probgrasp.sim.outcome import lift_outcome, stable_prob

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = [p for d in ("models", "inference", "sim", "reports", "probgrasp")
           for p in (ROOT / d).rglob("*.py")]


@pytest.mark.parametrize("outcome", OUTCOMES)
def test_the_simulated_lift_holds_with_the_declared_probability(outcome):
    """Lifts drawn at fixed poses hold as often as ``P(S|G,O)`` says (4 binomial se)."""
    spec = load_scenario("paper").replace(**{"stability.outcome": outcome}).stability
    rng = np.random.default_rng(0)
    grasp = jnp.asarray(rng.normal(0, [0.5, 0.15, 6.0], (8, 3)), jnp.float32)  # straddles the edge
    pose = jnp.zeros(3)
    p = np.asarray(stable_prob(spec, grasp, pose))
    draws = np.asarray(jax.vmap(lambda k: lift_outcome(k, spec, grasp, pose))(
        jax.random.split(jax.random.key(1), 4000)))
    se = np.sqrt(p * (1 - p) / 4000) + 1e-3
    np.testing.assert_array_less(np.abs(draws.mean(0) - p), 4 * se)


def test_the_model_and_the_simulator_state_the_same_probability():
    """The NumPyro stability site of every model is the simulator's declared probability."""
    for name in ("paper", "tolerance", "logistic-plateau", "unknown-size"):
        sc = load_scenario(name)
        model = get_model(sc.model)
        pose = {"x0": jnp.asarray(0.1), "y0": jnp.asarray(-0.05), "theta0": jnp.asarray(3.0)}
        if sc.model == "unknown-size":
            pose |= {"length": jnp.asarray(sc.object.length), "width": jnp.asarray(sc.object.width)}
        for g in ([0.0, 0.0, 0.0], [0.3, -0.1, -6.0], [0.0, 0.3, 20.0]):
            want = stable_prob(sc.stability, jnp.asarray(g), jnp.asarray([0.1, -0.05, 3.0]))
            got = stability_prob_fn(model, sc)(pose, jnp.asarray(g))
            assert float(got) == pytest.approx(float(want), rel=1e-5, abs=1e-6), (name, g)


@pytest.mark.parametrize("name", sorted(builtin_scenarios()))
def test_inside_the_tolerance_region_both_fingers_touch(name):
    """The simulator's truth no longer tests contact separately: inside the tolerance region a
    grasp of every shipped scenario touches with both fingers and starts outside the object."""
    sc = load_scenario(name)
    rng = np.random.default_rng(2)
    pose = jnp.asarray(rng.normal(sc.prior.mean, sc.prior.sigma_init, (2000, 3)), jnp.float32)
    half = np.sqrt(2 * np.log(2)) * np.asarray(sc.stability.widths)
    rel = rng.uniform(-1, 1, (2000, 3)) * half / np.sqrt(3)  # inside the ellipsoid
    grasp = sim.compose(pose, jnp.asarray(rel, jnp.float32))
    assert np.all(np.asarray(sim.inside_tolerance(sim.relative_pose(grasp, pose), sc.stability.widths)))
    c = sim.contact(sc.shape, sc.gripper_model, grasp, pose)
    assert np.all(np.asarray(c.touched)) and np.all(np.asarray(c.valid))


# --- one definition: a test that finds every place ---------------------------------------------

ALLOWED = {
    # the outcome model's formulas and its inputs
    r"\bstable_log_prob\(": {"sim/outcome.py", "models/grasp_model.py"},
    r"\blift_outcome\(": {"sim/outcome.py", "inference/loop.py"},
    r"\binside_tolerance\(": {"sim/outcome.py"},
    r"\bHALF_MAXIMUM_Q2\b": {"sim/outcome.py"},
    r"stability\.widths|\.widths\b": {"sim/outcome.py", "models/scenario.py", "reports/tables.py",
                                         "reports/figures/likelihoods.py"},  # shown, plot span
    r"stability\.slip|\.slip\b": {"sim/outcome.py", "reports/tables.py"},  # shown in the scenario facts
    r"stability\.softness|\.softness\b": {"sim/outcome.py"},
    # the simulated truth of a lift
    r"\bsimulated_lift\(": {"inference/loop.py", "probgrasp/compare.py"},
}


@pytest.mark.parametrize("pattern", sorted(ALLOWED))
def test_no_second_definition_of_stable(pattern):
    found = {str(p.relative_to(ROOT)) for p in PACKAGE if re.search(pattern, p.read_text())}
    assert found <= ALLOWED[pattern], f"{pattern} outside its owner: {sorted(found - ALLOWED[pattern])}"
    assert found, f"{pattern}: the owner moved; update the test"
