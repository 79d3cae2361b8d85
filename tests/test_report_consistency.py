"""One set of numbers per belief in every output (issue 23, item 5).

The timeline, the diagnostics table and ``summary.json`` show the same moments of a belief; the
headline counts the bullets it lists; flag thresholds follow the engine contract's
``collapse_threshold(N)``; a quantity has one name (``format.LABELS``); recorded ``EngineInfo``
fields are shown; an exact engine reports no sampling ESS; readings are written as given; the
PSIS-LOO table shows the main table's elpd.  One in-process ``probgrasp infer`` run; the
synthetic beliefs take its trees' shapes, so they reuse its compiled functions.
"""

import json
import re
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from probgrasp.cli import main
from probgrasp.inference.belief import Belief
from probgrasp.inference.contract import INFO_FIELDS, blank_info, collapse_threshold
from probgrasp.models import get_model, load_scenario
from probgrasp.reports import diagnostics as diag
from probgrasp.reports.belief_trees import observations_of
from probgrasp.reports.datatree import belief_to_datatree
from probgrasp.reports.format import LABELS, num
from probgrasp.reports.io import load_datatree
from probgrasp.reports.tables import diagnostics_tables, headline, timeline

SC = load_scenario("paper")
MODEL = get_model("paper")
SITES = ("x0", "y0", "theta0")
HEADER = "x,y,theta,d1,d2,touched1,touched2"
READINGS = [(0.0, 0.0, 0.0, 0.948, 1.09), (0.2, -0.1, 30.0, 1.3, 0.7)]


def _csv(path):
    path.write_text(HEADER + "\n" + "".join(",".join(map(repr, r)) + ",1,1\n" for r in READINGS))
    return path


@pytest.fixture(scope="module")
def infer_run(tmp_path_factory):
    """``probgrasp infer`` on two readings (pf-bayes at the paper's 500 particles, as test_session)."""
    tmp = tmp_path_factory.mktemp("infer")
    rc = main(["infer", "--observations", str(_csv(tmp / "seq.csv")), "--engine", "pf-bayes",
               "--out", str(tmp / "run")])
    assert rc == 0
    return tmp / "run"


@pytest.fixture(scope="module")
def tree(infer_run):
    """The run's belief after attempt 1: its shapes are the CLI's, so nothing compiles again."""
    return load_datatree(infer_run / "beliefs" / "pf-bayes" / "attempt-1.nc")


def _engine(kind="weighted", records=()):
    return SimpleNamespace(name="fake", kind=kind, has_evidence=False, records=frozenset(records),
                           extra_dims={})


def _dt(belief, tree, engine=None, info=None, attempt=1):
    return belief_to_datatree(belief, engine=engine or _engine(), info=info, scenario=SC,
                              obs=observations_of(tree, SC), attempt=attempt, seed=0, model=MODEL,
                              true_pose=None)


def _info(**fields):
    return jax.tree_util.tree_map(np.asarray, blank_info(**fields))


def _md_rows(md, header_start):
    lines = md.splitlines()
    i = next(k for k, line in enumerate(lines) if line.startswith(header_start))
    head = [c.strip() for c in lines[i].strip("|").split("|")]
    rows = []
    for line in lines[i + 2:]:
        if not line.startswith("|"):
            break
        rows.append(dict(zip(head, (c.strip() for c in line.strip("|").split("|")), strict=True)))
    return rows


# --- one set of moments, one count of flags, readings as given -----------------------------------


def test_diagnostics_table_moments_are_the_summary_moments(infer_run, tree):
    # the table read the resampled posterior draws before: their mean differs from the weighted
    # mean by ~ sd / sqrt(ESS); now both are belief_summary of the weighted particles
    a = json.loads((infer_run / "summary.json").read_text())["attempts"][0]
    res = diag.diagnose(tree)
    for s in SITES:
        assert res.summary.loc[s, "mean"] == pytest.approx(a["belief_mean"][s], rel=1e-5, abs=1e-6)
        assert res.summary.loc[s, "sd"] == pytest.approx(a["belief_sd"][s], rel=1e-5)
        lb, ub = (res.summary.loc[s, c] for c in ("eti94_lb", "eti94_ub"))
        assert lb < res.summary.loc[s, "mean"] < ub


