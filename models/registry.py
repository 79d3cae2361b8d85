"""Grasp models selectable by name (scenario ``model = "..."``, CLI ``--model``)."""

from __future__ import annotations

from probgrasp.models.alternatives import LOGISTIC_PLATEAU_MODEL, STUDENT_T_MODEL, UNKNOWN_SIZE_MODEL
from probgrasp.models.grasp_model import PAPER_MODEL, GraspModel

__all__ = ["register", "get_model", "available_models"]

_REGISTRY: dict[str, GraspModel] = {}


def register(model: GraspModel, *, replace: bool = False) -> GraspModel:
    """Add ``model`` under ``model.name``; refuses to shadow a name unless ``replace``."""
    if model.name in _REGISTRY and not replace:
        raise ValueError(f"model: a model named {model.name!r} is already registered")
    _REGISTRY[model.name] = model
    return model


def get_model(name: str) -> GraspModel:
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(
            f"model: unknown model {name!r}; available: {', '.join(available_models())}"
        ) from None


def available_models() -> tuple[str, ...]:
    return tuple(_REGISTRY)


for _m in (PAPER_MODEL, STUDENT_T_MODEL, LOGISTIC_PLATEAU_MODEL, UNKNOWN_SIZE_MODEL):
    register(_m)
