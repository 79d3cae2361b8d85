"""The run report rendered: one self-contained ``report.html`` plus a Markdown twin ``report.md``.

The functions here take loaded data (what :class:`probgrasp.rundir.RunDir` read: the summary,
the scenario, the beliefs as DataTrees, the comparison records, the figures' files) and return
``(html, markdown)`` text; :func:`probgrasp.report.build_report` reads the run directory and
writes the files.  The HTML embeds its images as base64 data URIs, inline CSS, no scripts from
anywhere else: it opens offline in any browser.  The cells come from
:mod:`probgrasp.reports.tables`, the numbers from :mod:`probgrasp.reports.format`.
"""

from __future__ import annotations

import base64
import functools
from pathlib import Path

import jinja2

from probgrasp.inference.contract import COLLAPSE_FRACTION, COLLAPSE_MIN_PARTICLES
from probgrasp.reports import diagnostics as diag
from probgrasp.reports.format import LABELS, MISSING, num, vec
from probgrasp.reports.reliability import RELIABILITY_INTRO, reliability_table
from probgrasp.reports.tables import (
    CHAIN_DISAGREE,
    HEALTH_CAPTION,
    RECORDED_KINDS,
    comparison_tables,
    diagnostics_tables,
    headline,
    scenario_facts,
    timeline,
)

__all__ = ["run_report", "sbc_record", "sbc_report", "prepare_run_report"]


def prepare_run_report(beliefs) -> None:
    """Pay :func:`run_report`'s first-call costs ahead of it: its template compiled, and the
    diagnostics of ``beliefs`` (``(engine, t, DataTree)``) computed once, which loads their
    compiled programs and ArviZ's first calls (together 0.2-0.3 s of a first report here)."""
    _env().get_template("report.html.j2")
    for _, _, dt in beliefs:
        diag.diagnose(dt)


@functools.cache
def _env():
    """The templates' environment, one per process: it compiles each template once (auto-reloaded
    when the file changes)."""
    return jinja2.Environment(
        loader=jinja2.FileSystemLoader(Path(__file__).parent / "templates"),
        autoescape=jinja2.select_autoescape(["html", "j2"]), undefined=jinja2.StrictUndefined,
        trim_blocks=True, lstrip_blocks=True,
    )


def _md_table(columns, rows) -> list[str]:
    return ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)] + [
        "| " + " | ".join(r) + " |" for r in rows]


def _markdown(ctx, figures) -> str:
    out = ["# Probabilistic sensor-based grasping: run report", "", ctx["headline_md"], "",
           "## Scenario", "", ctx["scenario_description"], ""]
    out += [f"- **{k}**: {v}" for k, v in ctx["scenario_facts"]]
    tl = ctx["timeline"]
    out += ["", "## Offline sequence" if ctx["comparison_run"] else "## Episode timeline", "",
            ctx["timeline_intro"], ""]
    cells = [[c["text"] + (f" ({c['note']})" if c["note"] else "") for c in row] for row in tl["rows"]]
    out += _md_table([c["md"] for c in tl["columns"]], cells)
    out += ["", "## Diagnostics per engine", "", ctx["diagnostics_intro"], ""]
    for eng in ctx["diagnostics"]:
        n = eng["n_flags"]
        out += [f"### {eng['name']} ({eng['kind']}; {n} flag{'s' if n != 1 else ''})", ""]
        out += [f"{why}" for why in eng["no_chain"]] + ([""] if eng["no_chain"] else [])
        out += _md_table(["attempt", "site", *eng["columns"]],
                         [[str(r["attempt"]), r["site"], *r["cells"]] for r in eng["rows"]])
        if eng["health_rows"]:
            out += ["", f"{HEALTH_CAPTION}:", ""]
            out += _md_table(["attempt", *eng["health_columns"]],
                             [[str(r["attempt"]), *r["cells"]] for r in eng["health_rows"]])
        out += [""] + [f"- {n}" for n in eng["chain_notes"]] + [f"- ⚠ {f}" for f in eng["flags"]] + [""]
    comp = ctx["comparison"]
    if comp:
        out += ["## Engine comparison", "", ctx["comparison_intro"], ""]
        out += _md_table(comp["offline"]["flat"], comp["offline"]["rows"]) + [""]
        if comp["closed"]:
            out += ["Closed loop (each engine drives the grasp loop):", ""]
            out += _md_table(comp["closed"]["flat"], comp["closed"]["rows"]) + [""]
        if comp.get("reliability"):
            out += [ctx["reliability_intro"], ""]
            out += _md_table(comp["reliability"]["flat"], comp["reliability"]["rows"]) + [""]
    out += ["## Figures", ""] + [f"- figure {n} could not be made: {e}" for n, e in ctx["figure_failures"]]
    for f in figures:
        out += [f"![{f.name}](figures/{f.path.name})", "", f"*{f.name}.* {f.caption}", ""]
    return "\n".join(out) + "\n"


