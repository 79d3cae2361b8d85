"""The steps the sequential engines are assembled from, one idea per module (BlackJAX style).

=====================  ==========================================================================
module                 the step
=====================  ==========================================================================
``weigh``              weigh by attempt ``t``'s ``logG_t``; the collapse test and its tempering
``resample``           resample a site dict; the distinct-value counters of a population
``jitter``             Alg. 1 line 11: per-site Gaussian jitter and its scales
``move``               random-walk Metropolis rejuvenation towards the tempered history
``paper``              paper Alg. 1 lines 7-12: weigh, resample, jitter until converged (pf-paper)
``resample_move``      weigh once, resample on low ESS, move (pf-bayes)
``kernels``            the MCMC moves inside smc's tempering steps (rmh, hmc)
``tempering``          adaptive tempering of the newest attempt with BlackJAX (smc)
=====================  ==========================================================================

Each ``build_*`` factory closes over an engine's configuration and returns the step
``attempt(rng_key, state, obs, t) -> (state, EngineInfo)`` that
:class:`probgrasp.inference.sequential.SequentialEngine` runs for every pending attempt.
"""
