"""Command-line commands of probgrasp (registered on :data:`probgrasp.cli.app`).

``compare-models``: which model explains the touches?  Every model is fitted to the same
attempts with one evidence engine and ranked by evidence (Bayes factors, posterior model
probabilities) and by PSIS-LOO (:mod:`probgrasp.inference.studies.model_comparison`).
"""

from __future__ import annotations

import time
from pathlib import Path

import typer

from probgrasp.cli import (
    CLIError,
    _engine_names,
    _load,
    _plugin_option,
    _plugins,
    _progress,
    _setup_jax,
    _versions,
    app,
)


def _model_names(text: str) -> list:
    from probgrasp.models import available_models, get_model

    names = [n.strip() for n in text.split(",") if n.strip()]
    if len(names) < 2:
        raise CLIError(f"--models: give at least two models to compare, got {text!r}")
    for n in names:
        if n not in available_models():
            raise CLIError(f"--models: unknown model {n!r}; choose from {', '.join(available_models())}")
        if names.count(n) > 1:
            raise CLIError(f"--models: {n} given more than once")
    return [get_model(n) for n in names]


@app.command("compare-models")
def compare_models_cmd(
    models: str = typer.Option(..., "--models", help="comma-separated models to compare, e.g. "
                               "paper,student-t,per-finger-bias,unknown-size (or a plugin's)"),
    observations: Path = typer.Option(None, "--observations", help="recorded attempts (CSV "  # noqa: B008
                                      "x,y,theta,d1,d2,touched1,touched2[,stable] or JSON); "
                                      "default: simulate them"),
    scenario: str = typer.Option("paper", help="shipped scenario name or a TOML file (gripper, "
                                 "sensor, prior; with simulated data also the grasps and true pose)"),
    simulate_from: str = typer.Option(None, "--simulate-from", help="model that simulates the "
                                      "readings at the scenario's offline grasps and true pose "
                                      "(default: the scenario's model); not with --observations"),
    seed: int = typer.Option(None, help="PRNG seed of the simulated readings and the engine "
                             "(default: the scenario's)"),
    engine: str = typer.Option("smc", help="evidence engine: smc (any model) or grid (pose-only "
                               "models), or a plugin's with has_evidence"),
    replicates: int = typer.Option(4, help="independent runs per model (the evidence's error bar; "
                                   "an exact engine runs once)"),
    particles: int = typer.Option(None, help="particle count (default: the scenario's)"),
    draws: int = typer.Option(1000, help="posterior draws per replicate for PSIS-LOO"),
    out: Path = typer.Option("runs/compare-models", help="run directory to write"),  # noqa: B008
    force: bool = typer.Option(False, "--force", help="replace an existing run directory"),
    plugin: list[str] = _plugin_option(),  # noqa: B008
):
    """Which model explains the touches? Fit every model to the same attempts and rank them by
    evidence (log Bayes factors, posterior model probabilities) and PSIS-LOO."""
    _setup_jax()
    from probgrasp.plugins import write_plugins_json
    from probgrasp.rundir import check_destination, check_writable, staged_run_dir, write_json

    plugins = _plugins(plugin)
    sc = _load(scenario, particles=particles)
    model_objs = _model_names(models)
    if observations is not None and simulate_from is not None:
        raise CLIError("--simulate-from: not with --observations (the readings come from the file)")
    if replicates < 1:
        raise CLIError(f"--replicates: must be >= 1, got {replicates}")
    if draws < 10:
        raise CLIError(f"--draws: must be >= 10, got {draws}")
    (name,) = _engine_names(engine, "--engine", single=True)
    from probgrasp.inference.engines import make_engine
    from probgrasp.inference.studies.model_comparison import check_engine
    from probgrasp.models import get_model, read_observations

    for m in model_objs:  # every refusal is one line before any work
        try:
            e = make_engine(name, m, sc)
            check_engine(e)
        except ValueError as err:
            raise CLIError(f"--engine: {name}: {m.name}: {str(err).split(': ', 1)[-1]}") from None
    if simulate_from is not None:
        from probgrasp.models import available_models

        if simulate_from not in available_models():
            raise CLIError(f"--simulate-from: unknown model {simulate_from!r}; choose from "
                           f"{', '.join(available_models())}")
    seed = sc.seed if seed is None else seed
    if observations is not None:
        recording = read_observations(observations)  # ObservationFileError: FILE:LINE: column: what
    check_destination(out, force=force)
    check_writable(out)

    import jax
    import jax.numpy as jnp
    import numpy as np

    from probgrasp.inference.studies.comparison import DEFAULT_OFFLINE_GRASPS
    from probgrasp.inference.studies.model_comparison import compare_models, simulate_observations
    from probgrasp.models import write_observations
    from probgrasp.report import build_report
    from probgrasp.reports.model_comparison import comparison_json, plot_model_compare, plot_model_evidence

    if observations is not None:
        obs = recording.observations()
        source = {"kind": "file", "path": str(observations), "attempts": len(recording),
                  "description": f"the recording {observations}"}
        stable = recording.stable
    else:
        gen = simulate_from or sc.model
        grasps = jnp.asarray(sc.offline_grasps or DEFAULT_OFFLINE_GRASPS)
        obs, latents = simulate_observations(get_model(gen), sc, grasps, jax.random.key(seed),
                                             pose=jnp.asarray(sc.object.true_pose))
        source = {"kind": "simulated", "model": gen, "seed": seed, "true_pose": list(sc.object.true_pose),
                  "latents": {k: float(v) for k, v in latents.items()}, "attempts": int(obs.count),
                  "description": f"readings simulated from {gen} (seed {seed}) at the true pose of "
                                 f"{sc.name}"}
        stable = None
    n_att = int(obs.count)
    with _progress() as bar, staged_run_dir(out, force=force) as stage:
        task = bar.add_task(f"{sc.name}: {len(model_objs)} models with {name}", total=len(model_objs) + 1)

        def progress(what, done, total):
            bar.update(task, description=what, completed=done, total=total + 1)

        write_plugins_json(stage, plugins)
        (stage / "scenario.toml").write_text(sc.to_toml())
        write_observations(stage / "observations.csv", np.asarray(obs.grasp)[:n_att],
                           np.asarray(obs.distance)[:n_att], np.asarray(obs.touched)[:n_att], stable)
        t0 = time.perf_counter()
        result = compare_models(model_objs, sc, obs, name, replicates=replicates, seed=seed,
                                draws=draws, progress=progress)
        doc = comparison_json(result, scenario=sc, source=source, versions=_versions(),
                              wall_s=time.perf_counter() - t0)
        write_json(stage / "model_comparison.json", doc)
        bar.update(task, description="figures and report")
        (stage / "figures").mkdir()
        plot_model_evidence(doc, stage / "figures" / "model_evidence.png")
        if result.compare_table is not None:
            plot_model_compare(result.compare_table, stage / "figures" / "model_compare.png")
        build_report(stage)
        bar.update(task, completed=len(model_objs) + 1)
    _print_table(doc)
    typer.echo(f"run directory: {out}  (model_comparison.json, report: {out / 'report.html'})")


def _print_table(doc: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"{doc['scenario']}: {doc['n_attempts']} attempt(s), engine {doc['engine']}, "
                    f"{doc['replicates']} replicate(s), uniform model prior")
    for col in ("model", "log evidence", "MC sd", "log BF vs best", "P(model)", "elpd LOO", "LOO se",
                "max Pareto k"):
        t.add_column(col)

    def f(v, d=3):
        return "–" if v is None else f"{v:.{d}f}"

    for r in doc["records"]:
        t.add_row(r["model"], f(r["log_evidence"]), f(r["log_evidence_sd"]), f(r["log_bayes_factor"]),
                  f(r["posterior_probability"]), f(r["elpd_loo"]), f(r["elpd_loo_se"]),
                  f(r["pareto_k_max"], 2))
    Console(width=160).print(t)
    for n in doc["notes"]:
        typer.echo(f"note: {n}")
