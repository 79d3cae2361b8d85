"""The run directory has one owner: RunDir's layout and kind, the one summary builder, the schema.

The commands' own summaries are checked against the schema by the tests that run them
(``run_schema.assert_valid_summary`` in test_cli_runs, test_session); here the pieces, without
running anything.
"""

import json

import pytest
from run_schema import validator

from probgrasp.models import Scenario
from probgrasp.rundir import KINDS, RunDir, RunDirError
from probgrasp.summary import SUMMARY_KINDS, SummaryError, build_summary

SC = Scenario()
ATTEMPT = {"attempt": 1, "grasp": [0.0, 0.1, 2.0], "distance": [1.0, 1.2], "touched": [True, False],
           "belief_mean": {"x0": 0.1, "y0": 0.0, "theta0": 1.0},
           "belief_sd": {"x0": 0.2, "y0": 0.3, "theta0": 4.0}, "p_stable": 0.4, "ess": 120.0,
           "collapsed": False, "true_outcome": False, "ess_before_resampling": None}
DEMO = dict(true_pose=[0.0, 0.0, 0.0], truly_stable=False, planner="paper", stop_rule="threshold",
            final_pose_error=[0.1, 0.0, 1.0])


def _demo(**over):
    fields = {**DEMO, **over}
    return build_summary("demo", SC, engine="pf-paper", seed=3, sites=["x0", "y0", "theta0"],
                         attempts=[dict(ATTEMPT)], believed_stable=False, versions={"jax": "0"}, **fields)


def test_the_builder_writes_what_the_schema_accepts():
    s = _demo()
    assert list(validator().iter_errors(json.loads(json.dumps(s)))) == []
    assert s["kind"] == "demo" and s["n_attempts"] == 1
    assert s["final_belief"] == {"mean": ATTEMPT["belief_mean"], "sd": ATTEMPT["belief_sd"]}
    assert set(SUMMARY_KINDS) < set(KINDS)


def test_the_builder_names_a_missing_or_unexpected_field():
    with pytest.raises(SummaryError, match="demo summary: missing planner"):
        build_summary("demo", SC, engine="e", seed=0, sites=["x0"], attempts=[], believed_stable=False,
                      versions={}, **{k: v for k, v in DEMO.items() if k != "planner"})
    with pytest.raises(SummaryError, match="unexpected note"):
        _demo(note="hi")
    with pytest.raises(SummaryError, match="kind"):
        build_summary("calibrate", SC, engine="e", seed=0, sites=[], attempts=[], believed_stable=False,
                      versions={})


@pytest.mark.parametrize("damage", ["no kind", "old final", "recorded field in a demo", "bad attempt"])
def test_the_schema_refuses_what_no_builder_writes(damage):
    s = json.loads(json.dumps(_demo()))
    if damage == "no kind":
        del s["kind"]
    elif damage == "old final":
        s["final"] = s["final_belief"]  # one name for the final belief: final_belief
    elif damage == "recorded field in a demo":
        s["observations_file"] = None
    else:
        s["attempts"][0]["touched"] = [True]
    assert list(validator().iter_errors(s))


def test_beliefs_are_listed_by_engine_then_attempt_number(tmp_path):
    run = RunDir(tmp_path)
    for engine, ts in (("smc", (0, 1)), ("pf-bayes", (10, 9, 0, 2))):
        for t in ts:
            path = run.belief_file(engine, t)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(b"")
    (run.belief_dir("smc") / ".attempt-1.nc.tmp-1").write_bytes(b"")  # never a belief
    assert [(e, t) for e, t, _ in run.belief_files()] == [
        ("pf-bayes", 0), ("pf-bayes", 2), ("pf-bayes", 9), ("pf-bayes", 10), ("smc", 0), ("smc", 1)]
    assert [t for _, t, _ in run.belief_files("smc")] == [0, 1]
    assert run.belief_file("smc", 1).relative_to(tmp_path).as_posix() == "beliefs/smc/attempt-1.nc"


def test_the_kind_is_recorded_not_guessed_from_the_files(tmp_path):
    run = RunDir(tmp_path)
    with pytest.raises(RunDirError, match="no recorded kind"):
        run.kind()
    run.write_record("compare", {**_demo(), "kind": "compare"})
    assert run.kind() == "compare" and run.read_json(run.summary_file)["kind"] == "compare"
    run.write_json(run.summary_file, {"scenario_name": "paper"})  # written before kinds existed
    with pytest.raises(RunDirError, match="summary.json: kind"):
        run.kind()
    run.summary_file.unlink()
    for kind, record in (("calibrate", run.sbc_file), ("compare-models", run.model_comparison_file),
                         ("sweep", run.sweep_file)):
        run.write_json(record, {})  # the record alone says nothing: its kind is not guessed
        with pytest.raises(RunDirError, match=f"{record.name}: kind"):
            run.kind()
        assert run.write_record(kind, {"x": 1}) == record
        assert run.kind() == kind and list(run.read_json(record)) == ["kind", "x"]
        record.unlink()
    run.write_json(run.sbc_file, {"kind": "sweep"})  # a kind its record cannot hold
    with pytest.raises(RunDirError, match="sbc.json: kind: expected one of calibrate, got 'sweep'"):
        run.kind()
    run.write_record("calibrate", {"x": 1, "kind": "sbc"})  # a document's own kind gives way
    assert run.read_json(run.sbc_file) == {"kind": "calibrate", "x": 1} and run.kind() == "calibrate"
    with pytest.raises(RunDirError, match="kind: expected one of"):
        run.record_file("grasp")


def test_the_layout_is_spelled_in_rundir_alone():
    """No module of the package but ``probgrasp/rundir.py`` names a file of a run directory."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    name = re.compile(r"""["'](?:(?:summary|sbc|sweep|session|comparison|model_comparison|plugins|timings|"""
                      r"""manifest)\.json|(?:scenario|sweep)\.toml|observations\.csv|"""
                      r"""(?:results|episodes|replications)\.parquet|closed_loop\.md|comparison\.md|"""
                      r"""report\.(?:html|md))["']|["']attempt-\{""")
    assert name.search('stage / "sbc.json"') and name.search("f'attempt-{t}.nc'")
    assert not name.search('"reason": "attempt-cap"')
    found = [f"{path.relative_to(root)}:{i}"
             for folder in ("probgrasp", "reports", "inference", "models", "sim")
             for path in sorted((root / folder).rglob("*.py")) if path != root / "probgrasp" / "rundir.py"
             for i, line in enumerate(path.read_text().splitlines(), 1) if name.search(line)]
    assert found == []
