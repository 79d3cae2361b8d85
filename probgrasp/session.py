"""A grasp session on disk: a robot driving the paper's loop one grasp at a time.

:class:`GraspSession` -- ``plan()`` / ``observe(...)`` one attempt at a time (the pure steps are
:func:`probgrasp.inference.session.plan_attempt` / ``observe_attempt``), saved to a directory
after every step so that each step can be a separate process
(``probgrasp session new|plan|observe|show``).

A session directory::

    session.json          the committed state: scenario, engine, seed, observations, plan, history
    scenario.toml         the scenario (also what ``probgrasp report`` reads)
    plugins.json          the plugins loaded when it was created (see below)
    steps/<t>/state.npz   the engine state after t attempts and the info of the update that made
                          it: their array leaves (``np.savez``)
    steps/<t>/state.json  what state.npz holds: format, engine, leaf shapes and dtypes, the trees
    beliefs/<engine>/attempt-<t>.nc, summary.json
                          derived: the run-directory view of the committed steps (for ``probgrasp
                          report``), the belief after t attempts as an ArviZ DataTree

The commit is cheap and durable: a step writes ``steps/<t>/`` whole (staged in
``steps/.<t>.partial-<pid>``, every file and the directory fsynced, then renamed) and only then
replaces ``session.json`` (an atomic rename, fsynced): that rename is the commit, so a process
killed at any moment leaves the session at the previous step or the next one.  The views are
derived data, never on a step's path: :meth:`GraspSession.refresh_views` rebuilds the missing
ones from the committed steps (``probgrasp report`` calls it; ``session show`` reads
``session.json`` alone).  Every command that changes a session holds an exclusive ``flock`` on
``.lock`` for its whole run (:meth:`probgrasp.rundir.RunDir.lock`, taken before JAX is imported;
``probgrasp serve`` takes it for each step); a second one fails at once, and the holder removes
the staged steps a killed one left.

Safe to open: the state files are data only (arrays read with ``allow_pickle=False`` and JSON;
the tree is rebuilt from the engine's own ``init`` structure and the NamedTuple types of the
engine's module, never from a type named by the file), so reading a session runs none of its
files.  Its recorded plugins are code: they are loaded only by the commands that need the
engine (``session plan`` / ``observe``), only when their sha256 still matches.  Sessions
written before this format (``steps/<t>/state.pkl``) are refused; re-create them with
``probgrasp session new`` and replay the readings (``session.json`` lists them).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import sys
from pathlib import Path

import jax
import numpy as np

from probgrasp.inference.contract import EngineInfo
from probgrasp.inference.engines import available_engines
from probgrasp.inference.errors import SessionError
from probgrasp.inference.planning import lift_decision
from probgrasp.inference.session import (
    built_engine,
    observe_attempt,
    plan_attempt,
    session_keys,
)
from probgrasp.models import get_model, latent_sites
from probgrasp.models.observations import Observations
from probgrasp.models.scenario import declared_outcome
from probgrasp.plugins import write_plugins_json
from probgrasp.reports.datatree import package_versions, recorded_belief_datatree
from probgrasp.reports.io import save_datatree
from probgrasp.rundir import SESSION_FORMAT, RunDir, RunDirBusy, RunDirError, read_session
from probgrasp.summary import recorded_summary

__all__ = ["SessionBusy", "GraspSession", "show_session", "session_lock", "save_state",
           "load_state", "load_step", "plan_line", "observe_line", "PLAN_KEYS",
           "STATE_FORMAT"]
STATE_FORMAT = 1  # steps/<t>/state.json
_FAULT_ENV = "PROBGRASP_FAULT"  # fault injection for the crash tests: kill the process at a point


class SessionBusy(SessionError):
    """Another process holds the session's lock."""


