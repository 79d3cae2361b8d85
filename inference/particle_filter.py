"""Hand-written particle filters over the NumPyro grasp model: ``pf-paper`` and ``pf-bayes``.

Two engines of the shared sequential Monte Carlo skeleton
(:mod:`probgrasp.inference.sequential`), each assembled from the steps of
:mod:`probgrasp.inference.steps`:

:class:`PaperFilterEngine` (``pf-paper``, faithful to Alg. 1)
    :mod:`~probgrasp.inference.steps.paper`: for the newest attempt repeat weigh (line 9),
    resample (line 10), jitter (line 11, :mod:`~probgrasp.inference.steps.jitter`) until
    converged (line 7) or ``filter.max_iterations``.
:class:`BayesFilterEngine` (``pf-bayes``, statistically correct resample-move SMC)
    :mod:`~probgrasp.inference.steps.resample_move`: weigh once, resample when
    ``ESS < filter.ess_threshold * N``, then ``filter.rejuvenation_steps`` random-walk
    Metropolis moves (:mod:`~probgrasp.inference.steps.move`).

Both weigh particles with attempt ``t``'s ``logG_t`` of the model's Feynman–Kac pieces
(:class:`probgrasp.models.FeynmanKac`: the log-density of ``models.likelihood_model`` on a
one-slot slice of the history), the same NumPyro model every engine uses, and draw the initial
set from ``M0``, the model's prior (Alg. 1 line 1).

Weight collapse (:mod:`~probgrasp.inference.steps.weigh`): a reading no particle explains is
tempered in with the largest exponent that keeps half the ESS; in paper mode it is applied once
(no repetition until convergence).  The exponent is kept in the state and the Bayes-mode MCMC
target uses the same tempered likelihood, so weights and moves stay consistent.  The reported
``collapsed`` flag (state, belief, info) is the engine contract's rule
(:mod:`probgrasp.inference.contract`): this weight collapse, or an ESS before resampling or a
number of distinct ancestors below ``max(1 % of N, 20)``.

Diagnostics (``EngineInfo``): ``ess_before_resampling`` is the Kish ESS of the first weighing by
the new attempt (before any resampling); ``distinct_ancestors`` counts the particles of the
population before the update that have descendants after it, through every resampling of the
update (paper mode resamples once per Alg. 1 iteration, so the genealogy is composed);
``distinct_particles`` (Bayes mode) the distinct particle values after the Metropolis moves.
Paper mode jitters every particle with continuous noise, so its particles are distinct by
construction and it does not record ``distinct_particles``.  Bayes mode runs the mixing check
(:mod:`~probgrasp.inference.steps.mixing`, ``extra["mixing_ess"]``): an update whose moves
left a few families of copies reports ``converged = False``; paper mode does not (its repeated
weighing is not meant to give posterior draws).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from probgrasp.inference.belief import ess_from_log_weights
from probgrasp.inference.contract import blank_info
from probgrasp.inference.resampling import get_resampler
from probgrasp.inference.sequential import SequentialEngine
from probgrasp.inference.steps.jitter import jitter_scales
from probgrasp.inference.steps.mixing import init_lineage
from probgrasp.inference.steps.paper import build_paper_iteration
from probgrasp.inference.steps.resample_move import build_resample_move
from probgrasp.inference.steps.weigh import max_weight

__all__ = ["PaperFilterEngine", "BayesFilterEngine"]


class _FilterEngine(SequentialEngine):
    """What both filters share: the population size, resampler, jitter scales and the carry
    of one likelihood exponent per attempt slot (``(A,)``: 1, or < 1 after a collapse).

    ``EngineInfo.extra``: ``ess_after`` (ESS at the end of the update), ``resampled``,
    ``temper`` (the newest likelihood's exponent), ``max_log_lik`` (best log-likelihood
    increment over particles), ``ancestors`` (``(N,)`` ancestor in the population before the
    update of every particle after it); pf-bayes also ``mixing_ess`` (the smallest
    per-coordinate family ESS of the mixing check, :mod:`probgrasp.inference.steps.mixing`).
    """

    extra_dims = {"ess_after": (), "resampled": (), "temper": (), "max_log_lik": (),
                  "ancestors": ("particle",)}
    _common_records = frozenset({"ess_before_resampling", "distinct_ancestors", "max_weight",
                                 "steps", "collapsed", "converged"})
    _build = None  # the step factory of the subclass
    checks_mixing = False  # the step runs the mixing check (carries a Lineage, records mixing_ess)

    def __init__(self, model, scenario, n_particles: int | None = None, resampler=None):
        n = scenario.filter.n_particles if n_particles is None else n_particles
        if not (isinstance(n, int | np.integer) and n >= 2):
            raise ValueError(f"n_particles: must be an integer >= 2, got {n!r}")
        super().__init__(model, scenario, int(n))
        self.resampler = get_resampler(scenario.filter.resampler if resampler is None else resampler)
        self.scales = jitter_scales(model, scenario, self.sites)
        self._capacity = scenario.loop.max_attempts
        self.attempt = type(self)._build(self.fk, self.n_particles, self.resampler, self.scales,
                                         scenario.filter)

    def _config(self):
        return (*super()._config(), self.resampler)

    def __repr__(self):
        return f"{type(self).__name__}({self.model.name!r}, n={self.n_particles})"

    def init_carry(self):
        # likelihood exponent per attempt slot, and the families of the mixing check
        return jnp.ones((self._capacity,)), (init_lineage(self.n_particles) if self.checks_mixing else ())

    def prepare(self, state, obs):
        exponents, lineage = state.carry
        return state._replace(carry=(_fit_exponents(exponents, obs.capacity), lineage))

    def finish(self, state):
        exponents, lineage = state.carry
        return state._replace(carry=(_fit_exponents(exponents, self._capacity), lineage))

    def _blank_info(self, state, acceptance, distinct_particles):
        n = self.n_particles
        return blank_info(
            ess_before_resampling=ess_from_log_weights(state.log_weights),
            distinct_ancestors=jnp.asarray(float(n)), max_weight=max_weight(state.log_weights),
            acceptance=jnp.asarray(acceptance), distinct_particles=jnp.asarray(distinct_particles),
            extra=dict(ess_after=ess_from_log_weights(state.log_weights), resampled=jnp.zeros((), bool),
                       temper=jnp.ones(()), max_log_lik=jnp.zeros(()),
                       ancestors=jnp.arange(n, dtype=jnp.int32),
                       **({"mixing_ess": jnp.full((), jnp.nan, jnp.float32)} if self.checks_mixing else {})),
        )


class PaperFilterEngine(_FilterEngine):
    """``pf-paper``: the paper's Alg. 1 (re-weigh, resample, jitter to convergence).

    Parameters
    ----------
    model : GraspModel
    scenario : Scenario
    n_particles : int, optional
        Default ``scenario.filter.n_particles``.
    resampler : str or callable, optional
        Name in :data:`probgrasp.inference.resampling.RESAMPLERS` or a function
        ``(rng_key, weights, num_samples) -> indices``; default ``scenario.filter.resampler``.
    """

    name = "pf-paper"
    has_evidence = False  # paper mode re-weighs: no evidence estimate
    records = _FilterEngine._common_records
    _build = staticmethod(build_paper_iteration)

    def blank_info(self, state):
        return self._blank_info(state, jnp.nan, jnp.nan)


class BayesFilterEngine(_FilterEngine):
    """``pf-bayes``: resample-move SMC (Bayes-correct; random-walk rejuvenation).

    Parameters as :class:`PaperFilterEngine`.
    """

    name = "pf-bayes"
    has_evidence = True
    checks_mixing = True
    extra_dims = {**_FilterEngine.extra_dims, "mixing_ess": ()}
    records = _FilterEngine._common_records | {"log_evidence_increment", "acceptance",
                                               "distinct_particles"}
    _build = staticmethod(build_resample_move)

    def blank_info(self, state):
        return self._blank_info(state, 0.0, float(self.n_particles))


def _fit_exponents(exponents, capacity):
    a = exponents.shape[0]
    if a == capacity:
        return exponents
    if a > capacity:
        return exponents[:capacity]
    return jnp.concatenate([exponents, jnp.ones((capacity - a,), exponents.dtype)])
