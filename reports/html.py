"""The run report: one self-contained ``report.html`` plus a Markdown twin ``report.md``.

:func:`build_report` reads only the run directory (``scenario.toml``, ``summary.json``,
optional ``comparison.json``, ``beliefs/<engine>/attempt-<t>.nc``, ``figures/*.png``), makes
any missing figure from the saved DataTrees, and writes both files atomically. The HTML embeds
its images as base64 data URIs, inline CSS, no scripts from anywhere else: it opens offline
in any browser. A missing or corrupt input raises :class:`RunDirError` naming the file.

A calibration run directory (``probgrasp calibrate``: ``scenario.toml``, ``sbc.json``,
``figures/sbc.png``) gets its own report from :func:`build_sbc_report`; :func:`build_report`
dispatches to it when the directory holds ``sbc.json`` and no ``summary.json``.
"""

from __future__ import annotations

import base64
import json
import math
from pathlib import Path

import jinja2

from probgrasp.models import Scenario, ScenarioError
from probgrasp.reports import diagnostics as diag
from probgrasp.reports.io import atomic_write_text, load_beliefs

__all__ = ["RunDirError", "build_report", "build_sbc_report", "load_run", "comparison_tables",
           "format_value", "SUMMARY_KEYS", "SBC_KEYS"]

SUMMARY_KEYS = ("scenario_name", "engine", "seed", "n_attempts", "stable", "truly_stable", "sites",
                "attempts")
# measurements from outside (probgrasp infer, grasp sessions): no ground truth to require
RECORDED_SUMMARY_KEYS = tuple(k for k in SUMMARY_KEYS if k != "truly_stable")
_ATTEMPT_KEYS = ("attempt", "grasp", "distance", "touched")
SBC_KEYS = ("engine", "scenario", "model", "sites", "grasps", "replications", "num_draws", "ranks",
            "alpha", "p_values", "passed", "chi2_p", "gamma", "collapsed", "mean_ess")
# arviz-stats summary columns: (column, header); lb/ub are found by suffix (eti94_lb, ...)
_STAT_COLUMNS = (("mean", "mean"), ("sd", "sd"), ("lb", "{ci} low"), ("ub", "{ci} high"))
_CHAIN_COLUMNS = (("r_hat", "R-hat"), ("ess_bulk", "ESS bulk"), ("ess_tail", "ESS tail"),
                  ("mcse_mean", "MCSE mean"))
# engine-level numbers of diagnose(): (stats key, header); shown where some attempt has them
_HEALTH_COLUMNS = (("ess_before_resampling", "ESS before resampling"),
                   ("distinct_ancestors", "distinct ancestors"),
                   ("distinct_particles", "distinct particles"), ("max_weight", "max weight"),
                   ("min_smc_acceptance", "min acceptance (tempering step)"),
                   ("divergences", "divergences"))
HEALTH_CAPTION = "Weighted-particle health (engine contract; the worst replicate)"
CHAIN_DISAGREE = 0.2  # per-chain P(theta0 > 0) further apart: listed (3 MC sd at 100 draws)
_KIND_TXT = {"weighted": "weighted particles", "mcmc": "MCMC", "exact": "exact reference draws"}


class RunDirError(ValueError):
    """The run directory lacks a file the report needs, or one is corrupt (message names it)."""


def _read_json(path: Path, required: bool):
    if not path.is_file():
        if required:
            raise RunDirError(f"{path}: missing (not a probgrasp run directory?)")
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise RunDirError(f"{path}: corrupt JSON ({e})") from None


def _read_record(path: Path, keys) -> dict:
    """A required JSON object holding every key of ``keys`` (RunDirError naming the file)."""
    record = _read_json(path, True)
    if not isinstance(record, dict):
        raise RunDirError(f"{path}: expected a JSON object")
    missing = [k for k in keys if k not in record]
    if missing:
        raise RunDirError(f"{path}: missing keys {', '.join(missing)}")
    return record


