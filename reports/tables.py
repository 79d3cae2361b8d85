"""The run report's tables, from loaded data: the episode timeline, the scenario's facts, the
diagnostics per engine, the engine comparison and the headline.

Every function takes what :class:`probgrasp.rundir.RunDir` loaded (the summary dict, the
scenario, the beliefs as DataTrees, the comparison records) and returns cells already written
by :mod:`probgrasp.reports.format`; :mod:`probgrasp.reports.html` renders them.
"""

from __future__ import annotations

from probgrasp.inference.contract import INFO_FIELDS
from probgrasp.reports import diagnostics as diag
from probgrasp.reports.format import LABELS, MISSING, format_value, num, site_txt, vec

__all__ = ["timeline", "scenario_facts", "chain_masses", "diagnostics_tables", "comparison_tables",
           "headline", "HEALTH_CAPTION", "CHAIN_DISAGREE", "RECORDED_KINDS"]

# runs of measurements from outside (no ground truth): summary.json's kind
RECORDED_KINDS = ("infer", "session")

# arviz-stats summary columns: (column, header); lb/ub are found by suffix (eti94_lb, ...)
_STAT_COLUMNS = (("mean", "mean"), ("sd", "sd"), ("lb", "{ci} low"), ("ub", "{ci} high"))
_CHAIN_COLUMNS = (("r_hat", "R-hat"), ("ess_bulk", LABELS["ess_bulk"]), ("ess_tail", LABELS["ess_tail"]),
                  ("mcse_mean", "MCSE mean"))
# engine-level numbers of diagnose() shown per attempt (where some attempt has them): the
# fallback ESS, the contract's EngineInfo fields in their order, then the report's own
_HEALTH_KEYS = ("kish_ess", *INFO_FIELDS, "min_smc_acceptance", "divergences")
_COUNT_KEYS = ("distinct_ancestors", "distinct_particles", "divergences", "steps")
HEALTH_CAPTION = ("Engine diagnostics per attempt: the engine-contract fields the engine records "
                  "(the worst replicate)")
CHAIN_DISAGREE = 0.2  # per-chain P(theta0 > 0) further apart: listed (3 MC sd at 100 draws)
_KIND_TXT = {"weighted": "weighted particles", "mcmc": "MCMC", "exact": "exact reference draws"}


def _touch(a) -> str:
    return ", ".join(num(d) if t else f"{num(d)} (miss)" for d, t in
                     zip(a["distance"], a["touched"], strict=False))


def timeline(summary) -> dict:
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
         lambda a: cell(vec(a["grasp"])), None),
        ("planned", "planned P(S)", "the planner's expected P(S) of this grasp (eq. 4) under the "
         "belief before it was made", lambda a: cell(num(a.get("planned_p_stable"))), "planned_p_stable"),
        ("touch", "d1, d2 (units)", "finger contact distances; (miss): the finger touched nothing",
         lambda a: cell(_touch(a)), None),
    ]
    for x in sites:
        cols.append((f"site:{x}", f"{site_txt(x)} mean ± sd", f"belief after this attempt ({x})",
                     lambda a, x=x: cell(f"{num((a.get('belief_mean') or {}).get(x))} ± "
                                         f"{num((a.get('belief_sd') or {}).get(x))}"), None))
    cols += [
        ("mass", "P(θ0>0)", "mass of the belief on theta0 > 0 (the mirror mode)",
         lambda a: cell(num(a.get("mass_theta0_positive"))), "mass_theta0_positive"),
        ("p", "P(S) of this grasp, updated belief", "expected P(S) of the grasp just made under the "
         "belief updated on its readings (the stopping test)",
         lambda a: cell(num(a.get("p_stable"))), "p_stable"),
        ("ess", LABELS["ess_before_resampling"], "Kish ESS 1/sum(w^2) of the particle weights after "
         "weighing by this attempt, before resampling (after it, every weight is 1/N)",
         lambda a: cell(num(a.get("ess_before_resampling"), 1),
                        "bad" if a.get("collapsed") else None,
                        (LABELS["unexplained"] if a.get("unexplained") else LABELS["collapsed"])
                        if a.get("collapsed") else None), "ess_before_resampling"),
        ("anc", LABELS["distinct_ancestors"], "particles before the update that have descendants after it",
         lambda a: cell(num(a.get("distinct_ancestors"), 0)), "distinct_ancestors"),
    ]
    if summary["kind"] in RECORDED_KINDS:
        cols.append(("outcome", "observed S", "the outcome the robot observed when it lifted at this "
                     "grasp (—: it did not lift); an observed outcome conditions the belief",
                     lambda a: cell(MISSING if a.get("observed_stable") is None else
                                    ("stable" if a["observed_stable"] else "unstable"),
                                    None if a.get("observed_stable") is None
                                    else ("ok" if a["observed_stable"] else "bad")),
                     None))
    else:
        cols.append(("outcome", "true outcome", "the simulated lift at the executed grasp, drawn from "
                     "the scenario's declared outcome model at the true pose",
                     lambda a: cell("held" if a.get("true_outcome") else "failed",
                                    "ok" if a.get("true_outcome") else "bad"), None))
    keep = [c for c in cols if c[4] is None or any(a.get(c[4]) is not None for a in attempts)]
    return {
        "columns": [{"key": k, "label": lab, "md": lab, "title": title, "left": k == "outcome"}
                    for k, lab, title, _, _ in keep],
        "rows": [[fn(a) for _, _, _, fn, _ in keep] for a in attempts],
    }


