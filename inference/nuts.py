"""NumPyro NUTS over the joint model, as an :class:`inference.contract.Engine` (eager).

Each update runs ``scenario.nuts.chains`` chains of NUTS (warm-up + kept draws) on the joint
NumPyro model given the whole history ``obs``, which is the model's only (traced) argument.
Chains run in parallel on host devices when there are enough (``chain_method="parallel"``, a
``pmap``; the process must set ``XLA_FLAGS=--xla_force_host_platform_device_count=K`` before
JAX starts, as ``inference/__init__.py`` and ``tests/conftest.py`` do), otherwise vectorised.

Two drivers, same kernel (``numpyro`` NUTS with its step-size and diagonal mass adaptation):

``driver="jit"`` (default)
    NumPyro's functional NUTS (``numpyro.infer.hmc.hmc`` with ``potential_fn_gen`` from
    ``initialize_model(..., dynamic_args=True)``) inside one jitted function of
    ``(keys, obs)``: warm-up and sampling are one ``lax.scan``; a new attempt never recompiles.
``driver="mcmc"``
    ``numpyro.infer.MCMC(..., jit_model_args=True)``; ``engine.mcmc`` is the last run's MCMC
    object (for ``arviz_base.from_numpyro``).  Measured with numpyro 0.22 / jax 0.12: every
    ``run`` recompiles its sampling loop (~14 s on 2 cores) even with ``jit_model_args``, and
    numpyro documents that ``jit_model_args`` has no effect for parallel chains; hence the
    default.

Failure is reported, never hidden: the :class:`~probgrasp.inference.contract.EngineInfo` of an
update carries the mean acceptance and leapfrog steps, a ``converged`` flag (no divergences,
split R-hat < 1.05 on every site) and, in ``extra``, the divergences, step size and the
per-chain draw statistics (``diverging``, ``energy``, ...) for ArviZ's ``sample_stats``.
NUTS is a local sampler: with a precise sensor its chains lock into one ``theta0`` mode each,
which shows up as R-hat >> 1 and as per-chain mode masses of 0 or 1
(``info.extra["chain_mass_theta0_positive"]``).  So that the chains can find every mode, they
start from a weighted population of the posterior (``init="population"``, default): for a
pose-only model the :mod:`~probgrasp.inference.manifold` engine's exact importance sample of the
same history, otherwise prior draws weighted by the likelihood; chain ``c`` starts at the
population's ``(c + u)/C`` quantile of ``theta0`` (systematic over the ``theta0``-sorted weights),
so two modes of comparable mass both get chains.  What NUTS cannot check it flags: besides the
R-hat and divergence rule, ``converged`` is False when the population holds both ``theta0``
signs (mass in ``[MODE_MIN, 1 - MODE_MIN]``) but every chain ends in one, or when the chains'
pooled mode mass differs from the population's by more than :data:`MODE_MASS_TOL`
(``extra["start_mass_theta0_positive"]``).  ``init="prior"`` starts every chain at a prior draw.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from numpyro import handlers
from numpyro.diagnostics import effective_sample_size, split_gelman_rubin
from numpyro.distributions.transforms import biject_to
from numpyro.infer import MCMC, NUTS, init_to_sample
from numpyro.infer.hmc import hmc
from numpyro.infer.util import initialize_model

from probgrasp.inference.belief import Belief, normalise_log_weights
from probgrasp.inference.contract import blank_info
from probgrasp.inference.manifold import ManifoldEngine
from probgrasp.inference.steps.weigh import LOG_LIK_FLOOR
from probgrasp.models.feynman_kac import feynman_kac
from probgrasp.models.grasp_model import (
    POSE_SITES,
    GraspModel,
    joint_model,
    latent_sites,
    log_likelihood_fn,
)
from probgrasp.models.observations import Observations
from probgrasp.models.scenario import Scenario

__all__ = ["NUTSEngine", "NUTSState", "EXTRA_FIELDS", "RHAT_MAX", "MODE_MASS_TOL", "MODE_MIN",
           "START_POPULATION"]

EXTRA_FIELDS = ("diverging", "energy", "num_steps", "accept_prob", "adapt_state.step_size")
RHAT_MAX = 1.05  # split R-hat above this flags non-convergence (Vehtari et al. 2021 use 1.01
# for final results; 1.05 keeps 4 x 500 draws of a well-mixed chain from tripping it by chance)
MODE_MASS_TOL = 0.2  # C = 4 quantile starts put a mode's mass on a 1/4 lattice: 0.125 at worst
MODE_MIN = 0.02  # population mass of the smaller theta0 sign above which both signs are modes
START_POPULATION = 2000  # particles of the start population


class NUTSState(NamedTuple):
    draws: dict  # site -> (chains, samples)
    extra: dict | None  # numpyro extra fields, (chains, samples)


class NUTSEngine:
    """NUTS (``numpyro.infer.MCMC``) on ``joint_model(model, scenario, obs)`` (engine contract)."""

    name = "nuts"
    jittable = False
    has_evidence = False
    kind = "mcmc"
    records = frozenset({"acceptance", "steps", "converged", "unexplained"})
    extra_dims = {
        "divergences": ("chain",), "step_size": ("chain",), "r_hat_max": (), "ess_bulk_min": (),
        "chain_mass_theta0_positive": ("chain",), "start_mass_theta0_positive": (),
        "diverging": ("chain", "draw"),
        "energy": ("chain", "draw"), "n_steps": ("chain", "draw"),
        "acceptance_rate": ("chain", "draw"), "step_size_draw": ("chain", "draw"),
    }

    def __init__(self, model: GraspModel, scenario: Scenario, chains: int | None = None,
                 warmup: int | None = None, samples: int | None = None,
                 chain_method: str | None = None, driver: str = "jit", init: str = "population"):
        if driver not in ("jit", "mcmc"):
            raise ValueError(f"driver: must be 'jit' or 'mcmc', got {driver!r}")
        if init not in ("population", "prior"):
            raise ValueError(f"init: must be 'population' or 'prior', got {init!r}")
        self.init_from = init
        self.model, self.scenario, self.driver = model, scenario, driver
        cfg = scenario.nuts
        self.chains = int(chains or cfg.chains)
        self.warmup = int(warmup or cfg.warmup)
        self.samples = int(samples or cfg.samples)
        if chain_method is None:
            chain_method = "parallel" if jax.local_device_count() >= self.chains else "vectorized"
        if chain_method not in ("parallel", "vectorized"):
            raise ValueError(f"chain_method: must be 'parallel' or 'vectorized', got {chain_method!r}")
        self.chain_method = chain_method
        self.sites = latent_sites(model, scenario)
        self._fk = feynman_kac(model, scenario)
        self._population = None
        if init == "population" and tuple(self.sites) == POSE_SITES:
            self._population = ManifoldEngine(model, scenario, n_particles=START_POPULATION)
        tr = handlers.trace(handlers.seed(model.object_prior, 0)).get_trace(scenario)
        self._transforms = {s: biject_to(tr[s]["fn"].support) for s in self.sites}
        self._model_fn = functools.partial(joint_model, model, scenario)
        self.mcmc = None
        self.n_traces = 0
        if driver == "mcmc":
            kernel = NUTS(self._model_fn, target_accept_prob=cfg.target_accept,
                          init_strategy=init_to_sample)
            self.mcmc = MCMC(kernel, num_warmup=self.warmup, num_samples=self.samples,
                             num_chains=self.chains, chain_method=chain_method,
                             jit_model_args=True, progress_bar=False)
        else:
            self._run = self._build_jit_driver()

    def _build_jit_driver(self):
        """``run(keys (chains,), obs) -> (draws site -> (chains, samples), extra)``, jitted once."""
        template = Observations.empty(self.scenario.loop.max_attempts)
        gens = {}

        def build(key):
            # Only the two function generators are kept: built under eval_shape, the model is
            # traced abstractly instead of op by op (hundreds of tiny eager compiles per process)
            _, gens["potential"], gens["postprocess"], _ = initialize_model(
                key, self._model_fn, model_args=(template,), dynamic_args=True,
                init_strategy=init_to_sample)

        jax.eval_shape(build, jax.random.key(0))
        potential_fn_gen, postprocess_fn_gen = gens["potential"], gens["postprocess"]
        init_kernel, sample_kernel = hmc(potential_fn_gen=potential_fn_gen, algo="NUTS")
        n_total, warmup = self.warmup + self.samples, self.warmup
        target = self.scenario.nuts.target_accept
        sites = self.sites

        def one_chain(key, z0, obs):
            self.n_traces += 1  # Python side effect: runs only when the sampler is (re)traced
            state = init_kernel(z0, warmup, target_accept_prob=target, model_args=(obs,),
                                rng_key=key)

            def step(st, _):
                st = sample_kernel(st, model_args=(obs,))
                return st, (st.z, st.diverging, st.energy, st.num_steps, st.accept_prob,
                            st.adapt_state.step_size)

            _, (z, div, energy, nsteps, acc, step_size) = jax.lax.scan(
                step, state, None, length=n_total)
            keep = slice(warmup, n_total)
            z = {k: v[keep] for k, v in z.items()}
            params = jax.vmap(postprocess_fn_gen(obs))(z)
            extra = {"diverging": div[keep], "energy": energy[keep], "num_steps": nsteps[keep],
                     "accept_prob": acc[keep], "adapt_state.step_size": step_size[keep]}
            return {s: params[s] for s in sites}, extra

        if self.chain_method == "parallel":
            return jax.pmap(one_chain, in_axes=(0, 0, None))
        return jax.jit(jax.vmap(one_chain, in_axes=(0, 0, None)))

    def _starts(self, rng_key, obs):
        """Unconstrained start per chain ``site -> (chains,)`` and the population's mass of
        ``theta0 > 0`` (NaN without a ``theta0`` site or with ``init="prior"``)."""
        k_pop, k_pick = jax.random.split(rng_key)
        c = self.chains
        if self.init_from == "prior":
            draws = self._fk.prior_draw(k_pop, c)
            return {s: self._transforms[s].inv(jnp.asarray(draws[s])) for s in self.sites}, np.nan
        if self._population is not None:
            pop = self._population
            st, _ = pop.update(k_pop, pop.init(k_pop), obs)
            parts, lw = st.particles, st.log_weights
        else:  # prior draws weighted by the likelihood of the history
            parts = self._fk.prior_draw(k_pop, START_POPULATION)
            lw = self._population_log_lik(parts, obs)
        w = np.exp(np.asarray(normalise_log_weights(jnp.where(jnp.isnan(lw), -jnp.inf, lw)), np.float64))
        key_site = "theta0" if "theta0" in parts else self.sites[0]
        order = np.argsort(np.asarray(parts[key_site]))
        cdf = np.cumsum(w[order])
        u = (np.arange(c) + float(jax.random.uniform(k_pick))) / c
        idx = order[np.minimum(np.searchsorted(cdf, u * cdf[-1]), len(order) - 1)]
        starts = {s: self._transforms[s].inv(jnp.asarray(np.asarray(parts[s])[idx])) for s in self.sites}
        mass = float(np.sum(w * (np.asarray(parts["theta0"]) > 0))) if "theta0" in parts else np.nan
        return starts, mass

    @functools.cached_property
    def _population_log_lik(self):
        return jax.jit(jax.vmap(log_likelihood_fn(self.model, self.scenario), (0, None)))

    def init(self, rng_key) -> NUTSState:
        """Prior draws in the ``(chains, samples)`` layout (the belief before any attempt)."""
        draws = feynman_kac(self.model, self.scenario).prior_draw(rng_key, self.chains * self.samples)
        return NUTSState({s: draws[s].reshape(self.chains, self.samples) for s in self.sites}, None)

    def update(self, rng_key, state: NUTSState, obs: Observations):
        """Run warm-up + sampling on the whole history from the start population's chains
        (state is not needed: NUTS restarts)."""
        k_start, k_run = jax.random.split(rng_key)
        z0, start_mass = self._starts(k_start, obs)
        if self.driver == "mcmc":
            self.mcmc.run(k_run, obs, extra_fields=EXTRA_FIELDS, init_params=z0)
            draws = self.mcmc.get_samples(group_by_chain=True)
            extra = self.mcmc.get_extra_fields(group_by_chain=True)
        else:
            draws, extra = self._run(jax.random.split(k_run, self.chains), z0, obs)
        draws = {s: jnp.asarray(draws[s]) for s in self.sites}
        extra = {k: np.asarray(v) for k, v in extra.items()}
        info = self.diagnostics(draws, extra, start_mass)
        t = int(obs.count) - 1
        if t >= 0:  # the contract's rule: no draw explains the newest reading
            ll = np.asarray(self._new_log_lik(draws, obs.only(t)))
            best = float(np.max(np.where(np.isnan(ll), -np.inf, ll)))
            info = info._replace(unexplained=np.asarray(not best > LOG_LIK_FLOOR))
        return NUTSState(draws, extra), info

    @functools.cached_property
    def _new_log_lik(self):
        """``(draws site -> (chains, samples), obs) -> log p(T_obs | O)`` per draw, jitted once."""
        one = log_likelihood_fn(self.model, self.scenario)
        return jax.jit(jax.vmap(jax.vmap(one, (0, None)), (0, None)))

    def diagnostics(self, draws: dict, extra: dict, start_mass: float = np.nan):
        """The update's :class:`EngineInfo`: acceptance, leapfrog steps and a convergence verdict
        (no divergences, split R-hat below :data:`RHAT_MAX` on every site, and the chains'
        ``theta0`` modes agree with the start population's, ``start_mass``: see the module doc)."""
        x = {s: np.asarray(v, np.float64) for s, v in draws.items()}
        rhat = [float(split_gelman_rubin(v)) for v in x.values()] if self.chains > 1 else []
        div = np.asarray(extra["diverging"]).sum(-1)
        finite_rhat = [r for r in rhat if np.isfinite(r)]
        # an undefined R-hat (a chain whose draws do not vary: stuck) is not convergence
        converged = bool(div.sum() == 0 and all(np.isfinite(r) and r < RHAT_MAX for r in rhat))
        more = {
            "divergences": div.astype(np.int64),  # (chains,)
            "step_size": np.asarray(extra["adapt_state.step_size"])[:, -1],
            "r_hat_max": np.asarray(max(finite_rhat) if finite_rhat else np.nan),
            "ess_bulk_min": np.asarray(min(float(effective_sample_size(v)) for v in x.values())),
            "diverging": np.asarray(extra["diverging"]),
            "energy": np.asarray(extra["energy"]),
            "n_steps": np.asarray(extra["num_steps"]),
            "acceptance_rate": np.asarray(extra["accept_prob"]),
            "step_size_draw": np.asarray(extra["adapt_state.step_size"]),
        }
        if "theta0" in x:
            chain_mass = (x["theta0"] > 0).mean(-1)
            more["chain_mass_theta0_positive"] = chain_mass
            more["start_mass_theta0_positive"] = np.asarray(start_mass, np.float64)
            if np.isfinite(start_mass):
                both = MODE_MIN < start_mass < 1 - MODE_MIN
                one_mode = bool(np.all(chain_mass > 0.5) or np.all(chain_mass < 0.5))
                off = abs(float(chain_mass.mean()) - start_mass) > MODE_MASS_TOL
                converged = converged and not (both and one_mode) and not off
        return blank_info(
            acceptance=np.asarray(np.mean(extra["accept_prob"]), np.float32),
            steps=np.asarray(np.round(np.mean(extra["num_steps"])), np.int32),
            converged=np.asarray(converged), extra=more,
        )

    def belief(self, state: NUTSState) -> Belief:
        return Belief.from_draws({s: jnp.asarray(v) for s, v in state.draws.items()})
