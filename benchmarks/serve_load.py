"""Load and overhead of ``probgrasp serve`` (loopback only, bounded in time).

    .venv/bin/python -m benchmarks.serve_load [--engine smc] [--sessions 8] [--steps 20] [--budget 900]

One run measures, against peers in the same run:

* **step ratios** -- the same sequence of steps (same seed, same simulated readings) three ways:
  a server step (plan + observe over HTTP from this process to a server subprocess, the commit
  included); the same step through a warm in-process :class:`~probgrasp.session.GraspSession`
  with a directory (commit included); the bare engine update (``engine.update``, jitted, on the
  same state and observations).  Targets: server <= 1.3x in-process + 50 ms; in-process <= 3x
  bare + 100 ms.
* **load** -- ``--sessions`` concurrent sessions (one thread each) x ``--steps`` steps: p50/p95
  step latency, steps/s, and that every acknowledged step is committed on disk afterwards
  (``session.json`` and ``steps/<t>/`` of each), with the server stopped first.

A step is: plan; the simulated robot closes its fingers at the plan's grasp at the scenario's
true pose (``sim.sense``); observe.  A plan that says stop (believed stable) is answered as a
robot would: it lifts there and records the lift as failed (``stable = 0``), so the loop goes
on until ``--steps`` (the scenario's ``loop.max_attempts`` is raised to it).  Writes
``benchmarks/serve_load.json`` (or ``--out``) and prints the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import jax
import numpy as np

from benchmarks.timing import machine
from probgrasp import sim
from probgrasp.client import SessionClient
from probgrasp.inference.session import attempt_keys
from probgrasp.models import load_scenario
from probgrasp.rundir import RunDir, read_session
from probgrasp.session import GraspSession

HERE = Path(__file__).parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Robot:
    """Readings of a grasp at the scenario's true pose (one noise key per session and attempt)."""

    def __init__(self, scenario):
        sc, s = scenario, scenario.sensor
        true = np.asarray(sc.object.true_pose, np.float32)
        self._sense = jax.jit(lambda k, g: sim.sense(k, sc.shape, sc.gripper_model, g, true, s.noise_sd,
                                                     s.contact_error))

    def read(self, grasp, seed: int, t: int):
        key = jax.random.fold_in(jax.random.key(1000 + seed), t)
        d, touched = jax.device_get(self._sense(key, np.asarray(grasp, np.float32)))
        return [float(v) for v in d], [bool(v) for v in touched]


def _step(plan_fn, observe_fn, robot: Robot, seed: int, t: int):
    """One step: plan, read at the grasp, observe (the lift of a stop recorded as failed)."""
    plan = plan_fn()
    (d1, d2), (t1, t2) = robot.read(plan["grasp"], seed, t)
    lift = plan["stop"]
    return observe_fn(d1, d2, t1, t2, 0 if lift else None)


def _quantiles(xs) -> dict:
    xs = sorted(xs)
    q = (lambda p: xs[min(len(xs) - 1, int(round(p * (len(xs) - 1))))]) if xs else (lambda p: None)
    return {"n": len(xs), "p50_s": q(0.5), "p95_s": q(0.95), "min_s": xs[0] if xs else None,
            "max_s": xs[-1] if xs else None}


