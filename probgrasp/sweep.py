"""Running a sweep (:mod:`probgrasp.inference.studies.sweep`) on Dask distributed.

:func:`run_sweep` connects to a running ``dask scheduler`` (``scheduler=ADDRESS``) or starts a
:class:`distributed.LocalCluster` (worker processes with one thread each), submits one Dask task
per unit that is not finished yet, and writes each unit's result into the run directory as it
arrives -- ``units/<id>.parquet`` (its tidy records), then ``units/<id>.json`` (timings
and the unit), both atomically; the JSON is the mark of a finished unit, so ``--resume``
recomputes nothing finished and an interrupted run loses only the units in flight.  Workers
send results back to the client, so they need no shared file system, only the same
``probgrasp`` installation (and plugin files at the same paths).

A worker lost mid-unit (killed, out of memory, its machine gone) only loses that unit: the
scheduler gives it to another worker (``distributed.scheduler.allowed-failures`` losses, 3 by
default); a unit that raises is retried ``retries`` times, then the run stops with its error.

Workers are prepared once (:class:`SweepWorkerSetup`, a Dask worker plugin, and again,
idempotently, at the start of every unit): one host device and XLA's own threads capped
(:data:`WORKER_XLA_FLAGS`: a worker is the unit of parallelism, so N workers use N cores and do
not oversubscribe them), the persistent JAX compilation cache on (the client's cache directory
for a local cluster, shared by its workers; the worker's own ``PROBGRASP_CACHE_DIR`` or user
cache otherwise) and the run's plugins imported.

At the end, ``results.parquet`` (one column per axis, then ``engine, seed, attempt, metric,
site, value``), ``sweep.json`` (units, workers, wall time, units/s, compile and run time per
unit; ``compute_s`` runs from the first submission to the last result, ``startup_s`` is the
cluster's start-up and worker set-up before it) and the report (:mod:`probgrasp.reports.sweep`).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import sys
import time
import uuid
from pathlib import Path

from distributed import WorkerPlugin

from probgrasp.rundir import RunDir, read_json, write_json

__all__ = ["run_sweep", "finish_sweep", "SweepWorkerSetup", "prepare_worker", "WORKER_XLA_FLAGS",
           "unit_done", "SweepRunError"]

WORKER_XLA_FLAGS = ("--xla_force_host_platform_device_count=1 --xla_cpu_multi_thread_eigen=false "
                    "intra_op_parallelism_threads=1")
_PREPARED: set = set()


class SweepRunError(RuntimeError):
    """A sweep could not run (no scheduler, a unit failed); the one-line message says why."""


# --- workers ---------------------------------------------------------------------------------


def prepare_worker(plugins=(), cache_dir: str | None = None) -> None:
    """Ready this process to compute units (idempotent): JAX flags before JAX starts, the
    persistent compilation cache, the run's plugins."""
    key = (tuple(plugins), cache_dir)
    if key in _PREPARED:
        return
    if "jax" not in sys.modules:
        from probgrasp.jaxconfig import DEVICE_FLAG

        flags = [t for t in os.environ.get("XLA_FLAGS", "").split() if not t.startswith(DEVICE_FLAG + "=")]
        for t in WORKER_XLA_FLAGS.split():
            if t.split("=")[0] not in {f.split("=")[0] for f in flags}:
                flags.append(t)
        os.environ["XLA_FLAGS"] = " ".join(flags)
        os.environ.setdefault("OMP_NUM_THREADS", "1")
    from probgrasp.jaxconfig import configure

    with contextlib.suppress(RuntimeWarning):
        configure(cache_dir, host_devices=1)
    if plugins:
        from probgrasp.plugins import load_plugins

        load_plugins(list(plugins))
    _PREPARED.add(key)


class SweepWorkerSetup(WorkerPlugin):
    """Prepares every worker, present and future, when the sweep starts (:func:`prepare_worker`)."""

    name = "probgrasp-sweep-setup"
    idempotent = False  # a new run may bring other plugins: set up again

    def __init__(self, plugins=(), cache_dir: str | None = None):
        self.plugins = tuple(plugins)
        self.cache_dir = cache_dir

    def setup(self, worker):
        prepare_worker(self.plugins, self.cache_dir)


def _unit_task(unit, plugins, cache_dir):
    """What a Dask worker runs for one unit."""
    prepare_worker(plugins, cache_dir)
    from probgrasp.inference.studies.sweep import run_unit

    return run_unit(unit)