def _fault(point: str) -> None:
    """Crash-test hook: ``PROBGRASP_FAULT=<point>`` kills this process there (SIGKILL)."""
    if os.environ.get(_FAULT_ENV) == point:
        import signal

        os.kill(os.getpid(), signal.SIGKILL)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _atomic_json(path: Path, data) -> None:
    tmp = path.parent / f".{path.name}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=1, allow_nan=False)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


@contextlib.contextmanager
def session_lock(directory):
    """Hold the session's exclusive lock (:meth:`RunDir.lock`) or raise :class:`SessionBusy` at
    once (:class:`SessionError` for a directory that cannot be written)."""
    try:
        with RunDir(directory).lock():
            yield
    except RunDirBusy as e:
        raise SessionBusy(f"session {e}") from None
    except RunDirError as e:
        raise SessionError(f"session {e}") from None


# --- the engine state as data: arrays (npz) and a JSON description of the tree -------------------


def _describe(node, leaves: list) -> dict:
    """The tree ``node`` as JSON (dict / NamedTuple / tuple / list / None nodes); its array
    leaves appended to ``leaves``."""
    if node is None:
        return {"t": "none"}
    if isinstance(node, dict):
        if not all(isinstance(k, str) for k in node):
            raise SessionError(f"state: dict keys must be strings, got {list(node)!r}")
        return {"t": "dict", "k": list(node), "c": [_describe(v, leaves) for v in node.values()]}
    if isinstance(node, tuple) and hasattr(node, "_fields"):
        return {"t": "namedtuple", "name": type(node).__qualname__, "f": list(node._fields),
                "c": [_describe(v, leaves) for v in node]}
    if isinstance(node, (tuple, list)):
        return {"t": type(node).__name__, "c": [_describe(v, leaves) for v in node]}
    py = next((t.__name__ for t in (bool, int, float) if type(node) is t), None)
    leaf = {"t": "leaf", "i": len(leaves), "py": py}
    if jax.dtypes.issubdtype(getattr(node, "dtype", None), jax.dtypes.prng_key):  # a typed key
        leaf["prng"] = str(jax.random.key_impl(node))
        arr = np.asarray(jax.random.key_data(node))
    else:
        arr = np.asarray(node)
    if arr.dtype == object:
        raise SessionError(f"state: a leaf of type {type(node).__name__} is not an array")
    leaves.append(arr)
    return leaf


def _namedtuples(engine, template) -> dict:
    """The NamedTuple types a restored state may hold: those of the engine's ``init`` state and
    those its module defines (an eager engine's state grows after ``update``), by name."""
    found = {}
    for cls in _tree_types(template) + list(vars(sys.modules[type(engine).__module__]).values()):
        if isinstance(cls, type) and issubclass(cls, tuple) and hasattr(cls, "_fields"):
            found.setdefault(cls.__qualname__, cls)
    return found


def _tree_types(node) -> list:
    if isinstance(node, dict):
        return [t for v in node.values() for t in _tree_types(v)]
    if isinstance(node, (tuple, list)):
        return [type(node), *(t for v in node for t in _tree_types(v))]
    return []


def _build(desc, leaves, types, where: str):
    t = desc.get("t") if isinstance(desc, dict) else None
    kids = desc.get("c", []) if isinstance(desc, dict) else []
    if t == "none":
        return None
    if t == "leaf":
        arr = leaves[desc["i"]]
        if desc.get("prng"):
            return jax.random.wrap_key_data(arr, impl=desc["prng"])
        py = {"bool": bool, "int": int, "float": float}.get(desc.get("py"))
        return py(arr.item()) if py else arr
    if t == "dict":
        return {k: _build(c, leaves, types, where) for k, c in zip(desc["k"], kids, strict=True)}
    if t in ("tuple", "list"):
        out = [_build(c, leaves, types, where) for c in kids]
        return tuple(out) if t == "tuple" else out
    if t == "namedtuple":
        cls = types.get(desc.get("name"))
        if cls is None or list(cls._fields) != desc.get("f"):
            raise SessionError(f"{where}: holds a {desc.get('name')!r} that the engine's state "
                               "does not have")
        return cls(*(_build(c, leaves, types, where) for c in kids))
    raise SessionError(f"{where}: unknown node {t!r}")


