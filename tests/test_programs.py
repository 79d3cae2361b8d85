"""The store of traced programs (``probgrasp.programs``): a later process loads a program instead
of tracing it, gets the same numbers, and never a stale or broken program."""

from __future__ import annotations

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from probgrasp import programs
from probgrasp.inference.contract import EngineInfo
from probgrasp.models import Scenario

# the test_loop.py configuration: one compilation shared with it
SMALL = Scenario().replace(**{"filter.n_particles": 500, "planner.n_particles": 200})


@pytest.fixture
def store(tmp_path, monkeypatch):
    """The store switched on in this process (conftest suspends it), in ``tmp_path``; its
    in-process memo emptied before and after; ``exports``: one entry per program traced and
    exported (jax.jit's own cache would hide a second trace from a counter in the function)."""
    monkeypatch.setattr(programs, "_state", {"active": True, "suspended": None})
    monkeypatch.setattr(programs, "_compilation_cache", lambda: str(tmp_path))
    monkeypatch.delenv(programs.STORE_ENV, raising=False)
    exports = []
    export = programs._export

    def counted(*args):
        exports.append(1)
        return export(*args)

    monkeypatch.setattr(programs, "_export", counted)
    programs._memo.clear()
    yield SimpleNamespace(path=tmp_path / "programs", exports=exports)
    programs._memo.clear()


def _counted():
    """A jitted function of a typed PRNG key and arrays, with a while loop, a cond and random
    draws inside (what the episode is made of), and a NamedTuple of the package and nested
    containers in its result."""
    traced = []

    def f(key, x, y):
        traced.append(1)
        noise = jax.random.normal(key, x.shape)

        def body(c):
            i, v = c
            return i + 1, jax.lax.cond(v.sum() > 0, lambda u: u * 0.5, lambda u: u + 1.0, v)

        n, v = jax.lax.while_loop(lambda c: (c[0] < 20) & (jnp.abs(c[1]).sum() > 1e-3), body, (0, x + noise))
        info = EngineInfo(*(v.sum() * (i + 1) for i in range(len(EngineInfo._fields) - 1)), {"y": y})
        return {"a": v, "n": n, "b": (y, [x + y.sum(), None]), "info": info}

    return jax.jit(f), traced


KEY = jax.random.key(7)


def _same(a, b):
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    assert ta == tb
    for u, v in zip(la, lb, strict=True):
        np.testing.assert_array_equal(np.asarray(u), np.asarray(v))


def test_a_stored_program_is_loaded_not_traced_and_gives_the_same_result(store):
    jitted, _ = _counted()
    fn = programs.stored(jitted, ("test", "counted"))
    x, y = jnp.arange(4.0), jnp.ones(3)
    first = fn(KEY, x, y)
    assert len(list(store.path.glob("*.program"))) == 1 and len(store.exports) == 1
    programs._memo.clear()  # as a new process: only the file is left
    again = fn(KEY, x, y)
    assert len(store.exports) == 1, "a stored program was traced again"
    _same(first, again)
    _same(first, jitted(KEY, x, y))


def test_other_shapes_and_identities_are_other_programs(store):
    jitted, _ = _counted()
    fn = programs.stored(jitted, ("test", "counted"))
    fn(KEY, jnp.arange(4.0), jnp.ones(3))
    fn(KEY, jnp.arange(5.0), jnp.ones(3))
    programs.stored(jitted, ("test", "counted", "other"))(KEY, jnp.arange(4.0), jnp.ones(3))
    assert len(list(store.path.glob("*.program"))) == 3 and len(store.exports) == 3


