"""Measurements from outside: recorded files (``probgrasp infer``) and grasp sessions.

Accuracy is checked against an exact posterior of the same model (the grid at twice the
default resolution); sessions are checked for crash safety (a process killed before and after
its commit point), the lock, rebuilding from disk, and -- in the slow test -- a simulated robot
driving a session in separate processes.
"""

import fcntl
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
import xarray as xr
from cli_checks import one_line_error
from run_schema import assert_valid_summary

from probgrasp import sim
from probgrasp.inference.engines import make_engine
from probgrasp.inference.errors import SessionError
from probgrasp.inference.grid import grid_posterior
from probgrasp.inference.session import infer_recording
from probgrasp.inference.studies.comparison import offline_sequence
from probgrasp.models import (
    ObservationFileError,
    get_model,
    load_scenario,
    read_observations,
    write_observations,
)
from probgrasp.reports.io import load_datatree
from probgrasp.rundir import read_session
from probgrasp.session import GraspSession

HEADER = "x,y,theta,d1,d2,touched1,touched2"




def two_attempts(scenario, tmp_path, stable=None, name="seq.csv"):
    """The first two attempts of the comparison's offline sequence at the true pose, as a file."""
    obs = offline_sequence(scenario, jax.random.key(0))
    path = tmp_path / name
    write_observations(path, np.asarray(obs.grasp[:2]), np.asarray(obs.distance[:2]),
                       np.asarray(obs.touched[:2]), stable)
    return path


# --- the file format ----------------------------------------------------------------------------