class Server:
    def __init__(self, root: Path, token: str):
        self.port, self.token = _free_port(), token
        self.log = open(root.parent / "serve.log", "w")  # noqa: SIM115
        self.proc = subprocess.Popen([sys.executable, "-m", "probgrasp", "serve", "--root", str(root),
                                      "--port", str(self.port), "--token", token],
                                     stdout=self.log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 300
        while True:
            if self.proc.poll() is not None:
                raise SystemExit(f"server exited: {(root.parent / 'serve.log').read_text()}")
            try:
                self.client().health()
                return
            except OSError:
                if time.monotonic() > deadline:
                    raise SystemExit("server did not answer in 300 s") from None
                time.sleep(0.2)

    def client(self) -> SessionClient:
        return SessionClient(f"http://127.0.0.1:{self.port}", token=self.token, timeout=600)

    def stop(self):
        self.proc.terminate()
        self.proc.wait(timeout=120)
        self.log.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--engine", default="smc")
    ap.add_argument("--particles", type=int, default=None, help="default: the scenario's")
    ap.add_argument("--sessions", type=int, default=8)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--ratio-steps", type=int, default=8, help="steps timed for the ratios")
    ap.add_argument("--budget", type=float, default=900.0, help="seconds for the load phase")
    ap.add_argument("--out", type=Path, default=HERE / "serve_load.json")
    args = ap.parse_args(argv)

    base = load_scenario("paper")
    changes = {"loop.max_attempts": max(args.steps, args.ratio_steps + 2)}
    if args.particles:
        changes.update({"filter.n_particles": args.particles, "smc.n_particles": args.particles})
    sc = base.replace(**changes)
    robot = Robot(sc)
    tmp = Path(tempfile.mkdtemp(prefix="serve-load-"))
    root = tmp / "root"
    root.mkdir()
    (root / "bench.toml").write_text(sc.to_toml())
    new = {"scenario": "bench.toml", "engine": args.engine}
    server = Server(root, secrets.token_hex(16))
    c = server.client()
    t0 = time.perf_counter()
    c.create("warm", **new, seed=99)
    for t in range(2):  # compiles the server's engine, planner and assessor
        _step(lambda: c.plan("warm"),
              lambda d1, d2, t1, t2, st: c.observe("warm", d1, d2, touched1=t1, touched2=t2, stable=st),
              robot, 99, t)
    warm_server_s = time.perf_counter() - t0

    # -- ratios: the same steps over HTTP, in-process, bare ------------------------------------
    seed, k = 7, args.ratio_steps
    c.create("ratio", **new, seed=seed)
    http = []
    for t in range(k):
        a = time.perf_counter()
        _step(lambda: c.plan("ratio"),
              lambda d1, d2, t1, t2, st: c.observe("ratio", d1, d2, touched1=t1, touched2=t2, stable=st),
              robot, seed, t)
        http.append(time.perf_counter() - a)
    s = GraspSession.create(tmp / "inproc", sc, args.engine, seed=seed)
    w = GraspSession.create(tmp / "inproc-warm", sc, args.engine, seed=99)
    for t in range(2):  # this process's compilations
        _step(w.plan, lambda d1, d2, t1, t2, st: w.observe(d1, d2, touched1=t1, touched2=t2, stable=st),
              robot, 99, t)
    inproc, updates = [], []
    for t in range(k):
        before = s._state
        a = time.perf_counter()
        _step(s.plan, lambda d1, d2, t1, t2, st: s.observe(d1, d2, touched1=t1, touched2=t2, stable=st),
              robot, seed, t)
        inproc.append(time.perf_counter() - a)
        updates.append((attempt_keys(s._k_loop, t)[1], before, s._obs.upto(t + 1)))
    eng = s.engine
    update = jax.jit(eng.update) if eng.jittable else eng.update
    jax.block_until_ready(update(*updates[0]))
    bare = []
    for args_t in updates:
        a = time.perf_counter()
        jax.block_until_ready(update(*args_t))
        bare.append(time.perf_counter() - a)
    same = c.show("ratio")["attempts"] == json.loads(json.dumps(s.history))

    # -- load: N concurrent sessions x steps -----------------------------------------------------
    acked: dict[str, int] = {}
    lat: list[float] = []
    errors: list[str] = []
    lock = threading.Lock()
    deadline = time.monotonic() + args.budget

    def drive(i: int):
        name, cl = f"load-{i}", server.client()
        cl.create(name, **new, seed=i)
        for t in range(args.steps):
            if time.monotonic() > deadline:
                return
            a = time.perf_counter()
            try:
                row = _step(lambda: cl.plan(name),
                            lambda d1, d2, t1, t2, st: cl.observe(name, d1, d2, touched1=t1, touched2=t2,
                                                                  stable=st), robot, i, t)
            except Exception as e:  # noqa: BLE001 - counted and reported, never hidden
                with lock:
                    errors.append(f"{name} step {t + 1}: {e}")
                return
            with lock:
                lat.append(time.perf_counter() - a)
                acked[name] = row["attempt"]

    threads = [threading.Thread(target=drive, args=(i,)) for i in range(args.sessions)]
    a = time.perf_counter()
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    wall = time.perf_counter() - a
    server.stop()
    lost = []
    for i in range(args.sessions):
        name = f"load-{i}"
        d = root / name
        rec = read_session(d)
        n = acked.get(name, 0)
        missing = [t for t in range(n + 1)
                   if not all(p.is_file() for p in RunDir.step_files(RunDir(d).step_dir(t)))]
        if rec["step"] != n or missing:
            lost.append({"session": name, "acknowledged": n, "on_disk": rec["step"], "missing": missing})

    med = statistics.median
    r_server, r_inproc, r_bare = med(http), med(inproc), med(bare)
    out = {
        "machine": {**machine(), "loadavg_at_end": os.getloadavg()},
        "engine": args.engine, "particles": {"filter": sc.filter.n_particles, "smc": sc.smc.n_particles},
        "server_warm_up_s": warm_server_s,
        "ratios": {
            "steps": k, "same_history": same,
            "server_step_median_s": r_server, "inprocess_step_median_s": r_inproc,
            "bare_update_median_s": r_bare,
            "server_over_inprocess": r_server / r_inproc, "inprocess_over_bare": r_inproc / r_bare,
            "server_target_s": 1.3 * r_inproc + 0.05, "inprocess_target_s": 3 * r_bare + 0.1,
            "server_met": r_server <= 1.3 * r_inproc + 0.05, "inprocess_met": r_inproc <= 3 * r_bare + 0.1,
        },
        "load": {"sessions": args.sessions, "steps_each": args.steps, "budget_s": args.budget,
                 "steps_done": len(lat), "wall_s": wall, "steps_per_s": len(lat) / wall,
                 "latency": _quantiles(lat), "errors": errors, "lost": lost, "nothing_lost": not lost},
    }
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    rt, ld = out["ratios"], out["load"]
    print(f"step medians: server {r_server * 1e3:.0f} ms, in-process {r_inproc * 1e3:.0f} ms, bare update "
          f"{r_bare * 1e3:.0f} ms (same history: {same})")
    verdict = {True: "met", False: "MISSED"}
    print(f"server <= 1.3x in-process + 50 ms: {r_server * 1e3:.0f} <= {rt['server_target_s'] * 1e3:.0f} ms "
          f"{verdict[rt['server_met']]}; in-process <= 3x bare + 100 ms: {r_inproc * 1e3:.0f} <= "
          f"{rt['inprocess_target_s'] * 1e3:.0f} ms {verdict[rt['inprocess_met']]}")
    q = ld["latency"]
    print(f"load: {ld['steps_done']} steps of {args.sessions} x {args.steps} in {wall:.1f} s, "
          f"{ld['steps_per_s']:.2f} steps/s, p50 {q['p50_s']:.3f} s, p95 {q['p95_s']:.3f} s; "
          f"errors {len(errors)}; lost {len(lost)}")
    print(f"wrote {args.out}")
    if lost or errors:
        print(f"kept {tmp} (the server's log: {tmp / 'serve.log'})")
        return 1
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