# --- the run directory -----------------------------------------------------------------------


def unit_done(out, uid: str) -> bool:
    """A unit is finished when its Parquet file and then its JSON record were written."""
    pq, js = RunDir(out).unit_files(uid)
    if not (pq.is_file() and js.is_file()):
        return False
    try:
        return json.loads(js.read_text()).get("id") == uid
    except (OSError, ValueError):
        return False


def _write_unit(out: Path, unit, result: dict) -> dict:
    import pandas as pd

    from probgrasp.reports.io import atomic_path
    pq, js = RunDir(out).unit_files(unit.id)
    df = pd.DataFrame.from_records(result["records"], columns=["engine", "seed", "attempt", "metric",
                                                               "site", "value", "episode"])
    df["episode"] = df["episode"].astype("Int64")
    df["value"] = df["value"].astype("float64")
    with atomic_path(pq, suffix=".parquet") as tmp:
        df.to_parquet(tmp, index=False)
    record = {**unit.to_dict(), "label": unit.label(), "rows": len(df),
              **{k: result[k] for k in ("compile_s", "run_s", "wall_s", "cache_hits", "host", "pid")},
              "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    write_json(js, record)
    return record


def _write_manifest(out: Path, sweep, units, done: set) -> None:
    write_json(RunDir(out).manifest_file, {
        "kind": "sweep-manifest", "task": sweep.task, "sweep_file": sweep.text,
        "axes": [[a, [list(v) if isinstance(v, tuple) else v for v in vals]] for a, vals in sweep.axes],
        "engines": list(sweep.engines), "seeds": list(sweep.seeds),
        "units": [{**u.to_dict(), "label": u.label(), "done_before_this_run": u.id in done} for u in units],
    })


# --- the cluster -----------------------------------------------------------------------------


@contextlib.contextmanager
def _client(scheduler: str | None, workers: int | None, *, timeout_s: float = 30.0):
    from distributed import Client, LocalCluster

    logging.getLogger("distributed").setLevel(logging.ERROR)
    if scheduler:
        try:
            client = Client(scheduler, timeout=f"{timeout_s}s")
        except (OSError, TimeoutError) as e:
            raise SweepRunError(f"--scheduler: cannot connect to {scheduler}: "
                                f"{str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
        try:
            try:  # with no worker at all the units would wait for ever
                client.wait_for_workers(workers or 1, timeout=timeout_s)
            except TimeoutError:
                have = len(client.scheduler_info()["workers"])
                what = (f"--workers: {workers} workers asked for, {have}" if workers
                        else "--scheduler: no worker")
                raise SweepRunError(f"{what} joined {scheduler} within {timeout_s:g} s") from None
            yield client, scheduler
        finally:
            client.close()
        return
    cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1,
                           processes=True, dashboard_address=None, silence_logs=logging.ERROR,
                           env={"XLA_FLAGS": WORKER_XLA_FLAGS, "OMP_NUM_THREADS": "1"})
    try:
        client = Client(cluster)
        try:
            yield client, "local"
        finally:
            client.close()
    finally:
        cluster.close()


def run_sweep(sweep, out, *, scheduler: str | None = None, workers: int | None = None,
              resume: bool = False, force: bool = False, plugins=(), retries: int = 2,
              progress=None) -> dict:
    """Compute every unfinished unit of ``sweep`` on Dask and write the run directory ``out``.

    ``plugins`` are plugin specs (files as absolute paths) each worker imports.
    ``progress(done, total, label)`` is called as units finish.  Returns the ``sweep.json`` dict.
    """
    from probgrasp.inference.studies.sweep import sweep_units
    from probgrasp.jaxconfig import default_cache_dir

    out = Path(out)
    units = sweep_units(sweep)
    if force and out.exists():
        shutil.rmtree(out)
    run = RunDir(out)
    run.units_dir.mkdir(parents=True, exist_ok=True)
    done = {u.id for u in units if unit_done(out, u.id)} if resume else set()
    _write_manifest(out, sweep, units, done)
    run.write_text(run.sweep_toml, sweep.text)
    todo = [u for u in units if u.id not in done]
    total = len(units)
    if progress is not None:
        progress(len(done), total, "resuming" if done else "starting")
    cache = default_cache_dir()
    cache_dir = str(cache) if cache is not None else None
    n_workers, where = 0, scheduler or "local"
    t_start = time.perf_counter()
    t0 = t_start
    if todo:
        from distributed import as_completed

        with _client(scheduler, workers) as (client, where):
            # a remote worker uses its own cache directory; the local ones share ours
            remote_cache = cache_dir if where == "local" else None
            client.register_plugin(SweepWorkerSetup(plugins, remote_cache))
            n_workers = len(client.scheduler_info()["workers"])
            t0 = time.perf_counter()  # the cluster is up: units/s counts from here
            token = uuid.uuid4().hex[:8]  # a unit's Dask key is new in every run
            futures = {client.submit(_unit_task, u, tuple(plugins), remote_cache, retries=retries,
                                     key=f"probgrasp-unit-{u.id}-{token}", pure=False): u for u in todo}
            finished = len(done)
            try:
                for fut in as_completed(futures):
                    unit = futures[fut]
                    try:
                        result = fut.result()
                    except Exception as e:  # noqa: BLE001 - one line naming the unit
                        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
                        raise SweepRunError(f"unit {unit.id} ({unit.label()}): {type(e).__name__}: "
                                            f"{msg}; finished units are kept, rerun with --resume") from e
                    _write_unit(out, unit, result)
                    finished += 1
                    if progress is not None:
                        progress(finished, total, unit.label())
                n_workers = max(n_workers, len(client.scheduler_info()["workers"]))
                compute_s = time.perf_counter() - t0
            finally:
                for f in futures:
                    f.cancel()
    else:
        compute_s = 0.0
    total_s = time.perf_counter() - t_start
    return finish_sweep(out, sweep, units, computed=len(todo), reused=len(done), workers=n_workers,
                        scheduler=where, compute_s=compute_s, startup_s=total_s - compute_s)


def finish_sweep(out, sweep, units, *, computed: int, reused: int, workers: int, scheduler: str,
                 compute_s: float, startup_s: float = 0.0) -> dict:
    """Merge the unit files into ``results.parquet`` (the study's merge:
    :func:`~probgrasp.inference.studies.sweep.merge_units`), write ``sweep.json`` and the report."""
    import pandas as pd

    from probgrasp.inference.studies.sweep import axis_value, merge_units
    from probgrasp.reports.io import atomic_path

    out = Path(out)
    run = RunDir(out)
    frames, timings = [], []
    for u in units:
        pq, js = run.unit_files(u.id)
        rec = read_json(js)
        timings.append({k: rec.get(k) for k in ("id", "label", "engine", "seeds", "episodes", "compile_s",
                                                "run_s", "wall_s", "cache_hits", "host", "pid", "rows")})
        df = pd.read_parquet(pq)
        for a, v in u.point:
            df[a] = axis_value(v)
        df["unit"] = u.id
        frames.append(df)
    raw = pd.concat(frames, ignore_index=True)
    # the units' own records, per episode or replication, beside the merged table
    per_unit = {"closed-loop": run.episodes_file, "calibrate": run.replications_file}.get(sweep.task)
    if per_unit:
        with atomic_path(per_unit, suffix=".parquet") as tmp:
            raw.to_parquet(tmp, index=False)
    table, task_results = merge_units(sweep, units, raw, {t["id"]: t["wall_s"] for t in timings})
    if sweep.task == "closed-loop":
        from probgrasp.reports.sweep import study_table

        run.write_text(run.closed_loop_md, study_table(task_results) + "\n")
    table = table.astype({"value": "float64"})
    with atomic_path(run.results_file, suffix=".parquet") as tmp:
        table.to_parquet(tmp, index=False)
    from probgrasp.reports.datatree import package_versions

    summary = {
        "task": sweep.task, "scenario": sweep.scenario,
        "axes": [[a, [axis_value(v) for v in vals]] for a, vals in sweep.axes],
        "engines": list(sweep.engines), "seeds": list(sweep.seeds), "options": dict(sweep.options),
        "units": len(units), "computed": computed, "reused": reused, "workers": workers,
        "scheduler": scheduler, "compute_s": compute_s, "startup_s": startup_s,
        "units_per_s": (computed / compute_s) if computed and compute_s > 0 else None,
        "rows": int(len(table)), "unit_timings": timings, "task_results": task_results,
        "versions": package_versions(),
    }
    run.write_record("sweep", _finite(summary))
    from probgrasp.report import build_report

    build_report(out)
    return summary


def _finite(obj):
    """NaN/inf become None (``write_json`` refuses them)."""
    import math

    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj
