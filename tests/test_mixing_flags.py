"""The mixing check: an update whose moves left a few families of copies says so
(``converged = False``), and one whose particles are independent draws does not."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_grid import paper_first_grasp

from probgrasp.inference.smc import SMCEngine
from probgrasp.inference.steps.mixing import init_lineage, lineage_ess, mixing_check, mixing_threshold
from probgrasp.models import Scenario, get_model, load_scenario
from probgrasp.reports.datatree import belief_to_datatree
from probgrasp.reports.diagnostics import diagnose

N = 2000
ESS = jax.jit(lineage_ess, static_argnums=3)
CHECK = jax.jit(mixing_check, static_argnums=4)  # jitted: one executable instead of one per op


def _draws(seed, n=N, d=3):
    return jnp.asarray(np.random.default_rng(seed).standard_normal((n, d)), jnp.float32)


def test_independent_draws_in_families_count_as_independent():
    # families of 4 (a resampling's genealogy) holding independent values: ESS about N; the
    # estimate from 500 families has relative sd ~ sqrt(2 / 500) = 6 %, so 25 % is > 4 sd
    w = jnp.full((N,), 1.0 / N)
    families = jnp.repeat(jnp.arange(N // 4, dtype=jnp.int32), 4)
    ess = np.asarray(ESS(_draws(0), w, families, N))
    assert np.all(np.abs(ess / N - 1) < 0.25), ess


def test_copies_count_as_their_families():
    # 100 families of 20 exact copies each: 100 effective draws (up to the same 25 %)
    w = jnp.full((N,), 1.0 / N)
    families = jnp.repeat(jnp.arange(100, dtype=jnp.int32), 20)
    x = _draws(1, 100)[families]
    ess = np.asarray(ESS(x, w, families, N))
    assert np.all(np.abs(ess / 100 - 1) < 0.25), ess
    lineage, _, lost = CHECK(init_lineage(N), families, x, w, N)
    assert bool(lost) and bool(lineage.lost)  # 100 < 5 % of 2000


def test_one_family_is_lost_and_families_carry_over_a_failed_update():
    w = jnp.full((N,), 1.0 / N)
    one = jnp.zeros((N,), jnp.int32)
    assert np.all(np.asarray(ESS(_draws(2), w, one, N)) == 1.0)
    # the update after a failed one is checked against the last healthy population: an
    # identity genealogy cannot make a single family independent again
    lineage, _, _ = CHECK(init_lineage(N), one, _draws(3), w, N)
    _, ess, lost = CHECK(lineage, jnp.arange(N, dtype=jnp.int32), _draws(4), w, N)
    assert bool(lost) and float(ess) == 1.0
    # ... while after a healthy update the families start again from every particle
    healthy, _, ok_lost = CHECK(init_lineage(N), jnp.arange(N, dtype=jnp.int32), _draws(5), w, N)
    assert not bool(ok_lost) and not bool(healthy.lost)


def test_smc_is_flagged_on_a_precise_sensor():
    """Noise 0.002 (five times the precise-sensor scenario's precision): the tempering leaves
    the descendants of a few dozen prior draws that the random-walk moves cannot spread out
    (measured family ESS 8-27 on held-out recordings, mode mass off by up to 0.36); SMC must
    say so instead of returning that belief as converged."""
    sc = load_scenario("precise-sensor").replace(**{"sensor.noise_sd": 0.002})
    eng = SMCEngine(get_model("paper"), sc)
    obs = paper_first_grasp(sc)
    for seed in (0, 1):
        st, info = eng.update(jax.random.key(seed), eng.init(jax.random.key(10 + seed)), obs)
        assert not bool(info.converged), seed
        assert float(info.extra["mixing_ess"]) < mixing_threshold(N), seed
        assert bool(st.carry[1].lost)
    # ... and the report's headline gives that reason, not a generic one
    dt = belief_to_datatree(eng.belief(st), engine=eng, info=info, scenario=sc, obs=obs, attempt=1, seed=1)
    said = [f.message for f in diagnose(dt).flags if f.code == "converged"]
    assert said and "did not mix" in said[0], said


@pytest.mark.slow
def test_smc_is_not_flagged_at_the_paper_noise():
    """The paper's noise (0.05): the same check passes (measured family ESS 550-1100)."""
    sc = Scenario()
    eng = SMCEngine(get_model("paper"), sc)
    obs = paper_first_grasp(sc)
    for seed in range(4):
        _, info = eng.update(jax.random.key(seed), eng.init(jax.random.key(10 + seed)), obs)
        assert bool(info.converged), seed
        assert float(info.extra["mixing_ess"]) > 2 * mixing_threshold(N), seed
