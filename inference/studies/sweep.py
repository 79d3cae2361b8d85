"""Sweeps: a study over a grid of scenario settings, cut into independent units of work.

A *sweep file* (TOML) names a base scenario, the axes to vary (any scenario field by dotted
name), the engines, the seeds and the task run at every point::

    scenario = "paper"              # base: a shipped name or a scenario file
    task = "offline"                # offline | closed-loop | calibrate
    engines = ["smc", "pf-bayes"]
    seeds = [0]
    [axes]
    "sensor.noise_sd" = [0.03, 0.05]

Optional: ``seeds_per_unit`` (seeds a unit runs, default 1), ``[set]`` (fixed dotted scenario
changes applied to the base before the axes, e.g. ``"filter.n_particles" = 500``) and
``[task_options]`` (:data:`TASK_OPTIONS`).  :func:`parse_sweep` validates the whole file as a
scenario is validated: a bad key, axis name or axis value is one :class:`SweepError` line
naming it (``axes."sensor.noise_sd": -1: must be > 0``).

The *unit* of work is one sweep point (axis values) x one engine x one chunk of seeds (and,
for ``closed-loop``, one chunk of episodes, so a slow engine's episodes spread over workers).
:func:`sweep_units` lists them; a unit's id is a hash of everything that determines its result
(the point's full scenario, engine, seeds, episodes, task options), so a finished unit is
recognised whatever the file's order.  :func:`run_unit` computes one unit in the current
process and returns tidy records; it keeps what it builds (engines, compiled functions, grid
references) per process (:func:`functools.lru_cache` keyed on the scenario TOML and the engine
name), so a worker compiles once per scenario and engine and later units only run.  It splits
its wall time into ``compile_s`` (JAX tracing, lowering and XLA compilation or persistent-cache
loads: :func:`~probgrasp.inference.studies.common.compile_clock`) and ``run_s`` (the rest).

Tasks, at each point, engine and seed (each unit is its study's own unit function, so the
numbers equal those of the single-machine command at the same seed):

``offline``
    :func:`~probgrasp.inference.studies.comparison.offline_unit`, as
    :func:`~probgrasp.inference.studies.comparison.compare_offline` runs it: the offline
    sequence simulated at ``seed`` is fed to the engine (``replicates`` runs) and scored against
    the grid reference after each attempt (``attempt`` column).
``closed-loop``
    :func:`~probgrasp.inference.studies.scale_study.run_episode_chunk`, the chunks of
    :func:`~probgrasp.inference.studies.scale_study.closed_loop_study` (``make study``):
    ``episodes`` episodes at ``true_pose`` from the root ``seed``; units of
    ``episodes_per_unit`` episodes each;
    :func:`~probgrasp.inference.studies.scale_study.summarise_episode_rows` merges them in
    episode order and summarises them as ``closed_loop_study`` does.
``calibrate``
    :func:`~probgrasp.inference.studies.calibration.sbc_replications`, the slices of
    :func:`~probgrasp.inference.studies.calibration.run_sbc` (``probgrasp calibrate --seed``):
    ``replications`` SBC replications with ``draws`` draws and ``attempts`` fixed grasps, in
    units of ``replications_per_unit`` (the same keys); :func:`summarise_calibration` merges
    the units' ranks and runs the tests.

:func:`merge_units` turns the finished units' records into the results table and the task
results.  This module knows nothing of Dask or of files: :mod:`probgrasp.sweep` ships
:func:`run_unit` to workers and writes the run directory.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import itertools
import json
import math
import os
import time
import tomllib
from pathlib import Path
from typing import Any

__all__ = ["SweepError", "Sweep", "Unit", "TASKS", "TASK_OPTIONS", "parse_sweep", "load_sweep",
           "sweep_units", "run_unit", "merge_units", "summarise_calibration", "axis_value",
           "RESULT_COLUMNS", "UNIT_FORMAT"]

TASKS = ("offline", "closed-loop", "calibrate")
UNIT_FORMAT = 2  # part of every unit id: bump when a unit's records change meaning
# (name, type check, default, what it must be); defaults None are filled in later
TASK_OPTIONS: dict[str, dict[str, tuple]] = {
    "offline": {"replicates": (int, 4, lambda v: v >= 2, "an integer >= 2 (R-hat needs chains)")},
    "closed-loop": {
        "episodes": (int, 100, lambda v: v >= 1, "an integer >= 1"),
        "episodes_per_unit": (int, None, lambda v: v >= 1, "an integer >= 1"),
        "true_pose": (str, "paper", lambda v: v in ("paper", "prior"), "'paper' or 'prior'"),
    },
    "calibrate": {
        "replications": (int, 200, lambda v: v >= 2, "an integer >= 2"),
        "draws": (int, 99, lambda v: v >= 1, "an integer >= 1"),
        "attempts": (int, 1, lambda v: v in (1, 2), "1 or 2"),
        "replications_per_unit": (int, None, lambda v: v >= 1, "an integer >= 1"),
    },
}
_TOP_KEYS = ("scenario", "task", "engines", "seeds", "seeds_per_unit", "axes", "set", "task_options")
# The tidy table: one column per axis first, then these
RESULT_COLUMNS = ("engine", "seed", "attempt", "metric", "site", "value")


class SweepError(ValueError):
    """An invalid sweep file; the message starts with the offending key."""


@dataclasses.dataclass(frozen=True)
class Sweep:
    """A validated sweep file."""

    scenario: str  # as written (a path is resolved against the sweep file's folder)
    base_toml: str  # the base scenario after ``[set]``, as TOML
    task: str
    engines: tuple[str, ...]
    seeds: tuple[int, ...]
    seeds_per_unit: int
    axes: tuple[tuple[str, tuple], ...]  # (dotted field, values), in file order
    fixed: tuple[tuple[str, Any], ...]  # the [set] table
    options: tuple[tuple[str, Any], ...]  # task options with defaults filled in
    text: str = ""  # the file as read

    @property
    def axis_names(self) -> tuple[str, ...]:
        return tuple(a for a, _ in self.axes)

    @property
    def n_points(self) -> int:
        return math.prod(len(v) for _, v in self.axes)

    def option(self, name):
        return dict(self.options)[name]

    def points(self):
        """Every combination of axis values, as ``((field, value), ...)`` (the first axis slowest)."""
        names = self.axis_names
        for combo in itertools.product(*(v for _, v in self.axes)):
            yield tuple(zip(names, combo, strict=True))


@dataclasses.dataclass(frozen=True)
class Unit:
    """One unit of work: a sweep point, an engine, a chunk of seeds (and of episodes)."""

    id: str
    task: str
    point: tuple[tuple[str, Any], ...]
    engine: str
    seeds: tuple[int, ...]
    scenario_toml: str
    options: tuple[tuple[str, Any], ...]
    # closed-loop: episodes [start, stop) of each seed; calibrate: its replications [start, stop)
    episodes: tuple[int, int] | None = None

    def label(self) -> str:
        where = ", ".join(f"{k}={v}" for k, v in self.point) or "base"
        what = "replications" if self.task == "calibrate" else "episodes"
        eps = f" {what} {self.episodes[0]}-{self.episodes[1] - 1}" if self.episodes else ""
        return f"{self.engine} @ {where} seeds {','.join(map(str, self.seeds))}{eps}"

    def to_dict(self) -> dict:
        return {"id": self.id, "task": self.task, "point": [list(p) for p in self.point],
                "engine": self.engine, "seeds": list(self.seeds),
                "episodes": list(self.episodes) if self.episodes else None}


# --- the sweep file --------------------------------------------------------------------------


def _plain(value):
    """TOML values as hashable Python (lists become tuples)."""
    if isinstance(value, list):
        return tuple(_plain(v) for v in value)
    return value


def _listed(v):
    return list(v) if isinstance(v, tuple) else v


def _fmt(value) -> str:
    return json.dumps(_listed(value)) if not isinstance(value, str) else repr(value)


def load_sweep(path) -> Sweep:
    """Read and validate a sweep file (:func:`parse_sweep`); a missing file is a ``SweepError``."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise SweepError(f"{path}: cannot read ({getattr(e, 'strerror', None) or e})") from None
    return parse_sweep(text, base_dir=path.resolve().parent)


