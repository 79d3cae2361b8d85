"""The engine contract: what a belief-update engine declares, returns and records.

This module is the reference for engine authors.  Everything that drives engines -- the closed
loop (:mod:`probgrasp.inference.loop`), the comparison and calibration studies, the DataTree
conversion, the diagnostics and the figures -- reads only what is written here, never an
engine's name.  An engine registered by name (:func:`probgrasp.inference.engines.register_engine`,
or the ``probgrasp.engines`` entry-point group, or a ``--plugin`` module) works with all of them.

What an engine declares (class or instance attributes)
------------------------------------------------------
``name`` : str
    The registry name (``--engine NAME``); stored with every result.
``jittable`` : bool
    ``init``/``update``/``belief`` are pure JAX functions that may be traced (``jit``, ``vmap``
    over replicates and episodes, ``lax.scan`` over attempts).  Otherwise the callers drive the
    engine eagerly (a Python loop over attempts).
``has_evidence`` : bool
    ``update`` returns an estimate of ``log p(T_t | T_1:t-1)`` in
    ``EngineInfo.log_evidence_increment`` and ``Belief.log_evidence`` is the running sum.
``kind`` : :data:`KINDS`
    ``"weighted"``: one run is one weighted (or resampled) particle set; its health is read
    from the weights and the genealogy (Kish ESS before resampling, distinct ancestors), and
    chain diagnostics (R-hat, bulk ESS) exist only across *independent replicates*.
    ``"mcmc"``: one run holds several Markov chains; R-hat, bulk ESS and trace plots apply.
    ``"exact"``: independent draws from a reference posterior (the dense grid); the comparison
    uses an ``exact`` engine as its reference and no sampling diagnostic applies.
``records`` : frozenset of str
    The :class:`EngineInfo` fields the engine fills; the others hold their "not recorded"
    value (``NaN`` for the float fields).  Reports show only recorded fields.
``extra_dims`` : dict, optional
    ``name -> dims`` of every array in ``EngineInfo.extra`` (e.g. ``{"tempering": ("step",)}``);
    the DataTree conversion stores them in ``sample_stats`` with these dims (a leading
    ``chain`` dim is added for stacked replicates).  A ``step`` dim is a fixed-size buffer of
    which only the first ``EngineInfo.steps`` entries are meaningful (jittable engines cannot
    return ragged arrays); :func:`sample_stats` trims it.

How an engine is built
----------------------
A factory registered with :func:`probgrasp.inference.engines.register_engine` is called as
``factory(model, scenario, **overrides)``.  Every command-line option reaches it through
``scenario``, the one documented path: ``--particles N`` sets ``scenario.filter.n_particles``
and ``scenario.smc.n_particles`` (a weighted engine reads its particle count there), ``--seed``,
``--model``, ``--planner`` and ``--stop`` their fields.  ``overrides`` are keyword arguments a
Python caller passes (``make_engine("smc", model, sc, n_particles=500)``, the studies'
``engine_overrides``); the command line passes none.  A factory refuses a configuration it
cannot run with ``ValueError`` naming the field.

:func:`~probgrasp.inference.engines.make_engine` enforces this contract where the engine is
built (:class:`EngineContractError`, one line naming the engine and the field): the declared
attributes (:func:`check_declared`), and for an engine from outside the package the first
results -- ``init``, ``belief`` and ``update`` on a one-attempt buffer traced abstractly
(``jax.eval_shape``, nothing compiled) for a jittable engine; ``init`` and ``belief`` run, and
``update`` checked on its first real call (``infer``, a session, the closed loop), for an
eager one (:func:`check_belief`, :func:`check_info`).  A factory's exception is reported as
that engine's error.

What an engine provides
-----------------------
``init(rng_key) -> state``
    The belief before any attempt (draws from ``model.object_prior``).
``update(rng_key, state, obs) -> (state, EngineInfo)``
    Assimilate every attempt of the history ``obs`` (a fixed-capacity
    :class:`probgrasp.models.Observations`) that the state has not seen yet -- normally the
    newest, slot ``obs.count - 1``.  When nothing is pending (every recorded attempt already
    assimilated) it returns the same belief and an info of the same structure with nothing
    done (``log_evidence_increment`` 0, ``steps`` 0: :func:`blank_info`); engines that redo
    the whole history (the grid, NUTS) return the same posterior again.  Numerical failure is
    reported in the info (``collapsed``, ``converged``), never as NaN in the belief.
``belief(state) -> Belief``
    The particles with leading ``(chain, draw)`` shape on every site, ``log_weights``
    ``(chain, draw)``, ``log_evidence`` and ``collapsed`` ``(chain,)``
    (:class:`probgrasp.inference.belief.Belief`).

Who validates what
------------------
The physics of a reading (a distance within the gripper's stroke, no distance on a finger that
did not touch) is checked where it comes in, before any buffer is built
(:mod:`probgrasp.models.physics`: ``infer``, a session, the Python API, the server).  An
engine's ``update`` validates a *concrete* buffer's values
(:func:`probgrasp.models.observations.validate_buffer`: finite, non-negative); a traced buffer
cannot be checked, and a bad value there shows as weight collapse (``collapsed``).

What callers may rely on
------------------------
* The info type is the same for every engine and its fields have the same meaning; for a
  jittable engine its shapes do not depend on the data (so infos stack under ``scan``/``vmap``).
* A new measurement never changes shapes, so it never recompiles a jittable engine.
* ``collapsed`` follows one rule for weighted engines: ``unexplained`` (a reading no particle
  explains: its best log-likelihood is below ``LOG_LIK_FLOOR``), or (:func:`degenerate`) an
  ESS before resampling / a number of distinct ancestors below :func:`collapse_threshold`
  (1 % of the particles or 20, whichever is larger).
* ``converged`` is False when the engine knows its belief is not what its inner loop aims at,
  for weighted engines whose moves should make the particles independent draws (smc, pf-bayes)
  also when they did not (:mod:`probgrasp.inference.steps.mixing`: the per-coordinate ESS of
  the particles' families below 5 % of N, ``extra["mixing_ess"]``).
"""

