"""Measurements from outside: a recorded sequence, or a robot driving the loop one grasp at a time.

The paper's loop (Fig. 2) with the gripper outside the package: the planner proposes a grasp,
a real robot executes it and reports the finger readings, the belief is updated on them, and
the loop stops when the grasp just made is believed stable.  Two ways in:

* :func:`infer_recording` -- every attempt of a :class:`probgrasp.models.Recording` in order,
  the belief after each (``probgrasp infer``);
* :class:`GraspSession` -- ``plan()`` / ``observe(...)`` one attempt at a time, saved to a
  directory after every step so that each step can be a separate process
  (``probgrasp session new|plan|observe|show``).

Keys follow the closed loop (:func:`probgrasp.inference.loop.attempt_step`): from the seed's key
``k_init, k_loop = split(key)``, the prior is ``engine.init(k_init)`` and attempt ``t`` plans with
the first half of ``split(fold_in(k_loop, t))[0]`` and updates with ``split(fold_in(k_loop, t))[1]``,
so a session fed the simulator's readings plans the same grasps as ``find_stable_grasp``.

A session directory::

    session.json          the committed state: scenario, engine, seed, observations, plan, history
    scenario.toml         the scenario (also what ``probgrasp report`` reads)
    plugins.json          the plugins loaded when it was created (loaded again on every step)
    steps/<t>/state.pkl   the engine state after t attempts (``jax.device_get`` of it, pickled)
    steps/<t>/belief.nc   the belief after t attempts as an ArviZ DataTree
    beliefs/<engine>/attempt-<t>.nc, summary.json
                          the run-directory view of the committed steps (for ``probgrasp report``)

A step writes ``steps/<t>/`` whole (staged, then renamed) and only then replaces
``session.json`` (an atomic rename): that rename is the commit, so a process killed at any
moment leaves the session at the previous step or the next one.  The views are rebuilt from
``session.json`` after every commit and before every read.  Every command that changes a session
holds an exclusive ``flock`` on ``.lock`` for its whole run; a second one fails at once
(:class:`SessionBusy`).  The state files are pickles: open only sessions you created.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import pickle
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from probgrasp.inference.belief import belief_summary, flat_particles
from probgrasp.inference.contract import info_to_json
from probgrasp.inference.planner import expected_stability
from probgrasp.inference.planning import plan_grasp, stop_rule
from probgrasp.models import latent_sites
from probgrasp.models.observations import MeasurementError, Observations, check_measurement

__all__ = [
    "SessionError", "SessionBusy", "GraspSession", "infer_recording", "RecordedRun",
    "attempt_keys", "session_keys", "SESSION_FILE", "FORMAT",
]

SESSION_FILE = "session.json"
FORMAT = 1
_FAULT_ENV = "PROBGRASP_FAULT"  # fault injection for the crash tests: kill the process at a point


class SessionError(RuntimeError):
    """A session directory is missing, corrupt, full, or used out of order; the message says why."""


class SessionBusy(SessionError):
    """Another process holds the session's lock."""


# --- keys and the per-attempt step ------------------------------------------------------------


def session_keys(seed: int):
    """``(k_init, k_loop)`` of a run with ``seed`` (as the closed loop splits its key)."""
    return tuple(jax.random.split(jax.random.key(int(seed))))


def attempt_keys(k_loop, t: int):
    """``(k_plan, k_update)`` of attempt slot ``t`` (0-based), as :func:`loop.attempt_step`."""
    k_plan, k_upd = jax.random.split(jax.random.fold_in(k_loop, int(t)))
    return k_plan, k_upd


@functools.lru_cache(maxsize=16)
def _built_engine(name: str, model, scenario):
    """One engine object per (name, model, scenario) in a process, so sessions of the same
    scenario share its compiled functions (engines hold configuration only, no state)."""
    from probgrasp.inference.engines import make_engine

    return make_engine(name, model, scenario)


@functools.lru_cache(maxsize=16)
def _updater(engine):
    """``engine.update`` compiled once per engine object (jittable engines); the data are
    arguments, so a new reading never recompiles."""
    return jax.jit(engine.update) if engine.jittable else engine.update


@functools.lru_cache(maxsize=16)
def _assessor(model, scenario):
    def assess(belief, grasp):
        parts, lw = flat_particles(belief)
        return expected_stability(model, scenario, parts, lw, grasp), belief_summary(belief)

    return jax.jit(assess)