def parse_sweep(text: str, *, base_dir=None, check_engines: bool = True) -> Sweep:
    """Validate a sweep file's text; every problem is one :class:`SweepError` line naming its key.

    ``base_dir`` resolves a relative ``scenario`` path.  ``check_engines`` builds each engine at
    one point of every model (a grid engine refuses a model with latent size sites) and needs
    the plugins that register models and engines to be loaded first.
    """
    from probgrasp.models.scenario import ScenarioError, builtin_scenarios, load_scenario

    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SweepError(f"sweep file is not valid TOML: {e}") from None
    for k in data:
        if k not in _TOP_KEYS:
            raise SweepError(f"{k}: unknown key; a sweep file has {', '.join(_TOP_KEYS)}")
    for k in ("scenario", "task", "engines", "seeds"):
        if k not in data:
            raise SweepError(f"{k}: missing")

    # base scenario
    scen = data["scenario"]
    if not isinstance(scen, str) or not scen.strip():
        raise SweepError("scenario: expected a shipped scenario name or a .toml file")
    where = scen
    if scen not in builtin_scenarios() and base_dir is not None and not Path(scen).is_absolute():
        where = str(Path(base_dir) / scen)
    try:
        base = load_scenario(where)
    except ScenarioError as e:
        raise SweepError(f"scenario: {scen!r}: {e}") from None
    fixed = data.get("set", {})
    if not isinstance(fixed, dict):
        raise SweepError("set: expected a table of dotted scenario fields")
    try:
        base = base.replace(**fixed) if fixed else base
    except ScenarioError as e:
        raise SweepError(f"set.{e}") from None

    task = data["task"]
    if task not in TASKS:
        raise SweepError(f"task: {_fmt(task)}: choose from {', '.join(TASKS)}")

    engines = data["engines"]
    if (not isinstance(engines, list) or not engines
            or not all(isinstance(e, str) and e for e in engines)):
        raise SweepError("engines: expected a non-empty list of engine names")
    if check_engines:
        from probgrasp.inference.engines import available_engines

        for e in engines:
            if e not in available_engines():
                raise SweepError(f"engines: unknown engine {e!r}; "
                                 f"choose from {', '.join(available_engines())}")
    for e in engines:
        if engines.count(e) > 1:
            raise SweepError(f"engines: {e} given more than once")

    seeds = data["seeds"]
    if (not isinstance(seeds, list) or not seeds
            or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 2**31 for s in seeds)):
        raise SweepError("seeds: expected a non-empty list of integers in 0 .. 2**31 - 1")
    for s in seeds:
        if seeds.count(s) > 1:
            raise SweepError(f"seeds: {s} given more than once")
    spu = data.get("seeds_per_unit", 1)
    if not isinstance(spu, int) or isinstance(spu, bool) or spu < 1:
        raise SweepError(f"seeds_per_unit: must be an integer >= 1, got {_fmt(spu)}")

    axes = data.get("axes", {})
    if not isinstance(axes, dict):
        raise SweepError("axes: expected a table: \"dotted.field\" = [values]")
    clean_axes = []
    for name, values in axes.items():
        label = f'axes."{name}"' if "." in name else f"axes.{name}"
        if name in fixed:
            raise SweepError(f"{label}: also fixed in [set]; give it in one place")
        if name == "seed":
            raise SweepError(f"{label}: use the top-level seeds list to vary seeds")
        node = base.to_dict()
        for part in name.split("."):
            if not isinstance(node, dict) or part not in node:
                raise SweepError(f"{label}: unknown scenario field")
            node = node[part]
        if not isinstance(values, list) or not values:
            raise SweepError(f"{label}: expected a non-empty list of values")
        vals = tuple(_plain(v) for v in values)
        for v in vals:
            if vals.count(v) > 1:
                raise SweepError(f"{label}: {_fmt(v)} given more than once")
            try:
                base.replace(**{name: _listed(v)})
            except ScenarioError as e:
                msg = str(e)
                field, _, what = msg.partition(":")
                if field == name and "unknown field" in what:
                    raise SweepError(f"{label}: unknown scenario field") from None
                raise SweepError(f"{label}: {_fmt(v)}: {what.strip() if field == name else msg}") from None
        clean_axes.append((name, vals))

    opts = data.get("task_options", {})
    if not isinstance(opts, dict):
        raise SweepError("task_options: expected a table")
    known = TASK_OPTIONS[task]
    filled = {}
    for k, v in opts.items():
        if k not in known:
            raise SweepError(f"task_options.{k}: unknown option for task {task}; "
                             f"choose from {', '.join(known) or 'none'}")
        typ, _, ok, what = known[k]
        if not isinstance(v, typ) or isinstance(v, bool) or not ok(v):
            raise SweepError(f"task_options.{k}: must be {what}, got {_fmt(v)}")
        filled[k] = v
    for k, (_, default, _, _) in known.items():
        filled.setdefault(k, default)
    for total, per in (("episodes", "episodes_per_unit"), ("replications", "replications_per_unit")):
        if per in filled:
            filled[per] = min(filled[per] or filled[total], filled[total])

    sweep = Sweep(scenario=scen, base_toml=base.to_toml(), task=task, engines=tuple(engines),
                  seeds=tuple(seeds), seeds_per_unit=spu, axes=tuple(clean_axes),
                  fixed=tuple((k, _plain(v)) for k, v in fixed.items()),
                  options=tuple(sorted(filled.items())), text=text)
    # every point is a valid scenario (combinations too), and every engine fits its model
    checked_models = set()
    for point in sweep.points():
        sc = _point_scenario(sweep, point)
        if check_engines and sc.model not in checked_models:
            checked_models.add(sc.model)
            _check_engines(sweep, sc, point)
    return sweep