BAD_FILES = {
    # name: (file name, content, expected line, expected column / phrase)
    "non-numeric": ("a.csv", f"{HEADER}\n0,0,0,1,1,1,1\n0,0,abc,1,1,1,1\n", 3,
                    "theta: 'abc' is not a number"),
    "missing column": ("b.csv", "x,y,theta,d1,touched1,touched2\n0,0,0,1,1,1\n", 1, "missing column d2"),
    "negative distance": ("c.csv", f"{HEADER}\n0,0,0,-0.5,1,1,1\n", 2, "d1: a distance must be >= 0"),
    "nan": ("d.csv", f"{HEADER}\n0,0,0,1,nan,1,1\n", 2, "d2: must be finite"),
    "empty file": ("e.csv", "", 1, "file is empty"),
    "header only": ("f.csv", f"{HEADER}\n", 2, "no attempts"),
    "wrong delimiter": ("g.csv", HEADER.replace(",", ";") + "\n0;0;0;1;1;1;1\n", 1,
                        "separated by semicolons"),
    "bad flag": ("h.csv", f"{HEADER}\n0,0,0,1,1,yes,1\n", 2, "touched1: must be 0, 1, true or false"),
    "bad stable": ("i.csv", f"{HEADER},stable\n0,0,0,1,1,1,1,2\n", 2, "stable: must be 0, 1, true or false"),
    "short row": ("j.csv", f"{HEADER}\n0,0,0,1,1,1\n", 2, "expected 7 comma-separated cells"),
    "unknown column": ("k.csv", f"{HEADER},force\n0,0,0,1,1,1,1,3\n", 1, "unknown column 'force'"),
    "json negative": ("l.json", '[\n {"x": 0, "y": 0, "theta": 0, "d1": 1, "d2": 1, "touched1": 1, '
                      '"touched2": 1},\n {"x": 0, "y": 0, "theta": 0, "d1": 1, "d2": -2, "touched1": 1, '
                      '"touched2": 1}\n]\n', 3, "d2: a distance must be >= 0"),
    "json missing key": ("m.json", '[{"x": 0, "y": 0, "theta": 0, "d1": 1, "touched1": 1, "touched2": 1}]',
                         1, "d2: missing"),
    "json syntax": ("n.json", '[\n {"x": 0,,}\n]', 2, "invalid JSON"),
    "json string number": ("o.json", '[{"x": "left", "y": 0, "theta": 0, "d1": 1, "d2": 1, '
                           '"touched1": 1, "touched2": 1}]', 1, "x: 'left' is not a number"),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_malformed_recording_is_one_line_naming_file_line_column(case, tmp_path, cli):
    name, text, line, phrase = BAD_FILES[case]
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(ObservationFileError) as e:
        read_observations(path)
    assert str(e.value).startswith(f"{path}:{line}: "), str(e.value)
    out = tmp_path / "run"
    res = cli("infer", "--observations", path, "--engine", "pf-bayes", "--out", out)
    err = one_line_error(res, f"{path}:{line}: ", phrase)
    assert err == f"error: {e.value}"
    assert not out.exists() and not list(tmp_path.glob(".run*")), "a refused run wrote something"


def test_reader_round_trip_and_spellings(tmp_path):
    p = tmp_path / "r.csv"
    p.write_text(f"{HEADER},stable\n\n0.5,-0.25,-12.5,1.25,0.75,true,FALSE,\n0,0,0,0,1.5,0,1,1\n")
    r = read_observations(p)
    assert len(r) == 2 and r.lines == (3, 4)
    np.testing.assert_array_equal(r.grasp, [[0.5, -0.25, -12.5], [0, 0, 0]])
    np.testing.assert_array_equal(r.touched, [[True, False], [False, True]])
    assert np.isnan(r.stable[0]) and r.stable[1] == 1
    q = write_observations(tmp_path / "q.csv", r.grasp, r.distance, r.touched, r.stable)
    r2 = read_observations(q)
    for f in ("grasp", "distance", "touched", "stable"):
        np.testing.assert_array_equal(getattr(r2, f), getattr(r, f))
    js = tmp_path / "r.json"
    js.write_text(json.dumps(r.rows()))
    r3 = read_observations(js)
    np.testing.assert_array_equal(r3.distance, r.distance)
    obs = r3.observations(capacity=4)
    assert int(obs.count) == 2 and obs.outcome_mask.tolist() == [False, True, False, False]


# --- infer --------------------------------------------------------------------------------------


@pytest.mark.parametrize("engine", ["smc", "grid"])
def test_infer_matches_exact_posterior(engine, tmp_path):
    """Must-show: the final belief's mean within 0.15 reference sd and its sd within 15 % of the
    exact posterior (the grid at twice the default resolution) on a recorded two-attempt file."""
    sc = load_scenario("paper")
    model = get_model(sc.model)
    rec = read_observations(two_attempts(sc, tmp_path))
    run = infer_recording(rec, make_engine(engine, model, sc), model, sc, seed=3)
    ref = grid_posterior(model, sc, rec.observations(), resolution=6.0)
    final = run.attempts[-1]
    for s in ("x0", "y0", "theta0"):
        z = abs(final["belief_mean"][s] - ref.mean[s]) / ref.sd[s]
        ratio = final["belief_sd"][s] / ref.sd[s]
        assert z < 0.15, (engine, s, z)
        assert abs(ratio - 1) < 0.15, (engine, s, ratio)
    assert len(run.beliefs) == 3 and final["log_evidence"] is not None


def test_observed_outcome_conditions_the_belief(tmp_path):
    """An observed stable = 1 at attempt 2 raises that grasp's P(S) under the belief; stable = 0
    lowers it (the model's stability term, which the paper's loop leaves out)."""
    sc = load_scenario("paper")
    model = get_model(sc.model)
    p = {}
    for label, stable in (("none", None), ("stable", [None, 1]), ("unstable", [None, 0])):
        rec = read_observations(two_attempts(sc, tmp_path, stable, name=f"{label}.csv"))
        ref = infer_recording(rec, make_engine("grid", model, sc), model, sc, seed=0)
        p[label] = ref.attempts[-1]["p_stable"]
    assert p["unstable"] + 0.05 < p["none"] < p["stable"] - 0.02, p


def test_infer_cli_writes_a_run_without_ground_truth(tmp_path, cli, monkeypatch):
    monkeypatch.chdir(tmp_path)  # from a user's folder, outside the repository
    sc = load_scenario("paper")
    path = two_attempts(sc, tmp_path, stable=[None, 1])
    res = cli("infer", "--observations", path.name, "--engine", "pf-bayes", "--out", "run")
    assert res.returncode == 0, res.stderr
    run = tmp_path / "run"
    summary = assert_valid_summary(run, "infer")
    assert summary["n_attempts"] == 2

    def keys(x):
        if isinstance(x, dict):
            for k, v in x.items():
                yield k
                yield from keys(v)
        elif isinstance(x, list):
            for v in x:
                yield from keys(v)

    assert not [k for k in keys(summary) if "true" in k], "a recorded run claims a ground truth"
    assert summary["attempts"][1]["observed_stable"] == 1
    assert set(summary["final_belief"]["mean"]) == {"x0", "y0", "theta0"}
    from probgrasp.reports.io import load_datatree

    files = sorted((run / "beliefs" / "pf-bayes").glob("attempt-*.nc"))
    assert [f.name for f in files] == ["attempt-0.nc", "attempt-1.nc", "attempt-2.nc"]
    dt = load_datatree(files[-1])
    assert "true_pose" not in dt["constant_data"] and dt.attrs["data_source"] == "recorded"
    assert "stable" in dt["observed_data"]
    md = (run / "report.md").read_text()
    assert "no ground truth" in md and "true outcome" not in md and "observed S" in md
    assert (run / "report.html").stat().st_size > 10_000


# --- sessions -----------------------------------------------------------------------------------


def robot_reading(scenario, grasp, seed, t):
    """The simulated robot: the readings of ``grasp`` at the scenario's true pose."""
    key = jax.random.fold_in(jax.random.key(1000 + seed), t)
    s = scenario.sensor
    d, touched = sim.sense(key, scenario.shape, scenario.gripper_model, np.asarray(grasp, np.float32),
                           np.asarray(scenario.object.true_pose, np.float32), s.noise_sd, s.contact_error)
    return [float(v) for v in d], [bool(v) for v in touched]


def test_session_in_python_rebuilds_bit_for_bit(tmp_path):
    sc = load_scenario("paper")
    s = GraspSession.create(tmp_path / "s", sc, "pf-bayes", seed=5)
    p1 = s.plan()
    assert p1["attempt"] == 1 and not p1["stop"]
    d, t = robot_reading(sc, p1["grasp"], 5, 0)
    row = s.observe(d[0], d[1], touched1=t[0], touched2=t[1])
    assert row["planned"] and row["planned_p_stable"] == p1["p_stable"]
    again = GraspSession.load(tmp_path / "s")
    for a, b in zip(jax.tree.leaves(s._state), jax.tree.leaves(again._state), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert again.plan() == s.plan()  # the same next plan from disk
    # the views are derived data, off the step's path: built when asked, from memory or from disk
    view = tmp_path / "s" / "beliefs" / "pf-bayes" / "attempt-1.nc"
    assert not view.exists()
    shutil.copytree(tmp_path / "s", tmp_path / "copy")
    s.refresh_views()
    summary = assert_valid_summary(tmp_path / "s", "session")  # the run-directory view
    assert summary["n_attempts"] == 1 and summary["attempts"][0]["planned"]
    GraspSession.load(tmp_path / "copy").refresh_views()  # rebuilt from steps/1 alone
    made, rebuilt = load_datatree(view), load_datatree(tmp_path / "copy" / view.relative_to(tmp_path / "s"))
    for group in ("posterior", "sample_stats", "observed_data"):
        xr.testing.assert_identical(made[group].to_dataset(), rebuilt[group].to_dataset())
    with pytest.raises(SessionError, match="no planned grasp"):
        GraspSession(sc, "pf-bayes").observe(1.0, 1.0)
    # an in-memory session saved later holds every step
    mem = GraspSession(sc, "pf-bayes", seed=5)
    mem.plan()
    mem.observe(d[0], d[1], touched1=t[0], touched2=t[1])
    mem.save(tmp_path / "m")
    assert read_session(tmp_path / "m")["step"] == 1
    assert (tmp_path / "m" / "steps" / "1" / "state.npz").is_file()
    assert GraspSession.load(tmp_path / "m").plan() == again.plan()


def test_session_cli_errors(tmp_path, cli):
    res = cli("session", "plan", tmp_path / "nowhere")
    one_line_error(res, "no such directory")
    d = tmp_path / "s"
    assert cli("session", "new", d, "--engine", "pf-bayes").returncode == 0
    one_line_error(cli("session", "new", d), "already exists")
    one_line_error(cli("session", "observe", d, "--d1", 1, "--d2", 1), "no planned grasp")
    one_line_error(cli("session", "observe", d, "--d1", -1, "--d2", 1), "--d1", ">= 0")
    one_line_error(cli("session", "observe", d, "--d1", 1, "--d2", 1, "--touched1", "yes"), "--touched1")
    one_line_error(cli("session", "observe", d, "--d1", 1, "--d2", 1, "--grasp", "1,2"), "--grasp")
    assert read_session(d)["step"] == 0  # nothing applied
    res = cli("session", "observe", d, "--d1", 1.0, "--d2", 1.2, "--grasp", "0,0,0")
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["attempt"] == 1
    assert_valid_summary(d, "session")
    shown = json.loads(cli("session", "show", d).stdout)
    assert shown["n_attempts"] == 1 and shown["attempts"][0]["planned"] is False
    assert set(shown["belief"]["mean"]) == {"x0", "y0", "theta0"} and not shown["stop"]
    (d / "session.json").write_text("{not json")
    one_line_error(cli("session", "show", d), "corrupt")


def _cli_process(*args, env=None):
    return subprocess.run([sys.executable, "-m", "probgrasp", *map(str, args)], capture_output=True,
                          text=True, timeout=300, env={**os.environ, **(env or {})})


def test_killed_observe_leaves_previous_or_next_step(tmp_path, cli):
    """A process killed just before its commit leaves the previous step; just after, the next
    one (views rebuilt on the next read); either way the session goes on."""
    d = tmp_path / "s"
    assert cli("session", "new", d, "--engine", "pf-bayes").returncode == 0
    before = (d / "session.json").read_text()
    proc = _cli_process("session", "observe", d, "--d1", 1.0, "--d2", 1.2, "--grasp", "0,0,0",
                        env={"PROBGRASP_FAULT": "before-commit"})
    assert proc.returncode == -9, (proc.returncode, proc.stderr)
    assert (d / "session.json").read_text() == before  # the previous step, untouched
    assert (d / "steps" / "1").is_dir()  # the uncommitted step's files: ignored, then replaced
    assert GraspSession.load(d).n_attempts == 0
    proc = _cli_process("session", "observe", d, "--d1", 1.0, "--d2", 1.2, "--grasp", "0,0,0",
                        env={"PROBGRASP_FAULT": "after-commit"})
    assert proc.returncode == -9, (proc.returncode, proc.stderr)
    assert read_session(d)["step"] == 1  # committed: the next step
    assert json.loads((d / "summary.json").read_text())["n_attempts"] == 0  # its view is stale ...
    res = cli("report", d)  # ... until the next read rebuilds it
    assert res.returncode == 0, res.stderr
    assert json.loads((d / "summary.json").read_text())["n_attempts"] == 1
    assert (d / "beliefs" / "pf-bayes" / "attempt-1.nc").is_file()
    plan = json.loads(cli("session", "plan", d).stdout)
    assert plan["attempt"] == 2


def test_second_concurrent_observe_fails(tmp_path, cli):
    d = tmp_path / "s"
    assert cli("session", "new", d, "--engine", "pf-bayes").returncode == 0
    fd = os.open(d / ".lock", os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)  # a first observe in progress holds the lock
    try:
        res = cli("session", "observe", d, "--d1", 1.0, "--d2", 1.2, "--grasp", "0,0,0")
        one_line_error(res, "busy")
    finally:
        os.close(fd)
    assert read_session(d)["step"] == 0


HARNESS = r"""
import json, sys
from pathlib import Path
sys.path.insert(0, {tests!r})
from test_session import robot_reading
from probgrasp.session import GraspSession
action, dirs = sys.argv[1], sys.argv[2:]
out = {{}}
for d in dirs:
    s = GraspSession.load(d)
    if action == "plan":
        out[d] = s.plan()
    else:
        p = s.pending_plan
        seed = int(Path(d).name.split("-")[1])
        dist, touched = robot_reading(s.scenario, p["grasp"], seed, s.n_attempts)
        s.observe(dist[0], dist[1], touched1=touched[0], touched2=touched[1])
        out[d] = s.status()
print(json.dumps(out))
"""


@pytest.mark.slow
def test_robot_harness_reaches_stop_in_separate_processes(tmp_path, cli):
    """Must-show: a simulated robot drives sessions (plan -> simulate the reading at the true
    pose with ``sim`` -> observe), every step a separate process; at the paper's true pose at
    least 9 of 10 seeds stop believed stable within the loop cap, and a session rebuilt from disk
    gives the same next plan.  (The commands themselves run as processes in
    test_killed_observe_leaves_previous_or_next_step.)"""
    sc = load_scenario("paper")
    dirs = []
    for seed in range(10):
        d = tmp_path / f"seed-{seed}"
        GraspSession.create(d, sc, "smc", seed=seed)
        dirs.append(str(d))
    code = HARNESS.format(tests=str(Path(__file__).parent))
    active, checked = list(dirs), 0
    for _ in range(sc.loop.max_attempts + 1):
        plans = json.loads(subprocess.run([sys.executable, "-c", code, "plan", *active], check=True,
                                          capture_output=True, text=True, timeout=600).stdout)
        if active:  # rebuilt from disk in this process: the plan the other process printed
            fresh = GraspSession.load(active[0]).plan()
            assert json.loads(json.dumps(fresh)) == plans[active[0]], (fresh, plans[active[0]])
            checked += 1
        active = [d for d in active if not plans[d]["stop"]]
        if not active:
            break
        subprocess.run([sys.executable, "-c", code, "observe", *active], check=True, capture_output=True,
                       text=True, timeout=600)
    reasons = [GraspSession.load(d).status()["reason"] for d in dirs]
    assert sum(r == "believed-stable" for r in reasons) >= 9, reasons
    assert checked >= 3  # the same-plan check ran at several attempts
