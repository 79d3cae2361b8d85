"""The engine registry: a name (CLI ``--engine``, comparison lists, sweep files) -> an engine.

The six shipped engines are registered here; a user's engine registers from their own module
with :func:`register_engine` (a ``--plugin`` file or module) or through the entry-point group
``probgrasp.engines`` (``name = "package.module:factory"``, loaded the first time the registry
is read).  A factory is called as ``factory(model, scenario, **overrides)`` and returns an
object meeting :mod:`probgrasp.inference.contract` (which says how the command line's options
reach it: through ``scenario``), and :func:`make_engine` checks that it does.  This module is the
only place that knows engine names; every caller asks the engine itself (``engine.kind``,
``engine.has_evidence`` ...).

The registry itself imports no JAX (the contract checks do, when an engine is built), so that an
engine name is checked without it: a refusal stays fast.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable
from typing import TYPE_CHECKING, NamedTuple

if TYPE_CHECKING:
    from probgrasp.inference.contract import EngineContractError
    from probgrasp.models.grasp_model import GraspModel
    from probgrasp.models.scenario import Scenario

__all__ = ["EngineSpec", "register_engine", "make_engine", "verify_engine", "available_engines",
           "engine_spec", "BUILTIN_ENGINES", "ENTRY_POINT_GROUP"]

ENTRY_POINT_GROUP = "probgrasp.engines"


class EngineSpec(NamedTuple):
    """A registered engine: its name, factory and a one-line description."""

    name: str
    factory: Callable
    description: str
    source: str  # "builtin", "plugin" or "entry point <value>"


_REGISTRY: dict[str, EngineSpec] = {}
_entry_points_loaded = False


def register_engine(name: str, factory: Callable, *, description: str = "", replace: bool = False,
                    source: str = "plugin") -> EngineSpec:
    """Register ``factory(model, scenario, **overrides) -> engine`` under ``name``.

    Refuses to shadow a registered name unless ``replace``; returns the spec.  May be used as a
    plain call from a plugin module.
    """
    if not isinstance(name, str) or not name or any(c.isspace() or c == "," for c in name):
        raise ValueError(f"engine: a name must be a non-empty string without spaces or commas, "
                         f"got {name!r}")
    if not callable(factory):
        raise TypeError(f"engine {name!r}: the factory must be callable, got {factory!r}")
    if name in _REGISTRY and not replace and _REGISTRY[name].factory is not factory:
        raise ValueError(f"engine: an engine named {name!r} is already registered")
    spec = EngineSpec(name, factory, description or (factory.__doc__ or "").strip().split("\n")[0],
                      source)
    if source != "builtin":
        from probgrasp.programs import suspend

        suspend(f"engine {name!r} registered ({source})")  # its code is not in a program's key
    _REGISTRY[name] = spec
    return spec


def _load_entry_points() -> None:
    global _entry_points_loaded
    if _entry_points_loaded:
        return
    _entry_points_loaded = True  # before loading: a plugin may read the registry on import
    from probgrasp.models.registry import load_entry_point_group

    def handle(ep, obj):
        if callable(obj):
            register_engine(ep.name, obj, source=f"entry point {ep.value}")

    load_entry_point_group(ENTRY_POINT_GROUP, "engine", _REGISTRY, handle)


def available_engines() -> tuple[str, ...]:
    """Registered engine names (shipped first, then plugins)."""
    _load_entry_points()
    return tuple(_REGISTRY)


def engine_spec(name: str) -> EngineSpec:
    _load_entry_points()
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(f"engine: unknown engine {name!r}; available: {', '.join(_REGISTRY)}") from None


def make_engine(name: str, model: GraspModel, scenario: Scenario, **overrides):
    """Build engine ``name`` for ``model`` and ``scenario`` and check it meets the contract.

    ``overrides`` go to the engine's factory (``n_particles=500``, ``kernel="hmc"``,
    ``chains=2`` ...; the command line passes none: its options arrive in ``scenario``).
    Unknown names raise ``ValueError`` listing the registered engines.  An exception of the
    factory, or an engine that breaks the contract, raises
    :class:`~probgrasp.inference.contract.EngineContractError` ``engine 'NAME': <field>: <what>``
    (the declared attributes of every engine; the first results, :func:`verify_engine`, of one
    registered from outside the package, once per configuration in a process -- every engine's
    results are checked again where the loop and the session steps first see them).
    """
    from probgrasp.inference.contract import check_declared

    try:
        spec = engine_spec(name)
    except KeyError as e:
        raise ValueError(e.args[0]) from None
    try:
        engine = spec.factory(model, scenario, **overrides)
    except Exception as e:  # noqa: BLE001 - whatever a plugin raises is that plugin's error
        raise _raised(f"engine {name!r}: factory", e) from e
    check_declared(engine, name)
    _stamp_program_key(engine, spec, name, model, scenario, overrides)
    key = (spec.factory, model, scenario, repr(sorted(overrides.items())))
    if spec.source != "builtin" and key not in _VERIFIED:
        verify_engine(engine, scenario, name)
        _VERIFIED.add(key)
    return engine


_VERIFIED: set = set()  # (factory, model, scenario, overrides) whose engine passed verify_engine


_PROGRAM_KEYS: dict[int, tuple] = {}  # id(engine) -> (weak reference to it, key); by identity


def _stamp_program_key(engine, spec, name, model, scenario, overrides) -> None:
    """Remember what the shipped engine's traced programs are a function of (its name, the
    shipped model's, the scenario, the overrides), for :func:`program_key`; nothing for an
    engine from outside the package or a value without a faithful ``repr``.  Kept beside the
    engine, not on it: a wrapper that forwards attributes to it is not it."""
    from probgrasp.models.registry import program_identity

    if spec.source != "builtin":
        return
    try:
        text = program_identity(name, model, scenario, sorted(overrides.items()))
    except Exception:  # noqa: BLE001 - a model without the registry's attributes: never stored
        return
    if text is None:
        return
    try:
        ref = weakref.ref(engine)
    except TypeError:  # not weakly referenceable: never stored
        return
    _PROGRAM_KEYS[id(engine)] = (ref, text)
    weakref.finalize(engine, _PROGRAM_KEYS.pop, id(engine), None)


def program_key(engine) -> tuple | None:
    """The identity of ``engine``'s traced programs (:mod:`probgrasp.programs`): the shipped
    engine exactly as :func:`make_engine` built it, else None."""
    ref, key = _PROGRAM_KEYS.get(id(engine), (None, None))
    return key if ref is not None and ref() is engine else None


def _raised(who: str, e: Exception) -> EngineContractError:
    from probgrasp.inference.contract import EngineContractError

    text = str(e).splitlines()[0] if str(e) else ""
    return EngineContractError(f"{who} raised {type(e).__name__}" + (f": {text}" if text else ""))


def verify_engine(engine, scenario: Scenario, name: str | None = None) -> None:
    """Check the first results of ``engine`` before any run: ``init``, ``belief`` and ``update``
    on a one-attempt buffer, traced abstractly (``jax.eval_shape``, nothing compiled) for a
    jittable engine; ``init`` and ``belief`` run for an eager one (its ``update`` is checked
    on the first real call).  Raises :class:`EngineContractError` naming the engine and field."""
    import jax
    import jax.numpy as jnp

    from probgrasp.inference.contract import EngineContractError, check_belief, check_info
    from probgrasp.models.observations import Observations

    who = f"engine {name or engine.name!r}"
    obs = Observations.empty(scenario.loop.max_attempts).append(
        jnp.asarray(scenario.prior.mean, jnp.float32), jnp.ones(2), jnp.ones(2, bool), check=False)
    run = jax.eval_shape if engine.jittable else (lambda f, *a: f(*a))

    def call(method, *args):
        try:
            return run(getattr(engine, method), *args)
        except EngineContractError:
            raise
        except Exception as e:  # noqa: BLE001 - a plugin's failure is that plugin's error
            raise _raised(f"{who}: {method}", e) from e

    key = jax.random.key(0)
    state = call("init", key)
    check_belief(engine, call("belief", state), "belief", name)
    if engine.jittable:
        out = call("update", key, state, obs)
        if not (isinstance(out, tuple) and len(out) == 2):
            raise EngineContractError(f"{who}: update: expected (state, EngineInfo), got "
                                      f"{type(out).__name__}")
        check_info(engine, out[1], "update", name)
        check_belief(engine, call("belief", out[0]), "belief after update", name)


# --- the shipped engines (imports are lazy so one broken optional engine cannot break the others)


def _pf_paper(model, scenario, **kw):
    """Hand-written particle filter, the paper's Alg. 1 (re-weigh, resample, jitter to convergence)."""
    from probgrasp.inference.particle_filter import PaperFilterEngine

    return PaperFilterEngine(model, scenario, **kw)