def _believed_stable(session, last) -> bool:
    """The scenario's stop rule (``stability.stop``) on the last attempt, with the loop's keys."""
    parts, lw = flat_particles(session.belief)
    k_upd = attempt_keys(session._k_loop, session.n_attempts - 1)[1]
    stop, _ = _stop_rule(k_upd, session.model, session.scenario, parts, lw,
                         jnp.asarray(last["p_stable"], jnp.float32), jnp.asarray(last["grasp"], jnp.float32))
    return bool(stop)


_stop_rule = jax.jit(stop_rule, static_argnums=(1, 2))


@functools.lru_cache(maxsize=16)
def _planner(model, scenario):
    def plan(key, belief):
        parts, lw = flat_particles(belief)
        return plan_grasp(key, model, scenario, parts, lw)  # planner.kind (inference/planning.py)

    return jax.jit(plan)


def _belief_record(engine, model, scenario, belief, grasp) -> dict:
    """Belief summary after an update and ``P(S|G, belief)`` of ``grasp`` (plain Python)."""
    sites = latent_sites(model, scenario)
    p, summ = _assessor(model, scenario)(belief, jnp.asarray(grasp, jnp.zeros(()).dtype))
    summ = jax.device_get(summ)
    rec = {
        "belief_mean": {s: float(summ["mean"][s]) for s in sites},
        "belief_sd": {s: float(summ["sd"][s]) for s in sites},
        "mass_theta0_positive": (float(summ["mass_theta0_positive"])
                                 if "mass_theta0_positive" in summ else None),
        "p_stable": float(p),
        "ess": float(summ["ess"]),
        "log_evidence": float(np.mean(np.asarray(belief.log_evidence))) if engine.has_evidence else None,
    }
    return rec


def _assimilate(engine, model, scenario, state, obs: Observations, t: int, k_upd):
    """Update ``state`` on attempt ``t`` of ``obs``; returns ``(state, info, belief, record)``."""
    state, info = _updater(engine)(k_upd, state, obs.upto(t + 1))
    info = jax.device_get(info)
    belief = engine.belief(state)
    if bool(np.any(np.asarray(belief.collapsed))) and not np.all(np.isfinite(np.asarray(belief.log_weights))):
        raise SessionError(f"attempt {t + 1}: the belief has no finite weights after the update")
    rec = _belief_record(engine, model, scenario, belief, np.asarray(obs.grasp[t]))
    rec.update(info_to_json(info))
    rec["collapsed"] = bool(np.any(np.asarray(belief.collapsed)))
    return state, info, belief, rec


def _attempt_row(obs: Observations, t: int) -> dict:
    o = jax.device_get(obs)
    return {
        "attempt": t + 1,
        "grasp": [float(v) for v in o.grasp[t]],
        "distance": [float(v) for v in o.distance[t]],
        "touched": [bool(v) for v in o.touched[t]],
        "stable": int(o.outcome[t]) if bool(o.outcome_mask[t]) else None,
    }


# --- a recorded sequence ---------------------------------------------------------------------


class RecordedRun:
    """The beliefs after each attempt of a recording: ``beliefs[0]`` is the prior."""

    def __init__(self, engine, model, scenario, obs, seed, beliefs, infos, attempts, plans=None):
        self.engine, self.model, self.scenario, self.obs, self.seed = engine, model, scenario, obs, seed
        self.beliefs, self.infos, self.attempts = beliefs, infos, attempts
        self.plans = plans or [None] * len(beliefs)

    @property
    def final_belief(self):
        return self.beliefs[-1]

    def summary(self, *, source: str, versions: dict | None = None, observations_file=None) -> dict:
        """``summary.json`` of the run: no ground truth anywhere (the data came from outside)."""
        return recorded_summary(self.engine, self.model, self.scenario, self.seed, self.attempts,
                                source=source, versions=versions, observations_file=observations_file)

    def datatrees(self):
        """One ArviZ DataTree per belief (attempt 0 = prior), with the update's diagnostics."""
        return [belief_datatree(self.engine, self.model, self.scenario, self.obs, t, self.seed, b,
                                self.infos[t - 1] if t else None, self.plans[t])
                for t, b in enumerate(self.beliefs)]


def belief_datatree(engine, model, scenario, obs, t, seed, belief, info=None, plan=None):
    """The belief after ``t`` attempts of recorded data as a DataTree (no true pose in it)."""
    from probgrasp.reports.datatree import belief_to_datatree

    return belief_to_datatree(belief, engine=engine, scenario=scenario, info=info, obs=obs, attempt=t,
                              seed=seed, model=model, plan=plan, true_pose=None)


