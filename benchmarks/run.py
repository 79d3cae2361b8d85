"""The probgrasp benchmark suite: ``.venv/bin/python -m benchmarks.run [--quick] [--only NAME]``.

Prints a table and writes ``benchmarks/results.json`` (machine, versions, date, and every
figure as median and spread over repeats, compile time apart from run time).  Baselines are
measured in the same run: a vectorised NumPy implementation of the contact model and the
particle-filter update (``benchmarks.numpy_baseline``) and the ``particles`` library's
adaptive-tempering SMC on the same likelihood (``benchmarks.particles_worker``, in its own
environment).  A missed target is printed and marked MISSED, never hidden; an engine that is
not available yet is marked UNAVAILABLE.

Groups (``--only``, comma-separated): contact, pf, episode, engines, demo -- one module each in
``benchmarks.suite``; this driver runs them, prints the tables and writes the results.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import resource
import sys
import time
import traceback
from pathlib import Path

# Device count (NUTS chains in parallel) before JAX starts; no persistent cache in the suite
# itself, so compile times are real XLA compilations (the demo figure measures the cache).
from probgrasp.jaxconfig import configure  # noqa: E402

configure(cache=False)


from benchmarks.suite.contact import bench_contact  # noqa: E402
from benchmarks.suite.demo import bench_demo  # noqa: E402
from benchmarks.suite.engines import bench_engines  # noqa: E402
from benchmarks.suite.episode import bench_episode  # noqa: E402
from benchmarks.suite.pf import bench_pf  # noqa: E402
from benchmarks.suite.table import print_ratios, print_table  # noqa: E402
from benchmarks.timing import Figure, git_commit, machine  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results.json"
GROUPS = ("contact", "pf", "episode", "engines", "demo")


class Config:
    def __init__(self, quick: bool, particles: bool):
        self.quick = quick
        self.particles = particles
        self.repeats = 5 if quick else 15
        self.min_time = 0.3 if quick else 1.0
        self.contact_n = 1_000_000
        self.pf_ns = (1_000, 10_000, 100_000) if quick else (1_000, 10_000, 100_000, 1_000_000)
        self.episodes_probe = 8
        self.batch_budget_s = 30.0 if quick else 90.0
        # NUTS (~30 s per run on 2 cores) and the demo (two whole processes) only in the full run
        self.engines = ("smc", "pf-bayes") if quick else ("smc", "pf-bayes", "nuts")
        # 30: the accuracy ESS of one engine is uncertain by about +-26 % (10 gave +-45 %)
        self.replicates = 4 if quick else 30
        self.nuts_replicates = 2


BENCHES = {"contact": bench_contact, "pf": bench_pf, "episode": bench_episode, "engines": bench_engines,
           "demo": bench_demo}


def _versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version()}
    for pkg in ("jax", "jaxlib", "numpy", "numpyro", "blackjax", "scipy"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = None
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.run", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="fewer repeats and sizes, no NUTS and no demo (a few minutes)")
    ap.add_argument("--only", action="append", default=[],
                    help=f"run only these groups (repeatable or comma-separated): {', '.join(GROUPS)}")
    ap.add_argument("--no-particles", action="store_true", help="skip the particles-library baseline")
    ap.add_argument("--out", default=str(RESULTS), help="results JSON (default benchmarks/results.json)")
    ap.add_argument("--strict", action="store_true", help="exit 1 when a target is MISSED or a figure errs")
    args = ap.parse_args(argv)
    only = [g.strip() for s in args.only for g in s.split(",") if g.strip()]
    skipped = []
    if not only:
        only = list(GROUPS)
        if args.quick:
            only.remove("demo")
            skipped.append(Figure("demo", "`probgrasp demo` cold/warm", "s", status="SKIPPED",
                                  note="--quick: run the full suite or --only demo"))
    bad = [g for g in only if g not in GROUPS]
    if bad:
        ap.error(f"--only: unknown group(s) {', '.join(bad)}; choose from {', '.join(GROUPS)}")
    cfg = Config(args.quick, not args.no_particles)
    started = time.perf_counter()
    load_avg_at_start = list(os.getloadavg())  # the machine field's name: read before any group runs
    date = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    figs: list[Figure] = []
    group_time = {}
    for g in only:
        t0 = time.perf_counter()
        print(f"[bench] {g} ...", file=sys.stderr, flush=True)
        try:
            figs += BENCHES[g](cfg)
        except Exception as e:  # noqa: BLE001 - one failing group must not hide the others
            traceback.print_exc()
            figs.append(Figure(g, f"{g} (group failed)", "", status="ERROR",
                               note=f"{type(e).__name__}: {e}"[:300]))
        group_time[g] = round(time.perf_counter() - t0, 1)
        print(f"[bench] {g} done in {group_time[g]} s", file=sys.stderr, flush=True)
    if args.quick and "engines" in only:
        skipped.append(Figure("engines", "nuts update per attempt", "ms", status="SKIPPED",
                              note="--quick: NUTS runs in the full suite"))
    figs += skipped
    total = time.perf_counter() - started
    results = {
        "date": date, "quick": args.quick, "groups": only, "git_commit": git_commit(),
        "machine": {**machine(), "load_avg_at_start": load_avg_at_start}, "versions": _versions(),
        "wall_s": round(total, 1),
        "group_wall_s": group_time,
        "peak_rss_mib_self": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "compile_s": {f.name: f.compile_s for f in figs if f.compile_s is not None},
        "figures": [f.to_json() for f in figs],
    }
    Path(args.out).write_text(json.dumps(results, indent=2) + "\n")
    print_table(figs, f"probgrasp benchmarks ({'quick' if args.quick else 'full'}), {date}, "
                      f"{results['machine']['cpu']} x{results['machine']['cores']}, {total:.0f} s")
    print_ratios(figs)
    missed = [f for f in figs if f.status in ("MISSED", "ERROR")]
    print(f"{len(figs)} figures, {sum(f.status == 'PASS' for f in figs)} PASS, "
          f"{sum(f.status == 'MISSED' for f in figs)} MISSED, "
          f"{sum(f.status == 'ERROR' for f in figs)} ERROR, "
          f"{sum(f.status == 'UNAVAILABLE' for f in figs)} UNAVAILABLE; results in {args.out}")
    return 1 if (args.strict and missed) else 0


if __name__ == "__main__":
    sys.exit(main())