def test_a_broken_or_foreign_file_is_traced_again_and_replaced(store):
    jitted, _ = _counted()
    fn = programs.stored(jitted, ("test", "counted"))
    x, y = jnp.arange(4.0), jnp.ones(3)
    want = fn(KEY, x, y)
    (path,) = store.path.glob("*.program")
    good = path.read_bytes()
    for junk in (b"not a program", good.replace(b"probgrasp-program-1", b"probgrasp-program-0", 1),
                 good[: len(good) // 2]):
        path.write_bytes(junk)
        programs._memo.clear()
        n = len(store.exports)
        _same(fn(KEY, x, y), want)
        assert len(store.exports) == n + 1
        programs._memo.clear()
        fn(KEY, x, y)  # the file was replaced by a good one
        assert len(store.exports) == n + 1


def test_suspended_switched_off_or_unnamed_means_plain_jit(store, monkeypatch):
    jitted, _ = _counted()
    assert programs.stored(jitted, None) is jitted
    monkeypatch.setenv(programs.STORE_ENV, "off")
    programs.stored(jitted, ("test", "counted"))(KEY, jnp.arange(4.0), jnp.ones(3))
    assert not store.exports
    monkeypatch.delenv(programs.STORE_ENV)
    programs.suspend("a plugin")
    programs.stored(jitted, ("test", "counted"))(KEY, jnp.arange(4.0), jnp.ones(3))
    assert not list(store.path.glob("*.program")) and not store.exports


def test_code_from_outside_the_package_suspends_the_store(monkeypatch):
    from probgrasp.inference import engines

    monkeypatch.setattr(programs, "_state", {"active": True, "suspended": None})
    monkeypatch.setattr(engines, "_REGISTRY", dict(engines._REGISTRY))
    engines.register_engine("builtin-like", lambda model, scenario: None, source="builtin")
    assert programs._state["suspended"] is None
    engines.register_engine("outside", lambda model, scenario: None)
    assert "outside" in programs._state["suspended"]


def test_only_shipped_engines_of_shipped_models_get_a_program_key():
    from probgrasp.inference.engines import make_engine, program_key
    from probgrasp.models import get_model

    engine = make_engine("pf-paper", get_model("paper"), SMALL)
    name, model, scenario, overrides = program_key(engine)
    assert (name, model, scenario) == ("pf-paper", "paper", repr(SMALL))
    import dataclasses

    from probgrasp.models.grasp_model import GraspModel

    alias = dataclasses.replace(get_model("paper"))  # equal but not the registered object
    assert isinstance(alias, GraspModel)
    assert program_key(make_engine("pf-paper", alias, SMALL)) is None

    class Forwarding:  # a wrapper that forwards every attribute to the shipped engine
        def __getattr__(self, name):
            return getattr(engine, name)

    assert program_key(Forwarding()) is None


@pytest.mark.slow  # a compilation of the whole episode (20 s on an empty cache); the small
# program above has its parts
def test_the_episode_from_the_store_is_the_episode_bit_for_bit(store):
    """The demo's path: the scanned episode of a shipped engine, exported, loaded as a later
    process would, against the plain jitted episode."""
    from probgrasp.inference import loop
    from probgrasp.inference.engines import make_engine
    from probgrasp.models import get_model

    model = get_model("paper")
    engine = make_engine("pf-paper", model, SMALL)
    key = jax.random.key(3)
    loop._compiled.cache_clear()
    stored_ep = loop.find_stable_grasp(key, engine, model, SMALL)
    assert len(list(store.path.glob("*.program"))) == 1
    programs._memo.clear()
    loaded = loop.find_stable_grasp(key, engine, model, SMALL)
    assert len(store.exports) == 1
    programs.suspend("the plain path")
    loop._compiled.cache_clear()
    plain = loop.find_stable_grasp(key, engine, model, SMALL)
    loop._compiled.cache_clear()
    _same(loaded, stored_ep)
    _same(loaded, plain)


def test_a_loaded_program_that_fails_to_run_is_traced_again(store, monkeypatch):
    jitted, _ = _counted()
    fn = programs.stored(jitted, ("test", "counted"))
    x, y = jnp.arange(4.0), jnp.ones(3)
    want = fn(KEY, x, y)
    programs._memo.clear()

    def broken(*leaves):
        raise RuntimeError("NOT_FOUND: Function fusion.2 not found")

    load = programs._load
    monkeypatch.setattr(programs, "_load", lambda d, k: (broken, load(d, k)[1]))
    n = len(store.exports)
    _same(fn(KEY, x, y), want)
    assert len(store.exports) == n + 1  # traced and exported again, the file replaced


def test_unreadable_source_means_no_store(store, monkeypatch):
    from pathlib import Path

    def unreadable(self):
        raise PermissionError(self)

    monkeypatch.setattr(programs, "_fingerprint", [])
    monkeypatch.setattr(Path, "read_bytes", unreadable)
    assert programs.code_fingerprint() is None
    assert programs.store_dir() is None


def test_the_environment_is_in_the_key(monkeypatch):
    before = programs._environment()
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=7")
    assert programs._environment() != before


def test_the_episode_key_names_the_model_and_scenario_it_is_traced_with(monkeypatch):
    """``_compiled`` may be handed a scenario other than the engine's: the key is both."""
    from probgrasp.inference import loop
    from probgrasp.inference.engines import make_engine
    from probgrasp.models import get_model

    model = get_model("paper")
    engine = make_engine("pf-paper", model, SMALL)
    other = SMALL.replace(**{"loop.max_attempts": SMALL.loop.max_attempts + 1})
    seen = []
    monkeypatch.setattr(loop, "stored", lambda fn, identity: seen.append(identity) or fn)
    for scenario in (SMALL, other):
        loop._compiled.__wrapped__(engine, model, scenario, True, False)
    assert None not in seen and seen[0] != seen[1]
    assert repr(other) in seen[1]