from __future__ import annotations

from typing import Any, Literal, NamedTuple, Protocol, runtime_checkable

import jax.numpy as jnp
import numpy as np

from probgrasp.inference.belief import Belief

__all__ = [
    "EngineInfo",
    "Engine",
    "EngineContractError",
    "check_declared",
    "check_belief",
    "check_info",
    "KINDS",
    "INFO_FIELDS",
    "info_to_json",
    "blank_info",
    "collapse_threshold",
    "degenerate",
    "distinct_count",
    "sample_stats",
    "COLLAPSE_FRACTION",
    "COLLAPSE_MIN_PARTICLES",
]

KINDS = ("weighted", "mcmc", "exact")
COLLAPSE_FRACTION = 0.01  # of N: below this ESS / distinct ancestors a weighted belief is collapsed
COLLAPSE_MIN_PARTICLES = 20  # ... or below this many, whichever is larger


class EngineInfo(NamedTuple):
    """What one ``update`` did; one type with the same field names for every engine.

    Every field is a scalar per update (an array of shape ``()``; stacked replicates or
    episodes add leading axes): ``steps`` an integer (``int32``), ``unexplained``,
    ``collapsed`` and ``converged`` booleans, the others floats (``float32``).  ``NaN`` in a
    float field means "not recorded by this engine" (see ``Engine.records``), never a
    numerical failure.
    """

    log_evidence_increment: Any  # log p(T_new | T_old) estimate; not an evidence where has_evidence is False
    ess_before_resampling: Any  # Kish ESS 1/sum(w^2) after weighing by the new attempt, before resampling
    distinct_ancestors: Any  # particles of the population before the update with descendants after it
    distinct_particles: Any  # distinct particle values at the end of the update (after any move)
    max_weight: Any  # largest normalised weight after weighing, before resampling
    acceptance: Any  # mean acceptance of the MCMC moves
    steps: Any  # inner steps: tempering steps, Alg. 1 iterations, MH moves, leapfrog steps, passes
    unexplained: Any  # bool: no particle explains the new reading (weight collapse; tempered in or skipped)
    collapsed: Any  # bool: unexplained, or degenerate (see degenerate)
    converged: Any  # bool: the inner loop reached its goal (schedule at 1, Alg. 1 converged, R-hat ok,
    # the moves mixed: inference.steps.mixing)
    extra: dict  # engine-specific arrays, dims in Engine.extra_dims


INFO_FIELDS = tuple(f for f in EngineInfo._fields if f != "extra")
_FLAG_FIELDS = ("collapsed", "converged", "unexplained")
_INT_FIELDS = ("steps",)


class EngineContractError(ValueError):
    """An engine breaks this contract; the message is ``engine 'NAME': <field>: <what>``."""


def _who(engine, name=None) -> str:
    return f"engine {name or getattr(engine, 'name', None) or type(engine).__name__!r}"


