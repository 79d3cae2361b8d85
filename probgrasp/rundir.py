"""Run directories: their layout, their kind, reading and atomic writing (:class:`RunDir`).

:class:`RunDir` is the only code that knows where a file of a run directory lives
(``docs/run-directory.md``); everything else asks it for paths, or for the loaded contents.
Run directories are created whole or not at all, never overwritten by accident.

A run is built in a staging directory beside its destination (``OUT.partial-<pid>``) and
moved into place only when complete, so an interrupted run never leaves a half-written run
directory, and an existing one is only replaced with ``--force``.  Resumable commands
(``compare --resume``) write each finished unit of work as its own file under
``OUT/partial/`` instead, and skip units already there.

:func:`check_writable` tries the destination before any work (a run that cannot be saved is
refused up front, leaving nothing behind), and an ``OSError`` while writing a run (a full
disk, a vanished mount) becomes a :class:`RunDirError` naming ``--out`` and the OS reason.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from pathlib import Path

from probgrasp.inference.errors import SessionError

__all__ = ["RunDir", "RunDirError", "RunDirBusy", "KINDS", "staged_run_dir", "check_destination",
           "check_writable", "output_errors", "write_json", "read_json", "read_session", "SESSION_FORMAT",
           "CONVERT_HINT"]

# what made a run directory: the run's record (summary.json, or the one record of the runs without
# one) says it as "kind", written by RunDir.write_record
KINDS = ("demo", "compare", "infer", "session", "calibrate", "compare-models", "sweep")
_RECORD_OF_KIND = {"demo": "summary.json", "compare": "summary.json", "infer": "summary.json",
                   "session": "summary.json", "calibrate": "sbc.json",
                   "compare-models": "model_comparison.json", "sweep": "sweep.json"}
_RECORDS = tuple(dict.fromkeys(_RECORD_OF_KIND.values()))  # where kind() looks, in this order
_BELIEF_PREFIX, _BELIEF_SUFFIX = "attempt-", ".nc"
# what a report needs of the records (the full schema: docs/run-directory.schema.json)
_SUMMARY_KEYS = ("kind", "scenario_name", "engine", "seed", "n_attempts", "believed_stable", "sites",
                 "attempts")
_SIMULATED_KEYS = ("truly_stable",)  # demo, compare: the simulated ground truth
_ATTEMPT_KEYS = ("attempt", "grasp", "distance", "touched")
SBC_KEYS = ("engine", "scenario", "model", "sites", "grasps", "replications", "num_draws", "ranks",
            "alpha", "p_values", "passed", "chi2_p", "gamma", "collapsed", "mean_ess")
_MODEL_RECORD_KEYS = ("model", "log_evidence", "log_bayes_factor", "posterior_probability")


class RunDirError(RuntimeError):
    """A run directory cannot be created, read or replaced, or a file in it is missing or
    corrupt; the message names the file and says why."""


class RunDirBusy(RunDirError):
    """Another process holds the directory's lock (:meth:`RunDir.lock`)."""


def check_destination(out: Path, *, force: bool, resume: bool = False) -> None:
    """Refuse to clobber: an existing non-empty ``out`` needs ``force`` (or ``resume``)."""
    if out.exists() and not out.is_dir():
        raise RunDirError(f"--out: {out} exists and is not a directory")
    if out.exists() and any(out.iterdir()) and not (force or resume):
        raise RunDirError(f"--out: {out} already exists; pass --force to replace it")


def _reason(e: OSError) -> str:
    return e.strerror or str(e) or type(e).__name__


def check_writable(out: Path) -> None:
    """Refuse an ``out`` that cannot be written, before any work and leaving no trace.

    Creates the missing parents of ``out`` and a probe directory where the staging directory
    will go (and inside ``out`` when it already exists: ``compare`` writes into it), then
    removes what it created.  Raises :class:`RunDirError` naming ``--out`` and the OS reason.
    """
    out = Path(out)
    created = []
    try:
        missing = [p for p in (out.parent, *out.parent.parents) if not p.exists()]
        for p in reversed(missing):
            p.mkdir()
            created.append(p)
        for where in (out.parent, out) if out.is_dir() else (out.parent,):
            probe = where / f".{out.name}.probe-{os.getpid()}"
            probe.mkdir()
            created.append(probe)
    except OSError as e:
        raise RunDirError(f"--out: cannot write {out}: {_reason(e)}") from None
    finally:
        for p in reversed(created):
            with contextlib.suppress(OSError):
                p.rmdir()


