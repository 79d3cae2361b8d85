"""An observed lift outcome is a fact: a failed lift never ends with "stop" at that grasp."""

import json

import pytest

FAILED_AT = [0.2055, -0.343, 12.216]  # the repro: the lift there failed



@pytest.mark.parametrize("scenario", ["paper", "tolerance"])
def test_a_failed_lift_is_not_answered_lift_there_again(tmp_path, cli, scenario):
    s = tmp_path / "s7"
    assert cli("session", "new", s, "--particles", 500, "--scenario", scenario).returncode == 0
    assert cli("session", "observe", s, "--grasp", "0,0,0", "--d1", 0.95, "--d2", 1.58).returncode == 0
    res = cli("session", "observe", s, "--grasp", ",".join(map(str, FAILED_AT)), "--d1", 1.09,
              "--d2", 1.02, "--stable", 0)
    assert res.returncode == 0, res.stderr
    res = cli("session", "plan", s)
    assert res.returncode == 0, res.stderr
    plan = json.loads(res.stdout.strip().splitlines()[-1])
    assert not plan["stop"], plan
    assert plan["grasp"] != pytest.approx(FAILED_AT, abs=1e-3), plan


def test_infer_ending_on_a_failed_lift_says_so(tmp_path, cli, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "rec.csv").write_text(
        "x,y,theta,d1,d2,touched1,touched2,stable\n"
        "0,0,0,0.95,1.58,1,1,\n"
        f"{FAILED_AT[0]},{FAILED_AT[1]},{FAILED_AT[2]},1.09,1.02,1,1,0\n")
    res = cli("infer", "--observations", "rec.csv", "--engine", "smc", "--particles", 500, "--out", "run")
    assert res.returncode == 0, res.stderr
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    last = summary["attempts"][-1]
    # the belief's verdict (P(S) > threshold) and the fact are kept apart, and the report says both
    assert last["observed_stable"] == 0 and "stable" not in last, last
    assert last["believed_stable"] == (last["p_stable"] > 0.5) == summary["believed_stable"]
    headline = (tmp_path / "run" / "report.md").read_text().split("\n## ")[0]
    assert "last lift observed to fail" in headline, headline


def test_the_lift_a_stop_recommends_is_recorded_without_force(tmp_path, cli):
    """plan -> observe -> stop (believed stable) -> the robot lifts there and it fails: recorded
    with the readings of the fingers closing there and --stable 0, no --force or --grasp needed;
    the next plan then moves on."""
    s = tmp_path / "lift"
    assert cli("session", "new", s, "--particles", 500, "--scenario", "tolerance").returncode == 0
    assert cli("session", "plan", s).returncode == 0
    res = cli("session", "observe", s, "--d1", 0.94, "--d2", 1.05)
    stop = json.loads(res.stdout)
    assert stop["stop"] and stop["reason"] == "believed-stable", stop  # seed 0 stops after one touch
    res = cli("session", "observe", s, "--d1", 0.95, "--d2", 1.04, "--stable", 0)
    assert res.returncode == 0, res.stderr
    lifted = json.loads(res.stdout)
    assert lifted["grasp"] == stop["grasp"] and not lifted["stop"], lifted
    plan = json.loads(cli("session", "plan", s).stdout)
    assert not plan["stop"] and plan["grasp"] != pytest.approx(stop["grasp"], abs=1e-3), plan
