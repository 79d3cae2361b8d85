"""Timing helpers and the figure record of the benchmark suite (no JAX import at module level)."""

from __future__ import annotations

import math
import os
import platform
import subprocess
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["Figure", "figure", "ratio", "unavailable", "stats", "repeat", "compile_and_time",
           "fit_slope", "git_commit"]

ROOT = Path(__file__).resolve().parents[1]


def machine() -> dict:
    """What a figure was measured on: CPU model, cores (all and usable), memory, platform, JAX
    devices; the caller adds the load average at the moment it means."""
    import jax

    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem = round(int(line.split()[1]) / 1024**2, 1)
    except OSError:
        pass
    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        affinity = os.cpu_count()
    return {"cpu": model, "cores": os.cpu_count(), "usable_cores": affinity, "memory_gib": mem,
            "platform": platform.platform(), "jax_devices": [str(d) for d in jax.devices()]}


def git_commit(mark_dirty: bool = False) -> str | None:
    """Short hash of ``HEAD`` of the checkout (``None`` when git cannot tell); with
    ``mark_dirty``, ``+dirty`` is appended when tracked files have uncommitted changes."""
    def git(*args):
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=10)

    try:
        head = git("rev-parse", "--short", "HEAD")
        if head.returncode != 0 or not head.stdout.strip():
            return None
        dirty = mark_dirty and bool(git("status", "--porcelain", "--untracked-files=no").stdout.strip())
        return head.stdout.strip() + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return None


@dataclass
class Figure:
    """One measured figure: median and spread over repeats, compile time kept apart.

    ``target`` is ``(op, value)`` with ``op`` in ``"<="``/``">="``; ``status`` is PASS, MISSED,
    INFO (no target), UNAVAILABLE (the engine is not there yet), SKIPPED or ERROR.
    """

    group: str
    name: str
    unit: str
    median: float | None = None
    q25: float | None = None
    q75: float | None = None
    min: float | None = None
    max: float | None = None
    n: int = 0
    compile_s: float | None = None
    target: tuple | None = None
    status: str = "INFO"
    note: str = ""
    extra: dict = field(default_factory=dict)

    def judge(self) -> Figure:
        if self.status in ("UNAVAILABLE", "ERROR", "SKIPPED"):
            return self
        if self.target is None or self.median is None or not math.isfinite(self.median):
            self.status = "INFO" if self.target is None else "MISSED"
            return self
        op, value = self.target
        ok = self.median <= value if op == "<=" else self.median >= value
        self.status = "PASS" if ok else "MISSED"
        return self

    def to_json(self) -> dict:
        d = asdict(self)
        d["target"] = None if self.target is None else {"op": self.target[0], "value": self.target[1]}
        return d


def figure(group, name, unit, samples=None, *, compile_s=None, target=None, note="", extra=None,
           status=None) -> Figure:
    """A judged :class:`Figure` of ``samples`` (median and spread); ``status`` set overrides the
    judgement."""
    f = Figure(group, name, unit, compile_s=compile_s, target=target, note=note, extra=extra or {})
    if samples is not None:
        for k, v in stats(samples).items():
            setattr(f, k, v)
    if status:
        f.status = status
        return f
    return f.judge()


def ratio(group, name, value, target, *, measured: str, peer: str, note="") -> Figure:
    """A figure that is a ratio against its peer measured in the same run (``extra`` keeps
    both sides for the peer table)."""
    return figure(group, name, "x", [value], target=target, note=note or f"{measured} vs {peer}",
                  extra={"measured": measured, "peer": peer, "ratio": True})


def unavailable(group, name, unit, err, target=None) -> Figure:
    """A figure that could not be measured: status UNAVAILABLE, the error as its note."""
    return Figure(group, name, unit, target=target, status="UNAVAILABLE", note=f"{type(err).__name__}: {err}")


def stats(samples) -> dict:
    """Median, quartiles, min, max and count of a list of numbers."""
    a = np.asarray(samples, float)
    if a.size == 0:
        return {"median": None, "q25": None, "q75": None, "min": None, "max": None, "n": 0}
    q25, med, q75 = np.percentile(a, [25, 50, 75])
    return {"median": float(med), "q25": float(q25), "q75": float(q75), "min": float(a.min()),
            "max": float(a.max()), "n": int(a.size)}


def repeat(fn, repeats: int, *, warmup: int = 1, min_total_s: float = 0.0, max_repeats: int | None = None):
    """Wall times (s) of ``fn()`` (which must block until its result is ready).

    Runs ``warmup`` untimed calls, then at least ``repeats`` timed ones and more while the total is
    below ``min_total_s`` (short calls get more samples), up to ``max_repeats``.
    """
    for _ in range(warmup):
        fn()
    times = []
    cap = max_repeats or max(repeats, 1000)
    while len(times) < repeats or (sum(times) < min_total_s and len(times) < cap):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return times


def compile_and_time(jitted, args, repeats: int, **kw):
    """``(compile_s, run_times, compiled)``: ``lower(...).compile()`` timed apart from the calls."""
    import jax

    t0 = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    compile_s = time.perf_counter() - t0

    def call():
        jax.block_until_ready(compiled(*args))

    return compile_s, repeat(call, repeats, **kw), compiled


def fit_slope(ns, ts) -> float:
    """Least-squares ``k`` in ``t ~ c N^k`` (log-log)."""
    x, y = np.log(np.asarray(ns, float)), np.log(np.asarray(ts, float))
    return float(np.polyfit(x, y, 1)[0])