def _point_scenario(sweep: Sweep, point):
    from probgrasp.models.scenario import Scenario, ScenarioError

    base = Scenario.from_toml(sweep.base_toml)
    try:
        return base.replace(**{k: _listed(v) for k, v in point})
    except ScenarioError as e:
        where = ", ".join(f"{k} = {_fmt(v)}" for k, v in point)
        raise SweepError(f"axes: the point ({where}): {e}") from None


def _check_engines(sweep, sc, point):
    from probgrasp.inference.engines import make_engine
    from probgrasp.models.registry import get_model

    try:
        model = get_model(sc.model)
    except (KeyError, ValueError) as e:
        raise SweepError(f"model: {e}") from None
    for name in sweep.engines:
        try:
            make_engine(name, model, sc)
        except ValueError as e:
            where = ", ".join(f"{k} = {_fmt(v)}" for k, v in point) or "the base scenario"
            raise SweepError(f"engines: {name} at {where}: {str(e).splitlines()[0]}") from None


def sweep_units(sweep: Sweep) -> list[Unit]:
    """Every unit of the sweep: points x engines x seed chunks (x episode chunks)."""
    units = []
    chunks = [tuple(sweep.seeds[i:i + sweep.seeds_per_unit])
              for i in range(0, len(sweep.seeds), sweep.seeds_per_unit)]
    episode_chunks = [None]
    for total, per in (("episodes", "episodes_per_unit"), ("replications", "replications_per_unit")):
        if per in dict(sweep.options):
            n, k = sweep.option(total), sweep.option(per)
            episode_chunks = [(a, min(a + k, n)) for a in range(0, n, k)]
    for point in sweep.points():
        sc = _point_scenario(sweep, point)
        toml = sc.to_toml()
        for engine in sweep.engines:
            for seeds in chunks:
                for eps in episode_chunks:
                    ident = {"format": UNIT_FORMAT, "task": sweep.task, "scenario": toml,
                             "engine": engine, "seeds": list(seeds), "options": sweep.options,
                             "episodes": list(eps) if eps else None}
                    uid = hashlib.sha256(json.dumps(ident, sort_keys=True, default=str).encode()
                                         ).hexdigest()[:16]
                    units.append(Unit(id=uid, task=sweep.task, point=point, engine=engine,
                                      seeds=seeds, scenario_toml=toml, options=sweep.options,
                                      episodes=eps))
    return units