def _pf_bayes(model, scenario, **kw):
    """Hand-written resample-move particle filter (Bayes-correct; random-walk rejuvenation)."""
    from probgrasp.inference.particle_filter import BayesFilterEngine

    return BayesFilterEngine(model, scenario, **kw)


def _smc(model, scenario, **kw):
    """BlackJAX adaptive tempered SMC within each attempt."""
    from probgrasp.inference.smc import SMCEngine

    return SMCEngine(model, scenario, **kw)


def _nuts(model, scenario, **kw):
    """NumPyro NUTS chains on the whole history."""
    from probgrasp.inference.nuts import NUTSEngine

    return NUTSEngine(model, scenario, **kw)


def _manifold(model, scenario, **kw):
    """Importance sampling on the newest touch's contact manifold (exact weights, any noise)."""
    from probgrasp.inference.manifold import ManifoldEngine

    return ManifoldEngine(model, scenario, **kw)


def _grid(model, scenario, **kw):
    """Dense-grid reference posterior over the pose (pose-only models)."""
    from probgrasp.inference.grid import GridEngine

    return GridEngine(model, scenario, **kw)


for _name, _factory in (("pf-paper", _pf_paper), ("pf-bayes", _pf_bayes), ("smc", _smc),
                        ("nuts", _nuts), ("grid", _grid), ("manifold", _manifold)):
    register_engine(_name, _factory, source="builtin")

BUILTIN_ENGINES = tuple(_REGISTRY)
