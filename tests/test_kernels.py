"""The moves inside SMC's tempering steps (inference.steps.kernels), checked on their own."""

import blackjax
import jax
import jax.numpy as jnp

from probgrasp.inference.steps.kernels import independent_move


def test_independent_move_leaves_its_target_invariant():
    """The independent t move's Metropolis-Hastings correction points the right way.

    Target N(1, 0.5^2); the proposal is a t centred at 0 with scale 2, far enough off that a
    correction of the wrong direction (q(proposed)/q(current)) settles on a different
    distribution (measured: mean 0.87, sd 0.47).  200 chains x 300 kept draws (acceptance
    ~0.4, ESS ~2e4): the se of the mean is ~0.004 and of the sd ~0.003, so 0.03 and 0.02 leave
    7 se while the wrong correction misses by 0.13 and 0.03.
    """
    def logdensity(x):
        return -0.5 * jnp.sum(((x - 1.0) / 0.5) ** 2)

    mean, tchol, tchol_inv = jnp.zeros(1), 2.0 * jnp.eye(1), 0.5 * jnp.eye(1)

    def chain(key):
        def body(state, k):
            state, _ = independent_move(k, state, logdensity, mean, tchol, tchol_inv)
            return state, state.position[0]

        state = blackjax.mcmc.random_walk.init(jnp.zeros(1), logdensity)
        return jax.lax.scan(body, state, jax.random.split(key, 400))[1][100:]

    draws = jax.vmap(chain)(jax.random.split(jax.random.key(0), 200))
    assert abs(float(draws.mean()) - 1.0) < 0.03
    assert abs(float(draws.std()) - 0.5) < 0.02


def _moves_made(step_fn, num_mcmc_steps, seed=0):
    """How many moves :func:`adaptive_moves` makes on 500 standard-normal particles in 2-D."""
    from probgrasp.inference.steps.tempering import adaptive_moves

    def logdensity(x):
        return -0.5 * jnp.sum(x**2)

    update, n = adaptive_moves(blackjax.mcmc.random_walk.init, logdensity, step_fn, 500, num_mcmc_steps)
    key = jax.random.key(seed)
    particles = jax.random.normal(key, (500, 2))
    positions, info = jax.jit(update)(jax.random.split(key, 500), particles, {})
    assert positions.shape == particles.shape and n == 500
    return int(info.moves), float(info.jump)


def test_adaptive_moves_stop_once_the_population_has_moved():
    """An exact independent redraw moves the population as far as the rule asks in one move
    (mean standardised squared jump ~2 per coordinate, against 0.5 x 2): the minimum is made.
    A random walk of step 0.01 sd barely moves it: the maximum is made, and reported."""
    from probgrasp.inference.steps.tempering import MAX_MOVES, MOVE_JUMP_TARGET

    def redraw(key, state, logdensity_fn):
        return independent_move(key, state, logdensity_fn, jnp.zeros(2), jnp.eye(2), jnp.eye(2))

    def tiny_walk(key, state, logdensity_fn):
        step = blackjax.mcmc.random_walk.build_additive_step()
        return step(key, state, logdensity_fn, lambda k, x: 0.01 * jax.random.normal(k, x.shape))

    moves, jump = _moves_made(redraw, 1)
    assert moves == 1 and jump >= MOVE_JUMP_TARGET * 2 * 2
    assert _moves_made(redraw, 3)[0] == 3  # never fewer than asked
    moves, jump = _moves_made(tiny_walk, 1)
    assert moves == MAX_MOVES and jump < MOVE_JUMP_TARGET * 2 * 2