def test_infer_report_timeline_equals_diagnostics_and_counts_its_bullets(infer_run):
    md = (infer_run / "report.md").read_text()
    summary = json.loads((infer_run / "summary.json").read_text())
    diag_rows = {(r["attempt"], r["site"]): r for r in _md_rows(md, "| attempt | site |")}
    for row in _md_rows(md, "| attempt | grasp"):
        a = summary["attempts"][int(row["attempt"]) - 1]
        for s in SITES:
            mean, sd = row[f"{s.replace('theta', 'θ')} mean ± sd"].split(" ± ")
            assert (mean, sd) == (num(a["belief_mean"][s]), num(a["belief_sd"][s]))
            d = diag_rows[(row["attempt"], s)]
            assert (d["mean"], d["sd"]) == (mean, sd), (row["attempt"], s, d, mean, sd)
    headline_line = md.splitlines()[2]
    bullets = [line for line in md.splitlines() if line.startswith("- ⚠ attempt")]
    n = re.search(r"(\d+) diagnostic flags?", headline_line)
    assert (int(n.group(1)) if n else 0) == len(bullets), (headline_line, bullets)
    if not n:
        assert "no diagnostic flags" in headline_line


def test_infer_writes_the_readings_as_given(infer_run):
    text = (infer_run / "summary.json").read_text()
    summary = json.loads(text)
    for a, (x, y, th, d1, d2) in zip(summary["attempts"], READINGS, strict=True):
        assert a["grasp"] == [x, y, th] and a["distance"] == [d1, d2]
    assert "0.948," in text and "0.94800" not in text
    assert "0.948," in (infer_run / "observations.csv").read_text()


def test_infer_report_shows_the_recorded_fields_and_one_ess_name(infer_run):
    from probgrasp.inference.engines import make_engine

    md = (infer_run / "report.md").read_text()
    engine = make_engine("pf-bayes", MODEL, SC)
    health = _md_rows(md, "| attempt | " + LABELS[next(f for f in INFO_FIELDS if f in engine.records)])
    shown = set(health[0]) - {"attempt"}
    assert shown == {LABELS[f] for f in INFO_FIELDS if f in engine.records}
    assert [r["attempt"] for r in health] == ["1", "2"]  # the prior: no update, nothing recorded
    # the quantity the timeline names is named so everywhere (no second name for it)
    assert LABELS["ess_before_resampling"] in md and LABELS["kish_ess"] not in md


# --- flags ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("n, ess, flagged", [(500, 250.0, False), (500, 43.0, False), (500, 22.0, False),
                                             (500, 12.0, True), (2500, 22.0, True)])
def test_ess_flag_threshold_is_the_contracts_collapse_threshold(tree, n, ess, flagged):
    # N = 500: the old fixed 400 flagged ESS 250 and 43; the contract's threshold is 20 (25 at 2500)
    rng = np.random.default_rng(0)
    parts = {s: jnp.asarray(rng.normal(size=(1, n)), jnp.float32) for s in SITES}
    b = Belief(parts, jnp.full((1, n), -jnp.log(n)), jnp.zeros(1), jnp.zeros(1, bool))
    info = _info(ess_before_resampling=jnp.float32(ess), distinct_ancestors=jnp.float32(n / 2))
    res = diag.diagnose(_dt(b, tree, _engine(records={"ess_before_resampling", "distinct_ancestors"}), info))
    assert res.stats["collapse_threshold"] == collapse_threshold(n)
    assert ("weight_collapse" in res.codes()) is flagged, res.flags
    if flagged:
        (msg,) = [f.message for f in res.flags]
        assert f"{LABELS['ess_before_resampling']} {ess:.1f} < {collapse_threshold(n):g}" in msg