@contextlib.contextmanager
def output_errors(out: Path):
    """Turn an ``OSError`` on a path inside ``out`` (or its staging directory) into a
    :class:`RunDirError` naming ``--out``; other errors pass unchanged."""
    out = Path(out)
    try:
        yield
    except OSError as e:
        names = [str(f) for f in (e.filename, e.filename2) if f]
        ours = (str(out.parent / f".{out.name}."), str(out) + os.sep)
        if any(n == str(out) or n.startswith(ours) for n in names):
            raise RunDirError(f"--out: cannot write {out}: {_reason(e)}") from e
        raise


@contextlib.contextmanager
def staged_run_dir(out: Path, *, force: bool):
    """Yield a staging directory; on success it atomically becomes ``out``.

    On an exception the staging directory is removed and ``out`` is untouched.
    """
    out = Path(out)
    check_destination(out, force=force)
    stage = out.parent / f".{out.name}.partial-{os.getpid()}"
    with output_errors(out):
        out.parent.mkdir(parents=True, exist_ok=True)
        if stage.exists():
            shutil.rmtree(stage)
        stage.mkdir()
    try:
        with output_errors(out):
            yield stage
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    old = None
    try:
        with output_errors(out):
            if out.exists():
                old = out.parent / f".{out.name}.old-{os.getpid()}"
                os.replace(out, old)
            os.replace(stage, out)
    except BaseException:
        if old is not None and not out.exists():
            os.replace(old, out)  # put the previous run back
        shutil.rmtree(stage, ignore_errors=True)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _plain_name(name: str, field: str) -> str:
    """``name`` as one path component (an engine name read from a record): no separator, no
    ``..``."""
    if not isinstance(name, str) or not name or name in (".", "..") or "/" in name or "\\" in name:
        raise RunDirError(f"{field}: {name!r} is not a plain name (a path component)")
    return name


def write_json(path: Path, data) -> None:
    """Write JSON atomically (temporary file, then rename); NaN/inf are refused, not written."""
    from probgrasp.reports.io import atomic_write_text  # here: importing rundir starts no JAX

    atomic_write_text(path, json.dumps(data, indent=2, allow_nan=False) + "\n")


def read_json(path: Path):
    """The JSON in ``path``; :class:`RunDirError` naming it when missing or corrupt."""
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise RunDirError(f"{path}: missing") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise RunDirError(f"{path}: unreadable or corrupt ({e})") from None


