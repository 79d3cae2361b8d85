"""The benchmark's baselines compute the same numbers as the package (else a ratio means nothing).

* ``benchmarks.numpy_baseline`` against ``sim.contact`` and the NumPyro model's log-density;
* the ``particles`` (N. Chopin) tempering-SMC worker against a dense-grid posterior (slow: it
  builds its own virtual environment from PyPI);
* ``probgrasp.jaxconfig`` (device count and persistent cache), in a subprocess because the
  device count only applies before JAX is imported.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import numpy_baseline as nb
from probgrasp.models import Observations, Scenario, get_model, log_joint_fn
from probgrasp.sim import contact

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def scenario():
    return Scenario()


@pytest.fixture(scope="module")
def params(scenario):
    return nb.params_from_scenario(scenario)


def _random_poses(rng, n, spread=1.5):
    return np.column_stack(
        [rng.normal(0, spread, n), rng.normal(0, spread, n), rng.uniform(-180, 180, n)]
    ).astype(np.float32)


@pytest.mark.parametrize("shape", ["rectangle", "polygon"])
def test_contact_matches_jax(shape):
    # Wide random grasps and poses: corners, short sides, misses and invalid starts all occur.
    sc = Scenario() if shape == "rectangle" else Scenario().replace(
        **{"object.shape": "polygon", "object.vertices": [[2.0, 0.0], [0.5, 1.5], [-2.0, 1.0],
                                                          [-1.5, -1.0], [1.0, -1.2]]})
    p = nb.params_from_scenario(sc)
    rng = np.random.default_rng(1)
    grasp, pose = _random_poses(rng, 20_000), _random_poses(rng, 20_000)
    c = contact(sc.shape, sc.gripper_model, grasp, pose)
    d, t, v = nb.contact(p, grasp, pose)
    assert np.all(np.asarray(c.touched) == t)
    assert np.all(np.asarray(c.valid) == v)
    # float32 with different operation order: distances up to ~7 agree to a few ulp (1e-4).
    np.testing.assert_allclose(d, np.asarray(c.distance), atol=1e-4)
    # the cases the comparison must cover
    assert t.any(-1).mean() > 0.2 and (~t).any(-1).mean() > 0.2 and (~v).any()


def test_pf_log_weights_match_model(scenario, params):
    """Tactile log-likelihood of the newest attempt = log_joint(only(t)) - log_joint(upto(0))."""
    rng = np.random.default_rng(2)
    n = 4000
    parts = np.column_stack([rng.normal(0, 0.3, n), rng.normal(0, 0.3, n), rng.normal(0, 6, n)])
    parts = parts.astype(np.float32)
    obs = Observations.empty(scenario.loop.max_attempts)
    # a two-finger contact, then a reading with one finger reporting a miss (touch-flag term)
    obs = obs.append(jnp.array([0.0, 0.0, 0.0]), jnp.array([0.81, 1.18]), jnp.array([True, True]))
    obs = obs.append(jnp.array([0.1, -0.3, -14.0]), jnp.array([1.02, 0.0]), jnp.array([True, False]))
    lj = jax.jit(jax.vmap(log_joint_fn(get_model("paper"), scenario), in_axes=(0, None)))
    sites = {"x0": parts[:, 0], "y0": parts[:, 1], "theta0": parts[:, 2]}
    base = lj(sites, obs.upto(0))
    for t in range(2):
        want = np.asarray(lj(sites, obs.only(t)) - base)
        got = nb.tactile_loglik(params, parts, obs.grasp[t], obs.distance[t], obs.touched[t])
        # log-likelihoods reach ~-1e3 for far particles: relative float32 agreement, plus 1e-3
        # absolute near the mode (the difference of two float32 log-joints loses ~1e-4).
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-3)
    # the full log-joint as well (prior + both attempts), used by the particles worker
    want = np.asarray(lj(sites, obs))
    got = nb.log_joint(params, parts, obs.grasp[:2], obs.distance[:2], obs.touched[:2])
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-3)


def test_systematic_resample_counts():
    # Systematic resampling gives particle i either floor(N w_i) or ceil(N w_i) copies.
    rng = np.random.default_rng(3)
    lw = rng.normal(0, 2, 1000)
    w = np.exp(lw - lw.max())
    w /= w.sum()
    idx = nb.systematic_resample(rng, lw)
    counts = np.bincount(idx, minlength=1000)
    assert counts.sum() == 1000
    assert np.all(counts >= np.floor(1000 * w - 1e-9)) and np.all(counts <= np.ceil(1000 * w + 1e-9))


def test_pf_update_jitter(params):
    rng = np.random.default_rng(4)
    parts = np.zeros((20_000, 3), np.float32)
    new, lw = nb.pf_update(rng, params, parts, [0, 0, 0], [1.0, 1.0], [True, True])
    # all particles equal: resampling keeps them, the jitter is N(0, sigma_1^2); the sd
    # estimate from 2e4 draws has relative sd 0.5%, so 3% is > 5 sd.
    np.testing.assert_allclose(new.std(0), params.sigma_1, rtol=0.03)
    assert np.allclose(lw, lw[0])


def test_jaxconfig_subprocess(tmp_path):
    cache = tmp_path / "cache"
    code = (
        "from probgrasp.jaxconfig import configure\n"
        f"s = configure(cache_dir={str(cache)!r}, host_devices=3)\n"
        "import jax, jax.numpy as jnp, json\n"
        "jax.jit(lambda x: jnp.sin(x) * 2)(jnp.ones(3)).block_until_ready()\n"
        "print(json.dumps({'devices': jax.device_count(), 'flag': s.device_flag_set,"
        " 'dir': jax.config.jax_compilation_cache_dir}))\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout.strip().splitlines()[-1])
    assert info == {"devices": 3, "flag": True, "dir": str(cache.resolve())}
    assert any(cache.rglob("*")), "the persistent cache wrote no entry"
    # the user's own XLA_FLAGS wins
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout.strip().splitlines()[-1])["devices"] == 2


def test_default_cache_dir(monkeypatch):
    from probgrasp.jaxconfig import default_cache_dir

    monkeypatch.delenv("PROBGRASP_CACHE_DIR", raising=False)
    d = default_cache_dir().resolve()
    assert d.parts[-2:] == ("probgrasp", "jax")
    assert ROOT not in d.parents, "the cache must never live inside the git tree"
    monkeypatch.setenv("PROBGRASP_CACHE_DIR", "off")
    assert default_cache_dir() is None
    monkeypatch.setenv("PROBGRASP_CACHE_DIR", "/tmp/x-cache")
    assert default_cache_dir() == Path("/tmp/x-cache")
    with pytest.raises(ValueError, match="host_devices"):
        from probgrasp.jaxconfig import configure

        configure(host_devices=0)


@pytest.mark.slow
def test_particles_worker_agrees_with_grid(tmp_path, params):
    """The particles library's tempering SMC on our likelihood matches a dense grid."""
    from benchmarks import particles_env

    python = particles_env.ensure_env()
    obs = {"params": params.to_json(), **particles_env.paper_observation()}
    (tmp_path / "in.json").write_text(json.dumps({**obs, "n_particles": 2000, "mcmc_steps": 5,
                                                   "replicates": 2, "seed": 0}))
    subprocess.run([str(python), str(ROOT / "benchmarks" / "particles_worker.py"),
                    str(tmp_path / "in.json"), str(tmp_path / "out.json")], check=True, timeout=600)
    res = json.loads((tmp_path / "out.json").read_text())
    ref = nb.grid_moments(params, obs["grasps"], obs["distances"], obs["touched"])
    for rep in res["replicates"]:
        # 2,000 particles after 5 RW moves per step: the mean's Monte Carlo sd is about
        # sd/sqrt(ESS) with ESS >~ 200, i.e. ~0.07 sd; 0.35 sd is 5 of those.  The sd itself
        # must agree within 25% for the same reason.
        err = np.abs(np.subtract(rep["mean"], ref["mean"])) / np.asarray(ref["sd"])
        assert np.all(err < 0.35), (rep["mean"], ref)
        np.testing.assert_allclose(rep["sd"], ref["sd"], rtol=0.25)