def _open_run_dir(run_dir) -> tuple[Path, Scenario]:
    """The run directory (it must exist) and its ``scenario.toml``."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunDirError(f"{run_dir}: run directory does not exist")
    toml_path = run_dir / "scenario.toml"
    if not toml_path.is_file():
        raise RunDirError(f"{toml_path}: missing")
    try:
        text = toml_path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise RunDirError(f"{toml_path}: unreadable ({e})") from None
    try:
        return run_dir, Scenario.from_toml(text)
    except ScenarioError as e:
        if str(e).startswith("model: unknown model"):
            # a well-formed scenario naming a model that no loaded plugin registers
            raise RunDirError(f"{toml_path}: {e} (a plugin model? load the plugin that registers "
                              "it with --plugin FILE.py|module.name)") from None
        raise RunDirError(f"{toml_path}: corrupt scenario ({e})") from None


def load_run(run_dir) -> dict:
    """Validate a run directory and read its small files: scenario, summary, comparison."""
    run_dir, scenario = _open_run_dir(run_dir)
    summary = _read_json(run_dir / "summary.json", True)
    recorded = isinstance(summary, dict) and summary.get("mode") == "recorded"
    summary = _read_record(run_dir / "summary.json", RECORDED_SUMMARY_KEYS if recorded else SUMMARY_KEYS)
    for i, a in enumerate(summary["attempts"]):
        gone = [k for k in _ATTEMPT_KEYS if k not in a]
        if gone:
            raise RunDirError(f"{run_dir / 'summary.json'}: attempts[{i}] lacks {', '.join(gone)}")
    comparison = _read_json(run_dir / "comparison.json", False)
    if comparison is not None and not isinstance(comparison, list):
        raise RunDirError(f"{run_dir / 'comparison.json'}: expected a JSON list of records")
    beliefs = run_dir / "beliefs"
    if not beliefs.is_dir() or not any(beliefs.glob("*/attempt-*.nc")):
        raise RunDirError(f"{beliefs}: missing (no beliefs/<engine>/attempt-<t>.nc files)")
    timings = _read_json(run_dir / "timings.json", False)
    return {"run_dir": run_dir, "scenario": scenario, "summary": summary, "comparison": comparison,
            "timings": timings if isinstance(timings, dict) else {}}


# --- formatting -----------------------------------------------------------------------------


def _num(v, digits=3) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    try:
        f = float(v)
    except (TypeError, ValueError):
        return str(v)
    if math.isnan(f):
        return "n/a"
    if math.isinf(f):
        return "inf" if f > 0 else "-inf"
    if f != 0 and (abs(f) >= 1e5 or abs(f) < 10 ** -digits):
        return f"{f:.{digits - 1}e}"
    txt = f"{f:.{digits}f}"
    return txt.rstrip("0").rstrip(".") if "." in txt else txt


def _vec(v, digits=3) -> str:
    return "(" + ", ".join(_num(x, digits) for x in v) + ")"


def _touch(a) -> str:
    return ", ".join(_num(d) if t else f"{_num(d)} (miss)" for d, t in
                     zip(a["distance"], a["touched"], strict=False))


def _site_txt(site: str) -> str:
    return site.replace("theta", "θ")


def _timeline(summary) -> dict:
    """The episode timeline: ``columns`` (``label``, ``md`` Markdown label, ``title`` tooltip,
    ``left``) and ``rows`` of cells (``text``, optional ``badge`` class and ``note``).

    A column whose value no attempt records (``None`` in every attempt, e.g. the planner's
    P(S) of an offline comparison, or the ESS before resampling of an MCMC engine) is left out.
    """
    attempts = summary["attempts"]
    sites = list(summary["sites"])

    def cell(text, badge=None, note=None):
        return {"text": text, "badge": badge, "note": note}

    cols = [
        ("attempt", "attempt", "", lambda a: cell(str(a["attempt"])), None),
        ("grasp", "grasp (x, y, θ)", "gripper pose executed, world frame (units, units, deg)",
         lambda a: cell(_vec(a["grasp"])), None),
        ("planned", "planned P(S)", "the planner's expected P(S) of this grasp (eq. 4) under the "
         "belief before it was made", lambda a: cell(_num(a.get("planned_p_stable"))), "planned_p_stable"),
        ("touch", "d1, d2 (units)", "finger contact distances; (miss): the finger touched nothing",
         lambda a: cell(_touch(a)), None),
    ]
    for x in sites:
        cols.append((f"site:{x}", f"{_site_txt(x)} mean ± sd", f"belief after this attempt ({x})",
                     lambda a, x=x: cell(f"{_num((a.get('belief_mean') or {}).get(x))} ± "
                                         f"{_num((a.get('belief_sd') or {}).get(x))}"), None))
    cols += [
        ("mass", "P(θ0>0)", "mass of the belief on theta0 > 0 (the mirror mode)",
         lambda a: cell(_num(a.get("mass_theta0_positive"))), "mass_theta0_positive"),
        ("p", "P(S) of this grasp, updated belief", "expected P(S) of the grasp just made under the "
         "belief updated on its readings (the stopping test)",
         lambda a: cell(_num(a.get("p_stable"))), "p_stable"),
        ("ess", "ESS before resampling", "Kish ESS 1/sum(w^2) of the particle weights after "
         "weighing by this attempt, before resampling (after it, every weight is 1/N)",
         lambda a: cell(_num(a.get("ess_before_resampling"), 1),
                        "bad" if a.get("collapsed") else None,
                        "collapsed" if a.get("collapsed") else None), "ess_before_resampling"),
        ("anc", "distinct ancestors", "particles before the update that have descendants after it",
         lambda a: cell(_num(a.get("distinct_ancestors"), 0)), "distinct_ancestors"),
    ]
    if summary.get("mode") == "recorded":
        cols.append(("outcome", "observed S", "the outcome the robot observed when it lifted at this "
                     "grasp (—: it did not lift); an observed outcome conditions the belief",
                     lambda a: cell("—" if a.get("stable") is None else
                                    ("stable" if a["stable"] else "unstable"),
                                    None if a.get("stable") is None else ("ok" if a["stable"] else "bad")),
                     None))
    else:
        cols.append(("outcome", "true outcome", "whether the executed grasp was truly stable "
                     "(simulated ground truth)",
                     lambda a: cell("stable" if a.get("true_outcome") else "unstable",
                                    "ok" if a.get("true_outcome") else "bad"), None))
    keep = [c for c in cols if c[4] is None or any(a.get(c[4]) is not None for a in attempts)]
    return {
        "columns": [{"key": k, "label": lab, "md": lab, "title": title, "left": k == "outcome"}
                    for k, lab, title, _, _ in keep],
        "rows": [[fn(a) for _, _, _, fn, _ in keep] for a in attempts],
    }


def _scenario_facts(sc: Scenario, recorded: bool = False):
    truth = [] if recorded else [("true pose", _vec(sc.object.true_pose))]
    return [
        ("model", sc.model), ("object", f"{sc.object.shape} {sc.object.length:g} x {sc.object.width:g}"),
        *truth, ("prior sd", _vec(sc.prior.sigma_init)),
        ("contact noise sd", _num(sc.sensor.noise_sd)), ("touch error", _num(sc.sensor.contact_error)),
        ("stability widths", _vec(sc.stability.widths)), ("P(S) threshold", _num(sc.stability.threshold)),
        ("planner", sc.planner.kind), ("stop rule", sc.stability.stop),
        ("filter particles", sc.filter.n_particles), ("planner particles", sc.planner.n_particles),
        ("max attempts", sc.loop.max_attempts),
        ("finger width / opening", f"{sc.gripper.finger_width:g} / {sc.gripper.max_opening:g}"),
    ]


def chain_masses(dt) -> list[float] | None:
    """Per-chain posterior mass of ``theta0 > 0`` (mean of ``theta0 > 0`` over each chain's
    draws of the DataTree ``posterior``), or None without a ``theta0`` site."""
    post = dt["posterior"]
    if "theta0" not in post:
        return None
    return [float(v) for v in (post["theta0"] > 0).mean("draw").values.reshape(-1)]


def _belief_paths(run_dir: Path):
    paths = Path(run_dir, "beliefs").glob("*/attempt-*.nc")
    return sorted(paths, key=lambda p: (p.parent.name, int(p.stem.split("-", 1)[1])))


def _diagnostics(run_dir: Path) -> list[dict]:
    """Per engine: the summary table, the weighted-particle health table and the notes.

    Chain diagnostics (R-hat, bulk/tail ESS, MCSE) appear only where
    ``diagnose(dt).stats["chain_diagnostics"]`` holds (MCMC chains, replicates); otherwise the
    reason sentence is printed and the engine-contract numbers (ESS before resampling,
    distinct ancestors, max weight) carry the belief's health.
    """
    from probgrasp.reports.io import load_datatree

    ci = f"{int(diag.CI_PROB * 100)}% {diag.CI_KIND.upper()}"
    engines: dict[str, dict] = {}
    try:
        for path in _belief_paths(run_dir):
            dt = load_datatree(path)
            r = diag.diagnose(dt)
            attempt = int(path.stem.split("-", 1)[1])
            name = r.engine or path.parent.name
            eng = engines.setdefault(name, {"name": name, "items": [], "flags": [], "n_flags": 0,
                                            "kind": _KIND_TXT.get(r.stats.get("kind"), r.stats.get("kind"))})
            eng["items"].append((attempt, r, chain_masses(dt) if r.stats.get("chain_diagnostics") else None))
            if r.flags:
                eng["flags"].append(f"attempt {attempt}: " + "; ".join(f.message for f in r.flags))
            eng["n_flags"] += len(r.flags)
    except (ValueError, FileNotFoundError, KeyError) as e:
        raise RunDirError(f"{run_dir / 'beliefs'}: {e}") from None
    for eng in engines.values():
        items = eng.pop("items")
        chains = any(r.stats.get("chain_diagnostics") for _, r, _ in items)
        cols = [(c, h.format(ci=ci)) for c, h in _STAT_COLUMNS] + (list(_CHAIN_COLUMNS) if chains else [])
        eng["columns"] = [h for _, h in cols]
        eng["rows"] = []
        for attempt, r, _ in items:
            table = r.summary
            found = {"lb": next((c for c in table.columns if c.endswith("_lb")), None),
                     "ub": next((c for c in table.columns if c.endswith("_ub")), None)}
            for site, row in table.iterrows():
                cells = []
                for c, _ in cols:
                    key = found.get(c, c)
                    v = row.get(key) if key in table.columns else None
                    cells.append(_num(v, 0) if c.startswith("ess") else _num(v))
                eng["rows"].append({"attempt": attempt, "site": site, "cells": cells})
        # why no chain diagnostics (one sentence per distinct reason, with its attempts)
        reasons: dict[str, list] = {}
        for attempt, r, _ in items:
            if not r.stats.get("chain_diagnostics") and r.stats.get("no_chain_diagnostics"):
                reasons.setdefault(r.stats["no_chain_diagnostics"], []).append(attempt)
        eng["no_chain"] = []
        for why, ts in reasons.items():
            where = "" if len(ts) == len(items) else " at attempt " + ", ".join(map(str, ts))
            eng["no_chain"].append(f"No R-hat or bulk ESS{where}: {why}.")
        # weighted-particle health per attempt (engine-contract sample stats)
        hcols = [(k, h) for k, h in _HEALTH_COLUMNS if any(r.stats.get(k) is not None for _, r, _ in items)]
        if not any(k == "ess_before_resampling" for k, _ in hcols) and not chains and any(
                r.stats.get("min_kish_ess") is not None for _, r, _ in items):
            hcols.insert(0, ("min_kish_ess", "Kish ESS of the weights"))
        eng["health_columns"] = [h for _, h in hcols]
        eng["health_rows"] = []
        for attempt, r, _ in items:
            vals = [r.stats.get(k) for k, _ in hcols]
            if any(v is not None for v in vals):
                eng["health_rows"].append(
                    {"attempt": attempt, "n": r.stats.get("n_draws"),
                     "cells": [_num(v, 0) if k in ("distinct_ancestors", "distinct_particles", "divergences")
                               else _num(v, 1) if k.endswith("ess") or k == "ess_before_resampling"
                               else _num(v) for (k, _), v in zip(hcols, vals, strict=True)]})
        # chains that disagree about the theta0 mode
        eng["chain_notes"] = []
        for attempt, _, masses in items:
            if masses and len(masses) > 1 and max(masses) - min(masses) > CHAIN_DISAGREE:
                eng["chain_notes"].append(
                    f"attempt {attempt}: chains disagree on the θ0 mode: P(θ0 > 0) per chain = "
                    + ", ".join(_num(m, 2) for m in masses))
    return list(engines.values())


# --- the engine comparison (comparison.json) ---------------------------------------------------


def format_value(v) -> str:
    """How a comparison number is written, in the terminal, Markdown and HTML tables alike."""
    if v is None:
        return "—"
    try:
        v = float(v)
    except (TypeError, ValueError):
        return str(v)
    if math.isnan(v):
        return "n/a"
    if abs(v) < 1e-12:
        return "0"
    if v.is_integer() and abs(v) < 1e6:  # counts (episodes, ancestors, ESS of N draws)
        return str(int(v))
    if math.isinf(v) or abs(v) >= 100 or abs(v) < 1e-3:
        return f"{v:.3g}"
    return f"{v:.3f}"


def _collect(records):
    """``(mode, engine, attempt) -> {metric: value or {site: value}}`` in record order."""
    rows: dict = {}
    for i, r in enumerate(records):
        if not isinstance(r, dict) or "metric" not in r or "value" not in r or "engine" not in r:
            raise RunDirError(f"comparison.json: record {i} lacks 'engine', 'metric' or 'value'")
        key = (r.get("mode", "offline"), r["engine"], r.get("attempt", 0))
        row = rows.setdefault(key, {})
        if r.get("site") is not None:
            row.setdefault(r["metric"], {})[r["site"]] = r["value"]
        else:
            row[r["metric"]] = r["value"]
    return rows


def _sites_of(rows, metric) -> list[str]:
    out: list[str] = []
    for v in rows.values():
        for s in (v.get(metric) or {}) if isinstance(v.get(metric), dict) else ():
            if s not in out:
                out.append(s)
    return out


def _max_rhat(v):
    rhat = v.get("rhat") or {}
    vals = list(rhat.values()) if isinstance(rhat, dict) else [rhat]
    return max(vals) if vals and None not in vals else None


def comparison_tables(records) -> dict:
    """The comparison as tables: the one source of the terminal table
    (``probgrasp.compare.comparison_table``), ``comparison.md`` and the report's section.

    Returns ``{"offline": table, "closed": table or None}``; a table has ``columns`` (each a
    ``(group, leaf)`` pair: the HTML header groups leaves under ``group``; ``flat`` labels join
    them) and ``rows`` of formatted cells (:func:`format_value`). Offline: one row per engine
    and attempt (the reference rows, ``engine = "reference"``, are the yardstick and left out),
    one column per (site, metric): mean and sd error per site, mode mass error (P(theta0 > 0)),
    energy distance, log Z error, ESS (before resampling and distinct ancestors, from the
    engine contract, and of the stored draws), max R-hat over sites, compile and run time.
    Closed loop: one row per engine.
    """
    rows = _collect(records)
    offline = {k: v for k, v in rows.items() if k[0] == "offline" and k[1] != "reference"}
    closed = {k: v for k, v in rows.items() if k[0] == "closed-loop"}
    sites = _sites_of(offline, "mean_error") or _sites_of(offline, "mean")

    def per_site(v, metric):
        d = v.get(metric) if isinstance(v.get(metric), dict) else {}
        return [format_value(d.get(s)) for s in sites]

    cols = ([("", "engine"), ("", "attempt")] + [("mean error", _site_txt(s)) for s in sites]
            + [("sd error", _site_txt(s)) for s in sites])
    has_mass = any("mass_error_theta0_positive" in v for v in offline.values())
    if has_mass:
        cols.append(("mode mass error", "P(θ0 > 0)"))
    cols += [("energy distance", ""), ("log Z error", ""), ("ESS", "before resampling"),
             ("ESS", "distinct ancestors"), ("ESS", "of the draws"), ("max R-hat", ""),
             ("time (s)", "compile"), ("time (s)", "run")]
    out_rows = []
    for (_, engine, attempt), v in offline.items():
        cells = [engine, str(attempt), *per_site(v, "mean_error"), *per_site(v, "sd_error")]
        if has_mass:
            cells.append(format_value(v.get("mass_error_theta0_positive")))
        cells += [format_value(v.get(k)) for k in ("energy_distance", "log_evidence_error",
                                                   "info_ess_before_resampling",
                                                   "info_distinct_ancestors", "ess")]
        cells += [format_value(_max_rhat(v)), format_value(v.get("compile_s")), format_value(v.get("run_s"))]
        out_rows.append(cells)
    result = {"offline": _table(cols, out_rows, 2), "closed": None}
    if closed:
        err_sites = _sites_of(closed, "final_pose_error")
        ccols = ([("", "engine"), ("", "episodes"), ("", "mean attempts"), ("share", "believed stable"),
                  ("share", "truly stable")] + [("final abs. error", _site_txt(s)) for s in err_sites]
                 + [("wall s", "")])
        crow = []
        for (_, engine, _), v in closed.items():
            err = v.get("final_pose_error") if isinstance(v.get("final_pose_error"), dict) else {}
            crow.append([engine] + [format_value(v.get(k)) for k in ("episodes", "mean_attempts",
                                                                     "share_stable", "share_truly_stable")]
                        + [format_value(err.get(s)) for s in err_sites] + [format_value(v.get("wall_s"))])
        result["closed"] = _table(ccols, crow, 1)
    return result


def _table(cols, rows, n_keys) -> dict:
    """``head1``/``head2``: two header rows (a group over its leaves; a lone column spans both)."""
    head1: list[dict] = []
    head2: list[str] = []
    i = 0
    while i < len(cols):
        g, leaf = cols[i]
        j = i + 1
        while g and j < len(cols) and cols[j][0] == g:
            j += 1
        if j - i == 1 and not (g and leaf):
            head1.append({"text": g or leaf, "rowspan": 2, "colspan": 1, "left": i < n_keys})
        else:
            head1.append({"text": g, "rowspan": 1, "colspan": j - i, "left": False})
            head2 += [leaf for _, leaf in cols[i:j]]
        i = j
    return {"columns": cols, "flat": [f"{g} {leaf}".strip() for g, leaf in cols], "rows": rows,
            "head1": head1, "head2": head2, "n_keys": n_keys}


def _env():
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
    out += ["", "## Diagnostics per engine", ""]
    for eng in ctx["diagnostics"]:
        out += [f"### {eng['name']} ({eng['kind']}; {eng['n_flags']} flags)", ""]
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
    out += ["## Figures", ""] + [f"- figure {n} could not be made: {e}" for n, e in ctx["figure_failures"]]
    for f in figures:
        out += [f"![{f.name}](figures/{f.path.name})", "", f"*{f.name}.* {f.caption}", ""]
    return "\n".join(out) + "\n"


_TIMELINE_INTRO = (
    "Each row is one grasp attempt: the grasp executed (world frame; x, y in units, θ in deg), "
    "the planner's expected P(S) for it (planned P(S), under the belief before the grasp), "
    "the finger readings, the belief after updating on them, the P(S) of the same grasp under "
    "that updated belief (the stopping test: the loop stops once it exceeds the threshold), "
    "the health of the particle set after the update where the engine records it (Kish ESS of "
    "the weights before resampling and the number of distinct ancestors; after resampling "
    "every weight is 1/N), "
    "and whether the executed grasp was truly stable (simulated ground truth).")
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
    "whether the grasp was truly stable (simulated ground truth). No engine planned these "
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


def _headline(s, n_flags, diagnostics, comparison_run):
    """The sub-title: ``(parts, badges, markdown)``; a part is ``(text, bold)``.

    Stability badges only for a run that drove the grasp loop: a comparison's attempts are a
    fixed offline sequence, so "believed stable" and the attempt count say nothing there.
    """
    n = s["n_attempts"]
    if s.get("mode") == "recorded":
        src = "grasp session" if s.get("source") == "session" else "recorded data"
        parts = [("scenario", s["scenario_name"]), ("engine", s["engine"]), (src, ""),
                 (f"{n} attempt{'s' if n != 1 else ''}", "")]
        badges = [("ok", "believed stable") if s["stable"] else ("bad", "not believed stable"),
                  ("warn", "no ground truth (measurements from outside)")]
    elif comparison_run:
        engines = ", ".join(e["name"] for e in diagnostics)
        parts = [("scenario", s["scenario_name"]), ("engine comparison:", engines),
                 (f"seed {s['seed']}", ""), (f"offline sequence of {n} fixed grasps", "")]
        badges = []
    else:
        parts = [("scenario", s["scenario_name"]), ("engine", s["engine"]), (f"seed {s['seed']}", ""),
                 (f"{n} attempt{'s' if n != 1 else ''}", "")]
        badges = [("ok", "believed stable") if s["stable"] else ("bad", "not believed stable"),
                  ("ok", "truly stable") if s["truly_stable"] else ("bad", "truly unstable")]
    badges.append(("warn", f"{n_flags} diagnostic flag{'s' if n_flags != 1 else ''}") if n_flags
                  else ("ok", "no diagnostic flags"))
    md = ", ".join(f"{t} **{b}**" if b else t for t, b in parts) + "; " + "; ".join(b for _, b in badges)
    return parts, badges, md


def build_report(run_dir, *, force_figures: bool = False) -> tuple[Path, Path]:
    """Write ``report.html`` (self-contained) and ``report.md`` into ``run_dir``.

    Returns ``(html_path, md_path)``; raises :class:`RunDirError` when the run directory is
    missing a file or one is corrupt.  A comparison run (``summary.json`` with
    ``"mode": "comparison"``) gets no stability badges: its attempts are a fixed offline
    sequence that no engine planned.
    """
    from probgrasp.reports.figures import generate_run_figures

    if (Path(run_dir) / "sweep.json").is_file():  # probgrasp sweep: its own report
        from probgrasp.reports.sweep import build_sweep_report

        return build_sweep_report(run_dir)
    if (Path(run_dir) / "sbc.json").is_file() and not (Path(run_dir) / "summary.json").exists():
        return build_sbc_report(run_dir, force_figures=force_figures)
    if (Path(run_dir) / "model_comparison.json").is_file() and not (Path(run_dir) / "summary.json").exists():
        from probgrasp.reports.model_comparison import build_model_comparison_report

        return build_model_comparison_report(run_dir, force_figures=force_figures)
    run = load_run(run_dir)
    run_dir, s, sc = run["run_dir"], run["summary"], run["scenario"]
    diagnostics = _diagnostics(run_dir)
    failures: list = []
    try:
        figures = generate_run_figures(run_dir, load_beliefs(run_dir), force=force_figures, failures=failures)
    except (ValueError, FileNotFoundError, KeyError) as e:
        raise RunDirError(f"{run_dir}: cannot make the figures ({e})") from None
    embedded = []
    for f in figures:
        data = f.path.read_bytes()
        if not data.startswith(b"\x89PNG\r\n\x1a\n"):
            raise RunDirError(f"{f.path}: corrupt PNG")
        embedded.append({"name": f.name, "caption": f.caption, "data": base64.b64encode(data).decode()})
    fb = s.get("final_belief") or {}
    comparison_run = s.get("mode") == "comparison"
    n_flags = sum(e["n_flags"] for e in diagnostics)
    headline, badges, headline_md = _headline(s, n_flags, diagnostics, comparison_run)
    recorded = s.get("mode") == "recorded"
    true_pose = None if recorded else s.get("true_pose", sc.object.true_pose)
    ctx = {
        "s": s, "scenario": sc, "scenario_toml": sc.to_toml(),
        "scenario_facts": _scenario_facts(sc, recorded),
        "scenario_description": (f"Measurements from outside the package, interpreted with the "
                                 f"gripper, sensor, prior and model of scenario {sc.name!r} (its "
                                 "true pose is not used)." if recorded else sc.description),
        "sites": list(s["sites"]), "timeline": _timeline(s), "comparison_run": comparison_run,
        "timeline_intro": (_COMPARISON_TIMELINE_INTRO if comparison_run else
                           _RECORDED_TIMELINE_INTRO if recorded else _TIMELINE_INTRO),
        "note": s.get("note") or "", "headline": headline, "badges": badges, "headline_md": headline_md,
        "final_txt": {x: f"{_num((fb.get('mean') or {}).get(x))} ± {_num((fb.get('sd') or {}).get(x))}"
                      for x in s["sites"]},
        "final_label": "Final reference posterior (dense grid)" if comparison_run else "Final belief",
        "true_pose_txt": _vec(true_pose) if true_pose is not None else "",
        "timings": ", ".join(f"{k} {_num(v, 2)}" for k, v in (s.get("timings") or run["timings"]).items()),
        "diagnostics": diagnostics, "n_flags": n_flags, "health_caption": HEALTH_CAPTION,
        "comparison": comparison_tables(run["comparison"]) if run["comparison"] else None,
        "comparison_intro": _COMPARISON_INTRO, "figures": embedded,
        "versions": s.get("versions") or {}, "figure_failures": failures,
        "ci_label": f"{int(diag.CI_PROB * 100)}% {diag.CI_KIND.upper()}",
        "thresholds": {"rhat": diag.RHAT_MAX, "ess": diag.ESS_MIN, "disagree": CHAIN_DISAGREE,
                       "collapse": f"{diag.COLLAPSE_FRACTION:.0%}", "smc": diag.SMC_ACCEPT_MIN},
    }
    html = _env().get_template("report.html.j2").render(**ctx)
    html_path = atomic_write_text(run_dir / "report.html", html)
    md_path = atomic_write_text(run_dir / "report.md", _markdown(ctx, figures))
    return html_path, md_path


# --- calibration runs -------------------------------------------------------------------------


def load_sbc_run(run_dir) -> dict:
    """Validate a calibration run directory; returns ``scenario`` and the ``sbc`` record."""
    run_dir, scenario = _open_run_dir(run_dir)
    sbc = _read_record(run_dir / "sbc.json", SBC_KEYS)
    ranks = sbc["ranks"]
    if not (isinstance(ranks, list) and len(ranks) == sbc["replications"]
            and all(isinstance(r, list) and len(r) == len(sbc["sites"]) for r in ranks)):
        raise RunDirError(f"{run_dir / 'sbc.json'}: ranks must be replications x sites")
    return {"run_dir": run_dir, "scenario": scenario, "sbc": sbc}


def build_sbc_report(run_dir, *, force_figures: bool = False) -> tuple[Path, Path]:
    """Write ``report.html`` and ``report.md`` of a calibration run (``probgrasp calibrate``).

    The verdict table (simultaneous ECDF-band p-value and chi-square p-value per site, each
    raw and Holm-adjusted over the sites, the verdict calibrated / inconclusive /
    MISCALIBRATED), the power statement (minimum replications), the per-chain mass of
    ``theta0 > 0`` per replication with the chain-disagreement flag, the set-up, and the rank
    figure ``figures/sbc.png`` (made from ``sbc.json`` when missing or when ``force_figures``)
    embedded as a data URI.  A record written before the verdicts were power-aware gets them
    recomputed from its p-values.
    """
    from probgrasp.inference.studies.calibration import SBCResult
    from probgrasp.reports.figures import plot_sbc

    run = load_sbc_run(run_dir)
    run_dir, raw, sc = run["run_dir"], run["sbc"], run["scenario"]
    try:
        res = SBCResult.from_dict(raw)
    except (TypeError, ValueError, KeyError) as e:
        raise RunDirError(f"{run_dir / 'sbc.json'}: corrupt record ({e})") from None
    r = {**raw, **res.to_dict(), "versions": raw.get("versions") or {}}
    fig_path = run_dir / "figures" / "sbc.png"
    figure, figure_error = None, ""
    try:
        if force_figures or not fig_path.is_file():
            fig_path.parent.mkdir(exist_ok=True)
            plot_sbc(r, fig_path)
        data = fig_path.read_bytes()
        if not data.startswith(b"\x89PNG\r\n\x1a\n"):
            raise RunDirError(f"{fig_path}: corrupt PNG")
        figure = base64.b64encode(data).decode()
    except (OSError, ValueError, KeyError) as e:
        if isinstance(e, RunDirError):
            raise
        figure_error = str(e)
    failed = [x for x in r["sites"] if r["verdicts"][x] == "MISCALIBRATED"]
    rows = [{"site": x, "p": _num(r["p_values"][x]), "p_adj": _num(r["p_adjusted"][x]),
             "chi2": _num(r["chi2_p"][x]), "chi2_adj": _num(r["chi2_p_adjusted"][x]),
             "verdict": r["verdicts"][x]} for x in r["sites"]]
    band = f"{100 * (1 - float(r['alpha'])):g}%"
    power, mt = r["power"], r["multiple_testing"]
    min_r = power["min_replications"]
    at_r = power["at_replications"]
    power_txt = (f"Power: against a belief with every posterior sd times {power['sd_factor']:g} the test "
                 f"rejects with probability {_num(at_r, 2)} at R = {r['replications']}; "
                 + (f"'calibrated' needs R >= {min_r} (power >= {power['target']:g})"
                    if min_r is not None else
                    f"these settings never reach power {power['target']:g}, so no site can be "
                    "called calibrated")
                 + "; below that a site that is not rejected is inconclusive.")
    mt_txt = (f"Multiple testing: {mt['rule']}. The chi² p-values are adjusted the same way and "
              "reported only.")
    mode = _sbc_mode_section(r)
    facts = [
        ("fixed grasps", "; ".join(_vec(g) for g in r["grasps"])),
        ("simulator", r.get("simulator", "")), ("posterior draws", r.get("draws", "")),
        ("mean ESS", _num(r["mean_ess"])), ("collapsed", str(r["collapsed"])),
        ("seed", str(r.get("seed", ""))), ("wall time", f"{_num(r.get('wall_s'), 3)} s"),
    ]
    ctx = {"r": r, "failed": failed, "rows": rows, "band": band, "gamma_txt": _num(r["gamma"]),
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
               f"{'DISAGREE' if m['disagree'] else ('agree' if mode['multi'] else '–')} |"
               for m in mode["rows"]]
    md += [""] + [f"- **{k}**: {v}" for k, v in facts] + [""] + [f"- {n}" for n in r.get("notes") or []]
    if figure:
        md += ["", "![sbc](figures/sbc.png)"]
    html_path = atomic_write_text(run_dir / "report.html", html)
    md_path = atomic_write_text(run_dir / "report.md", "\n".join(md) + "\n")
    return html_path, md_path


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
    out["rows"] = [{"rep": i, "masses": [_num(x) for x in m], "spread": _num(s) if out["multi"] else "–",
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
