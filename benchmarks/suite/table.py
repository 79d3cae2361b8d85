"""The printed tables of the benchmark suite: every figure, then the ratios against peers."""

from __future__ import annotations


def _fmt(v, unit=""):
    if v is None:
        return "-"
    if abs(v) >= 1000:
        return f"{v:,.0f}"
    if abs(v) >= 100:
        return f"{v:.0f}"
    if abs(v) >= 10:
        return f"{v:.1f}"
    return f"{v:.3g}"


def print_table(figs, title):
    from rich.console import Console
    from rich.table import Table

    t = Table(title=title, show_lines=False)
    for col, kw in (("group", {}), ("figure", {}), ("median", {"justify": "right"}),
                    ("IQR", {"justify": "right"}), ("min-max", {"justify": "right"}), ("unit", {}),
                    ("compile s", {"justify": "right"}), ("target", {}), ("status", {}), ("note", {})):
        t.add_column(col, **kw)
    colour = {"PASS": "green", "MISSED": "bold red", "INFO": "cyan", "UNAVAILABLE": "yellow",
              "SKIPPED": "dim", "ERROR": "bold red"}
    for f in figs:
        iqr = f"{_fmt(f.q25)}-{_fmt(f.q75)}" if f.n > 1 else ""
        mm = f"{_fmt(f.min)}-{_fmt(f.max)}" if f.n > 1 else ""
        tgt = f"{f.target[0]} {f.target[1]:g}" if f.target else ""
        t.add_row(f.group, f.name, _fmt(f.median), iqr, mm, f.unit, _fmt(f.compile_s), tgt,
                  f"[{colour.get(f.status, 'white')}]{f.status}[/]", f.note)
    Console(width=220).print(t)


def print_ratios(figs):
    """The figures measured against a peer in this run: measured, peer, ratio, goal, status."""
    from rich.console import Console
    from rich.table import Table

    rows = [f for f in figs if f.extra.get("ratio")]
    if not rows:
        return
    t = Table(title="Ratios against peers measured in this run (the figures that count; absolute "
                    "times move 2x between runs)")
    for col in ("figure", "measured", "peer", "ratio", "goal", "status"):
        t.add_column(col, justify="right" if col == "ratio" else "left")
    colour = {"PASS": "green", "MISSED": "bold red", "INFO": "cyan"}
    for f in rows:
        goal = f"{f.target[0]} {f.target[1]:g}x" if f.target else ""
        t.add_row(f.name, f.extra["measured"], f.extra["peer"], f"{_fmt(f.median)}x", goal,
                  f"[{colour.get(f.status, 'white')}]{f.status}[/]")
    Console(width=220).print(t)