class RunDir:
    """One run directory: every path in it, its kind, reading and atomic writing.

    The layout (``docs/run-directory.md``)::

        scenario.toml  plugins.json  summary.json  timings.json  observations.csv
        comparison.json  comparison.md  partial/<mode>-<engine>.json      (compare)
        sbc.json (calibrate)  model_comparison.json (compare-models)
        sweep.json  sweep.toml  manifest.json  results.parquet  episodes.parquet
        replications.parquet  closed_loop.md  units/<id>.parquet  units/<id>.json      (sweep)
        session.json  steps/<t>/                                                       (session)
        beliefs/<engine>/attempt-<t>.nc   the belief after t attempts (t = 0: the prior)
        figures/*.png  report.html  report.md
    """

    def __init__(self, path):
        self.path = Path(path)

    def __repr__(self) -> str:
        return f"RunDir({str(self.path)!r})"

    # -- the layout ----------------------------------------------------------------------------
    @property
    def scenario_file(self) -> Path:
        return self.path / "scenario.toml"

    @property
    def plugins_file(self) -> Path:
        return self.path / "plugins.json"

    @property
    def summary_file(self) -> Path:
        return self.path / _RECORD_OF_KIND["demo"]

    def record_file(self, kind: str) -> Path:
        """The record that says what made a run of ``kind`` (``summary.json``, ``sbc.json``, ...)."""
        if kind not in KINDS:
            raise RunDirError(f"kind: expected one of {', '.join(KINDS)}, got {kind!r}")
        return self.path / _RECORD_OF_KIND[kind]

    @property
    def session_file(self) -> Path:
        """The committed state of a grasp session (:mod:`probgrasp.session`)."""
        return self.path / "session.json"

    @property
    def lock_file(self) -> Path:
        """What a process holds while it changes a grasp session."""
        return self.path / ".lock"

    @property
    def steps_dir(self) -> Path:
        """A grasp session's committed steps, ``steps/<t>/``."""
        return self.path / "steps"

    def step_dir(self, t: int) -> Path:
        """The committed step ``t`` of a grasp session (the engine state after ``t`` attempts)."""
        return self.steps_dir / str(int(t))

    @staticmethod
    def step_files(step_dir) -> tuple[Path, Path]:
        """``(state.npz, state.json)`` inside a step directory, committed or staged: the arrays
        of the engine state (and of the update's info), their description."""
        step_dir = Path(step_dir)
        return step_dir / "state.npz", step_dir / "state.json"

    @staticmethod
    def old_state_file(step_dir) -> Path:
        """Where sessions before the data-only format kept a step's (pickled) state."""
        return Path(step_dir) / "state.pkl"

    def stale_partial_steps(self) -> list[Path]:
        """``steps/.<t>.partial-<pid>`` left by a step that was killed before its rename; only
        stale while nobody holds :meth:`lock` (every writer holds it)."""
        return sorted(self.steps_dir.glob(".*.partial-*")) if self.steps_dir.is_dir() else []

    @property
    def timings_file(self) -> Path:
        return self.path / "timings.json"

    @property
    def comparison_file(self) -> Path:
        return self.path / "comparison.json"

    @property
    def comparison_md(self) -> Path:
        return self.path / "comparison.md"

    @property
    def observations_file(self) -> Path:
        return self.path / "observations.csv"

    @property
    def sbc_file(self) -> Path:
        return self.path / _RECORD_OF_KIND["calibrate"]

    @property
    def model_comparison_file(self) -> Path:
        return self.path / _RECORD_OF_KIND["compare-models"]

    @property
    def sweep_file(self) -> Path:
        return self.path / _RECORD_OF_KIND["sweep"]

    @property
    def sweep_toml(self) -> Path:
        """The sweep file a sweep ran."""
        return self.path / "sweep.toml"

    @property
    def manifest_file(self) -> Path:
        """A sweep's resumable manifest."""
        return self.path / "manifest.json"

    @property
    def units_dir(self) -> Path:
        return self.path / "units"

    def unit_files(self, uid: str) -> tuple[Path, Path]:
        """A finished unit of a sweep: ``(units/<id>.parquet, units/<id>.json)``."""
        return self.units_dir / f"{uid}.parquet", self.units_dir / f"{uid}.json"

    @property
    def results_file(self) -> Path:
        return self.path / "results.parquet"

    @property
    def episodes_file(self) -> Path:
        """The per-episode records of a closed-loop sweep."""
        return self.path / "episodes.parquet"

    @property
    def replications_file(self) -> Path:
        """The per-replication records of a calibration sweep."""
        return self.path / "replications.parquet"

    @property
    def closed_loop_md(self) -> Path:
        """The closed-loop tabulation of a closed-loop sweep."""
        return self.path / "closed_loop.md"

    @property
    def figures_dir(self) -> Path:
        return self.path / "figures"

    def figure_file(self, name: str) -> Path:
        """The figure ``name`` of the report: ``figures/<name>.png``."""
        return self.figures_dir / f"{name}.png"

    @property
    def report_html(self) -> Path:
        return self.path / "report.html"

    @property
    def report_md(self) -> Path:
        return self.path / "report.md"

    @property
    def beliefs_dir(self) -> Path:
        return self.path / "beliefs"

    @property
    def partial_dir(self) -> Path:
        """The finished units of a resumable comparison."""
        return self.path / "partial"

    def partial_file(self, mode: str, engine: str) -> Path:
        """A finished unit of a resumable comparison: ``partial/<mode>-<engine>.json``."""
        return self.partial_dir / f"{mode}-{engine}.json"

    def belief_dir(self, engine: str) -> Path:
        return self.inside(self.beliefs_dir / _plain_name(engine, "engine"))

    def belief_file(self, engine: str, t: int) -> Path:
        """The belief of ``engine`` after ``t`` attempts (``t = 0``: the prior)."""
        return self.belief_dir(engine) / f"{_BELIEF_PREFIX}{int(t)}{_BELIEF_SUFFIX}"

    def belief_files(self, engine: str | None = None) -> list[tuple[str, int, Path]]:
        """``(engine, t, path)`` of every saved belief (of ``engine``, else of all), sorted by
        engine name, then attempt number (so attempt-10 follows attempt-9)."""
        found = []
        for path in self.beliefs_dir.glob(f"{engine or '*'}/{_BELIEF_PREFIX}*{_BELIEF_SUFFIX}"):
            try:
                t = int(path.name[len(_BELIEF_PREFIX):-len(_BELIEF_SUFFIX)])
            except ValueError:
                continue  # not a belief of ours (a temporary file, a stray copy)
            found.append((path.parent.name, t, self.inside(path)))
        return sorted(found, key=lambda e: (e[0], e[1]))

    # -- paths stay inside ---------------------------------------------------------------------
    def inside(self, path) -> Path:
        """``path`` (a path of this layout, maybe read from a file of the directory), refused
        with :class:`RunDirError` when it or a symlink on the way leads outside the directory:
        a directory from someone else reads nothing outside itself."""
        path = Path(path)
        root = self.path.resolve()
        target = (path if path.is_absolute() else Path.cwd() / path).resolve()
        if target != root and root not in target.parents:
            raise RunDirError(f"{path}: leads outside the run directory {self.path} (a '..' or a "
                              "symlink out); refused")
        return path

    @contextlib.contextmanager
    def lock(self, *, write: bool = True):
        """Hold the directory's exclusive ``flock`` on ``.lock`` or raise :class:`RunDirBusy` at
        once; light (no JAX), so a busy directory is refused before any heavy import.  Held,
        it removes the stale partial steps (:meth:`stale_partial_steps`).  An unwritable
        directory (``write``) is a :class:`RunDirError` naming it."""
        import fcntl

        if not self.path.is_dir():
            raise RunDirError(f"{self.path}: no such directory")
        if write and not os.access(self.path, os.W_OK):
            raise RunDirError(f"{self.path}: cannot write: permission denied")
        try:
            fd = os.open(self.lock_file, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise RunDirError(f"{self.path}: cannot write {self.lock_file.name}: {_reason(e)}") from None
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise RunDirBusy(f"{self.path}: busy: another probgrasp command is running on it "
                                 f"(it holds {self.lock_file}); try again when it ends") from None
            for stale in self.stale_partial_steps():
                shutil.rmtree(stale, ignore_errors=True)
            yield
        finally:
            os.close(fd)  # releases the lock (also when the process dies)

    # -- the kind --------------------------------------------------------------------------------
    def kind(self) -> str:
        """What made this run directory (one of :data:`KINDS`): the ``kind`` its record
        (``summary.json``, ``sbc.json``, ``model_comparison.json`` or ``sweep.json``) says,
        as :meth:`write_record` wrote it."""
        if not self.path.is_dir():
            raise RunDirError(f"{self.path}: run directory does not exist")
        for name in _RECORDS:
            path = self.path / name
            if path.is_file():
                record = self.read_json(path)
                kind = record.get("kind") if isinstance(record, dict) else None
                if kind not in KINDS or _RECORD_OF_KIND[kind] != name:
                    kinds = [k for k, n in _RECORD_OF_KIND.items() if n == name]
                    raise RunDirError(f"{path}: kind: expected one of {', '.join(kinds)}, got {kind!r}")
                return kind
        raise RunDirError(f"{self.path}: no recorded kind (none of {', '.join(_RECORDS)}; "
                          "not a probgrasp run directory?)")

    # -- reading and writing ---------------------------------------------------------------------
    # the methods below take the paths of the layout above (``run.summary_file``, ...)
    def read_json(self, path, *, required: bool = True):
        """The JSON in ``path``; None when absent and not ``required``."""
        if not required and not path.is_file():
            return None
        return read_json(self.inside(path))

    def read_record(self, path, keys) -> dict:
        """A required JSON object holding every key of ``keys`` (RunDirError naming the file)."""
        record = self.read_json(path)
        if not isinstance(record, dict):
            raise RunDirError(f"{path}: expected a JSON object")
        missing = [k for k in keys if k not in record]
        if missing:
            raise RunDirError(f"{path}: missing keys {', '.join(missing)}")
        return record

    def read_scenario(self):
        """The scenario of the run (``scenario.toml``)."""
        from probgrasp.models import Scenario, ScenarioError

        if not self.path.is_dir():
            raise RunDirError(f"{self.path}: run directory does not exist")
        path = self.scenario_file
        if not path.is_file():
            raise RunDirError(f"{path}: missing")
        self.inside(path)
        try:
            text = path.read_text()
        except (OSError, UnicodeDecodeError) as e:
            raise RunDirError(f"{path}: unreadable ({e})") from None
        try:
            return Scenario.from_toml(text)
        except ScenarioError as e:
            if str(e).startswith("model: unknown model"):
                # a well-formed scenario naming a model that no loaded plugin registers
                raise RunDirError(f"{path}: {e} (a plugin model? load the plugin that registers "
                                  "it with --plugin FILE.py|module.name, or the recorded ones with "
                                  "--trust-plugins)") from None
            raise RunDirError(f"{path}: corrupt scenario ({e})") from None

    def read_summary(self) -> dict:
        """``summary.json``, checked for what the report reads (its kind, every attempt's grasp
        and readings)."""
        summary = self.read_record(self.summary_file, _SUMMARY_KEYS)
        if summary["kind"] in ("demo", "compare"):
            summary = self.read_record(self.summary_file, _SUMMARY_KEYS + _SIMULATED_KEYS)
        for i, a in enumerate(summary["attempts"]):
            gone = [k for k in _ATTEMPT_KEYS if k not in a]
            if gone:
                raise RunDirError(f"{self.summary_file}: attempts[{i}] lacks {', '.join(gone)}")
        return summary

    def read_comparison(self) -> list | None:
        """The records of ``comparison.json`` (None without one)."""
        records = self.read_json(self.comparison_file, required=False)
        if records is None:
            return None
        if not isinstance(records, list):
            raise RunDirError(f"{self.comparison_file}: expected a JSON list of records")
        for i, r in enumerate(records):
            if not isinstance(r, dict) or not {"engine", "metric", "value"} <= set(r):
                raise RunDirError(f"{self.comparison_file}: record {i} lacks 'engine', 'metric' or 'value'")
        return records

    def read_timings(self) -> dict:
        """``timings.json`` (``{}`` without one)."""
        timings = self.read_json(self.timings_file, required=False)
        return timings if isinstance(timings, dict) else {}

    def load_beliefs(self, engine: str | None = None) -> list:
        """``(engine, t, DataTree)`` of every saved belief (:meth:`belief_files` order); raises
        :class:`RunDirError` naming a missing directory or an unreadable file."""
        from probgrasp.reports.io import load_datatree

        files = self.belief_files(engine)
        if not files:
            raise RunDirError(f"{self.beliefs_dir}: missing (no beliefs/<engine>/attempt-<t>.nc files)")
        try:
            return [(name, t, load_datatree(path)) for name, t, path in files]
        except (ValueError, FileNotFoundError) as e:
            raise RunDirError(f"{self.beliefs_dir}: {e}") from None

    def beliefs_by_engine(self) -> dict:
        """``engine -> [DataTree after t attempts, t = 0, 1, ...]`` (:meth:`load_beliefs`)."""
        out: dict[str, list] = {}
        for name, _, dt in self.load_beliefs():
            out.setdefault(name, []).append(dt)
        return out

    def read_sbc(self) -> dict:
        """``sbc.json`` of a calibration run, checked (ranks: replications x sites)."""
        sbc = self.read_record(self.sbc_file, SBC_KEYS)
        ranks = sbc["ranks"]
        if not (isinstance(ranks, list) and len(ranks) == sbc["replications"]
                and all(isinstance(r, list) and len(r) == len(sbc["sites"]) for r in ranks)):
            raise RunDirError(f"{self.sbc_file}: ranks must be replications x sites")
        return sbc

    def read_model_comparison(self) -> dict:
        """``model_comparison.json`` of a ``compare-models`` run, checked (every record names
        its model, log evidence, log Bayes factor and posterior probability)."""
        path = self.model_comparison_file
        if not path.is_file():
            raise RunDirError(f"{path}: missing (not a compare-models run directory?)")
        doc = self.read_json(path)
        try:
            for r in doc["records"]:
                missing = [k for k in _MODEL_RECORD_KEYS if k not in r]
                if missing:
                    raise KeyError(", ".join(missing))
        except (KeyError, TypeError) as e:
            raise RunDirError(f"{path}: unreadable or corrupt ({e})") from None
        return doc

    def read_sweep(self):
        """``(sweep.json, results.parquet as a DataFrame)`` of a sweep run."""
        import pandas as pd

        summary = self.read_json(self.sweep_file)
        try:
            table = pd.read_parquet(self.inside(self.results_file))
        except (OSError, ValueError) as e:
            raise RunDirError(f"{self.results_file}: missing or unreadable ({e})") from None
        return summary, table

    def write_record(self, kind: str, data: dict) -> Path:
        """Write the record of a run of ``kind`` (:meth:`record_file`) atomically, ``"kind":
        kind`` first: what :meth:`kind` reads back.  The run's kind replaces a document's own
        ``kind`` (``SBCResult.to_dict`` says ``"sbc"``; ``sbc.json`` says ``"calibrate"``)."""
        return self.write_json(self.record_file(kind), {"kind": kind, **{k: v for k, v in data.items()
                                                                         if k != "kind"}})

    def write_json(self, path, data) -> Path:
        """Write ``data`` as JSON to ``path`` atomically."""
        write_json(path, data)
        return Path(path)

    def write_text(self, path, text: str) -> Path:
        """Write ``text`` to ``path`` atomically."""
        from probgrasp.reports.io import atomic_write_text

        return atomic_write_text(path, text)


# --- sessions: the committed record, read with light modules only (the CLI refuses a bad session
# before JAX is imported, with the words the session itself uses) ---------------------------------

SESSION_FORMAT = 2  # session.json; 1: the pickled states (steps/<t>/state.pkl), refused
CONVERT_HINT = ("re-create it with `probgrasp session new` and replay its readings (session.json "
                "lists them) with `probgrasp session observe`")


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
    if rec["format"] == 1 or RunDir.old_state_file(RunDir(directory).step_dir(0)).exists():
        raise SessionError(f"session {directory}: written by an older probgrasp (pickled engine "
                           f"states, steps/<t>/state.pkl, never read: they could run code); {CONVERT_HINT}")
    if rec["format"] != SESSION_FORMAT:
        raise SessionError(f"session {directory}: format {rec['format']} is not supported (this "
                           f"probgrasp writes {SESSION_FORMAT})")
    try:
        RunDir(directory).belief_dir(rec["engine"])  # a plain name: it becomes a path
    except RunDirError as e:
        raise SessionError(f"session {directory}: {path.name}: {e}") from None
    if rec["step"] != len(rec["history"]):
        raise SessionError(f"session {directory}: {path.name} is inconsistent (step {rec['step']}, "
                           f"{len(rec['history'])} attempts)")
    return rec