# --- computing a unit (in a worker process) --------------------------------------------------


@functools.lru_cache(maxsize=64)
def _built(scenario_toml: str, engine_name: str):
    """``(scenario, model, engine)``, built once per process per scenario and engine."""
    from probgrasp.inference.engines import make_engine
    from probgrasp.models.registry import get_model
    from probgrasp.models.scenario import Scenario

    sc = Scenario.from_toml(scenario_toml)
    model = get_model(sc.model)
    return sc, model, make_engine(engine_name, model, sc)


@functools.lru_cache(maxsize=64)
def _offline_functions(scenario_toml: str, engine_name: str):
    """The replicated ``init``/``update`` of a jittable engine, jitted once per process."""
    from probgrasp.inference.studies.comparison import replicated

    return replicated(_built(scenario_toml, engine_name)[2])


@functools.lru_cache(maxsize=16)
def _offline_reference(scenario_toml: str, seed: int):
    """The offline sequence at ``seed`` and its grid references (shared by the engines)."""
    import jax

    from probgrasp.inference.studies.comparison import offline_sequence, reference_posteriors
    from probgrasp.models.registry import get_model
    from probgrasp.models.scenario import Scenario

    sc = Scenario.from_toml(scenario_toml)
    model = get_model(sc.model)
    key = jax.random.key(seed)
    obs = offline_sequence(sc, jax.random.fold_in(key, 0))
    refs = reference_posteriors(model, sc, obs, key)
    return obs, refs


