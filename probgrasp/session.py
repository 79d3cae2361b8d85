"""A grasp session on disk: a robot driving the paper's loop one grasp at a time.

:class:`GraspSession` -- ``plan()`` / ``observe(...)`` one attempt at a time (the pure steps are
:func:`probgrasp.inference.session.plan_attempt` / ``observe_attempt``), saved to a directory
after every step so that each step can be a separate process
(``probgrasp session new|plan|observe|show``).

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
import json
import os
import pickle
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from probgrasp.inference.session import (
    SessionError,
    belief_record,
    believed_stable_after,
    built_engine,
    observe_attempt,
    plan_attempt,
    session_keys,
)
from probgrasp.models import get_model, latent_sites
from probgrasp.models.observations import Observations
from probgrasp.plugins import write_plugins_json
from probgrasp.reports.datatree import package_versions, recorded_belief_datatree
from probgrasp.reports.io import save_datatree
from probgrasp.rundir import RunDir
from probgrasp.summary import recorded_summary

__all__ = ["SessionBusy", "GraspSession", "read_session", "session_lock", "FORMAT"]
FORMAT = 1
_FAULT_ENV = "PROBGRASP_FAULT"  # fault injection for the crash tests: kill the process at a point


class SessionBusy(SessionError):
    """Another process holds the session's lock."""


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
    lock = RunDir(directory).lock_file
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise SessionBusy(f"session {directory}: busy: another probgrasp session command is "
                              f"running on it (it holds {lock}); try again when it "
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
        run = RunDir(directory)
        rec = read_session(directory)
        try:
            scenario = Scenario.from_toml(rec["scenario"])
        except ScenarioError as e:
            raise SessionError(f"session {directory}: {run.session_file.name}: scenario: {e}") from None
        state_path, _ = run.step_files(run.step_dir(rec["step"]))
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
            if fired if fired is not None else self._believed_stable(last):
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
        A session that has stopped (:meth:`status`) refuses another attempt unless ``force``.
        """
        t = self.n_attempts
        cap = self.scenario.loop.max_attempts
        if t >= cap:
            raise SessionError(f"session: full: {t} attempts made, the cap loop.max_attempts is {cap}")
        st = self.status()
        if st["stop"] and not force:
            raise SessionError(f"session: stopped: the loop stopped after attempt {t} ({st['reason']}); "
                               "pass --force (force=True) to record another attempt")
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
        self.history.append(row)
        # the stop rule's verdict, once, with the update's key (status() reads it back)
        row["believed_stable"] = self._believed_stable(row)
        self.pending_plan = None
        if self.directory is not None:
            self._write_step(t + 1)
            _fault("before-commit")
            self._commit()
            _fault("after-commit")
            self.refresh_views()
        return row

    def _believed_stable(self, last) -> bool:
        return believed_stable_after(self.model, self.scenario, self.belief, self._k_loop,
                                     self.n_attempts - 1, last)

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
            run = RunDir(directory)
            run.write_text(run.scenario_file, self.scenario.to_toml())
            write_plugins_json(directory, self.plugins)
            self.directory = directory
            for t in range(self.n_attempts + 1):
                self._write_step(t)
        return self.save()

    def _write_step(self, t: int) -> None:
        """Write ``steps/<t>/`` (state and belief after ``t`` attempts) whole: staged, then renamed."""
        state, info = self._states[t]
        run = RunDir(self.directory)
        run.steps_dir.mkdir(exist_ok=True)
        final = run.step_dir(t)
        stage = final.parent / f".{final.name}.partial-{os.getpid()}"
        shutil.rmtree(stage, ignore_errors=True)
        stage.mkdir()
        state_file, belief_file = RunDir.step_files(stage)
        with open(state_file, "wb") as f:
            pickle.dump(jax.device_get(state), f, protocol=pickle.HIGHEST_PROTOCOL)
            f.flush()
            os.fsync(f.fileno())
        save_datatree(recorded_belief_datatree(self.engine, self.model, self.scenario, self._obs, t,
                                               self.seed, self.engine.belief(state), info),
                      belief_file)
        if final.exists():  # left by a step killed before its commit: never committed
            shutil.rmtree(final)
        os.replace(stage, final)

    def _record(self) -> dict:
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
        _atomic_json(RunDir(self.directory).session_file, self._record())

    def summary(self) -> dict:
        return recorded_summary("session", self.engine, self.scenario, self.seed, self.sites, self.history,
                                versions=package_versions(), status=self.status(),
                                pending_plan=self.pending_plan)

    def refresh_views(self) -> None:
        """Rebuild ``summary.json`` and ``beliefs/<engine>/attempt-<t>.nc`` from the committed steps."""
        if self.directory is None:
            return
        run = RunDir(self.directory)
        run.belief_dir(self.engine_name).mkdir(parents=True, exist_ok=True)
        for t in range(self.n_attempts + 1):
            src, dst = RunDir.step_files(run.step_dir(t))[1], run.belief_file(self.engine_name, t)
            if dst.exists() and os.path.samefile(src, dst):
                continue
            tmp = dst.parent / f".{dst.name}.tmp-{os.getpid()}"
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            try:
                os.link(src, tmp)
            except OSError:
                shutil.copyfile(src, tmp)
            os.replace(tmp, dst)
        for _, t, old in run.belief_files(self.engine_name):  # beliefs of steps never committed
            if t > self.n_attempts:
                old.unlink()
        run.write_record("session", self.summary())

    def show(self) -> dict:
        """History, current belief and status as plain JSON."""
        last = self.history[-1] if self.history else None
        b = self.belief
        if last is None:
            rec = belief_record(self.engine, self.model, self.scenario, b, jnp.zeros(3))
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
    path = RunDir(directory).session_file
    if not directory.is_dir():
        raise SessionError(f"session {directory}: no such directory (create it with probgrasp session new)")
    if not path.is_file():
        raise SessionError(f"session {directory}: not a session ({path.name} missing)")
    try:
        rec = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise SessionError(f"session {directory}: {path.name} is corrupt ({e})") from None
    need = ("format", "engine", "seed", "scenario", "step", "history")
    if not isinstance(rec, dict) or any(k not in rec for k in need):
        raise SessionError(f"session {directory}: {path.name} lacks one of {', '.join(need)}")
    if rec["format"] != FORMAT:
        raise SessionError(f"session {directory}: format {rec['format']} is not supported (this "
                           f"probgrasp writes {FORMAT})")
    if rec["step"] != len(rec["history"]):
        raise SessionError(f"session {directory}: {path.name} is inconsistent (step {rec['step']}, "
                           f"{len(rec['history'])} attempts)")
    return rec
