"""The report of a sweep run directory (``probgrasp sweep``): ``report.html`` and ``report.md``.

Built from ``sweep.json`` and ``results.parquet`` alone.  For every headline metric of the
task (:data:`HEADLINE`) and every axis, one figure: the metric against the axis values, one line
per engine (and per combination of the other axes' values when there are several), a point
the mean over the seeds with an error bar of one standard error over the seeds; with a single
seed, a share over episodes (closed loop) gets its binomial standard error instead, and other
metrics get no bar.  Offline metrics are read after the last attempt of the sequence.  Then the
set-up, the numbers behind the figures, the closed-loop table (``closed_loop.md``) or the
calibration verdicts, and the compile and run time of every unit.
"""

from __future__ import annotations

import base64
import html
import json
import math
from pathlib import Path

from probgrasp.inference.studies.reliability import miscalibrated_bins
from probgrasp.reports.format import MISSING

__all__ = ["sweep_report", "study_table", "HEADLINE", "axis_figures"]

# (metric, how it reads); a metric with a site gets one panel per site
HEADLINE = {
    "offline": [("mass_error_theta0_positive", "mode-mass error (engine - grid)"),
                ("log_evidence_error", "log Z error (engine - grid)"),
                ("energy_distance", "energy distance to the grid (sd units)"),
                ("mean_error", "mean error (engine - grid)"),
                ("ess", "ESS")],
    "closed-loop": [("share_truly_stable", "share truly stable"),
                    ("mean_attempts", "mean attempts"),
                    ("share_2_or_3", "share stable after 2 or 3 attempts"),
                    ("share_false_success", "share declared stable but not")],
    "calibrate": [("p_adjusted", "ECDF p-value (Holm)"), ("power", "power at R"),
                  ("mean_ess", "mean ESS")],
}


def _numeric(values):
    try:
        return [float(v) for v in values], True
    except (TypeError, ValueError):
        return list(values), False


def _se(vals, metric, episodes):
    n = len(vals)
    if n >= 2:
        m = sum(vals) / n
        return math.sqrt(sum((v - m) ** 2 for v in vals) / (n - 1) / n)
    if n == 1 and metric.startswith("share_") and episodes:
        p = vals[0]
        return math.sqrt(max(p * (1 - p), 0.0) / episodes)
    return None


