"""Reliability of decisions: binning, the calibration verdict, the report's table and diagram."""

import json

import numpy as np
import pytest

from probgrasp.inference.studies.reliability import (
    RELIABILITY_EDGES,
    miscalibrated_bins,
    reliability,
    reliability_records,
)
from probgrasp.reports.reliability import fig_reliability, reliability_by_engine, reliability_table


def test_bins_match_a_hand_count():
    p = np.array([0.2, 0.55, 0.58, 0.61, 0.95, 1.0])
    held = np.array([0, 1, 0, 1, 1, 1], bool)
    t = reliability(p, held)
    by = {(b["lo"], b["hi"]): b for b in t["bins"]}
    assert by[(0.0, 0.5)]["n"] == 1 and by[(0.5, 0.6)]["n"] == 2 and by[(0.9, 1.0)]["n"] == 2
    assert by[(0.5, 0.6)]["mean_p"] == pytest.approx(0.565) and by[(0.5, 0.6)]["share"] == 0.5
    assert by[(0.5, 0.6)]["se"] == pytest.approx(np.sqrt(0.565 * 0.435 / 2))
    assert sum(b["n"] for b in t["bins"]) == t["overall"]["n"] == 6
    assert len(t["bins"]) == len(RELIABILITY_EDGES) - 1
    # empty bins (0.6-0.9 here) record their count only: the records are strict JSON
    json.dumps(reliability_records(t, engine="e"), allow_nan=False)
    assert by[(0.7, 0.8)] == {"lo": 0.7, "hi": 0.8, "n": 0, "mean_p": None, "share": None, "se": None}


def test_calibrated_outcomes_pass_and_an_overconfident_belief_fails():
    rng = np.random.default_rng(0)
    p = rng.uniform(0.5, 1.0, 4000)
    honest = rng.random(4000) < p
    assert miscalibrated_bins(reliability(p, honest)) == []
    # the finding: stated 0.74 where 84.5 % held (a different event was scored)
    under = rng.random(4000) < np.minimum(p + 0.1, 1.0)
    bad = miscalibrated_bins(reliability(p, under))
    assert "overall" in bad and len(bad) >= 3, bad


def test_report_table_and_figure_read_the_records():
    rng = np.random.default_rng(1)
    p = rng.uniform(0.5, 1.0, 300)
    t = reliability(p, rng.random(300) < p)
    recs = reliability_records(t, engine="smc", mode="closed-loop", attempt=0)
    got = reliability_by_engine(recs)["smc"]
    assert got["overall"]["n"] == 300 and got["0.7-0.8"]["mean_p"] == pytest.approx(t["bins"][3]["mean_p"])
    table = reliability_table(recs)
    assert [r[1] for r in table["rows"]] == ["overall", "0.0-0.5", "0.5-0.6", "0.6-0.7", "0.7-0.8",
                                             "0.8-0.9", "0.9-1.0"]
    assert table["rows"][0][2] == "300"
    assert fig_reliability(recs) is not None
    assert reliability_table([{"engine": "smc", "metric": "mean_attempts", "value": 2.0}]) is None

