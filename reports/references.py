"""Reference posteriors of a run's beliefs: the dense grid of the observations each belief saved.

The figures draw a reference they are given (``figures.overlay.marginals_overlay``); this is
where it is computed.
"""

from __future__ import annotations

from probgrasp.inference.grid import grid_posterior
from probgrasp.models import POSE_SITES, Scenario, get_model
from probgrasp.reports.belief_trees import observations_of, scenario_of

__all__ = ["reference_available", "grid_references"]


def reference_available(scenario: Scenario, model=None) -> bool:
    """Whether :func:`grid_references` can compute a dense-grid reference for this model
    (``inference.grid`` covers pose-only models: latent sites exactly ``(x0, y0, theta0)``)."""
    model = get_model(scenario.model) if model is None else model
    return tuple(model.latent_sites(scenario)) == POSE_SITES


def grid_references(dts, scenario: Scenario | None = None, model=None, *,
                    max_points: int = 2**20) -> dict:
    """``attempt -> GridPosterior``: the dense-grid reference posterior
    (``probgrasp.inference.grid.grid_posterior``) of each belief's saved observations, for
    attempts >= 1; empty where the model is not pose-only.  ``max_points`` (1M cells) keeps
    it to about a second per attempt; the moments agree with the 4M-cell default to ~1e-6."""
    dts = list(dts)
    if not dts:
        return {}
    scenario = scenario_of(dts[0]) if scenario is None else scenario
    model = get_model(scenario.model) if model is None else model
    if not reference_available(scenario, model):
        return {}
    out = {}
    for dt in dts:
        t = int(dt.attrs.get("attempt", 0))
        if t >= 1 and t not in out:
            out[t] = grid_posterior(model, scenario, observations_of(dt, scenario), max_points=max_points)
    return out