def scenario_facts(sc, recorded: bool = False):
    truth = [] if recorded else [("true pose", vec(sc.object.true_pose))]
    return [
        ("model", sc.model), ("object", f"{sc.object.shape} {sc.object.length:g} x {sc.object.width:g}"),
        *truth, ("prior sd", vec(sc.prior.sigma_init)),
        ("contact noise sd", num(sc.sensor.noise_sd)), ("touch error", num(sc.sensor.contact_error)),
        ("outcome model P(S|G,O)", sc.stability.outcome
         + (f" (slip {num(sc.stability.slip)})" if sc.stability.outcome == "tolerance" else "")),
        ("stability widths", vec(sc.stability.widths)), ("P(S) threshold", num(sc.stability.threshold)),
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


def diagnostics_tables(beliefs) -> list[dict]:
    """Per engine: the summary table, the engine's recorded diagnostics per attempt and the notes.

    ``beliefs``: ``(engine, attempt, DataTree)`` of every saved belief, sorted by engine and
    attempt (``RunDir.load_beliefs``).

    Chain diagnostics (R-hat, bulk/tail ESS, MCSE) appear only where
    ``diagnose(dt).stats["chain_diagnostics"]`` holds (MCMC chains, replicates); otherwise the
    reason sentence is printed and the engine-contract numbers (ESS before resampling,
    distinct ancestors, max weight) carry the belief's health.  Every flag is one bullet, so
    ``n_flags`` is the number of bullets.
    """
    ci = f"{int(diag.CI_PROB * 100)}% {diag.CI_KIND.upper()}"
    engines: dict[str, dict] = {}
    for engine, attempt, dt in beliefs:
        r = diag.diagnose(dt)
        name = r.engine or engine
        eng = engines.setdefault(name, {"name": name, "items": [], "flags": [], "n_flags": 0,
                                        "kind": _KIND_TXT.get(r.stats.get("kind"), r.stats.get("kind"))})
        eng["items"].append((attempt, r, chain_masses(dt) if r.stats.get("chain_diagnostics") else None))
        eng["flags"] += [f"attempt {attempt}: {f.message}" for f in r.flags]  # one bullet per flag
        eng["n_flags"] = len(eng["flags"])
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
                    cells.append(num(v, 0) if c.startswith("ess") else num(v))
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
        # the engine's recorded diagnostics per attempt (engine contract sample stats)
        hkeys = [k for k in _HEALTH_KEYS if any(r.stats.get(k) is not None for _, r, _ in items)]
        eng["health_columns"] = [LABELS[k] for k in hkeys]
        eng["health_rows"] = []
        for attempt, r, _ in items:
            vals = [r.stats.get(k) for k in hkeys]
            if any(v is not None for v in vals):
                eng["health_rows"].append(
                    {"attempt": attempt, "n": r.stats.get("n_draws"),
                     "cells": [num(v, 0) if k in _COUNT_KEYS else num(v, 1) if "ess" in k else num(v)
                               for k, v in zip(hkeys, vals, strict=True)]})
        # chains that disagree about the theta0 mode
        eng["chain_notes"] = []
        for attempt, _, masses in items:
            if masses and len(masses) > 1 and max(masses) - min(masses) > CHAIN_DISAGREE:
                eng["chain_notes"].append(
                    f"attempt {attempt}: chains disagree on the θ0 mode: P(θ0 > 0) per chain = "
                    + ", ".join(num(m, 2) for m in masses))
    return list(engines.values())


def _collect(records):
    """``(mode, engine, attempt) -> {metric: value or {site: value}}`` in record order."""
    rows: dict = {}
    for i, r in enumerate(records):
        if not isinstance(r, dict) or "metric" not in r or "value" not in r or "engine" not in r:
            raise ValueError(f"comparison.json: record {i} lacks 'engine', 'metric' or 'value'")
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

    cols = ([("", "engine"), ("", "attempt")] + [("mean error", site_txt(s)) for s in sites]
            + [("sd error", site_txt(s)) for s in sites])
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
                  ("final grasp", "mean stated P(S)"), ("share", "truly stable")]
                 + [("final abs. error", site_txt(s)) for s in err_sites]
                 + [("wall s", "")])
        crow = []
        for (_, engine, _), v in closed.items():
            err = v.get("final_pose_error") if isinstance(v.get("final_pose_error"), dict) else {}
            crow.append([engine] + [format_value(v.get(k)) for k in (
                "episodes", "mean_attempts", "share_believed_stable", "mean_p_stable_final",
                "share_truly_stable")]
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


def headline(s, n_flags, diagnostics):
    """The sub-title: ``(parts, badges, markdown)``; a part is ``(text, bold)``.

    Stability badges only for a run that drove the grasp loop: a comparison's attempts are a
    fixed offline sequence, so "believed stable" and the attempt count say nothing there.
    """
    n = s["n_attempts"]
    if s["kind"] in RECORDED_KINDS:
        src = "grasp session" if s["kind"] == "session" else "recorded data"
        parts = [("scenario", s["scenario_name"]), ("engine", s["engine"]), (src, ""),
                 (f"{n} attempt{'s' if n != 1 else ''}", "")]
        badges = [("ok", "believed stable") if s["believed_stable"] else ("bad", "not believed stable")]
        observed = s["attempts"][-1].get("observed_stable") if s["attempts"] else None
        if observed is not None:  # a fact, shown beside the belief's verdict, which it overrides
            badges.append(("ok", "last lift observed to hold") if observed
                          else ("bad", "last lift observed to fail"))
        badges.append(("warn", "no ground truth (measurements from outside)"))
        unexplained = [str(a["attempt"]) for a in s["attempts"] if a.get("unexplained")]
        badges += [("bad", f"unexplained reading: attempt {', '.join(unexplained)}")] if unexplained else []
    elif s["kind"] == "compare":
        engines = ", ".join(e["name"] for e in diagnostics)
        parts = [("scenario", s["scenario_name"]), ("engine comparison:", engines),
                 (f"seed {s['seed']}", ""), (f"offline sequence of {n} fixed grasps", "")]
        badges = []
    else:
        parts = [("scenario", s["scenario_name"]), ("engine", s["engine"]), (f"seed {s['seed']}", ""),
                 (f"{n} attempt{'s' if n != 1 else ''}", "")]
        badges = [("ok", "believed stable") if s["believed_stable"] else ("bad", "not believed stable"),
                  ("ok", "truly stable") if s["truly_stable"] else ("bad", "truly unstable")]
    badges.append(("warn", f"{n_flags} diagnostic flag{'s' if n_flags != 1 else ''}") if n_flags
                  else ("ok", "no diagnostic flags"))
    md = ", ".join(f"{t} **{b}**" if b else t for t, b in parts) + "; " + "; ".join(b for _, b in badges)
    return parts, badges, md