def recorded_summary(engine, model, scenario, seed, attempts, *, source, versions=None,
                     observations_file=None, extra=None) -> dict:
    """The ``summary.json`` of measurements from outside (``mode = "recorded"``)."""
    sites = latent_sites(model, scenario)
    n = len(attempts)
    last = attempts[-1] if attempts else None
    fired = None if last is None else last.get("believed_stable")  # a session's stop rule verdict
    stable = bool(last is not None and (fired if fired is not None else
                                        last["p_stable"] > scenario.stability.threshold))
    out = {
        "mode": "recorded",
        "source": source,
        "scenario_name": scenario.name,
        "model": scenario.model,
        "engine": engine.name,
        "has_evidence": bool(engine.has_evidence),
        "seed": int(seed),
        "versions": versions or {},
        "sites": list(sites),
        "n_attempts": n,
        "max_attempts": scenario.loop.max_attempts,
        "threshold": scenario.stability.threshold,
        "stable": stable,
        "observations_file": None if observations_file is None else str(observations_file),
        "attempts": attempts,
        # "final" (the documented name) and "final_belief" (the name the report reads for every run)
        "final": {"mean": dict(last["belief_mean"]), "sd": dict(last["belief_sd"])} if last else None,
        "final_belief": {"mean": dict(last["belief_mean"]), "sd": dict(last["belief_sd"])} if last else None,
        "log_evidence": last["log_evidence"] if last else None,
    }
    out.update(extra or {})
    return out


def infer_recording(recording, engine, model, scenario, *, seed: int, progress=None) -> RecordedRun:
    """Run ``engine`` over every attempt of ``recording`` in order (the belief after each).

    ``recording``: a :class:`probgrasp.models.Recording` (or an :class:`Observations` buffer).
    Observed ``stable`` outcomes condition the belief through the model's stability term.
    ``progress(done, total)`` is called after each attempt.
    """
    obs = recording if isinstance(recording, Observations) else recording.observations()
    n = int(obs.count)
    if n < 1:
        raise MeasurementError("observations: no attempts to assimilate")
    k_init, k_loop = session_keys(seed)
    state = engine.init(k_init)
    beliefs, infos, attempts = [engine.belief(state)], [], []
    for t in range(n):
        _, k_upd = attempt_keys(k_loop, t)
        state, info, belief, rec = _assimilate(engine, model, scenario, state, obs, t, k_upd)
        beliefs.append(belief)
        infos.append(info)
        attempts.append({**_attempt_row(obs, t), "planned": False, "planned_p_stable": None, **rec})
        if progress:
            progress(t + 1, n)
    return RecordedRun(engine, model, scenario, obs, seed, beliefs, infos, attempts)


# --- the grasp session ------------------------------------------------------------------------


def _fault(point: str) -> None:
    """Crash-test hook: ``PROBGRASP_FAULT=<point>`` kills this process there (SIGKILL)."""
    if os.environ.get(_FAULT_ENV) == point:
        import signal

        os.kill(os.getpid(), signal.SIGKILL)


def _atomic_json(path: Path, data) -> None:
    tmp = path.parent / f".{path.name}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=1, allow_nan=False)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


