"""Group ``demo``: ``probgrasp demo`` as a whole process, cold and warm compilation cache,
against the floor of importing its libraries; a refusal of a bad option and of a bad scenario
file against a bare interpreter's start-up."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from benchmarks.timing import Figure, figure, ratio

ROOT = Path(__file__).resolve().parents[2]


# A small launcher process: a child forked straight from this (large) benchmark process would
# inherit its resident-set high-water mark (Linux keeps it across exec), so the demo is started
# from a fresh interpreter and its own peak RSS read with wait4.
_LAUNCHER = """
import json, os, subprocess, sys, time
t0 = time.perf_counter()
p = subprocess.Popen(sys.argv[2:], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
out = p.stdout.read()
_, status, ru = os.wait4(p.pid, 0)
p.returncode = os.waitstatus_to_exitcode(status)
wall = time.perf_counter() - t0
json.dump({"wall_s": wall, "maxrss_kib": ru.ru_maxrss, "rc": os.waitstatus_to_exitcode(status),
           "output": out.decode(errors="replace")[-4000:]}, open(sys.argv[1], "w"))
"""


def _run_child(cmd, env):
    """``(wall_s, peak_rss_mib, returncode, output)`` of ``cmd`` run as a separate process."""
    with tempfile.TemporaryDirectory() as tmp:
        res = Path(tmp) / "rusage.json"
        subprocess.run([sys.executable, "-I", "-c", _LAUNCHER, str(res), *cmd], env=env, cwd=ROOT,
                       check=True)
        r = json.loads(res.read_text())
    return r["wall_s"], r["maxrss_kib"] / 1024, r["rc"], r["output"]


# The libraries the demo process imports (its floor): JAX and NumPyro for the episode, xarray with
# netCDF4 (and distributed: xarray's netCDF writer asks dask for its scheduler whenever dask is
# installed; dask.array: xarray imports it when it makes its first Dataset, whenever dask is
# installed -- 0.3-0.5 s here, counted in the demo's own time before 2026-12-24) for the beliefs,
# ArviZ, matplotlib and SciPy for the report, typer and rich for the CLI.
DEMO_LIBRARIES = ("jax", "jax.numpy", "numpyro", "xarray", "netCDF4", "distributed", "dask.array",
                  "arviz_base", "arviz_stats", "arviz_plots", "matplotlib.pyplot", "scipy.stats", "typer",
                  "rich")


# the refusals timed: a bad option and a bad scenario file (refused before any heavy import)
REFUSALS = (("a bad option", ["demo", "--particles", "-3"]),
            ("a bad scenario file", ["demo", "--scenario", "{bad}"]))


def _refusals(exe_cmd, env, tmp: Path) -> list[Figure]:
    """Each refusal's wall (3 runs, median) and its ratio to ``python -c pass``."""
    bad = tmp / "bad.toml"
    bad.write_text((ROOT / "models" / "scenarios" / "paper.toml").read_text()
                   .replace("noise_sd = 0.05", "noise_sd = -1.0"))
    startup = [_run_child([sys.executable, "-c", "pass"], env)[0] for _ in range(3)]
    start_s = float(np.median(startup))
    figs = [figure("demo", "python start-up: `python -c pass`", "s", startup)]
    for label, args in REFUSALS:
        cmd = exe_cmd + [a.format(bad=bad) for a in args] + ["--out", str(tmp / "refused")]
        runs = [_run_child(cmd, env) for _ in range(3)]
        walls = [r[0] for r in runs]
        status = None if all(r[2] == 2 for r in runs) else "ERROR"
        wall = float(np.median(walls))
        figs.append(figure("demo", f"refusal of {label} wall", "s", walls, target=("<=", 1.5),
                           status=status, note=runs[0][3].strip()[-120:]))
        figs.append(ratio("demo", f"refusal of {label} / python start-up", wall / start_s, None,
                          measured=f"refusal {wall:.2f} s", peer=f"python start-up {start_s:.2f} s"))
    return figs


def bench_demo(cfg) -> list[Figure]:
    exe = ROOT / ".venv" / "bin" / "probgrasp"
    if not exe.exists():
        exe_cmd = [sys.executable, "-m", "probgrasp"]
    else:
        exe_cmd = [str(exe)]
    figs = []
    cache = Path(tempfile.mkdtemp(prefix="probgrasp-bench-cache-"))
    outdir = Path(tempfile.mkdtemp(prefix="probgrasp-bench-demo-"))
    env = dict(os.environ, PROBGRASP_CACHE_DIR=str(cache))
    env.pop("XLA_FLAGS", None)
    try:
        imports = "import " + ", ".join(DEMO_LIBRARIES)

        def floor_run() -> float:
            wall, _, rc, output = _run_child([sys.executable, "-c", imports], env)
            if rc != 0:
                raise RuntimeError(f"import floor: {output.strip()[-200:]}")
            return wall

        floor = [floor_run()]
        figs += _refusals(exe_cmd, env, outdir)
        runs, phases, ratios = [], [], []
        # each demo run right after a run of its floor, and each ratio taken against that floor:
        # these CPUs drift by up to 2x within minutes, so a floor measured before every demo run
        # (one figure) moved the warm ratio by 0.8 between two fresh clones of one commit.  The
        # warm run three times (the median of its ratios is judged; one run moves by 1 s here);
        # the last draws every figure in the demo's own process: the figure process's share of
        # the warm run, on this machine
        one_process = {"PROBGRASP_FIGURE_WORKERS": "0"}
        for label, extra_env, repeats in (("first run (empty compilation cache)", {}, 1),
                                          ("second run (warm persistent cache)", {}, 3),
                                          ("warm, figures in one process", one_process, 1)):
            cmd = exe_cmd + ["demo", "--out", str(outdir / "run"), "--force"]
            walls, paired = [], []
            for _ in range(repeats):
                floor.append(floor_run())
                wall, rss, rc, output = _run_child(cmd, dict(env, **extra_env))
                walls.append(wall)
                paired.append(wall / floor[-1])
                if rc != 0:
                    break
            runs.append(float(np.median(walls)))
            ratios.append((float(np.median(paired)), float(np.median(floor[-len(paired):]))))
            try:
                ph = json.loads((outdir / "run" / "timings.json").read_text())
            except (OSError, ValueError):
                ph = {}
            phases.append(ph)
            status = None if rc == 0 else "ERROR"
            split = ", ".join(f"{k.removesuffix('_s')} {v:.1f} s" for k, v in ph.items())
            runs_note = "" if repeats == 1 else f"median of {len(walls)} runs; the last run's "
            failed = "" if rc == 0 else f"; exit {rc}: " + output.strip()[-200:]
            figs.append(figure("demo", f"`probgrasp demo` wall, {label}", "s", walls, status=status,
                               extra={"peak_rss_mib": rss, "returncode": rc, "phases_s": ph},
                               note=f"peak RSS {rss:.0f} MiB; {runs_note}{split}{failed}"))
        figs.insert(0, figure("demo", "import floor: a process importing the demo's libraries", "s", floor,
                              note=", ".join(DEMO_LIBRARIES) + "; one run before each demo run"))
        n_entries = sum(1 for p in cache.rglob("*") if p.is_file())
        figs.append(figure("demo", "demo speed-up second / first run", "x", [runs[0] / runs[1]],
                           target=(">=", 2.0), note=f"{n_entries} cache files written"
                           + ("" if n_entries else " (the demo did not enable the cache: "
                                                 "jaxconfig.configure())")))
        for label, wall, (r, floor_s), goal in (
                ("warm cache", runs[1], ratios[1], ("<=", 2.0)),
                ("cold cache", runs[0], ratios[0], ("<=", 4.0)),
                ("warm, figures in one process", runs[2], ratios[2], None)):
            figs.append(ratio("demo", f"`probgrasp demo`, {label} / import floor", r, goal,
                              measured=f"demo {wall:.1f} s",
                              peer=f"import floor {floor_s:.1f} s (each run against the floor run "
                                   "before it)"))
    finally:
        shutil.rmtree(cache, ignore_errors=True)
        shutil.rmtree(outdir, ignore_errors=True)
    return figs