def _offline(unit: Unit, seed: int, rec) -> None:
    """:func:`~probgrasp.inference.studies.comparison.offline_unit` of one engine at one seed
    (:func:`compare_offline`'s keys and numbers), with this process's cached engine, compiled
    update and grid reference."""
    from probgrasp.inference.studies.comparison import offline_unit

    sc, model, engine = _built(unit.scenario_toml, unit.engine)
    obs, references = _offline_reference(unit.scenario_toml, seed)
    functions = _offline_functions(unit.scenario_toml, unit.engine) if engine.jittable else None
    for r in offline_unit(unit.engine, engine, model, sc, obs, references, seed=seed,
                          replicates=dict(unit.options)["replicates"], functions=functions):
        rec(seed=seed, attempt=r["attempt"], metric=r["metric"], value=r["value"], site=r.get("site"))


def _closed_loop(unit: Unit, seed: int, rec) -> None:
    """Episodes ``[start, stop)`` of :func:`closed_loop_study` at root ``seed`` (the same keys
    and true poses as the whole study, so the merged units give its numbers)."""
    from probgrasp.inference.studies.scale_study import episode_inputs, episode_rows, run_episode_chunk

    sc, model, engine = _built(unit.scenario_toml, unit.engine)
    opts = dict(unit.options)
    start, stop = unit.episodes
    keys, poses = episode_inputs(model, sc, opts["episodes"], opts["true_pose"], seed)
    # every chunk of a sweep has one shape: one compilation
    data = run_episode_chunk(engine, model, sc, keys[start:stop], poses[start:stop],
                             pad_to=opts["episodes_per_unit"])
    for r in episode_rows(data, start):
        rec(seed=seed, attempt=0, **r)


def _sbc_parts(options, engine_name, scenario_toml, seed):
    """The engine, model, scenario (seed set), grasps, ``(how, simulator)`` of a calibrate unit."""
    from probgrasp.inference.studies.calibration import DEFAULT_GRASPS, sbc_settings

    sc, model, engine = _built(scenario_toml, engine_name)
    opts = dict(options)
    grasps = DEFAULT_GRASPS["one" if opts["attempts"] == 1 else "two"]
    how, simulator = sbc_settings(engine, model)
    return engine, model, sc.replace(seed=seed), grasps, how, simulator, opts


def _calibrate(unit: Unit, seed: int, rec) -> None:
    """Replications ``[start, stop)`` of :func:`run_sbc` at ``seed`` (``probgrasp calibrate --seed
    seed``: the same keys, ``split(key(seed), replications)``), one row per replication and
    value; :func:`summarise_calibration` merges the units into the run's SBC result."""
    import jax

    from probgrasp.inference.studies.calibration import replication_rows, sbc_replications
    from probgrasp.models.grasp_model import latent_sites

    engine, model, sc, grasps, how, simulator, opts = _sbc_parts(unit.options, unit.engine,
                                                                unit.scenario_toml, seed)
    start, stop = unit.episodes
    keys = jax.random.split(jax.random.key(sc.seed), opts["replications"])[start:stop]
    out = sbc_replications(engine, model, sc, keys, grasps, opts["draws"], how, simulator)
    for r in replication_rows(out, latent_sites(model, sc), start):
        rec(seed=seed, attempt=0, **r)


def run_unit(unit: Unit) -> dict:
    """Compute one unit here; returns ``{"records": [...], "compile_s", "run_s", "wall_s",
    "cache_hits", "host", "pid"}`` (records: :data:`RESULT_COLUMNS` plus ``episode``;
    closed-loop records are per episode, calibrate records per replication).  A debugging delay
    ``PROBGRASP_SWEEP_UNIT_DELAY_S`` (seconds) is slept first, so tests can stop a worker while
    it holds a unit."""
    import socket

    from probgrasp.inference.studies.common import compile_clock

    delay = float(os.environ.get("PROBGRASP_SWEEP_UNIT_DELAY_S", "0") or 0)
    if delay > 0:
        time.sleep(delay)
    clock = compile_clock()
    c0, h0, t0 = clock.seconds, clock.cache_hits, time.perf_counter()
    records: list[dict] = []

    def rec(*, seed, attempt, metric, value, site=None, episode=None):
        records.append({"engine": unit.engine, "seed": int(seed), "attempt": int(attempt),
                        "metric": metric, "site": site,
                        "value": None if value is None else float(value), "episode": episode})

    for seed in unit.seeds:
        if unit.task == "offline":
            _offline(unit, seed, rec)
        elif unit.task == "closed-loop":
            _closed_loop(unit, seed, rec)
        elif unit.task == "calibrate":
            _calibrate(unit, seed, rec)
        else:  # pragma: no cover - parse_sweep refuses it
            raise SweepError(f"task: {unit.task!r}")
    wall = time.perf_counter() - t0
    compile_s = min(clock.seconds - c0, wall)
    return {"records": records, "compile_s": compile_s, "run_s": wall - compile_s, "wall_s": wall,
            "cache_hits": clock.cache_hits - h0, "host": socket.gethostname(), "pid": os.getpid()}