_DIAGNOSTICS_INTRO = (
    f"Mean, sd and {int(diag.CI_PROB * 100)}% {diag.CI_KIND.upper()} interval of each belief's "
    "weighted particles (the same numbers as the timeline and summary.json). R-hat and bulk / "
    "tail ESS (arviz-stats, on the equally weighted posterior draws) need chains (MCMC chains, or "
    "independent replicates of a particle engine): one weighted particle set has none, and its "
    f"health is its {LABELS['ess_before_resampling']} and the number of "
    f"{LABELS['distinct_ancestors']} that survive resampling (engine contract). The table beside "
    "shows every engine-contract field the engine records. Flags: R-hat > "
    f"{diag.RHAT_MAX}, {LABELS['ess_bulk']} or tail < {diag.ESS_MIN_PER_CHAIN} per chain, any "
    f"divergence, weight collapse (the engine's flag, or {LABELS['ess_before_resampling']} or "
    f"{LABELS['distinct_ancestors']} below the engine contract's collapse threshold: "
    f"{COLLAPSE_FRACTION:.0%} of the N particles, at least {COLLAPSE_MIN_PARTICLES}), an "
    f"{LABELS['unexplained']}, an inner loop that did not converge, SMC acceptance < "
    f"{diag.SMC_ACCEPT_MIN} in some tempering step. Where chains exist and their mass on θ0 > 0 "
    f"differs by more than {CHAIN_DISAGREE}, the per-chain masses are listed.")
_TIMELINE_INTRO = (
    "Each row is one grasp attempt: the grasp executed (world frame; x, y in units, θ in deg), "
    "the planner's expected P(S) for it (planned P(S), under the belief before the grasp), "
    "the finger readings, the belief after updating on them, the P(S) of the same grasp under "
    "that updated belief (the stopping test: the loop stops once it exceeds the threshold), "
    "the health of the particle set after the update where the engine records it "
    f"({LABELS['ess_before_resampling']}: "
    "the Kish ESS of the weights after weighing by this attempt, and the number of distinct "
    "ancestors; after resampling every weight is 1/N), "
    "and whether the executed grasp was truly stable: the simulated lift there, drawn from the "
    "scenario's declared outcome model at the true pose (the event P(S) predicts).")
_RECORDED_TIMELINE_INTRO = (
    "Each row is one recorded grasp attempt, in the order it was made: the grasp executed (world "
    "frame; x, y in units, θ in deg), the planner's expected P(S) for it where this package "
    "planned it, the finger readings, the belief after updating on them, the P(S) of the same "
    "grasp under that updated belief (the stopping test), the health of the particle set where "
    "the engine records it, and the outcome the robot observed where it lifted. The measurements "
    "came from outside the package: there is no ground truth, so nothing here is scored against "
    "a true pose.")
