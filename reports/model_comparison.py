"""Model-comparison run directories (``probgrasp compare-models``): figures and the report.

A run directory holds ``model_comparison.json`` (:func:`comparison_json`), ``scenario.toml``,
``plugins.json``, ``observations.csv`` (the attempts every model was fitted to) and
``figures/model_compare.png`` (``arviz_plots.plot_compare`` of the PSIS-LOO table) and
``figures/model_evidence.png`` (log-evidence per model with every replicate).
:func:`model_comparison_report` renders ``report.html`` (self-contained, images as data URIs)
and ``report.md`` from the loaded record; :func:`probgrasp.report.build_report` reads the run
directory and writes them.
"""

from __future__ import annotations

import base64
import html
import math
from pathlib import Path

from probgrasp.reports.format import fixed

__all__ = ["comparison_json", "plot_model_compare", "plot_model_evidence", "main_table",
           "model_comparison_report", "COMPARE_COLUMNS", "MAIN_COLUMNS", "STACKING_NOTE"]

# arviz_stats.compare columns kept in the JSON and the report
COMPARE_COLUMNS = ("rank", "elpd", "se", "elpd_diff", "dse", "p", "weight", "p_worse", "diag_diff",
                   "diag_elpd")


def _plain(v):
    if v is None:
        return None
    if isinstance(v, str):
        return v
    try:
        f = float(v)
    except (TypeError, ValueError):
        return str(v)
    if isinstance(v, bool):
        return v
    if f.is_integer() and not isinstance(v, float):
        return int(f)
    return f if math.isfinite(f) else None


def compare_table_rows(table) -> list[dict]:
    """The ArviZ compare DataFrame as JSON rows (``model`` plus :data:`COMPARE_COLUMNS`)."""
    if table is None:
        return []
    rows = []
    for name, row in table.iterrows():
        rows.append({"model": str(name), **{c: _plain(row[c]) for c in COMPARE_COLUMNS if c in row}})
    return rows


def comparison_json(result, *, scenario, source: dict, versions: dict, wall_s: float) -> dict:
    """The ``model_comparison.json`` document of a :class:`ModelComparison` (its run's kind is
    added by the writer, ``RunDir.write_record``)."""
    from probgrasp.inference.studies.model_comparison import LOO_NOTE

    n_att = len(result.records[0]["pareto_k"]) if result.records else 0
    return {
        "scenario": scenario.name,
        "engine": result.engine,
        "replicates": result.records[0]["replicates"] if result.records else 0,
        "n_attempts": n_att,
        "observations": source,
        "model_prior": "uniform over the compared models",
        "evidence_combination": "log_evidence = log mean_r Z_r over the replicates (unbiased-Z "
                                "pooling); log_evidence_sd = sd of log Z_r across replicates; "
                                "log_evidence_se = sd / sqrt(R)",
        "best_model": result.records[0]["model"] if result.records else None,
        "records": result.records,
        "compare_table": compare_table_rows(result.compare_table),
        "compare_error": result.compare_error,
        "notes": list(result.notes),
        "loo_note": LOO_NOTE,
        "wall_s": wall_s,
        "versions": versions,
    }


def plot_model_compare(table, path: Path) -> Path:
    """``arviz_plots.plot_compare`` of the PSIS-LOO compare table, saved as PNG."""
    import arviz_plots as azp
    import matplotlib.pyplot as plt

    pc = azp.plot_compare(table, backend="matplotlib")
    fig = pc.viz["figure"].item() if hasattr(pc.viz, "__getitem__") else None
    if fig is not None:
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
    else:  # pragma: no cover - another arviz-plots layout
        pc.savefig(path)
    return Path(path)