def check_declared(engine, name: str | None = None) -> None:
    """The declared attributes: ``name`` a non-empty str, ``jittable`` / ``has_evidence`` bools,
    ``kind`` in :data:`KINDS`, ``records`` a set of :class:`EngineInfo` fields, ``extra_dims`` a
    dict of dims tuples, ``init`` / ``update`` / ``belief`` callable.  ``name``: the registry
    name, for the message.  Raises :class:`EngineContractError`."""
    who = _who(engine, name)

    def fail(field, what):
        raise EngineContractError(f"{who}: {field}: {what}")

    for attr, typ in (("name", str), ("jittable", bool), ("has_evidence", bool)):
        if not hasattr(engine, attr):
            fail(attr, f"missing; an engine declares {attr} (a {typ.__name__})")
        if not isinstance(getattr(engine, attr), typ):
            fail(attr, f"expected a {typ.__name__}, got {getattr(engine, attr)!r}")
    if not engine.name:
        fail("name", "is empty")
    kind = getattr(engine, "kind", None)
    if kind not in KINDS:
        fail("kind", f"expected one of {', '.join(map(repr, KINDS))}, got {kind!r}")
    if not hasattr(engine, "records"):
        fail("records", f"missing; declare the EngineInfo fields the engine fills (a frozenset of "
             f"{', '.join(INFO_FIELDS)})")
    records = engine.records
    if not isinstance(records, (set, frozenset)) or not all(isinstance(f, str) for f in records):
        fail("records", f"expected a frozenset of EngineInfo field names, got {records!r}")
    unknown = sorted(set(records) - set(INFO_FIELDS))
    if unknown:
        fail("records", f"{', '.join(map(repr, unknown))}: not an EngineInfo field (the fields: "
             f"{', '.join(INFO_FIELDS)})")
    dims = getattr(engine, "extra_dims", {})
    if not isinstance(dims, dict) or not all(
            isinstance(k, str) and isinstance(v, tuple) and all(isinstance(d, str) for d in v)
            for k, v in dims.items()):
        fail("extra_dims", f"expected a dict name -> tuple of dim names, got {dims!r}")
    for method in ("init", "update", "belief"):
        if not callable(getattr(engine, method, None)):
            fail(method, "missing; an engine provides init, update and belief")


def _shape(x) -> tuple:
    return tuple(getattr(x, "shape", np.shape(x)))


def _dtype(x):
    return np.dtype(x.dtype) if hasattr(x, "dtype") else np.asarray(x).dtype


def check_belief(engine, belief, where: str = "belief", name: str | None = None) -> None:
    """A :class:`Belief` with ``(chain, draw)`` leading shape on every site (arrays, tracers or
    ``jax.ShapeDtypeStruct``); raises :class:`EngineContractError` naming the field."""
    who = f"{_who(engine, name)}: {where}"
    if not isinstance(belief, Belief):
        raise EngineContractError(f"{who}: expected a Belief (probgrasp.inference.belief), got "
                                  f"{type(belief).__name__}")
    lw = _shape(belief.log_weights)
    if len(lw) != 2:
        raise EngineContractError(f"{who}: log_weights: expected shape (chain, draw), got {lw}")
    if not isinstance(belief.particles, dict) or not belief.particles:
        raise EngineContractError(f"{who}: particles: expected a dict site -> (chain, draw) array, "
                                  f"got {type(belief.particles).__name__}")
    for site, v in belief.particles.items():
        if _shape(v)[:2] != lw:
            raise EngineContractError(f"{who}: particles[{site!r}]: expected leading shape "
                                      f"(chain, draw) = {lw}, got {_shape(v)}")
    for field in ("log_evidence", "collapsed"):
        if _shape(getattr(belief, field)) != lw[:1]:
            raise EngineContractError(f"{who}: {field}: expected shape (chain,) = {lw[:1]}, got "
                                      f"{_shape(getattr(belief, field))}")


def check_info(engine, info, where: str = "update", name: str | None = None) -> None:
    """An :class:`EngineInfo` with scalar fields of the documented kinds and ``extra`` arrays
    with the dims ``engine.extra_dims`` declares; raises :class:`EngineContractError`."""
    who = f"{_who(engine, name)}: {where}"
    if not isinstance(info, EngineInfo):
        raise EngineContractError(f"{who}: info: expected an EngineInfo (build it with "
                                  f"probgrasp.inference.contract.blank_info), got {type(info).__name__}")
    for field in INFO_FIELDS:
        v = getattr(info, field)
        if _shape(v) != ():
            raise EngineContractError(f"{who}: info.{field}: expected a scalar (shape ()), got shape "
                                      f"{_shape(v)}")
        dt = _dtype(v)
        if field in _FLAG_FIELDS:
            kind, ok = "bool", dt == np.dtype(bool)
        elif field in _INT_FIELDS:
            kind, ok = "integer", np.issubdtype(dt, np.integer)
        else:
            kind, ok = "float", np.issubdtype(dt, np.floating)
        if not ok:
            raise EngineContractError(f"{who}: info.{field}: expected a {kind}, got {dt}")
    if not isinstance(info.extra, dict):
        raise EngineContractError(f"{who}: info.extra: expected a dict, got {type(info.extra).__name__}")
    dims = getattr(engine, "extra_dims", {})
    for key, v in info.extra.items():
        if key not in dims:
            raise EngineContractError(f"{who}: info.extra[{key!r}]: not in extra_dims (declare the "
                                      "dims of every extra array)")
        if len(_shape(v)) != len(dims[key]):
            raise EngineContractError(f"{who}: info.extra[{key!r}]: shape {_shape(v)} does not match "
                                      f"extra_dims {dims[key]}")


