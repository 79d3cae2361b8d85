"""Resamplers: unbiased offspring counts, support, low-variance properties."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from probgrasp.inference.resampling import RESAMPLERS, get_resampler, residual, systematic

N = 20
REPS = 4000


@pytest.fixture(scope="module")
def weights():
    rng = np.random.default_rng(0)
    w = rng.dirichlet(np.full(N, 0.7))
    w[[3, 11]] = 0.0  # zero-weight particles must never be selected
    return jnp.asarray(w / w.sum(), jnp.float32)


def _counts(fn, weights, m, reps=REPS, seed=0):
    keys = jax.random.split(jax.random.key(seed), reps)
    idx = jax.jit(jax.vmap(lambda k: fn(k, weights, m)))(keys)
    return np.asarray(jax.vmap(lambda i: jnp.bincount(i, length=weights.shape[0]))(idx)), np.asarray(idx)


@pytest.mark.parametrize("name", sorted(RESAMPLERS))
@pytest.mark.parametrize("m", [N, 37])
def test_unbiased_offspring_counts(name, m, weights):
    counts, idx = _counts(RESAMPLERS[name], weights, m)
    assert idx.shape == (REPS, m)
    assert idx.min() >= 0 and idx.max() < N
    np.testing.assert_array_equal(counts.sum(1), m)
    expected = m * np.asarray(weights, np.float64)
    mean = counts.mean(0)
    se = counts.std(0) / np.sqrt(REPS)
    # 4.5 standard errors: with 20 particles x 8 cases the chance of a false alarm is ~1e-3;
    # 2e-3 absorbs float32 rounding in cumulative sums when a count is deterministic (se = 0)
    z_ok = np.abs(mean - expected) <= 4.5 * se + 2e-3
    assert z_ok.all(), (name, m, mean, expected)
    assert np.all(counts[:, [3, 11]] == 0), "a zero-weight particle was selected"


@pytest.mark.parametrize("fn", [systematic, residual])
def test_low_variance_counts_bracket_expectation(fn, weights):
    # systematic: every count is floor or ceil of N w_i; residual: at least floor(N w_i)
    counts, _ = _counts(fn, weights, N, reps=500, seed=1)
    nw = N * np.asarray(weights, np.float64)
    assert np.all(counts >= np.floor(nw - 1e-4))
    if fn is systematic:
        assert np.all(counts <= np.ceil(nw + 1e-4))


def test_degenerate_weights_pick_the_only_particle():
    w = jnp.zeros(10).at[7].set(1.0)
    for name, fn in RESAMPLERS.items():
        idx = jax.jit(fn, static_argnums=2)(jax.random.key(3), w, 10)
        assert np.all(np.asarray(idx) == 7), name


def test_systematic_is_the_sorted_search_of_its_positions():
    """The O(N) systematic resampler returns searchsorted(cdf, (u + j) / M, side="right")."""
    rng = np.random.default_rng(7)
    w = rng.exponential(size=5000) ** 3
    w[:3] = w[-3:] = w[100:110] = 0.0  # leading, trailing and interior zero weights
    w = jnp.asarray(w / w.sum(), jnp.float32)
    for seed in range(5):
        key = jax.random.key(seed)
        for m in (5000, 777):
            got = np.asarray(systematic(key, w, m))
            u = float(jax.random.uniform(key, (), jnp.float32))
            cdf = np.cumsum(np.asarray(w, np.float64))
            want = np.searchsorted(cdf / cdf[-1], (u + np.arange(m)) / m, side="right")
            # float32 cumsum vs float64: a position within rounding of a cdf entry may flip
            assert np.mean(got == want) > 0.995, (seed, m)
            assert np.all(np.abs(got - want) <= 2)
            assert not np.any(np.asarray(w)[got] == 0.0)
            assert np.all(np.diff(got) >= 0)  # sorted, as the positions are


def test_get_resampler_names_field():
    assert get_resampler("stratified") is RESAMPLERS["stratified"]
    assert get_resampler(systematic) is systematic
    with pytest.raises(ValueError, match="filter.resampler"):
        get_resampler("bogus")