@contextlib.contextmanager
def session_lock(directory):
    """Hold the session's exclusive lock (``DIR/.lock``) or raise :class:`SessionBusy` at once."""
    import fcntl

    directory = Path(directory)
    fd = os.open(directory / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise SessionBusy(f"session {directory}: busy: another probgrasp session command is "
                              f"running on it (it holds {directory / '.lock'}); try again when it "
                              "ends") from None
        yield
    finally:
        os.close(fd)  # releases the lock (also when the process dies)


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
        from probgrasp.models import get_model

        self.scenario = scenario
        self.model = get_model(scenario.model)
        self.engine_name = engine if isinstance(engine, str) else engine.name
        self.engine = _built_engine(engine, self.model, scenario) if isinstance(engine, str) else engine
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
            (stage / "scenario.toml").write_text(scenario.to_toml())
            from probgrasp.plugins import write_plugins_json

            write_plugins_json(stage, s.plugins)
            s.directory = stage
            s._write_step(0)
            s._commit()
            s.directory = directory
            if directory.exists():
                shutil.rmtree(directory)
            os.replace(stage, directory)
        except BaseException:
            shutil.rmtree(stage, ignore_errors=True)
            raise
        s.refresh_views()
        return s

    @classmethod
    def load(cls, directory) -> GraspSession:
        """The session saved in ``directory`` (its plugins must be loaded already: the CLI
        loads the ones recorded in ``plugins.json``)."""
        from probgrasp.models import Scenario, ScenarioError

        directory = Path(directory)
        rec = read_session(directory)
        try:
            scenario = Scenario.from_toml(rec["scenario"])
        except ScenarioError as e:
            raise SessionError(f"session {directory}: {SESSION_FILE}: scenario: {e}") from None
        state_path = directory / "steps" / str(rec["step"]) / "state.pkl"
        try:
            with open(state_path, "rb") as f:
                state = pickle.load(f)
        except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ImportError) as e:
            raise SessionError(f"session {directory}: cannot read {state_path}: {e}") from None
        cap = scenario.loop.max_attempts
        obs = Observations.empty(cap)
        for a in rec["history"]:
            obs = obs.append(a["grasp"], a["distance"], a["touched"])
            if a.get("stable") is not None:
                obs = obs.with_outcome(a["attempt"] - 1, float(a["stable"]))
        return cls(scenario, rec["engine"], seed=rec["seed"], directory=directory,
                   plugins=rec.get("plugins") or [],
                   _restore=(state, obs, list(rec["history"]), rec.get("pending_plan")))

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

    def status(self) -> dict:
        """``{"stop", "reason"}``: stop once the last grasp is believed stable (Alg. 1 line 14),
        was observed stable, or the attempt cap is reached."""
        if self.history:
            last = self.history[-1]
            if last.get("stable") == 1:
                return {"stop": True, "reason": "observed-stable"}
            fired = last.get("believed_stable")
            if fired if fired is not None else _believed_stable(self, last):
                return {"stop": True, "reason": "believed-stable"}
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
        t = self.n_attempts
        k_plan, _ = attempt_keys(self._k_loop, t)
        k_planner = jax.random.split(k_plan)[0]  # the loop's split: (planner, sensing)
        b = self.belief
        res = _planner(self.model, self.scenario)(k_planner, b)
        res = jax.device_get(res)
        out = {"attempt": t + 1, "grasp": [float(v) for v in res.grasp], "p_stable": float(res.p_stable),
               "stop": False, "reason": None, "iterations": int(res.iterations)}
        self.pending_plan = out
        if self.directory is not None:
            self._commit()
        return out

    def observe(self, d1, d2, *, touched1=True, touched2=True, stable=None, grasp=None) -> dict:
        """Record the readings of the planned grasp (or of ``grasp``) and update the belief.

        ``stable``: the observed outcome of lifting at this grasp (0/1), when the robot tried;
        it conditions the belief through the stability model.  Returns the attempt's record
        (readings, belief mean/sd, P(S) of the grasp, diagnostics).  Saved before it returns.
        """
        t = self.n_attempts
        cap = self.scenario.loop.max_attempts
        if t >= cap:
            raise SessionError(f"session: full: {t} attempts made, the cap loop.max_attempts is {cap}")
        planned = grasp is None
        if planned:
            if self.pending_plan is None or self.pending_plan.get("attempt") != t + 1:
                raise SessionError("session: no planned grasp to observe; run plan first or give the "
                                   "grasp the robot executed (--grasp x,y,theta)")
            grasp = self.pending_plan["grasp"]
        g, d, tch = check_measurement(grasp, [d1, d2], [touched1, touched2])
        if stable is not None and stable not in (0, 1, True, False):
            raise MeasurementError(f"stable: must be 0 or 1, got {stable!r}")
        obs = self._obs.append(g, d, tch, check=False)
        if stable is not None:
            obs = obs.with_outcome(t, float(stable))
        _, k_upd = attempt_keys(self._k_loop, t)
        state, info, belief, rec = _assimilate(self.engine, self.model, self.scenario, self._state, obs,
                                               t, k_upd)
        planned_p = self.pending_plan["p_stable"] if planned else None
        row = {**_attempt_row(obs, t), "planned": planned, "planned_p_stable": planned_p, **rec}
        self._state, self._obs = state, obs
        self._states[t + 1:] = [(state, info)]
        self.history.append(row)
        # the stop rule's verdict, once, with the update's key (status() reads it back)
        row["believed_stable"] = _believed_stable(self, row)
        self.pending_plan = None
        if self.directory is not None:
            self._write_step(t + 1)
            _fault("before-commit")
            self._commit()
            _fault("after-commit")
            self.refresh_views()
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
            shutil.copytree(self.directory, directory, ignore=shutil.ignore_patterns(".lock", ".*tmp*"))
            self.directory = directory
        else:
            directory.mkdir(parents=True, exist_ok=True)
            (directory / "scenario.toml").write_text(self.scenario.to_toml())
            from probgrasp.plugins import write_plugins_json

            write_plugins_json(directory, self.plugins)
            self.directory = directory
            for t in range(self.n_attempts + 1):
                self._write_step(t)
        return self.save()

    def _write_step(self, t: int) -> None:
        """Write ``steps/<t>/`` (state and belief after ``t`` attempts) whole: staged, then renamed."""
        from probgrasp.reports.io import save_datatree

        state, info = self._states[t]
        steps = self.directory / "steps"
        steps.mkdir(exist_ok=True)
        final = steps / str(t)
        stage = steps / f".{t}.partial-{os.getpid()}"
        shutil.rmtree(stage, ignore_errors=True)
        stage.mkdir()
        with open(stage / "state.pkl", "wb") as f:
            pickle.dump(jax.device_get(state), f, protocol=pickle.HIGHEST_PROTOCOL)
            f.flush()
            os.fsync(f.fileno())
        save_datatree(belief_datatree(self.engine, self.model, self.scenario, self._obs, t, self.seed,
                                      self.engine.belief(state), info), stage / "belief.nc")
        if final.exists():  # left by a step killed before its commit: never committed
            shutil.rmtree(final)
        os.replace(stage, final)

    def _record(self) -> dict:
        from probgrasp.reports.datatree import package_versions

        return {
            "format": FORMAT,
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
        _atomic_json(self.directory / SESSION_FILE, self._record())

    def summary(self) -> dict:
        from probgrasp.reports.datatree import package_versions

        return recorded_summary(self.engine, self.model, self.scenario, self.seed, self.history,
                                source="session", versions=package_versions(),
                                extra={"status": self.status(), "pending_plan": self.pending_plan})

    def refresh_views(self) -> None:
        """Rebuild ``summary.json`` and ``beliefs/<engine>/attempt-<t>.nc`` from the committed steps."""
        if self.directory is None:
            return
        bdir = self.directory / "beliefs" / self.engine_name
        bdir.mkdir(parents=True, exist_ok=True)
        for t in range(self.n_attempts + 1):
            src, dst = self.directory / "steps" / str(t) / "belief.nc", bdir / f"attempt-{t}.nc"
            if dst.exists() and os.path.samefile(src, dst):
                continue
            tmp = bdir / f".attempt-{t}.nc.tmp-{os.getpid()}"
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            try:
                os.link(src, tmp)
            except OSError:
                shutil.copyfile(src, tmp)
            os.replace(tmp, dst)
        for old in bdir.glob("attempt-*.nc"):  # beliefs of steps that were never committed
            with contextlib.suppress(ValueError):
                if int(old.stem.split("-", 1)[1]) > self.n_attempts:
                    old.unlink()
        _atomic_json(self.directory / "summary.json", self.summary())

    def show(self) -> dict:
        """History, current belief and status as plain JSON."""
        last = self.history[-1] if self.history else None
        b = self.belief
        if last is None:
            rec = _belief_record(self.engine, self.model, self.scenario, b, jnp.zeros(3))
        else:
            rec = last
        return {
            "session": str(self.directory) if self.directory else None,
            "scenario": self.scenario.name, "model": self.scenario.model, "engine": self.engine_name,
            "seed": self.seed, "attempts": self.history, "n_attempts": self.n_attempts,
            "max_attempts": self.scenario.loop.max_attempts, "pending_plan": self.pending_plan,
            "belief": {"mean": rec["belief_mean"], "sd": rec["belief_sd"],
                       "mass_theta0_positive": rec["mass_theta0_positive"],
                       "log_evidence": rec["log_evidence"]},
            **self.status(),
        }


def read_session(directory) -> dict:
    """The committed ``session.json`` of ``directory`` (validated); :class:`SessionError` if not."""
    directory = Path(directory)
    path = directory / SESSION_FILE
    if not directory.is_dir():
        raise SessionError(f"session {directory}: no such directory (create it with probgrasp session new)")
    if not path.is_file():
        raise SessionError(f"session {directory}: not a session ({SESSION_FILE} missing)")
    try:
        rec = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise SessionError(f"session {directory}: {SESSION_FILE} is corrupt ({e})") from None
    need = ("format", "engine", "seed", "scenario", "step", "history")
    if not isinstance(rec, dict) or any(k not in rec for k in need):
        raise SessionError(f"session {directory}: {SESSION_FILE} lacks one of {', '.join(need)}")
    if rec["format"] != FORMAT:
        raise SessionError(f"session {directory}: format {rec['format']} is not supported (this "
                           f"probgrasp writes {FORMAT})")
    if rec["step"] != len(rec["history"]):
        raise SessionError(f"session {directory}: {SESSION_FILE} is inconsistent (step {rec['step']}, "
                           f"{len(rec['history'])} attempts)")
    return rec
