"""End-to-end runs of the CLI: demo, report, compare (incl. --resume after a kill), reproducibility.

Small particle counts keep these affordable; what is checked is the contract (exit status,
files, their validity, determinism), not statistical quality, which the engine tests cover.
"""

import json
import math
import os
import signal
import subprocess
import sys
import time

import pytest
from run_schema import assert_valid_summary

from probgrasp.cli import main

SMALL = ["--particles", "300"]


def _cli(*args, timeout=900):
    return subprocess.run([sys.executable, "-m", "probgrasp", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout)


def _finite(x):
    if isinstance(x, dict):
        return all(_finite(v) for v in x.values())
    if isinstance(x, list):
        return all(_finite(v) for v in x)
    if isinstance(x, float):
        return math.isfinite(x)
    return True


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "run"
    proc = _cli("demo", "--out", out, "--seed", "3", *SMALL)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, proc


def test_demo_subprocess_writes_a_valid_run_directory(demo_run):
    out, proc = demo_run
    summary = assert_valid_summary(out, "demo")
    assert summary["engine"] == "pf-paper" and summary["seed"] == 3
    n = summary["n_attempts"]
    assert 1 <= n <= summary["max_attempts"]
    assert len(summary["attempts"]) == n
    for a in summary["attempts"]:
        assert len(a["grasp"]) == 3 and len(a["distance"]) == 2 and 0.0 <= a["p_stable"] <= 1.0
        assert set(a["belief_mean"]) == {"x0", "y0", "theta0"}
    assert _finite(summary)
    # the loop stops on the threshold or the cap, nothing else
    assert summary["believed_stable"] == (summary["attempts"][-1]["p_stable"] > 0.5)
    assert summary["believed_stable"] or n == summary["max_attempts"]
    beliefs = sorted((out / "beliefs" / "pf-paper").glob("attempt-*.nc"))
    assert len(beliefs) == n + 1
    html = (out / "report.html").read_text()
    assert "<img" in html and "http://" not in html and "https://" not in html
    assert "attempt" in proc.stdout


def test_report_rebuilds_from_the_run_directory_alone(demo_run, tmp_path, capsys):
    out, _ = demo_run
    copy = tmp_path / "copy"
    subprocess.run(["cp", "-r", str(out), str(copy)], check=True)
    (copy / "report.html").unlink()
    (copy / "report.md").unlink()
    assert main(["report", str(copy)]) == 0
    rebuilt = (copy / "report.html").read_text()
    original = (out / "report.html").read_text()
    # same sections and the same timeline table as the report the demo wrote
    for marker in ("Episode timeline", "Diagnostics per engine", "Figures"):
        assert marker in rebuilt and marker in original
    assert rebuilt.count("<tr") == original.count("<tr")
    assert (copy / "report.md").exists()


@pytest.mark.slow
def test_same_seed_same_summary_different_seed_differs(tmp_path, capsys):
    outs = {}
    for name, seed in (("a", 5), ("b", 5), ("c", 6)):
        outs[name] = tmp_path / name
        assert main(["demo", "--out", str(outs[name]), "--seed", str(seed), *SMALL]) == 0
    text = {k: (v / "summary.json").read_text() for k, v in outs.items()}
    assert text["a"] == text["b"]
    assert text["a"] != text["c"]


def test_compare_small_configuration(tmp_path):
    out = tmp_path / "cmp"
    proc = _cli("compare", "--engines", "pf-bayes,grid", "--seeds", "1", "--replicates", "2",
                "--out", out, *SMALL)
    assert proc.returncode == 0, proc.stderr[-3000:]
    records = json.loads((out / "comparison.json").read_text())
    engines = {r["engine"] for r in records}
    assert {"pf-bayes", "grid"} <= engines
    assert {r["mode"] for r in records} == {"offline", "closed-loop"}
    assert all(r["scenario"] == "paper" for r in records)
    assert any(r["metric"] == "energy_distance" and r["engine"] == "pf-bayes" for r in records)
    assert (out / "beliefs" / "pf-bayes" / "attempt-1.nc").exists()
    assert (out / "report.html").exists()
    assert_valid_summary(out, "compare")


@pytest.mark.slow
def test_compare_resume_after_kill_recomputes_nothing_finished(tmp_path):
    out = tmp_path / "cmp"
    args = [sys.executable, "-m", "probgrasp", "compare", "--engines", "pf-bayes,smc,grid",
            "--seeds", "0", "--replicates", "2", "--out", str(out), *SMALL]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True)
    first = out / "partial" / "offline-pf-bayes.json"
    deadline = time.time() + 600
    while not first.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.5)
    assert first.exists(), "first unit never finished"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "comparison.json").exists() or proc.returncode == 0
    kept = first.read_text()
    mtime = first.stat().st_mtime_ns
    # without --resume an existing run directory is refused
    assert _cli(*args[3:]).returncode == 2
    done = _cli(*args[3:], "--resume")
    assert done.returncode == 0, done.stderr[-3000:]
    assert first.stat().st_mtime_ns == mtime and first.read_text() == kept
    engines = {r["engine"] for r in json.loads((out / "comparison.json").read_text())}
    assert {"pf-bayes", "smc", "grid"} <= engines
