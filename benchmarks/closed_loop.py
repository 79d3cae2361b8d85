"""The closed loop at scale: ``.venv/bin/python -m benchmarks.closed_loop [--episodes N] ...``.

Runs :func:`inference.scale_study.closed_loop_study` for every engine on the paper's scenario,
once at the paper's true pose and once with true poses drawn from the prior, and writes
``benchmarks/closed_loop.json`` (one entry per setting, with machine, versions and wall time)
and ``benchmarks/closed_loop.md`` (the table the README quotes).  Each finished setting is
written at once and skipped on the next run (``--fresh`` recomputes the selected settings), so
an interrupted study resumes.  Non-jittable engines (NUTS, the grid) get ``--budget-s`` seconds
per setting and report how many episodes fitted.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import sys
from pathlib import Path

from probgrasp.jaxconfig import configure  # noqa: E402

configure()

from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn  # noqa: E402

from benchmarks.timing import git_commit  # noqa: E402
from probgrasp.inference.engines import available_engines  # noqa: E402
from probgrasp.inference.studies.scale_study import closed_loop_study  # noqa: E402
from probgrasp.models import load_scenario  # noqa: E402
from probgrasp.reports.datatree import package_versions  # noqa: E402
from probgrasp.reports.sweep import study_table  # noqa: E402

HERE = Path(__file__).resolve().parent
OUT_JSON = HERE / "closed_loop.json"
OUT_MD = HERE / "closed_loop.md"


def _load(path: Path) -> dict:
    if not path.exists():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        print(f"{path.name}: unreadable, starting afresh", file=sys.stderr)
        return {}


def _write(results: dict) -> None:
    from probgrasp.reports.io import atomic_write_text

    atomic_write_text(OUT_JSON, json.dumps(results, indent=1))
    rows = [results[k] for k in sorted(results)]
    if rows:
        atomic_write_text(OUT_MD, study_table(rows) + "\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="benchmarks.closed_loop", description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--engines", default="pf-paper,pf-bayes,smc,grid,nuts")
    p.add_argument("--poses", default="paper,prior")
    p.add_argument("--scenario", default="paper")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--budget-s", type=float, default=900.0, help="per setting, non-jittable engines")
    p.add_argument("--fresh", action="store_true",
                   help="recompute the selected settings even when they are in the JSON")
    a = p.parse_args(argv)
    engines = [e for e in a.engines.split(",") if e]
    bad = [e for e in engines if e not in available_engines()]
    if bad or a.episodes < 1:
        print(f"engines: unknown {bad}; available {available_engines()}" if bad else "episodes: must be >= 1",
              file=sys.stderr)
        return 2
    sc = load_scenario(a.scenario)
    commit = git_commit(mark_dirty=True) or "unknown"  # at the start: the code that runs
    results = _load(OUT_JSON)
    for engine in engines:
        for pose in a.poses.split(","):
            key = f"{sc.name}/{engine}/{pose}/{a.episodes}/{a.seed}"
            if key in results and not a.fresh:
                print(f"{key}: done ({results[key]['wall_s']:.0f} s), skipped")
                continue
            columns = (TextColumn(f"{engine} @ {pose}"), BarColumn(),
                       TextColumn("{task.completed}/{task.total}"), TimeRemainingColumn())
            with Progress(*columns) as bar:
                task = bar.add_task("", total=a.episodes)

                def progress(done, total, bar=bar, task=task):
                    bar.update(task, completed=done)

                r = closed_loop_study(engine, sc, episodes=a.episodes, true_pose=pose, seed=a.seed,
                                      chunk_size=50, time_budget_s=a.budget_s, progress=progress)
            r["date"] = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
            r["versions"] = package_versions()
            r["git_commit"] = commit
            results[key] = r
            _write(results)
            print(f"{key}: {r['episodes_run']} episodes in {r['wall_s']:.0f} s; 2 or 3 attempts "
                  f"{r['share_2_or_3']:.1%}, truly stable {r['share_truly_stable']:.1%}", flush=True)
    print(study_table([results[k] for k in sorted(results)]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