_COMPARISON_TIMELINE_INTRO = (
    "The fixed offline sequence of grasps fed to every engine (world frame; x, y in units, θ in "
    "deg), its finger readings, the dense-grid reference posterior after each attempt, and "
    "whether the grasp was truly stable (the simulated lift there, drawn from the declared outcome "
    "model at the true pose). No engine planned these "
    "grasps, so there is no planned P(S) or stopping test.")
_COMPARISON_INTRO = (
    "From comparison.json, against the dense-grid reference posterior of the offline sequence: "
    "one row per engine and attempt (means over replicates). Errors are engine minus "
    "reference, in each site's units (x0, y0: units; θ0: deg); mode mass error: error of "
    "P(θ0 > 0); energy distance between the engine's draws and the reference's "
    "(sites scaled by the reference sd); log Z error: error of the log evidence estimate "
    "(engines that estimate it); ESS before resampling and distinct ancestors: the engine "
    "contract's numbers (weighted engines); ESS of the draws: Kish ESS of the stored weights "
    "times replicates, or, for equally weighted draws, their bulk ESS across replicates; "
    "max R-hat over sites across replicates (from the comparison's own equally weighted draws "
    "of the replicates, so it can differ from the R-hat of the saved beliefs under Diagnostics, "
    "most where few distinct particles remain). The same numbers as the table probgrasp "
    "compare prints.")


def run_report(summary, scenario, beliefs, *, comparison=None, timings=None, figures=(),
               figure_failures=()) -> tuple[str, str]:
    """``(html, markdown)`` of a demo, compare, infer or session run.

    ``beliefs``: ``(engine, attempt, DataTree)`` of every saved belief; ``figures``: the
    :class:`probgrasp.reports.figures.FigureInfo` of the figures to embed (their PNGs are read
    and embedded as data URIs); ``figure_failures``: ``(name, error)`` of figures that could not
    be made.  A comparison run (``kind = "compare"``) gets no stability badges: its attempts are
    a fixed offline sequence that no engine planned.  Raises ``ValueError`` for a corrupt PNG
    or unusable beliefs.
    """
    s, sc = summary, scenario
    diagnostics = diagnostics_tables(beliefs)
    embedded = []
    for f in figures:
        data = f.path.read_bytes()
        if not data.startswith(b"\x89PNG\r\n\x1a\n"):
            raise ValueError(f"{f.path}: corrupt PNG")
        embedded.append({"name": f.name, "caption": f.caption, "data": base64.b64encode(data).decode()})
    fb = s.get("final_belief") or {}
    comparison_run = s["kind"] == "compare"
    n_flags = sum(e["n_flags"] for e in diagnostics)
    head, badges, headline_md = headline(s, n_flags, diagnostics)
    recorded = s["kind"] in RECORDED_KINDS
    true_pose = None if recorded else s.get("true_pose", sc.object.true_pose)
    ctx = {
        "s": s, "scenario": sc, "scenario_toml": sc.to_toml(),
        "scenario_facts": scenario_facts(sc, recorded),
        "scenario_description": (f"Measurements from outside the package, interpreted with the "
                                 f"gripper, sensor, prior and model of scenario {sc.name!r} (its "
                                 "true pose is not used)." if recorded else sc.description),
        "sites": list(s["sites"]), "timeline": timeline(s), "comparison_run": comparison_run,
        "timeline_intro": (_COMPARISON_TIMELINE_INTRO if comparison_run else
                           _RECORDED_TIMELINE_INTRO if recorded else _TIMELINE_INTRO),
        "note": s.get("note") or "", "headline": head, "badges": badges, "headline_md": headline_md,
        "final_txt": {x: f"{num((fb.get('mean') or {}).get(x))} ± {num((fb.get('sd') or {}).get(x))}"
                      for x in s["sites"]},
        "final_label": "Final reference posterior (dense grid)" if comparison_run else "Final belief",
        "true_pose_txt": vec(true_pose) if true_pose is not None else "",
        "timings": ", ".join(f"{k} {num(v, 2)}" for k, v in (timings or {}).items()),
        "diagnostics": diagnostics, "n_flags": n_flags, "health_caption": HEALTH_CAPTION,
        "comparison": ({**comparison_tables(comparison), "reliability": reliability_table(comparison)}
                       if comparison else None),
        "reliability_intro": RELIABILITY_INTRO,
        "comparison_intro": _COMPARISON_INTRO, "figures": embedded,
        "versions": s.get("versions") or {}, "figure_failures": list(figure_failures),
        "ci_label": f"{int(diag.CI_PROB * 100)}% {diag.CI_KIND.upper()}",
        "diagnostics_intro": _DIAGNOSTICS_INTRO,
    }
    html = _env().get_template("report.html.j2").render(**ctx)
    return html, _markdown(ctx, figures)