def info_to_json(info, index=None, records=None) -> dict:
    """The contract's fields of one update as plain JSON values: NaN ("not recorded") becomes
    ``None``, the flags become bools.  ``index`` picks one update from stacked infos
    (``Episode.info``); ``records`` (the engine's): a field outside it is ``None`` too, flags
    included, so that no output claims a check the engine did not make."""
    import numpy as np

    out = {}
    for f in INFO_FIELDS:
        v = np.asarray(getattr(info, f))
        v = float(v if index is None else v[index])
        unrecorded = records is not None and f not in records
        out[f] = None if unrecorded or np.isnan(v) else (bool(v) if f in _FLAG_FIELDS else v)
    return out


@runtime_checkable
class Engine(Protocol):
    """A belief-update engine (see the module docstring for the full contract)."""

    name: str
    jittable: bool
    has_evidence: bool
    kind: Literal["weighted", "mcmc", "exact"]
    records: frozenset
    extra_dims: dict

    def init(self, rng_key) -> Any: ...

    def update(self, rng_key, state, obs) -> tuple[Any, EngineInfo]: ...

    def belief(self, state): ...


def blank_info(extra: dict | None = None, **fields) -> EngineInfo:
    """An :class:`EngineInfo` with every field "not recorded" except those given.

    Float fields default to NaN (``log_evidence_increment`` to 0), ``steps`` to 0,
    ``unexplained`` and ``collapsed`` to False and ``converged`` to True.
    """
    nan = jnp.full((), jnp.nan, jnp.float32)
    base = dict(
        log_evidence_increment=jnp.zeros((), jnp.float32), ess_before_resampling=nan,
        distinct_ancestors=nan, distinct_particles=nan, max_weight=nan, acceptance=nan,
        steps=jnp.zeros((), jnp.int32), unexplained=jnp.zeros((), bool), collapsed=jnp.zeros((), bool),
        converged=jnp.ones((), bool), extra={} if extra is None else dict(extra),
    )
    unknown = set(fields) - set(base)
    if unknown:
        raise TypeError(f"blank_info: unknown EngineInfo fields {sorted(unknown)}")
    base.update(fields)
    return EngineInfo(**base)


def collapse_threshold(n_particles: int) -> float:
    """ESS / distinct-ancestor count below which ``n_particles`` weighted particles are collapsed."""
    return float(max(COLLAPSE_FRACTION * n_particles, COLLAPSE_MIN_PARTICLES))


def degenerate(ess_before, distinct_ancestors, n_particles: int):
    """The degeneracy half of the collapse rule: ESS or distinct ancestors below the threshold."""
    thr = collapse_threshold(n_particles)
    return (jnp.asarray(ess_before) < thr) | (jnp.asarray(distinct_ancestors) < thr)


def distinct_count(index, n: int | None = None):
    """Number of distinct values in an integer array ``index`` with values in ``[0, n)`` (jittable)."""
    n = index.shape[0] if n is None else n
    return jnp.sum(jnp.zeros((n,), jnp.int32).at[index].max(1)).astype(jnp.float32)


def sample_stats(engine, info: EngineInfo) -> dict:
    """The recorded info of one update as ArviZ ``sample_stats`` entries ``name -> (dims, array)``.

    Contract fields the engine records keep their names (scalars, or ``("chain",)`` for stacked
    replicates); ``extra`` arrays get ``engine.extra_dims`` (plus a leading ``chain`` dim when
    they carry one more axis).  Reads only the contract, never the engine's name.
    """
    import numpy as np

    out = {}
    for field in INFO_FIELDS:
        if field not in engine.records:
            continue
        v = np.asarray(getattr(info, field))
        if v.ndim > 1:
            raise ValueError(f"sample_stats: {field} has shape {v.shape}; expected () or (chains,)")
        out[field] = (("chain",) * v.ndim, v)
    dims_of = getattr(engine, "extra_dims", {}) or {}
    for name, value in (info.extra or {}).items():
        v = np.asarray(value)
        dims = tuple(dims_of.get(name, ()))
        lead = v.ndim - len(dims)
        if lead == 1:
            dims = ("chain", *dims)
        elif lead != 0:
            raise ValueError(f"sample_stats: extra {name!r} has shape {v.shape}; engine.extra_dims "
                             f"declares {dims}")
        if "step" in dims:
            k = int(np.max(np.asarray(info.steps)))
            v = np.take(v, np.arange(min(k, v.shape[dims.index("step")])), axis=dims.index("step"))
        out[name] = (dims, v)
    return out