def plot_model_evidence(doc: dict, path: Path) -> Path:
    """Log-evidence per model: the pooled value, +-2 se, and each replicate's ``log Z_r``."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    recs = doc["records"]
    fig, ax = plt.subplots(figsize=(6.4, 0.5 + 0.45 * len(recs)))
    for i, r in enumerate(recs):
        y = len(recs) - 1 - i
        reps = r.get("log_evidence_replicates") or []
        ax.plot(reps, [y] * len(reps), "o", ms=4, alpha=0.45, color="tab:gray",
                label="replicate log Z" if i == 0 else None)
        se = r.get("log_evidence_se") or 0.0
        ax.errorbar([r["log_evidence"]], [y], xerr=[[2 * se], [2 * se]], fmt="D", color="tab:blue",
                    capsize=3, label="log mean Z (+-2 se)" if i == 0 else None)
    ax.set_yticks(range(len(recs)))
    ax.set_yticklabels([f"{r['model']}  P={r['posterior_probability']:.2f}" for r in reversed(recs)])
    ax.set_xlabel("log evidence log p(T | G, model) [nats]")
    ax.set_title(f"Evidence ({doc['engine']}, {doc['replicates']} replicate(s), "
                 f"{doc['n_attempts']} attempt(s))",
                 fontsize=9)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


# the main table (report and terminal): (record key, header)
MAIN_COLUMNS = (("model", "model"), ("log_evidence", "log evidence"),
                ("log_evidence_sd", "MC sd (replicate)"), ("log_evidence_se", "se (pooled)"),
                ("log_bayes_factor", "log BF vs best"), ("posterior_probability", "P(model | T)"),
                ("elpd_loo", "elpd LOO"), ("elpd_loo_se", "elpd LOO se"),
                ("pareto_k_max", "max Pareto k"), ("collapsed_replicates", "collapsed replicates"))

STACKING_NOTE = (
    "Two different weights: P(model | T) is the posterior probability of each model from its "
    "evidence under a uniform prior over the compared models (which model generated the "
    "readings, if one of them did); the PSIS-LOO table's weight is the stacking weight of "
    "arviz_stats.compare, the mixture of the models' predictive distributions that best "
    "predicts each attempt left out (Yao et al. 2018). Stacking is not a probability that a "
    "model is true: it often puts all its weight on one model when the others add nothing to "
    "the prediction, and with few attempts it rests on very few points.")


def main_table(records) -> tuple[list[str], list[list[str]]]:
    """``(header, rows)`` of the main table, one row per model record, cells formatted by
    :func:`probgrasp.reports.format.fixed`; the report and ``probgrasp compare-models`` print it."""
    header = [h for _, h in MAIN_COLUMNS]
    rows = [[str(r.get(k, "")) if k in ("model", "collapsed_replicates") else fixed(r.get(k))
             for k, _ in MAIN_COLUMNS] for r in records]
    return header, rows


_CSS = ("body{font-family:system-ui,sans-serif;max-width:1100px;margin:1.5em auto;padding:0 1em;"
        "color:#222}table{border-collapse:collapse;margin:.8em 0}td,th{border:1px solid #ccc;"
        "padding:.25em .6em;text-align:right}th{background:#f3f3f3}td:first-child,th:first-child"
        "{text-align:left}.note{background:#fff8e0;border-left:4px solid #e0b000;padding:.4em .8em}"
        "img{max-width:100%}pre{background:#f6f6f6;padding:.6em;overflow-x:auto;font-size:.85em}")


def _table_md(header, rows) -> list[str]:
    return (["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
            + ["| " + " | ".join(r) + " |" for r in rows])


def _table_html(header, rows) -> str:
    h = "".join(f"<th>{html.escape(x)}</th>" for x in header)
    b = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{h}</tr></thead><tbody>{b}</tbody></table>"


def model_comparison_report(doc: dict, fig_dir: Path, *, scenario_toml: str | None = None,
                            force_figures: bool = False) -> tuple[str, str]:
    """``(html, markdown)`` of a ``compare-models`` run from its ``model_comparison.json``.

    Missing figures are remade into ``fig_dir`` from the record (the evidence figure always can
    be; the ArviZ compare plot from the record's compare table).  Raises ``ValueError`` for a
    corrupt PNG.
    """
    records = doc["records"]
    figdir = Path(fig_dir)
    figdir.mkdir(exist_ok=True)
    figures = []
    ev = figdir / "model_evidence.png"
    if force_figures or not ev.is_file():
        plot_model_evidence(doc, ev)
    figures.append(("model_evidence.png", ev, "Log-evidence per model: the pooled log mean Z "
                    "(+-2 se) and every replicate's log Z (grey)."))
    cp = figdir / "model_compare.png"
    if (force_figures or not cp.is_file()) and len(doc.get("compare_table") or []) >= 2:
        import pandas as pd

        table = pd.DataFrame(doc["compare_table"]).set_index("model")
        plot_model_compare(table, cp)
    if cp.is_file():
        figures.append(("model_compare.png", cp, "arviz_plots.plot_compare: PSIS-LOO elpd "
                        "difference from the best model (one point per attempt; weak with few "
                        "attempts)."))
    embedded = []
    for name, p, cap in figures:
        data = p.read_bytes()
        if not data.startswith(b"\x89PNG\r\n\x1a\n"):
            raise ValueError(f"{p}: corrupt PNG")
        embedded.append((name, cap, base64.b64encode(data).decode()))

    header, rows = main_table(records)
    ct = doc.get("compare_table") or []
    ct_cols = [c for c in COMPARE_COLUMNS if any(c in row for row in ct)]
    ct_rows = [[row["model"]] + [fixed(row.get(c)) if not isinstance(row.get(c), str) else row[c]
                                 for c in ct_cols] for row in ct]
    best = records[0]
    src = doc.get("observations") or {}
    title = f"Which model explains the touches? {doc.get('scenario', '')}, {doc.get('engine', '')}"
    lead = (f"Best model by evidence: **{best['model']}** (posterior probability "
            f"{best['posterior_probability']:.3f} under a uniform prior over "
            f"{len(records)} models), on {doc.get('n_attempts')} attempt(s) from "
            f"{src.get('description', 'the observations')}.")
    facts = [("evidence", doc.get("evidence_combination", "")),
             ("model prior", doc.get("model_prior", "")),
             ("replicates", str(doc.get("replicates"))),
             ("wall time", f"{fixed(doc.get('wall_s'), 1)} s")]
    notes = list(doc.get("notes") or [])
    if doc.get("compare_error"):
        notes.append(doc["compare_error"])
    warned = sorted({w for r in records for w in r.get("loo_warnings") or []})
    notes += [f"arviz-stats: {w}" for w in warned]

    md = [f"# {title}", "", lead, "", *_table_md(header, rows), ""]
    md += [f"- {n}" for n in notes] + [""]
    if ct_rows:
        md += ["## PSIS-LOO (arviz_stats.compare)", "", *_table_md(["model", *ct_cols], ct_rows), "",
               STACKING_NOTE, ""]
    md += [f"- **{k}**: {v}" for k, v in facts] + [""]
    md += [f"![{n}](figures/{n})" for n, _, _ in embedded]

    body = [f"<h1>{html.escape(title)}</h1>",
            "<p>" + html.escape(lead).replace("**", "") + "</p>",
            _table_html(header, rows)]
    body += [f'<p class="note">{html.escape(n)}</p>' for n in notes]
    if ct_rows:
        body += ["<h2>PSIS-LOO (arviz_stats.compare)</h2>", _table_html(["model", *ct_cols], ct_rows),
                 f"<p>{html.escape(STACKING_NOTE)}</p>"]
    body += ["<ul>"] + [f"<li><b>{html.escape(k)}</b>: {html.escape(v)}</li>" for k, v in facts] + ["</ul>"]
    for n, cap, data in embedded:
        body.append(f'<figure><img alt="{html.escape(n)}" src="data:image/png;base64,{data}">'
                    f"<figcaption>{html.escape(cap)}</figcaption></figure>")
    if scenario_toml is not None:
        body.append("<details><summary>scenario.toml</summary><pre>"
                    + html.escape(scenario_toml) + "</pre></details>")
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{_CSS}</style></head><body>{''.join(body)}</body></html>")
    return page, "\n".join(md) + "\n"