def test_headline_counts_one_bullet_per_flag(tree):
    # one attempt with three flags: an unexplained reading, no convergence, a collapse
    b = diag.belief_of(tree)
    collapsed = b._replace(log_weights=jnp.full(b.shape, -1e4).at[:, 0].set(0.0), collapsed=jnp.ones(1, bool))
    eng = _engine(records={"unexplained", "converged", "steps", "collapsed"})
    info = _info(unexplained=jnp.bool_(True), converged=jnp.bool_(False), steps=jnp.int32(7),
                 collapsed=jnp.bool_(True))
    dts = [("fake", 0, _dt(b, tree, eng, attempt=0)), ("fake", 1, _dt(collapsed, tree, eng, info))]
    (eng_table,) = diagnostics_tables(dts)
    assert diag.diagnose(dts[1][2]).codes() == {"unexplained", "converged", "weight_collapse"}
    assert eng_table["n_flags"] == len(eng_table["flags"]) == 3
    s = {"kind": "infer", "scenario_name": "paper", "engine": "fake", "n_attempts": 1,
         "believed_stable": False, "attempts": [{"attempt": 1, "unexplained": False}]}
    _, _, md = headline(s, eng_table["n_flags"], [eng_table])
    assert "3 diagnostic flags" in md
    # the recorded fields are shown, those the engine does not record are not
    cols = eng_table["health_columns"]
    assert {LABELS[k] for k in ("unexplained", "converged", "steps", "collapsed")} <= set(cols)
    assert LABELS["max_weight"] not in cols
    (row,) = [r["cells"] for r in eng_table["health_rows"] if r["attempt"] == 1]
    assert row[cols.index(LABELS["converged"])] == "no" and row[cols.index(LABELS["steps"])] == "7"


def test_labels_cover_the_contract_and_tables_use_them():
    assert set(INFO_FIELDS) <= set(LABELS) and set(diag.REDUCE) == set(INFO_FIELDS)
    tl = timeline({"kind": "infer", "sites": list(SITES), "attempts": [
        {"attempt": 1, "grasp": [0, 0, 0], "distance": [1, 1], "touched": [True, True],
         "belief_mean": {}, "belief_sd": {}, "ess_before_resampling": 40.0, "distinct_ancestors": 30.0}]})
    labels = [c["label"] for c in tl["columns"]]
    assert LABELS["ess_before_resampling"] in labels and LABELS["distinct_ancestors"] in labels


# --- the exact engine's summary ---------------------------------------------------------------------


def test_exact_engine_summary_has_no_sampling_ess(tmp_path):
    from probgrasp.inference.engines import make_engine
    from probgrasp.inference.session import infer_recording
    from probgrasp.models import read_observations
    from probgrasp.summary import recorded_summary

    engine = make_engine("grid", MODEL, SC)
    run = infer_recording(read_observations(_csv(tmp_path / "seq.csv")), engine, MODEL, SC, seed=0)
    assert all(a["ess"] is not None for a in run.attempts)  # the belief record has a Kish ESS
    summary = recorded_summary("infer", engine, SC, 0, SITES, run.attempts)
    assert [a["ess"] for a in summary["attempts"]] == [None, None]
    assert summary["attempts"][0]["distance"] == [0.948, 1.09]
    weighted_engine = SimpleNamespace(name="w", kind="weighted", has_evidence=True)
    kept = recorded_summary("infer", weighted_engine, SC, 0, SITES, run.attempts)
    assert [a["ess"] for a in kept["attempts"]] == [a["ess"] for a in run.attempts]


# --- compare-models -------------------------------------------------------------------------------


def test_psis_loo_table_shows_the_main_tables_elpd(tmp_path):
    from probgrasp.inference.studies.comparison import DEFAULT_OFFLINE_GRASPS
    from probgrasp.inference.studies.model_comparison import compare_models, simulate_observations
    from probgrasp.reports.model_comparison import (
        STACKING_NOTE,
        comparison_json,
        main_table,
        model_comparison_report,
    )

    obs, _ = simulate_observations(MODEL, SC, jnp.asarray(DEFAULT_OFFLINE_GRASPS), jax.random.key(0),
                                   pose=jnp.asarray(SC.object.true_pose))
    res = compare_models([MODEL, get_model("student-t")], SC, obs, "grid", replicates=1, seed=0, draws=100)
    doc = comparison_json(res, scenario=SC, source={"description": "simulated"}, versions={}, wall_s=0.0)
    elpd = {r["model"]: r["elpd_loo"] for r in doc["records"]}
    for row in doc["compare_table"]:  # unrounded: arviz_stats.compare's "auto" rounding is off
        assert row["elpd"] == pytest.approx(elpd[row["model"]], rel=1e-12)
    _, md = model_comparison_report(doc, tmp_path)
    header, rows = main_table(doc["records"])
    main = {r[0]: r[header.index("elpd LOO")] for r in rows}
    loo = {r["model"]: r["elpd"] for r in _md_rows(md, "| model | rank")}
    assert loo == main
    assert STACKING_NOTE in md and "posterior probability" in STACKING_NOTE