def axis_figures(table, summary, fig_dir: Path) -> list[dict]:
    """The figures (``{"name", "path", "caption"}``): each headline metric against each axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from probgrasp.reports.figures import save_figure

    task = summary["task"]
    axes = [a for a, _ in summary["axes"]]
    df = table
    if task == "offline" and len(df):
        df = df[df["attempt"] == df["attempt"].max()]
    episodes = None
    if task == "closed-loop":
        ep = df[df["metric"] == "episodes_run"]
        episodes = float(ep["value"].min()) if len(ep) else None
    figures = []
    fig_dir.mkdir(parents=True, exist_ok=True)
    for metric, reads in HEADLINE.get(task, []):
        sel = df[(df["metric"] == metric) & df["value"].notna()]
        if not len(sel):
            continue
        sites = [s for s in sel["site"].dropna().unique()] or [None]
        for axis in axes or [None]:
            fig, panels = plt.subplots(1, len(sites), figsize=(4.2 * len(sites), 3.3), squeeze=False)
            others = [a for a in axes if a != axis]
            for ax, site in zip(panels[0], sites, strict=True):
                part = sel if site is None else sel[sel["site"] == site]
                keys = ["engine"] + others
                for label_vals, grp in part.groupby(keys, sort=False, dropna=False):
                    label_vals = label_vals if isinstance(label_vals, tuple) else (label_vals,)
                    label = str(label_vals[0]) + "".join(f", {a}={v}" for a, v in
                                                         zip(others, label_vals[1:], strict=True))
                    xs_raw = list(grp[axis].unique()) if axis else ["base"]
                    xs, numeric = _numeric(xs_raw)
                    ys, es = [], []
                    for xv in xs_raw:
                        vals = [float(v) for v in (grp[grp[axis] == xv] if axis else grp)["value"]]
                        ys.append(sum(vals) / len(vals))
                        es.append(_se(vals, metric, episodes))
                    pos = xs if numeric else list(range(len(xs)))
                    bars = [e if e is not None else 0.0 for e in es]
                    ax.errorbar(pos, ys, yerr=bars if any(e is not None for e in es) else None,
                                marker="o", capsize=3, label=label)
                    if not numeric:
                        ax.set_xticks(range(len(xs)), [str(x) for x in xs])
                ax.set_xlabel(axis or "")
                if site is not None:
                    ax.set_title(f"site {site}", fontsize=10)
                if ax is panels[0][0]:
                    ax.set_ylabel(reads)
                if metric.endswith("_error"):
                    ax.axhline(0.0, color="0.6", lw=0.8, zorder=0)
                ax.legend(fontsize=7)
            name = f"{metric}_vs_{(axis or 'base').replace('.', '_')}"
            path = save_figure(fig, fig_dir / f"{name}.png")
            caption = (f"{reads} against {axis or 'the base scenario'}, one line per engine"
                       + (" and combination of the other axes" if others else "")
                       + ("; after the last attempt of the offline sequence" if task == "offline" else "")
                       + "; mean over the seeds, error bars one standard error over the seeds"
                       + (" (one seed: shares get their binomial standard error over the episodes)"
                          if task == "closed-loop" else ""))
            figures.append({"name": name, "path": path, "caption": caption})
    return figures


def _means_table(table, summary) -> tuple[list[str], list[list[str]]]:
    task = summary["task"]
    axes = [a for a, _ in summary["axes"]]
    df = table
    if task == "offline" and len(df):
        df = df[df["attempt"] == df["attempt"].max()]
    metrics = [m for m, _ in HEADLINE.get(task, [])]
    df = df[df["metric"].isin(metrics) & df["value"].notna()]
    if not len(df):
        return [], []
    df = df.assign(col=[m if s is None or s != s else f"{m} ({s})" for m, s in zip(df["metric"], df["site"],
                                                                                   strict=True)])
    piv = df.pivot_table(index=axes + ["engine"], columns="col", values="value", aggfunc="mean")
    head = axes + ["engine"] + [str(c) for c in piv.columns]
    rows = []
    for idx, vals in piv.iterrows():
        idx = idx if isinstance(idx, tuple) else (idx,)
        rows.append([str(i) for i in idx] + [f"{v:.4g}" if v == v else "—" for v in vals])
    return head, rows


def _timing_rows(summary):
    head = ["unit", "engine", "seeds", "compile s", "run s", "wall s", "cache hits", "host:pid"]
    rows = []
    for t in summary["unit_timings"]:
        rows.append([t["label"], t["engine"], ",".join(map(str, t["seeds"])),
                     f"{t['compile_s']:.2f}", f"{t['run_s']:.2f}", f"{t['wall_s']:.2f}",
                     str(t.get("cache_hits", "")), f"{t.get('host')}:{t.get('pid')}"])
    return head, rows


def _html_table(head, rows) -> str:
    th = "".join(f"<th>{html.escape(h)}</th>" for h in head)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{th}</tr></thead><tbody>{body}</tbody></table>"


def _md_table(head, rows) -> str:
    if not head:
        return ""
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _median(xs):
    xs = sorted(xs)
    if not xs:
        return float("nan")
    n = len(xs)
    return xs[n // 2] if n % 2 else 0.5 * (xs[n // 2 - 1] + xs[n // 2])


def study_table(results: list[dict]) -> str:
    """A Markdown table of several closed-loop study results (one row each;
    :func:`probgrasp.inference.studies.scale_study.closed_loop_study`): ``closed_loop.md``.
    "mean stated P(S)" of the final grasps sits beside the share whose simulated lift held
    (the same event); the bins of stated P(S) where the two disagree are listed
    (:func:`~probgrasp.inference.studies.reliability.miscalibrated_bins`)."""
    a = max(r["max_attempts"] for r in results)
    head = (["engine", "true pose", "episodes"] + [f"{k}" for k in range(1, a + 1)]
            + ["never", "2 or 3", "mean stated P(S)", "truly stable", "false success", "collapsed",
               "|err| x, y, theta", "miscalibrated P(S) bins"])
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in results:
        e = max(r["episodes_run"], 1)
        hist = [f"{r['attempts_histogram'].get(str(k), 0) / e:.1%}" for k in range(1, a + 1)]
        err = ", ".join(f"{v:.3g}" for v in r["final_error_abs_mean"])
        rows.append("| " + " | ".join(
            [r["engine"], str(r["true_pose"]), str(r["episodes_run"])] + hist
            + [f"{r['never_stable'] / e:.1%}", f"{r['share_2_or_3']:.1%}",
               # a study recorded before issue 22 has neither (it scored another event)
               f"{r['mean_p_stable_final']:.3f}" if "mean_p_stable_final" in r else MISSING,
               f"{r['share_truly_stable']:.1%}", f"{r['share_false_success']:.1%}",
               str(r["collapsed_episodes"]), err,
               (", ".join(miscalibrated_bins(r["reliability"])) or "none") if "reliability" in r
               else MISSING]) + " |")
    return "\n".join(rows)


def sweep_report(summary: dict, table, fig_dir: Path, *, closed_loop_md: str | None = None
                 ) -> tuple[str, str]:
    """``(html, markdown)`` of a sweep from its ``sweep.json`` record and ``results.parquet``
    table (figures made into ``fig_dir`` and embedded); ``closed_loop_md``: the closed-loop
    tabulation of a closed-loop sweep, where it has one."""
    figures = axis_figures(table, summary, Path(fig_dir))
    head, rows = _means_table(table, summary)
    thead, trows = _timing_rows(summary)
    t = summary["unit_timings"]
    comp, run = [x["compile_s"] for x in t], [x["run_s"] for x in t]
    axes_txt = "; ".join(f"{a} = {json.dumps(v)}" for a, v in summary["axes"]) or "none (the base scenario)"
    ups = summary.get("units_per_s")
    setup = [
        ("task", summary["task"]), ("base scenario", str(summary["scenario"])), ("axes", axes_txt),
        ("engines", ", ".join(summary["engines"])), ("seeds", ", ".join(map(str, summary["seeds"]))),
        ("task options", json.dumps(summary["options"])),
        ("units", f"{summary['units']} ({summary['computed']} computed in this run, "
                  f"{summary['reused']} reused)"),
        ("workers", f"{summary['workers']} ({summary['scheduler']})"),
        ("compute wall time", f"{summary['compute_s']:.1f} s"
         + (f" ({ups:.3g} units/s)" if ups else "")
         + f"; cluster start-up {summary.get('startup_s', 0.0):.1f} s before it"),
        ("per unit (median)", f"compile {_median(comp):.2f} s, run {_median(run):.2f} s"),
        ("rows in results.parquet", str(summary["rows"])),
    ]
    extra_md, extra_html = "", ""
    if summary["task"] == "closed-loop" and closed_loop_md is not None:
        md = closed_loop_md
        extra_md = "\n## Closed loop (as `make study` tabulates it)\n\n" + md
        extra_html = "<h2>Closed loop</h2><pre>" + html.escape(md) + "</pre>"
    elif summary["task"] == "calibrate":
        vr = [[r["engine"], ", ".join(f"{a}={v}" for a, v in r["point"]) or "base", str(r["seed"]),
               r["verdict"], ", ".join(f"{s}: {v}" for s, v in r["verdicts"].items())]
              for r in summary.get("task_results", [])]
        vh = ["engine", "point", "seed", "verdict", "per site"]
        extra_md = "\n## Calibration verdicts\n\n" + _md_table(vh, vr) + "\n"
        extra_html = "<h2>Calibration verdicts</h2>" + _html_table(vh, vr)

    title = f"Sweep: {summary['task']} on {summary['scenario']}"
    md = [f"# {title}", "", _md_table(["", ""], [[k, v] for k, v in setup]), ""]
    if head:
        md += ["## Means over the seeds", "", _md_table(head, rows), ""]
    for f in figures:
        md += [f"![{f['caption']}](figures/{f['path'].name})", "", f"*{f['caption']}*", ""]
    md += [extra_md, "## Compile and run time per unit", "", _md_table(thead, trows), ""]
    imgs = "".join(
        f"<figure><img alt='{html.escape(f['name'])}' src='data:image/png;base64,"
        f"{base64.b64encode(f['path'].read_bytes()).decode()}'><figcaption>{html.escape(f['caption'])}"
        "</figcaption></figure>" for f in figures)
    page = (
        "<!doctype html><html><head><meta charset='utf-8'><title>" + html.escape(title) + "</title>"
        "<style>body{font-family:sans-serif;max-width:1300px;margin:1em auto;padding:0 1em}"
        "table{border-collapse:collapse;margin:0.5em 0}td,th{border:1px solid #ccc;padding:2px 6px;"
        "font-size:13px}figure{display:inline-block;margin:0.5em}img{max-width:100%}"
        "figcaption{font-size:12px;max-width:600px}</style></head><body>"
        f"<h1>{html.escape(title)}</h1>" + _html_table(["", ""], [[k, v] for k, v in setup])
        + ("<h2>Means over the seeds</h2>" + _html_table(head, rows) if head else "")
        + "<h2>Figures</h2>" + imgs + extra_html
        + "<h2>Compile and run time per unit</h2>" + _html_table(thead, trows)
        + "</body></html>")
    return page, "\n".join(md)
