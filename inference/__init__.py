"""Belief-update engines behind one contract, the planner, the closed loop, and studies.

The engine contract (:mod:`~probgrasp.inference.contract`) is what every engine meets and the
only thing callers read; the registry (:mod:`~probgrasp.inference.engines`) maps names to
engines, including a user's own (``register_engine``, the ``probgrasp.engines`` entry points,
``--plugin``).

=========================  ===================================================================
module                     what it holds
=========================  ===================================================================
``contract``               ``EngineInfo``, the ``Engine`` protocol, the collapse rule
``engines``                ``register_engine``, ``make_engine``, ``available_engines``
``sequential``             the sequential Monte Carlo skeleton shared by pf-paper, pf-bayes, SMC
``steps``                  the steps those engines are assembled from, one idea per module
``particle_filter``        the hand-written filters: paper Alg. 1 (``pf-paper``), resample-move
                           (``pf-bayes``)
``smc``                    BlackJAX adaptive tempered SMC within each attempt (``smc``)
``nuts``                   NumPyro NUTS on the whole history (``nuts``)
``grid``                   the dense-grid reference posterior (``grid``, pose-only models)
``manifold``               importance sampling on the newest touch's contact manifold
                           (``manifold``, pose-only models; precise sensors)
``resampling``             systematic, stratified, multinomial, residual (BlackJAX signature)
``belief``                 ``Belief`` and weighted statistics
``planner``                paper Alg. 2: ``plan_relative_motion``, ``expected_stability`` (eq. 4)
``planning``               the other planners (``info-gain``, ``lookahead``) and the stop rule
``loop``                   the closed loop of Fig. 2: ``find_stable_grasp``, ``run_episodes``
``studies``                comparison, simulation-based calibration, the closed loop at scale
=========================  ===================================================================

The names in ``__all__`` are imported lazily (``probgrasp.inference.make_engine`` loads only
the registry), so importing the package stays cheap.
"""

from __future__ import annotations

from probgrasp._lazy import lazy_exports

__all__ = [
    "Belief", "belief_summary", "EngineInfo", "Engine", "blank_info", "sample_stats",
    "register_engine", "make_engine", "available_engines", "find_stable_grasp", "run_episodes",
    "Episode", "plan_relative_motion", "expected_stability", "grid_posterior",
]

_WHERE = {
    "Belief": "belief", "belief_summary": "belief",
    "EngineInfo": "contract", "Engine": "contract", "blank_info": "contract", "sample_stats": "contract",
    "register_engine": "engines", "make_engine": "engines", "available_engines": "engines",
    "find_stable_grasp": "loop", "run_episodes": "loop", "Episode": "loop",
    "plan_relative_motion": "planner", "expected_stability": "planner",
    "grid_posterior": "grid",
}


__getattr__, __dir__ = lazy_exports(__name__, _WHERE, globals())
