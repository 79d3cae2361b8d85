"""``probgrasp calibrate``: simulation-based calibration of one engine (:mod:`probgrasp.calibrate`)."""

from __future__ import annotations

from pathlib import Path

import typer

from probgrasp.cli.common import (
    ENGINES_HELP,
    CLIError,
    check_engines_fit,
    check_memory,
    engine_names,
    import_plugins,
    plugin_option,
    progress,
    scenario_from,
)


def calibrate(
    engine: str = typer.Option(..., help="engine to calibrate: " + ENGINES_HELP),
    scenario: str = typer.Option("paper", help="shipped scenario name or a TOML file"),
    replications: int = typer.Option(200, help="SBC replications (prior draw, data, posterior); "
                                     ">= 2, but below the power minimum (34 at 99 draws and 3 "
                                     "sites) a site that is not rejected is 'inconclusive'"),
    draws: int = typer.Option(99, help="posterior draws per replication (ranks in 0..draws)"),
    attempts: int = typer.Option(1, help="fixed grasps per replication: 1 (G=0) or 2"),
    seed: int = typer.Option(None, help="PRNG seed (default: the scenario's)"),
    particles: int = typer.Option(None, help="particle count of PF and SMC"),
    out: Path = typer.Option("runs/calibrate", help="run directory to write"),  # noqa: B008
    force: bool = typer.Option(False, "--force", help="replace an existing run directory"),
    plugin: list[str] = plugin_option(),  # noqa: B008
):
    """Simulation-based calibration (Talts et al. 2018) of one engine: rank ECDF band test per site,
    Holm–Bonferroni over the sites at 1%; 'inconclusive' below the replications that give power
    0.8 against a halved posterior sd; per-chain theta0 mode masses (mode-locking)."""
    from probgrasp.plugins import write_plugins_json
    from probgrasp.rundir import RunDir, check_destination, check_writable, staged_run_dir

    plugins = import_plugins(plugin)
    sc = scenario_from(scenario, seed=seed, particles=particles)
    (name,) = engine_names(engine, "--engine", single=True)
    if replications < 2:  # small R is allowed: its verdict is then inconclusive, not calibrated
        raise CLIError(f"--replications: must be >= 2, got {replications}")
    if draws < 1:
        raise CLIError(f"--draws: must be >= 1, got {draws}")
    if attempts not in (1, 2):
        raise CLIError(f"--attempts: must be 1 or 2, got {attempts}")
    check_destination(out, force=force)
    fitted = check_engines_fit([name], sc, "--engine")
    check_writable(out)
    chunk = min(replications, 250) if fitted[name].jittable else 1  # run_sbc's vmapped chunk
    check_memory(sc, [(name, fitted[name], {"planning": False, "draws": draws, "populations": chunk,
                                            "beliefs": 1})])
    from probgrasp.calibrate import run_calibrate

    with progress() as bar, staged_run_dir(out, force=force) as stage:
        task = bar.add_task(f"SBC {name} on {sc.name}", total=replications)
        write_plugins_json(stage, plugins)
        result = run_calibrate(sc, name, stage, replications=replications, draws=draws,
                               attempts=attempts, progress=lambda **kw: bar.update(task, **kw))
    _print_result(result, sc, name, attempts=attempts, replications=replications, draws=draws)
    typer.echo(f"run directory: {out}  (sbc.json, figures/sbc.png, report: {RunDir(out).report_html})")


def _print_result(result, sc, name: str, *, attempts: int, replications: int, draws: int) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"SBC: {name} on {sc.name}, {attempts} attempt(s), {replications} replications, "
                    f"{draws} draws (ECDF band test per site, Holm–Bonferroni over the sites at "
                    f"family-wise alpha = {result.alpha:g})")
    for col in ("site", "ECDF p-value", "ECDF p (Holm)", "chi² p-value", "chi² p (Holm)", "verdict"):
        t.add_column(col)
    for site in result.sites:
        t.add_row(site, f"{result.p_values[site]:.3g}", f"{result.p_adjusted[site]:.3g}",
                  f"{result.chi2_p[site]:.3g}", f"{result.chi2_p_adjusted[site]:.3g}",
                  result.verdicts[site])
    Console(width=200).print(t)
    import numpy as np

    from probgrasp.inference.studies.calibration import (
        MODE_DISAGREEMENT_SHARE_MAX,
        MODE_SPREAD_MAX,
        POWER_SD_FACTOR,
        POWER_TARGET,
    )

    min_r = result.min_replications
    reasons = "; ".join(result.verdict_reasons)
    typer.echo(f"verdict: {result.verdict}" + (f" ({reasons})" if reasons else "")
               + ".  Power against a belief with every sd times "
               f"{POWER_SD_FACTOR:g} at R = {replications}: {result.power:.2f}; 'calibrated' needs "
               + (f"R >= {min_r} (power >= {POWER_TARGET:g})" if min_r is not None else
                  f"power >= {POWER_TARGET:g}, which these settings never reach")
               + "; below it a site that is not rejected is inconclusive.  The chi² test is reported "
               "only.")
    cmm = result.chain_mode_mass
    if cmm is None:
        typer.echo("per-chain theta0 mode mass: the model has no theta0")
    elif result.mode_disagreement_share is None:
        typer.echo(f"per-chain theta0 mode mass: one chain per belief (mean mass of theta0 > 0 "
                   f"{float(np.nanmean(cmm)):.3f}); chain agreement not checked")
    else:
        spread = np.nanmax(cmm, 1) - np.nanmin(cmm, 1)
        bad = np.flatnonzero(spread > MODE_SPREAD_MAX)
        flag = ("CHAINS DISAGREE (mode-locking: SBC's pooled ranks hardly see it)"
                if result.mode_disagreement else "chains agree")
        typer.echo(f"per-chain mass of theta0 > 0 ({cmm.shape[1]} chains): spread > {MODE_SPREAD_MAX:g} "
                   f"in {len(bad)} of {replications} replications ({result.mode_disagreement_share:.0%}; "
                   f"flagged above {MODE_DISAGREEMENT_SHARE_MAX:.0%}): {flag}")
        for i in bad[:10]:
            typer.echo(f"  replication {i}: " + ", ".join(f"{m:.2f}" for m in cmm[i]))
        if len(bad) > 10:
            typer.echo(f"  ... {len(bad) - 10} more in sbc.json (chain_mode_mass)")