# --- calibration runs ---------------------------------------------------------------------------


def sbc_record(raw: dict) -> dict:
    """The calibration record of ``sbc.json`` with its verdicts (recomputed from its p-values
    for a record written before the verdicts were power-aware); ``ValueError`` if corrupt."""
    from probgrasp.inference.studies.calibration import SBCResult

    try:
        res = SBCResult.from_dict(raw)
    except (TypeError, ValueError, KeyError) as e:
        raise ValueError(f"sbc.json: corrupt record ({e})") from None
    return {**raw, **res.to_dict(), "versions": raw.get("versions") or {}}


def sbc_report(r: dict, scenario, *, figure: bytes | None = None,
               figure_error: str = "") -> tuple[str, str]:
    """``(html, markdown)`` of a calibration run (``probgrasp calibrate``) from its
    :func:`sbc_record`, the scenario and the rank figure's PNG (or why it could not be made).

    The verdict table (simultaneous ECDF-band p-value and chi-square p-value per site, each
    raw and Holm-adjusted over the sites, the verdict calibrated / inconclusive /
    MISCALIBRATED), the power statement (minimum replications), the per-chain mass of
    ``theta0 > 0`` per replication with the chain-disagreement flag, the set-up, and the rank
    figure embedded as a data URI.
    """
    sc = scenario
    if figure is not None:
        if not figure.startswith(b"\x89PNG\r\n\x1a\n"):
            raise ValueError("corrupt PNG")
        figure = base64.b64encode(figure).decode()
    failed = [x for x in r["sites"] if r["verdicts"][x] == "MISCALIBRATED"]
    rows = [{"site": x, "p": num(r["p_values"][x]), "p_adj": num(r["p_adjusted"][x]),
             "chi2": num(r["chi2_p"][x]), "chi2_adj": num(r["chi2_p_adjusted"][x]),
             "verdict": r["verdicts"][x]} for x in r["sites"]]
    band = f"{100 * (1 - float(r['alpha'])):g}%"
    power, mt = r["power"], r["multiple_testing"]
    min_r = power["min_replications"]
    at_r = power["at_replications"]
    power_txt = (f"Power: against a belief with every posterior sd times {power['sd_factor']:g} the test "
                 f"rejects with probability {num(at_r, 2)} at R = {r['replications']}; "
                 + (f"'calibrated' needs R >= {min_r} (power >= {power['target']:g})"
                    if min_r is not None else
                    f"these settings never reach power {power['target']:g}, so no site can be "
                    "called calibrated")
                 + "; below that a site that is not rejected is inconclusive.")
    mt_txt = (f"Multiple testing: {mt['rule']}. The chi² p-values are adjusted the same way and "
              "reported only.")
    mode = _sbc_mode_section(r)
    facts = [
        ("fixed grasps", "; ".join(vec(g) for g in r["grasps"])),
        ("simulator", r.get("simulator", "")), ("posterior draws", r.get("draws", "")),
        ("mean ESS", num(r["mean_ess"])), ("collapsed", str(r["collapsed"])),
        ("seed", str(r.get("seed", ""))), ("wall time", f"{num(r.get('wall_s'), 3)} s"),
    ]
    ctx = {"r": r, "failed": failed, "rows": rows, "band": band, "gamma_txt": num(r["gamma"]),
           "facts": facts, "figure": figure, "figure_error": figure_error,
           "scenario_toml": sc.to_toml(), "versions": r.get("versions") or {},
           "verdict": r["verdict"], "power_txt": power_txt, "mt_txt": mt_txt, "mode": mode}
    html = _env().get_template("sbc_report.html.j2").render(**ctx)
    md = [f"# Simulation-based calibration: {r['engine']} on {r['scenario']}", "",
          f"{r['replications']} replications, {r['num_draws']} posterior draws each; verdict "
          f"**{r['verdict']}**"
          + (f" ({'; '.join(r['verdict_reasons'])})" if r["verdict_reasons"] else "")
          + f", by the simultaneous {band} ECDF band test per site.", "", mt_txt, "", power_txt, "",
          "| site | ECDF p-value | ECDF p (Holm) | chi² p-value | chi² p (Holm) | verdict |",
          "|---|---|---|---|---|---|"]
    md += [f"| {x['site']} | {x['p']} | {x['p_adj']} | {x['chi2']} | {x['chi2_adj']} | {x['verdict']} |"
           for x in rows]
    md += ["", "## Per-chain mode mass", "", mode["summary"], ""]
    if mode["columns"]:
        md += ["| replication | " + " | ".join(mode["columns"]) + " | spread | chains |",
               "|---" * (len(mode["columns"]) + 3) + "|"]
        md += [f"| {m['rep']} | " + " | ".join(m["masses"]) + f" | {m['spread']} | "
               f"{'DISAGREE' if m['disagree'] else ('agree' if mode['multi'] else MISSING)} |"
               for m in mode["rows"]]
    md += [""] + [f"- **{k}**: {v}" for k, v in facts] + [""] + [f"- {n}" for n in r.get("notes") or []]
    if figure:
        md += ["", "![sbc](figures/sbc.png)"]
    return html, "\n".join(md) + "\n"


