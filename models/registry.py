"""Grasp models selectable by name (scenario ``model = "..."``, CLI ``--model``).

The shipped models are registered here; a user's model registers from their own module with
:func:`register` (a ``--plugin`` file or module) or through the entry-point group
``probgrasp.models`` (``name = "package.module:MODEL"`` naming a :class:`GraspModel`, or
``name = "package.module"`` naming a module that calls :func:`register` when imported), loaded
the first time the registry is read.

The shipped models are imported (with NumPyro) only when one is looked up: their names alone
are light, so that a scenario naming a model validates without JAX.
"""

from __future__ import annotations

import importlib
from types import ModuleType
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from probgrasp.models.grasp_model import GraspModel

__all__ = ["register", "get_model", "available_models", "is_builtin",
           "program_identity", "BUILTIN_MODELS", "ENTRY_POINT_GROUP"]

ENTRY_POINT_GROUP = "probgrasp.models"

# name -> (module, attribute) of each shipped model; _builtin checks the name against the model's
_BUILTIN = {
    "paper": ("probgrasp.models.grasp_model", "PAPER_MODEL"),
    "student-t": ("probgrasp.models.alternatives", "STUDENT_T_MODEL"),
    "unknown-size": ("probgrasp.models.alternatives", "UNKNOWN_SIZE_MODEL"),
    "per-finger-bias": ("probgrasp.models.alternatives", "PER_FINGER_BIAS_MODEL"),
}
BUILTIN_MODELS = tuple(_BUILTIN)

_REGISTRY: dict[str, GraspModel] = {}
_entry_points_loaded = False


def _builtin(name: str) -> None:
    """Import and register the shipped model ``name`` unless something is registered there."""
    if name in _REGISTRY:
        return
    module, attr = _BUILTIN[name]
    model = getattr(importlib.import_module(module), attr)
    if model.name != name:  # pragma: no cover - a renamed shipped model must be renamed here
        raise RuntimeError(f"models.registry: {module}.{attr} is named {model.name!r}, not {name!r}")
    _REGISTRY[name] = model


def register(model: GraspModel, *, replace: bool = False) -> GraspModel:
    """Add ``model`` under ``model.name``; returns it.

    Registering the same model again is a no-op (a plugin file may be imported by several
    commands of one process); a *different* model under a registered name is refused unless
    ``replace``.
    """
    from probgrasp.models.grasp_model import GraspModel

    if not isinstance(model, GraspModel):
        raise TypeError(f"model: register() takes a GraspModel, got {type(model).__name__}")
    if not isinstance(model.name, str) or not model.name or any(c.isspace() or c == "," for c in model.name):
        raise ValueError(f"model: a name must be a non-empty string without spaces or commas, "
                         f"got {model.name!r}")
    if model.name in _BUILTIN and not replace:
        _builtin(model.name)  # a different model under a shipped name is refused below
    old = _REGISTRY.get(model.name)
    if old is not None and not replace and old != model:
        raise ValueError(f"model: a model named {model.name!r} is already registered")
    from probgrasp.programs import suspend

    suspend(f"model {model.name!r} registered")  # its code is not in a stored program's key
    _REGISTRY[model.name] = model
    return model


def is_builtin(model) -> bool:
    """``model`` is the shipped model of its name (none registered over it)."""
    return model.name in _BUILTIN and _REGISTRY.get(model.name) is model


def program_identity(what: str, model, scenario, *extra) -> tuple | None:
    """The ``identity`` of a traced program (:func:`probgrasp.programs.stored`) that is a
    function of the shipped ``model``, ``scenario`` and ``extra`` alone: ``what`` names the
    program; None (never stored) for a model from outside the package or a value whose
    ``repr`` does not say all of it."""
    if not is_builtin(model):
        return None
    text = (what, model.name, repr(scenario), *map(repr, extra))
    return None if any(" at 0x" in t for t in text) else text


def load_entry_point_group(group: str, what: str, registered, handle) -> None:
    """Load every entry point of ``group`` whose name is not in ``registered`` and pass it to
    ``handle(entry_point, obj)``; a plugin that fails to load raises ``ImportError`` naming it.
    Shared by the model and the engine registries."""
    import importlib.metadata

    for ep in importlib.metadata.entry_points(group=group):
        if ep.name in registered:
            continue
        from probgrasp.programs import suspend

        suspend(f"{what} entry point {ep.name!r} loaded")  # its code is not in a program's key
        try:
            obj = ep.load()
        except Exception as e:  # noqa: BLE001 - a broken third-party plugin must be named, not crash
            raise ImportError(f"{what} plugin {ep.name!r} ({ep.value}): cannot be loaded: {e}") from e
        handle(ep, obj)


def _load_entry_points() -> None:
    global _entry_points_loaded
    if _entry_points_loaded:
        return
    _entry_points_loaded = True  # before loading: a plugin may read the registry on import

    def handle(ep, obj):
        from probgrasp.models.grasp_model import GraspModel

        if isinstance(obj, GraspModel):
            register(obj)
        elif not isinstance(obj, ModuleType):
            raise ImportError(f"model plugin {ep.name!r} ({ep.value}): expected a GraspModel or a "
                              f"module that registers one, got {type(obj).__name__}")

    load_entry_point_group(ENTRY_POINT_GROUP, "model", _REGISTRY, handle)


def get_model(name: str) -> GraspModel:
    _load_entry_points()
    if name in _BUILTIN:
        _builtin(name)
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(
            f"model: unknown model {name!r}; available: {', '.join(available_models())}"
        ) from None


def available_models() -> tuple[str, ...]:
    """Registered model names (shipped first, then plugins)."""
    _load_entry_points()
    return tuple(dict.fromkeys((*_BUILTIN, *_REGISTRY)))