def save_state(state, npz_path: Path, json_path: Path, engine_name: str, info=None) -> None:
    """Write the engine ``state`` (and the ``info`` of the update that made it, when given) as
    data: the leaves in ``npz_path`` (``np.savez``), the trees and the leaves' shapes and dtypes in
    ``json_path``; both fsynced (the caller renames the step)."""
    leaves: list = []
    tree = _describe(jax.device_get(state), leaves)
    info_tree = None if info is None else _describe(jax.device_get(info), leaves)
    with open(npz_path, "wb") as f:
        np.savez(f, **{f"leaf_{i}": a for i, a in enumerate(leaves)})
        f.flush()
        os.fsync(f.fileno())
    doc = {"format": STATE_FORMAT, "kind": "probgrasp-engine-state", "engine": engine_name,
           "n_leaves": len(leaves), "shapes": [list(a.shape) for a in leaves],
           "dtypes": [a.dtype.str for a in leaves], "tree": tree, "info": info_tree}
    with open(json_path, "w") as f:
        json.dump(doc, f, allow_nan=False)
        f.flush()
        os.fsync(f.fileno())


def _read_state_files(engine, npz_path: Path, json_path: Path):
    """``(doc, leaves)`` of a state :func:`save_state` wrote, checked against each other."""
    try:
        doc = json.loads(Path(json_path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise SessionError(f"{json_path}: not a probgrasp engine state ({e})") from None
    if not isinstance(doc, dict) or doc.get("kind") != "probgrasp-engine-state":
        raise SessionError(f"{json_path}: not a probgrasp engine state")
    if doc.get("format") != STATE_FORMAT:
        raise SessionError(f"{json_path}: format {doc.get('format')!r} is not supported (this "
                           f"probgrasp reads {STATE_FORMAT})")
    if doc.get("engine") != engine.name:
        raise SessionError(f"{json_path}: the state of engine {doc.get('engine')!r}, not {engine.name!r}")
    n = doc.get("n_leaves")
    if not (isinstance(n, int) and isinstance(doc.get("tree"), dict)
            and all(isinstance(doc.get(k), list) and len(doc[k]) == n for k in ("shapes", "dtypes"))):
        raise SessionError(f"{json_path}: n_leaves, shapes, dtypes or tree missing or inconsistent")
    try:
        with np.load(npz_path, allow_pickle=False) as z:
            leaves = [z[f"leaf_{i}"] for i in range(n)]
            if sorted(z.files) != sorted(f"leaf_{i}" for i in range(n)):
                raise ValueError(f"holds {len(z.files)} arrays, {json_path.name} says {n}")
    except (OSError, ValueError, KeyError, TypeError, EOFError) as e:
        reason = str(e).splitlines()[0] if str(e) else type(e).__name__
        if "pickled" in reason:  # numpy's own hint would be to load it unsafely: never
            reason = "it holds pickled objects; a state is arrays only, refused"
        raise SessionError(f"{npz_path}: not the arrays of an engine state ({reason})") from None
    for i, a in enumerate(leaves):
        if list(a.shape) != doc["shapes"][i] or a.dtype.str != doc["dtypes"][i]:
            raise SessionError(f"{npz_path}: leaf {i} is {a.dtype.str}{list(a.shape)}, "
                               f"{json_path.name} says {doc['dtypes'][i]}{doc['shapes'][i]}")
    return doc, leaves


def load_state(engine, key, npz_path: Path, json_path: Path):
    """The state :func:`save_state` wrote, rebuilt for ``engine`` (data only: no pickle, no type
    named by the file); :class:`SessionError` naming the file when it is not what it should be.
    Leaves where the tree is that of ``jax.eval_shape(engine.init, key)`` must match its shapes
    and dtypes."""
    return load_step(engine, key, npz_path, json_path)[0]


def load_step(engine, key, npz_path: Path, json_path: Path):
    """``(state, info)`` that :func:`save_state` wrote (:func:`load_state`); ``info``, the
    :class:`~probgrasp.inference.contract.EngineInfo` of the update that made the state, is None
    for the prior (or a state saved without one)."""
    doc, leaves = _read_state_files(engine, npz_path, json_path)
    template = jax.eval_shape(engine.init, key)
    try:
        state = _build(doc["tree"], leaves, _namedtuples(engine, template), str(json_path))
    except (KeyError, IndexError, TypeError, ValueError) as e:
        raise SessionError(f"{json_path}: tree: malformed ({type(e).__name__}: {e})") from None
    t_leaves, t_def = jax.tree_util.tree_flatten(template)
    s_leaves, s_def = jax.tree_util.tree_flatten(state)
    if s_def == t_def:  # the init structure (every jittable engine): shapes and dtypes fixed
        for i, (a, b) in enumerate(zip(s_leaves, t_leaves, strict=True)):
            a = a if hasattr(a, "dtype") else np.asarray(a)  # a typed key has no numpy form
            if a.shape != tuple(b.shape) or (not getattr(b, "weak_type", False) and a.dtype != b.dtype):
                raise SessionError(f"{npz_path}: leaf {i} is {a.dtype}{list(a.shape)}; engine "
                                   f"{engine.name} expects {b.dtype}{list(b.shape)}")
    if doc.get("info") is None:
        return state, None
    types = {**_namedtuples(engine, None), EngineInfo.__qualname__: EngineInfo}
    try:
        info = _build(doc["info"], leaves, types, str(json_path))
    except (KeyError, IndexError, TypeError, ValueError) as e:
        raise SessionError(f"{json_path}: info: malformed ({type(e).__name__}: {e})") from None
    if not isinstance(info, EngineInfo):
        raise SessionError(f"{json_path}: info: not an EngineInfo")
    return state, info


class GraspSession:
    """The paper's loop driven from outside, one attempt at a time.

    >>> s = GraspSession.create("runs/session", load_scenario("paper"), "smc")   # doctest: +SKIP
    >>> while not (plan := s.plan())["stop"]:                                     # doctest: +SKIP
    ...     d1, d2, t1, t2 = robot.grasp(plan["grasp"])  # execute, read the fingers
    ...     s.observe(d1, d2, touched1=t1, touched2=t2)  # saves the session
    >>> robot.lift(plan["grasp"])                                                 # doctest: +SKIP

    ``plan()`` runs Alg. 2 on the current belief and returns ``{"attempt", "grasp", "p_stable",
    "stop", "reason"}``; ``observe`` records the reading of the planned grasp (or of ``grasp=``
    when the robot executed another) and updates the belief.  With a ``directory`` every step is
    saved before it returns (atomically; see the module docstring); :meth:`load` rebuilds the
    same session, bit for bit, in another process.
    """

    def __init__(self, scenario, engine="pf-paper", *, seed: int | None = None, directory=None,
                 plugins=None, _restore=None):
        self.scenario = scenario
        self.model = get_model(scenario.model)
        self.engine_name = engine if isinstance(engine, str) else engine.name
        self.engine = built_engine(engine, self.model, scenario) if isinstance(engine, str) else engine
        self.seed = int(scenario.seed if seed is None else seed)
        self.directory = None if directory is None else Path(directory)
        self.plugins = list(plugins or [])
        self.sites = latent_sites(self.model, scenario)
        self._k_init, self._k_loop = session_keys(self.seed)
        cap = scenario.loop.max_attempts
        if _restore is None:
            self._state = self.engine.init(self._k_init)
            self._obs = Observations.empty(cap)
            self.history: list[dict] = []
            self.pending_plan: dict | None = None
        else:
            self._state, self._obs, self.history, self.pending_plan = _restore
        # (state, info) after each step this object made or loaded; index = attempts seen
        self._states = [None] * self.n_attempts + [(self._state, None)]

    # -- construction ----------------------------------------------------------------------
    @classmethod
    def create(cls, directory, scenario, engine="pf-paper", *, seed=None, plugins=None,
               force: bool = False) -> GraspSession:
        """A new session saved in ``directory`` (which must not hold one, unless ``force``)."""
        directory = Path(directory)
        if directory.exists() and not directory.is_dir():
            raise SessionError(f"session {directory}: exists and is not a directory")
        if directory.is_dir() and any(directory.iterdir()) and not force:
            raise SessionError(f"session {directory}: already exists and is not empty; pass --force "
                               "to replace it")
        s = cls(scenario, engine, seed=seed, directory=directory, plugins=plugins)
        stage = directory.parent / f".{directory.name}.new-{os.getpid()}"
        shutil.rmtree(stage, ignore_errors=True)
        stage.mkdir(parents=True)
        try:
            staged = RunDir(stage)
            staged.write_text(staged.scenario_file, scenario.to_toml())
            write_plugins_json(stage, s.plugins)
            s.directory = stage
            s._write_step(0)
            s._commit()
            s.refresh_views()  # the prior's view: what `session show` reads before any attempt
            s.directory = directory
            if directory.exists():
                shutil.rmtree(directory)
            os.replace(stage, directory)
        except BaseException:
            shutil.rmtree(stage, ignore_errors=True)
            raise
        return s

    @classmethod
    def load(cls, directory) -> GraspSession:
        """The session saved in ``directory`` (its plugins must be loaded already: the CLI
        loads the ones recorded in ``plugins.json``)."""
        from probgrasp.models import Scenario, ScenarioError

        directory = Path(directory)
        run = RunDir(directory)
        rec = read_session(directory)
        try:
            scenario = Scenario.from_toml(rec["scenario"])
        except ScenarioError as e:
            raise SessionError(f"session {directory}: {run.session_file.name}: scenario: {e}") from None
        if rec["engine"] not in available_engines():
            raise SessionError(f"session {directory}: engine {rec['engine']!r} is not registered (a "
                               "plugin's whose plugins.json record is gone?)")
        step = run.inside(run.step_dir(rec["step"]))
        npz, desc = (run.inside(p) for p in run.step_files(step))
        session = cls(scenario, rec["engine"], seed=rec["seed"], directory=directory,
                      plugins=rec.get("plugins") or [], _restore=(None, None, [], None))
        state, info = load_step(session.engine, session._k_init, npz, desc)
        cap = scenario.loop.max_attempts
        obs = Observations.empty(cap)
        for a in rec["history"]:
            obs = obs.append(a["grasp"], a["distance"], a["touched"])
            if a.get("observed_stable") is not None:
                obs = obs.with_outcome(a["attempt"] - 1, float(a["observed_stable"]))
        session._state, session._obs = state, obs
        session.history, session.pending_plan = list(rec["history"]), rec.get("pending_plan")
        session._states = [None] * session.n_attempts + [(state, info)]
        return session

    # -- state -----------------------------------------------------------------------------
    @property
    def belief(self):
        """The current belief (:class:`probgrasp.inference.Belief`)."""
        return self.engine.belief(self._state)

    @property
    def observations(self) -> Observations:
        return self._obs

    @property
    def n_attempts(self) -> int:
        return len(self.history)

    def header(self) -> dict:
        """What the session is (the line ``probgrasp session new`` prints)."""
        return {"session": None if self.directory is None else str(self.directory),
                "scenario": self.scenario.name, "model": self.scenario.model,
                "outcome": self.scenario.stability.outcome, "engine": self.engine_name, "seed": self.seed,
                "max_attempts": self.scenario.loop.max_attempts}

    def status(self) -> dict:
        """``{"stop", "reason"}``: stop once the last grasp is believed stable (Alg. 1 line 14) or
        was observed stable, never at a grasp observed to fail
        (:func:`~probgrasp.inference.planning.lift_decision`), or at the attempt cap."""
        if self.history:
            last = self.history[-1]
            stop, reason = lift_decision(last["believed_stable"], last.get("observed_stable"))
            if stop:
                return {"stop": True, "reason": reason}
        if self.n_attempts >= self.scenario.loop.max_attempts:
            return {"stop": True, "reason": "attempt-cap"}
        return {"stop": False, "reason": None}

    # -- the loop --------------------------------------------------------------------------
    def plan(self) -> dict:
        """The next grasp (Alg. 2 on the current belief), or the grasp to lift at when stopping.

        Returns ``{"attempt", "grasp", "p_stable", "stop", "reason"}``: ``attempt`` is the
        1-based number of the grasp proposed; when ``stop`` is true it is the last attempt made
        and ``grasp`` / ``p_stable`` are that grasp and its ``P(S)`` under the current belief.
        The plan is remembered (and saved) so that ``observe`` can refer to it.
        """
        st = self.status()
        if st["stop"] and self.history:
            last = self.history[-1]
            out = {"attempt": last["attempt"], "grasp": list(last["grasp"]),
                   "p_stable": float(last["p_stable"]), **st}
            return out
        out = plan_attempt(self.model, self.scenario, self.belief, self._k_loop, self.n_attempts)
        self.pending_plan = out
        if self.directory is not None:
            self._commit()
        return out

    def observe(self, d1, d2, *, touched1=True, touched2=True, stable=None, grasp=None,
                force: bool = False) -> dict:
        """Record the readings of the planned grasp (or of ``grasp``) and update the belief.

        ``stable``: the observed outcome of lifting at this grasp (0/1), when the robot tried;
        it conditions the belief through the stability model.  Returns the attempt's record
        (readings, belief mean/sd, P(S) of the grasp, diagnostics).  Saved before it returns.
        The lift a stop recommends (``believed-stable``) is recorded as the next attempt at the
        grasp it names, with the readings of the fingers closing there and ``stable``, the
        outcome; any other attempt after a stop (:meth:`status`) is refused unless ``force``.
        """
        t = self.n_attempts
        cap = self.scenario.loop.max_attempts
        if t >= cap:
            raise SessionError(f"session: full: {t} attempts made, the cap loop.max_attempts is {cap}")
        st = self.status()
        lift = st["reason"] == "believed-stable" and stable is not None and grasp is None
        if lift:  # the robot lifted where the stop said: its outcome is the fact the loop waits for
            grasp = self.history[-1]["grasp"]
        elif st["stop"] and not force:
            raise SessionError(f"session: stopped: the loop stopped after attempt {t} ({st['reason']}); "
                               "record the lift there with --stable 0/1, or pass --force to record "
                               "another attempt")
        planned = grasp is None
        if planned:
            if self.pending_plan is None or self.pending_plan.get("attempt") != t + 1:
                raise SessionError("session: no planned grasp to observe; run plan first or give the "
                                   "grasp the robot executed (--grasp x,y,theta)")
            grasp = self.pending_plan["grasp"]
        planned_p = self.pending_plan["p_stable"] if planned else None
        state, obs, info, row = observe_attempt(self.engine, self.model, self.scenario, self._state,
                                                self._obs, self._k_loop, grasp, d1, d2, touched1=touched1,
                                                touched2=touched2, stable=stable, planned_p=planned_p)
        self._state, self._obs = state, obs
        self._states[t + 1:] = [(state, info)]
        self.history.append(row)  # with the stop rule's verdict, once (status() reads it back)
        self.pending_plan = None
        if self.directory is not None:  # the cheap commit; the views wait for refresh_views
            self._write_step(t + 1)
            _fault("before-commit")
            self._commit()
            _fault("after-commit")
        return row

    # -- persistence -----------------------------------------------------------------------
    def save(self, directory=None) -> Path:
        """Save the session to ``directory`` (default: its own) and return the directory.

        A session already on disk is copied whole (every step's state); an in-memory one writes
        the states it kept.  The copy is then this session's directory.
        """
        if directory is None:
            if self.directory is None:
                raise SessionError("session: no directory to save to; pass one")
            self._commit()
            self.refresh_views()
            return self.directory
        directory = Path(directory)
        if self.directory is not None and directory.resolve() == self.directory.resolve():
            return self.save()
        if directory.exists() and (not directory.is_dir() or any(directory.iterdir())):
            raise SessionError(f"session {directory}: already exists and is not empty")
        if self.directory is not None:
            shutil.copytree(self.directory, directory,
                            ignore=shutil.ignore_patterns(".lock", ".*tmp*", ".*.partial-*"))
            self.directory = directory
        else:
            directory.mkdir(parents=True, exist_ok=True)
            run = RunDir(directory)
            run.write_text(run.scenario_file, self.scenario.to_toml())
            write_plugins_json(directory, self.plugins)
            self.directory = directory
            for t in range(self.n_attempts + 1):
                self._write_step(t)
        return self.save()

    def _write_step(self, t: int) -> None:
        """Write ``steps/<t>/`` (the engine state after ``t`` attempts and the info of the update
        that made it) whole: staged, fsynced, then renamed."""
        state, info = self._states[t]
        run = RunDir(self.directory)
        run.steps_dir.mkdir(exist_ok=True)
        final = run.step_dir(t)
        stage = final.parent / f".{final.name}.partial-{os.getpid()}"
        shutil.rmtree(stage, ignore_errors=True)
        stage.mkdir()
        save_state(state, *RunDir.step_files(stage), self.engine_name, info)
        _fsync_dir(stage)
        if final.exists():  # left by a step killed before its commit: never committed
            shutil.rmtree(final)
        os.replace(stage, final)
        _fsync_dir(final.parent)  # the rename itself durable before session.json names the step

    def _record(self) -> dict:
        return {
            "format": SESSION_FORMAT,
            "kind": "probgrasp-session",
            "engine": self.engine_name,
            "seed": self.seed,
            "rng_key": [int(v) for v in np.asarray(jax.random.key_data(jax.random.key(self.seed)))],
            "scenario": self.scenario.to_toml(),
            "plugins": self.plugins,
            "step": self.n_attempts,
            "history": self.history,
            "pending_plan": self.pending_plan,
            "status": self.status(),
            "versions": package_versions(),
        }

    def _commit(self) -> None:
        _atomic_json(RunDir(self.directory).session_file, self._record())

    def summary(self) -> dict:
        return recorded_summary("session", self.engine, self.scenario, self.seed, self.sites, self.history,
                                versions=package_versions(), status=self.status(),
                                pending_plan=self.pending_plan)

    def refresh_views(self) -> None:
        """Build the derived data of the committed steps: ``beliefs/<engine>/attempt-<t>.nc`` (the
        belief after ``t`` attempts as a DataTree, rebuilt from ``steps/<t>/``) where missing, and
        ``summary.json``.  A step is never changed once committed, so a view once written stays
        true; ``probgrasp report`` calls this before reading them."""
        if self.directory is None:
            return
        run = RunDir(self.directory)
        run.belief_dir(self.engine_name).mkdir(parents=True, exist_ok=True)
        for t in range(self.n_attempts + 1):
            dst = run.belief_file(self.engine_name, t)
            if dst.exists():
                continue
            if self._states[t] is not None:
                state, info = self._states[t]
            else:
                npz, desc = (run.inside(p) for p in RunDir.step_files(run.step_dir(t)))
                state, info = load_step(self.engine, self._k_init, npz, desc)
            tree = recorded_belief_datatree(self.engine, self.model, self.scenario, self._obs, t, self.seed,
                                            self.engine.belief(state), info)
            save_datatree(tree, dst)  # atomic: a view is whole or absent
        for _, t, old in run.belief_files(self.engine_name):  # beliefs of steps never committed
            if t > self.n_attempts:
                old.unlink()
        run.write_record("session", self.summary())


PLAN_KEYS = ("attempt", "grasp", "p_stable", "stop", "reason")


def plan_line(plan: dict) -> dict:
    """The part of :meth:`GraspSession.plan` a robot program is given (``session plan``, serve)."""
    return {k: plan[k] for k in PLAN_KEYS}


def observe_line(session: GraspSession, row: dict) -> dict:
    """The part of an attempt's record (:meth:`GraspSession.observe`) a robot program is given,
    with the session's status (``session observe``, serve); ``unexplained`` is None for an engine
    that does not record it."""
    unexplained = row["unexplained"] if "unexplained" in session.engine.records else None
    return {"attempt": row["attempt"], "grasp": row["grasp"], "belief_mean": row["belief_mean"],
            "belief_sd": row["belief_sd"], "p_stable": row["p_stable"], "unexplained": unexplained,
            **session.status()}


def _belief_block(row: dict) -> dict:
    return {"mean": row["belief_mean"], "sd": row["belief_sd"],
            "mass_theta0_positive": row["mass_theta0_positive"], "log_evidence": row["log_evidence"]}


def _prior_block(run: RunDir, engine: str) -> dict:
    """The prior's weighted moments from its view, ``beliefs/<engine>/attempt-0.nc`` (written
    when the session was created; numpy on the saved particles)."""
    from probgrasp.reports.io import load_datatree

    path = run.belief_file(engine, 0)
    try:
        dt = load_datatree(path)
        ps = dt["particles"].to_dataset()
        sites = list(dt["posterior"].data_vars)
        lw = np.asarray(ps["log_weight"].values, float).reshape(-1)
        vals = {k: np.asarray(ps[k].values, float).reshape(-1) for k in sites}
    except (OSError, ValueError, KeyError) as e:
        raise SessionError(f"{path}: unreadable belief ({str(e).splitlines()[0]})") from None
    w = np.exp(lw - lw.max())
    w /= w.sum()
    mean = {k: float(np.sum(w * v)) for k, v in vals.items()}
    sd = {k: float(np.sqrt(max(np.sum(w * (v - mean[k]) ** 2), 0.0))) for k, v in vals.items()}
    has_ev = bool(int(dt.attrs.get("has_evidence", 0)))
    return {"mean": mean, "sd": sd,
            "mass_theta0_positive": float(np.sum(w * (vals["theta0"] > 0))) if "theta0" in vals else None,
            "log_evidence": float(np.mean(ps["log_evidence"].values)) if has_ev else None}


def show_session(directory) -> dict:
    """History, current belief and status of the session in ``directory`` as plain JSON, from its
    files alone: no engine is built and no plugin is loaded (``probgrasp session show``)."""
    import tomllib

    directory = Path(directory)
    rec = read_session(directory)
    history = rec["history"]
    try:  # the scenario as data: its model may be a plugin's, which show does not load
        scen = tomllib.loads(rec["scenario"])
    except (tomllib.TOMLDecodeError, TypeError) as e:
        raise SessionError(f"session {directory}: session.json: scenario: {e}") from None
    status = rec.get("status") or {}
    return {
        "session": str(directory), "scenario": scen.get("name"), "model": scen.get("model"),
        "outcome": declared_outcome(scen),  # the event P(S) predicts
        "engine": rec["engine"], "seed": rec["seed"], "attempts": history, "n_attempts": len(history),
        "max_attempts": (scen.get("loop") or {}).get("max_attempts"), "pending_plan": rec.get("pending_plan"),
        "belief": _belief_block(history[-1]) if history else _prior_block(RunDir(directory), rec["engine"]),
        "stop": status.get("stop"), "reason": status.get("reason"),
    }