def _sbc_mode_section(r: dict) -> dict:
    """Per-replication masses of ``theta0 > 0`` per chain, with the disagreement summary."""
    rule = r["mode_rule"]
    cmm = r.get("chain_mode_mass")
    share = r.get("mode_disagreement_share")
    out = {"flag": bool(r["mode_disagreement"]), "share": share, "columns": [], "rows": [],
           "n_disagree": 0, "rule": rule["rule"], "multi": False}
    if cmm is None:
        out["summary"] = (f"The model has no {rule['site']}: per-chain mode masses are not recorded.")
        return out
    n_chains = len(cmm[0]) if cmm else 0
    out["columns"] = [f"chain {c}" for c in range(n_chains)]
    spreads = [max(m) - min(m) if m else float("nan") for m in cmm]
    out["multi"] = n_chains >= 2
    out["rows"] = [{"rep": i, "masses": [num(x) for x in m], "spread": num(s) if out["multi"] else MISSING,
                    "disagree": bool(out["multi"] and s > rule["spread_max"])}
                   for i, (m, s) in enumerate(zip(cmm, spreads, strict=True))]
    out["n_disagree"] = sum(row["disagree"] for row in out["rows"])
    if share is None:
        out["summary"] = (f"One chain per belief: the mass of {rule['site']} > 0 is recorded per "
                          "replication, but chain agreement cannot be checked.")
    else:
        verdict = ("CHAINS DISAGREE: the chains are mode-locked, which SBC's pooled ranks hardly see"
                   if out["flag"] else "chains agree")
        out["summary"] = (f"{n_chains} chains; chains disagree in {out['n_disagree']} of "
                          f"{len(cmm)} replications ({share:.0%}): {verdict}. Rule: {rule['rule']}.")
    return out