# --- merging ---------------------------------------------------------------------------------


def axis_value(v):
    """An axis value as the results table stores it (a list as its JSON text)."""
    return json.dumps(list(v)) if isinstance(v, tuple) else v


def summarise_calibration(rows, options, engine_name, scenario_toml, seed, wall_s):
    """The units' per-replication rows of one (point, engine, seed), merged in replication
    order, tested as :func:`run_sbc` tests them: ``(SBC result dict, tidy records)``."""
    import jax

    from probgrasp.inference.studies.calibration import (
        merge_replication_rows,
        result_records,
        sbc_result,
    )
    from probgrasp.models.grasp_model import latent_sites

    engine, model, sc, grasps, how, simulator, opts = _sbc_parts(options, engine_name, scenario_toml,
                                                                seed)
    out = merge_replication_rows(rows, latent_sites(model, sc))
    rng_key = jax.random.key(sc.seed)
    res = sbc_result(engine_name, engine, model, sc, grasps, out, num_draws=opts["draws"],
                     simulator=simulator, how=how, seed=int(jax.random.randint(rng_key, (), 0, 2**31 - 1)),
                     wall=wall_s)
    return ({"seed": seed, "verdict": res.verdict, "verdicts": res.verdicts, "sbc": res.to_dict()},
            result_records(res))


def merge_units(sweep: Sweep, units, raw, unit_walls: dict) -> tuple:
    """The results table and the task results of a finished sweep.

    ``raw`` is every unit's records as one ``pandas.DataFrame`` with one column per axis
    (:func:`axis_value`); ``unit_walls`` maps a unit id to its wall time.  ``offline`` records
    are the table as they are; ``closed-loop`` episodes and ``calibrate`` replications are
    merged per (point, engine, seed) by their study
    (:func:`~probgrasp.inference.studies.scale_study.summarise_episode_rows`,
    :func:`summarise_calibration`) into one summary each (the task results) and its tidy records.
    Returns ``(table with columns axes + RESULT_COLUMNS, task results)``.
    """
    import pandas as pd

    from probgrasp.inference.studies.scale_study import summarise_episode_rows
    from probgrasp.models.scenario import Scenario

    axes = list(sweep.axis_names)
    if sweep.task == "offline":
        return raw[axes + list(RESULT_COLUMNS)], []
    rows, results = [], []
    by_point, walls = {}, {}
    for u in units:
        by_point.setdefault((u.point, u.engine), u)
        walls[(u.point, u.engine)] = walls.get((u.point, u.engine), 0.0) + unit_walls[u.id]
    for (point, engine), u in by_point.items():
        where = [list(p) for p in point]
        sc = Scenario.from_toml(u.scenario_toml)
        for seed in sweep.seeds:
            sel = raw[(raw["engine"] == engine) & (raw["seed"] == seed)]
            for a, v in point:
                sel = sel[sel[a] == axis_value(v)]
            if sweep.task == "closed-loop":
                result, recs = summarise_episode_rows(sel.to_dict("records"), sc)
                result.update({"engine": engine, "scenario": sc.name,
                               "true_pose": sweep.option("true_pose"), "seed": seed, "point": where})
            else:
                result, recs = summarise_calibration(sel.to_dict("records"), u.options, engine,
                                                     u.scenario_toml, seed, walls[(point, engine)])
                result = {**result, "engine": engine, "point": where}
            results.append(result)
            rows += [{**{a: axis_value(v) for a, v in point}, "engine": engine, "seed": seed,
                      "attempt": 0, **r} for r in recs]
    return pd.DataFrame.from_records(rows, columns=axes + list(RESULT_COLUMNS)), results
