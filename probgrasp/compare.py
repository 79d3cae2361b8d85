"""``probgrasp compare``: every engine against the grid posterior, resumable.

The work is split into units, one per engine and mode (offline sequence, closed loop); each
finished unit is written atomically to ``OUT/partial/<mode>-<engine>.json`` (with its beliefs
under ``OUT/beliefs/<engine>/``), so ``--resume`` after an interruption recomputes only the
units that had not finished.  ``comparison.json`` and the report are written at the end.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import jax
import numpy as np

from probgrasp.models import Scenario, get_model, latent_sites
from probgrasp.rundir import RunDir, RunDirError, read_json
from probgrasp.summary import build_summary

__all__ = ["run_compare", "comparison_table"]

def _prepare(run: RunDir, scenario: Scenario, *, force: bool, resume: bool) -> None:
    out = run.path
    if force and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    saved = run.scenario_file
    if resume and saved.exists():
        try:
            previous = Scenario.from_toml(saved.read_text())
        except Exception as e:  # noqa: BLE001 - any unreadable file means we cannot resume
            raise RunDirError(f"--resume: {saved} is unreadable ({e})") from None
        if previous != scenario:
            raise RunDirError(f"--resume: the scenario differs from the one saved in {saved}")
    else:
        run.write_text(saved, scenario.to_toml())
    run.partial_dir.mkdir(exist_ok=True)


def _save_beliefs(run: RunDir, name, scenario, model, beliefs, seed):
    from probgrasp.inference.engines import make_engine
    from probgrasp.reports.datatree import belief_to_datatree
    from probgrasp.reports.io import save_datatree

    engine = make_engine(name, model, scenario)

    run.belief_dir(name).mkdir(parents=True, exist_ok=True)
    for t, (belief, obs, stats) in beliefs.items():
        dt = belief_to_datatree(belief, engine=name, kind=engine.kind, has_evidence=engine.has_evidence,
                                scenario=scenario, obs=obs, attempt=t,
                                seed=seed, model=model, sample_stats=stats,
                                rng_key=jax.random.fold_in(jax.random.key(seed), t))
        save_datatree(dt, run.belief_file(name, t))


class _References:
    """The grid reference of the offline sequence, computed at most once per process and shared
    by every engine's unit (it used to be recomputed once per engine)."""

    def __init__(self, scenario, model):
        self.scenario, self.model, self.records, self._value = scenario, model, [], None

    def get(self):
        if self._value is None:
            from probgrasp.inference.studies.comparison import (
                offline_sequence,
                reference_posteriors,
                versions,
            )

            key = jax.random.key(self.scenario.seed)
            obs = offline_sequence(self.scenario, jax.random.fold_in(key, 0))
            tag = {"scenario": self.scenario.name, "mode": "offline", "versions": versions()}

            def rec(engine, attempt, metric, value, site=None):
                r = dict(tag, engine=engine, attempt=attempt, metric=metric, value=float(value))
                if site is not None:
                    r["site"] = site
                self.records.append(r)

            self._value = reference_posteriors(self.model, self.scenario, obs, key, rec=rec)
        return self._value


def _offline_unit(run, scenario, model, name, replicates, progress, references):
    from probgrasp.inference.studies.comparison import compare_offline

    beliefs = {}

    def on_belief(engine, attempt, belief, obs, sample_stats=None):
        if engine == name:
            beliefs[attempt] = (belief, obs.upto(attempt), sample_stats)

    records = compare_offline(scenario, [name], replicates=replicates, seed=scenario.seed,
                              progress=progress, on_belief=on_belief, references=references.get())
    _save_beliefs(run, name, scenario, model, beliefs, scenario.seed)
    return records


def _closed_unit(scenario, name, seeds, progress):
    from probgrasp.inference.studies.comparison import compare_closed_loop

    return compare_closed_loop(scenario, [name], seeds=tuple(range(scenario.seed, scenario.seed + seeds)),
                               progress=progress)


