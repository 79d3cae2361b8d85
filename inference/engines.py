"""Engine factory: a name (CLI ``--engine``, comparison lists) -> an :class:`inference.belief.Engine`."""

from __future__ import annotations

from probgrasp.models.grasp_model import GraspModel
from probgrasp.models.scenario import Scenario

__all__ = ["ENGINE_NAMES", "make_engine"]

ENGINE_NAMES = ("pf-paper", "pf-bayes", "smc", "nuts", "grid")


def make_engine(name: str, model: GraspModel, scenario: Scenario, **overrides):
    """Build engine ``name`` for ``model`` and ``scenario``.

    ``overrides`` go to the engine's constructor (``n_particles=500``, ``kernel="hmc"``,
    ``chains=2`` ...).  Imports are lazy so that a missing optional engine cannot break the others.
    """
    if name in ("pf-paper", "pf-bayes"):
        from probgrasp.inference.particle_filter import ParticleFilterEngine

        return ParticleFilterEngine(model, scenario, mode=name.removeprefix("pf-"), **overrides)
    if name == "smc":
        from probgrasp.inference.smc import SMCEngine

        return SMCEngine(model, scenario, **overrides)
    if name == "nuts":
        from probgrasp.inference.nuts import NUTSEngine

        return NUTSEngine(model, scenario, **overrides)
    if name == "grid":
        from probgrasp.inference.grid import GridEngine

        return GridEngine(model, scenario, **overrides)
    raise ValueError(f"engine: unknown engine {name!r}; available: {', '.join(ENGINE_NAMES)}")