def _summary(scenario, model, records, versions) -> dict:
    """A ``summary.json`` for the report: the offline sequence with the grid's belief."""
    from probgrasp.inference.studies.comparison import offline_sequence

    sites = list(latent_sites(model, scenario))
    obs = offline_sequence(scenario, jax.random.fold_in(jax.random.key(scenario.seed), 0))
    n = int(obs.count)

    def grid_value(t, metric, site=None):
        for r in records:
            if (r["engine"] == "reference" and r["attempt"] == t and r["metric"] == metric
                    and r.get("site") == site and r.get("mode") == "offline"):
                return r["value"]
        return None

    from probgrasp.inference.loop import simulated_lift
    from probgrasp.inference.session import attempt_keys, session_keys

    # a simulated lift at each recorded grasp, keyed like the loop's (attempt t's update key)
    k_loop = session_keys(scenario.seed)[1]
    pose = np.asarray(scenario.object.true_pose)
    truth = [bool(simulated_lift(attempt_keys(k_loop, t)[1], scenario, obs.grasp[t], pose))
             for t in range(n)]
    attempts = []
    for t in range(n):
        attempts.append({
            "attempt": t + 1,
            "grasp": np.asarray(obs.grasp[t]).tolist(),
            "distance": np.asarray(obs.distance[t]).tolist(),
            "touched": [bool(b) for b in np.asarray(obs.touched[t])],
            "belief_mean": {s: grid_value(t + 1, "mean", s) for s in sites},
            "belief_sd": {s: grid_value(t + 1, "sd", s) for s in sites},
            "mass_theta0_positive": grid_value(t + 1, "mass_theta0_positive"),
            "p_stable": None, "planned_p_stable": None, "true_outcome": bool(truth[t]), "ess": None,
            "collapsed": False,
        })
    return build_summary(
        "compare", scenario, engine="comparison", seed=scenario.seed, sites=sites, attempts=attempts,
        believed_stable=False, versions=versions, true_pose=list(scenario.object.true_pose),
        truly_stable=bool(truth[n - 1]) if n else False,
        note="offline comparison: the attempts are the recorded sequence fed to every engine; "
             "the belief columns are the grid reference posterior")


def comparison_table(records, title=""):
    """The rich tables of ``reports.tables.comparison_tables`` (the report's tables, the same
    cells): one row per engine and attempt (offline), then the closed-loop rows."""
    from rich.console import Group
    from rich.table import Table

    from probgrasp.reports.tables import comparison_tables

    tables = comparison_tables(records)
    out = []
    for which, name in (("offline", title), ("closed", "closed loop (each engine drives the grasp loop)")):
        spec = tables[which]
        if spec is None:
            continue
        t = Table(title=name)
        for col in spec["flat"]:
            t.add_column(col, overflow="fold")  # wrap long headers, never cut them
        for row in spec["rows"]:
            t.add_row(*row)
        out.append(t)
    return Group(*out) if len(out) > 1 else out[0]


def comparison_markdown(records) -> str:
    """The same tables as :func:`comparison_table`, as Markdown (``comparison.md``)."""
    from probgrasp.reports.tables import comparison_tables

    lines = []
    for spec in comparison_tables(records).values():
        if spec is None:
            continue
        if lines:
            lines.append("")
        lines += ["| " + " | ".join(spec["flat"]) + " |", "|" + "---|" * len(spec["flat"])]
        lines += ["| " + " | ".join(c.replace("|", "\\|") for c in row) + " |" for row in spec["rows"]]
    return "\n".join(lines) + "\n"


def run_compare(scenario: Scenario, engines, out: Path, *, seeds: int, replicates: int,
                force: bool, resume: bool, progress=None, versions=None):
    """Run (or resume) the comparison into ``out``; returns the printed table."""
    from probgrasp.report import build_report, run_figures

    run = RunDir(out)
    model = get_model(scenario.model)
    _prepare(run, scenario, force=force, resume=resume)
    from probgrasp.inference.engines import make_engine

    units = [("offline", "reference")] + [("offline", n) for n in engines]
    if seeds > 0:
        # the exact (reference) engine is the yardstick of the offline comparison; its closed
        # loop is slow (eager) and is run by the closed-loop study, not here
        units += [("closed", n) for n in engines if make_engine(n, model, scenario).kind != "exact"]
    references = _References(scenario, model)
    records: list = []
    for mode, name in units:
        path = run.partial_file(mode, name)
        if resume and path.exists():
            records += read_json(path)
            continue
        if name == "reference":
            references.get()
            recs = references.records
        elif mode == "offline":
            recs = _offline_unit(run, scenario, model, name, replicates, progress, references)
        else:
            recs = _closed_unit(scenario, name, seeds, progress)
        run.write_json(path, recs)
        records += recs
    run.write_json(run.comparison_file, records)
    run.write_text(run.comparison_md, comparison_markdown(records))
    run.write_record("compare", _summary(scenario, model, records, versions or {}))
    run_figures(run.path, force=True)
    build_report(run.path)
    return comparison_table(records, title=f"{scenario.name}: engines vs the grid posterior")
