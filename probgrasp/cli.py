"""The ``probgrasp`` command line: ``demo``, ``compare``, ``report``, ``calibrate``, ``scenarios``.

Every command takes ``--plugin PATH.py|module.name`` (repeatable): a user's module that
registers models and engines (:mod:`probgrasp.plugins`), imported before the scenario is read.
Commands that write a run directory record the plugins in ``OUT/plugins.json``; ``report``
loads them again from there.

Bad input never produces a traceback: every known error becomes one line on stderr
(``error: <field>: <what is wrong>``) and exit status 2; an existing run directory is never
replaced without ``--force``.  A run that could not be saved (``--out`` not writable) or
would not fit in memory (:func:`estimate_memory_bytes`) is refused before any work.  JAX is
configured (host devices for parallel NUTS chains, persistent compilation cache) before it is
first imported, so heavy imports stay inside the commands.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import typer
from typer.exceptions import Abort, Exit, TyperException

app = typer.Typer(
    add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
    rich_markup_mode=None,
)


class CLIError(Exception):
    """A bad command-line value; the message names the option."""


@app.callback()
def _root():
    """Probabilistic sensor-based grasping (the paper's framework, NumPyro/BlackJAX/ArviZ)."""


_PLUGIN_HELP = ("a .py file or an importable module that registers models/engines "
                "(repeatable; loaded before the scenario is read)")


def _plugin_option():
    return typer.Option(None, "--plugin", help=_PLUGIN_HELP, metavar="PATH.py|module.name")


def _plugins(specs) -> list[dict]:
    """Import the ``--plugin`` modules (and the installed entry points); their records."""
    from probgrasp.plugins import load_plugins

    return load_plugins(list(specs or ()))


def _setup_jax():
    from probgrasp.jaxconfig import configure

    configure()


def _versions() -> dict:
    from probgrasp.reports.datatree import package_versions

    return package_versions()


def _load(scenario: str, *, seed=None, particles=None, model=None, planner=None, stop=None):
    from probgrasp.models import ScenarioError, load_scenario

    sc = load_scenario(scenario)
    changes = {}
    if seed is not None:
        changes["seed"] = seed
    if particles is not None:
        changes["filter.n_particles"] = particles
        changes["smc.n_particles"] = particles
    if model is not None:
        changes["model"] = model
    if planner is not None:
        changes["planner.kind"] = planner
    if stop is not None:
        changes["stability.stop"] = stop
    try:
        return sc.replace(**changes) if changes else sc
    except ScenarioError as e:
        opt = {"seed": "--seed", "filter.n_particles": "--particles", "smc.n_particles": "--particles",
               "model": "--model", "planner.kind": "--planner", "stability.stop": "--stop"}
        field = str(e).split(":", 1)[0]
        raise CLIError(f"{opt.get(field, field)}: {str(e).split(':', 1)[1].strip()}") from None


def _engine_names(text: str, option: str = "--engines", *, single: bool = False) -> list[str]:
    from probgrasp.inference.engines import available_engines

    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise CLIError(f"{option}: give {'an' if single else 'at least one'} engine")
    if single and len(names) > 1:
        raise CLIError(f"{option}: give one engine, got {', '.join(names)}")
    for n in names:
        if n not in available_engines():
            raise CLIError(f"{option}: unknown engine {n!r}; choose from {', '.join(available_engines())}")
        if names.count(n) > 1:
            raise CLIError(f"{option}: {n} given more than once")
    return names


def _check_engines_fit(names, sc, option: str = "--engines") -> dict:
    """Build each engine once so that one that refuses the model (the grid and a model with
    latent size sites) is a one-line error before any work starts; the engines by name."""
    from probgrasp.inference.engines import make_engine
    from probgrasp.models import get_model

    model = get_model(sc.model)
    engines = {}
    for n in names:
        try:
            engines[n] = make_engine(n, model, sc)
        except ValueError as e:
            raise CLIError(f"{option}: {n}: {e}") from None
    return engines


def estimate_memory_bytes(scenario, engine_name: str, n_particles: int, *, populations: int = 1,
                          planning: bool = True, draws: int = 0, beliefs: int | None = None) -> int:
    """An upper bound on the memory a run holds at once beyond the process's own, in bytes.

    ``N * P * (4 (M + 4 L + 2 A + 8 S + 8) + 56 B (S + 2))`` with

    * ``N`` particles of one population (``n_particles``: the size of the engine's belief, e.g.
      ``chains * samples`` draws for NUTS whatever the particle count), ``P`` populations
      held at once (``populations``: vmapped
      replicates or episodes side by side);
    * float32 device work arrays (4 bytes each): ``M = planner.n_particles`` when the run plans
      grasps (``planning``; Alg. 2 evaluates ``P(S|G, O)`` for its ``M`` candidates against
      every particle, an ``(M, N)`` array), ``4 L`` for ``L = draws`` posterior draws
      (categorical sampling holds ``(L, N)`` Gumbel noise and its arg-max work), and
      ``2 A + 8 S + 8`` for the engine itself (jitter, log-likelihoods, contact distances,
      resampling indices, proposals), ``A = loop.max_attempts``, ``S`` latent sites;
    * the ``B`` beliefs kept (``beliefs``, default ``A + 1``: the episode's), each ``S`` sites, a
      log-weight and an ancestor index per particle: float32 on the device and on the host and
      up to six float64 copies while they become DataTrees, files, figures and the report
      (``2 x 4 + 6 x 8 = 56`` bytes a value).

    Measured on the paper (``S = 3``, ``A = 6``, ``M = 500``): the compiled episodes of
    ``pf-paper``, ``pf-bayes`` and ``smc`` (RMH and HMC kernels; also the unknown-size model)
    hold 2.1-2.2 kB per particle (XLA's memory analysis: temporaries plus outputs), and
    ``probgrasp demo --particles 200000`` peaked 3.6 kB per particle above the 2000-particle run;
    the bound is 4.1 kB (``4 * 544 + 56 * 35 = 4136`` bytes).  The grid's lattice and NUTS's
    per-chain state do not scale with ``N`` and are left out.
    """
    from probgrasp.models import get_model, latent_sites

    s = len(latent_sites(get_model(scenario.model), scenario))
    a = scenario.loop.max_attempts
    b = a + 1 if beliefs is None else beliefs
    m = scenario.planner.n_particles if planning else 0
    per_particle = 4 * (m + 4 * draws + 2 * a + 8 * s + 8) + 56 * b * (s + 2)
    return int(n_particles) * int(populations) * per_particle


def available_memory_bytes() -> int | None:
    """Memory this process may still take: ``MemAvailable`` (``/proc/meminfo``, else free pages
    from ``sysconf``), capped by a cgroup limit less its usage; ``None`` when unknown."""
    found = []
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                found.append(int(line.split()[1]) * 1024)
    except (OSError, ValueError, IndexError):
        pass
    if not found:
        try:
            found.append(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
        except (ValueError, OSError, AttributeError):
            pass
    for limit, usage in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                         ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                          "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        try:
            cap = int(Path(limit).read_text().strip())  # "max" (no limit) fails here
            if cap < 2**60:
                found.append(max(cap - int(Path(usage).read_text().strip()), 0))
        except (OSError, ValueError):
            pass
    return min(found) if found else None


def _belief_size(engine) -> int:
    """Particles (or draws) in the engine's belief, from its shape alone: ``jax.eval_shape``
    traces ``init``/``belief`` without allocating (asked of the engine, never by its name)."""
    import math

    import jax

    shape = jax.eval_shape(lambda: engine.belief(engine.init(jax.random.key(0))).log_weights).shape
    return math.prod(shape)


def _check_memory(sc, runs) -> None:
    """Refuse before any work when a run would not fit: ``runs`` is ``[(engine name, engine,
    estimate_memory_bytes keywords), ...]``, the largest estimate is compared with
    :func:`available_memory_bytes`."""
    avail = available_memory_bytes()
    if avail is None:
        return
    worst = None
    for name, engine, kw in runs:
        n = _belief_size(engine)
        est = estimate_memory_bytes(sc, name, n, **kw)
        if worst is None or est > worst[0]:
            worst = (est, name, n)
    if worst is not None and worst[0] > avail:
        est, name, n = worst
        raise CLIError(f"--particles: {n} particles ({name}) need an estimated {est / 2**30:.1f} GiB "
                       f"of memory, but only {avail / 2**30:.1f} GiB available; use fewer particles")


def _host_devices() -> int:
    """Episodes a CPU closed loop runs side by side (the host device count in ``XLA_FLAGS``)."""
    from probgrasp.jaxconfig import DEVICE_FLAG

    for tok in os.environ.get("XLA_FLAGS", "").split():
        if tok.startswith(DEVICE_FLAG + "="):
            try:
                return max(int(tok.split("=", 1)[1]), 1)
            except ValueError:
                break
    return 1


def _progress():
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(TextColumn("{task.description}"), BarColumn(), TimeElapsedColumn(),
                    transient=True, disable=not sys.stderr.isatty())


@app.command()
def demo(
    scenario: str = typer.Option("paper", help="shipped scenario name or a TOML file"),
    engine: str = typer.Option("pf-paper", help="belief engine: pf-paper, pf-bayes, smc, nuts, grid, "
                               "or a plugin's"),
    seed: int = typer.Option(None, help="PRNG seed (default: the scenario's)"),
    particles: int = typer.Option(None, help="particle count (default: the scenario's)"),
    out: Path = typer.Option("runs/demo", help="run directory to write"),  # noqa: B008
    force: bool = typer.Option(False, "--force", help="replace an existing run directory"),
    plugin: list[str] = _plugin_option(),  # noqa: B008
    planner: str = typer.Option(None, help="grasp planner: paper (Alg. 2), info-gain, lookahead "
                                "(default: the scenario's planner.kind); docs/planning.md"),
    stop: str = typer.Option(None, help="stop rule: threshold (paper) or decision (default: the "
                             "scenario's stability.stop)"),
):
    """Run the paper's demonstration (Sec. IV) and write a run directory with a report."""
    _setup_jax()
    from probgrasp.plugins import write_plugins_json
    from probgrasp.rundir import check_destination, check_writable, staged_run_dir, write_json

    plugins = _plugins(plugin)
    sc = _load(scenario, seed=seed, particles=particles, planner=planner, stop=stop)
    check_destination(out, force=force)
    (name,) = _engine_names(engine, "--engine", single=True)
    fitted = _check_engines_fit([name], sc, "--engine")
    check_writable(out)
    _check_memory(sc, [(name, fitted[name], {})])
    from probgrasp.demo import run_demo
    from probgrasp.report import build_report, run_figures

    with _progress() as bar, staged_run_dir(out, force=force) as stage:
        task = bar.add_task(f"{sc.name}: closed loop with {name}", total=3)
        write_plugins_json(stage, plugins)
        t0 = time.perf_counter()
        result = run_demo(sc, name, sc.seed, stage, versions=_versions())
        timings = {"episode_s": result["episode_s"], "inference_and_save_s": time.perf_counter() - t0}
        bar.update(task, advance=1, description="figures")
        t0 = time.perf_counter()
        run_figures(stage, engine=name)
        timings["figures_s"] = time.perf_counter() - t0
        write_json(stage / "timings.json", timings)  # the report shows the phases before it
        bar.update(task, advance=1, description="report")
        t0 = time.perf_counter()
        build_report(stage)
        timings["report_s"] = time.perf_counter() - t0
        write_json(stage / "timings.json", timings)
        bar.update(task, advance=1)
    _print_attempts(result["summary"])
    typer.echo(f"run directory: {out}  (report: {out / 'report.html'})")


@app.command()
def compare(
    scenario: str = typer.Option("paper", help="shipped scenario name or a TOML file"),
    engines: str = typer.Option("pf-paper,pf-bayes,smc,nuts,grid", help="comma-separated engines"),
    seeds: int = typer.Option(16, help="closed-loop episodes per engine (0: offline only)"),
    replicates: int = typer.Option(4, help="independent runs of PF/SMC (the 'chains' of R-hat)"),
    seed: int = typer.Option(None, help="PRNG seed (default: the scenario's)"),
    particles: int = typer.Option(None, help="particle count of PF and SMC"),
    out: Path = typer.Option("runs/compare", help="run directory to write"),  # noqa: B008
    force: bool = typer.Option(False, "--force", help="replace an existing run directory"),
    resume: bool = typer.Option(False, "--resume", help="continue an interrupted run in --out"),
    plugin: list[str] = _plugin_option(),  # noqa: B008
):
    """Compare engines against the grid posterior: offline sequence and closed loop."""
    _setup_jax()
    from probgrasp.compare import run_compare
    from probgrasp.plugins import write_plugins_json
    from probgrasp.rundir import check_destination, check_writable, output_errors

    plugins = _plugins(plugin)
    sc = _load(scenario, seed=seed, particles=particles)
    names = _engine_names(engines)
    fitted = _check_engines_fit(names, sc)
    if seeds < 0:
        raise CLIError(f"--seeds: must be >= 0, got {seeds}")
    if replicates < 2:
        raise CLIError(f"--replicates: must be >= 2 (R-hat needs chains), got {replicates}")
    if force and resume:
        raise CLIError("--force and --resume: choose one")
    if resume and not (out / "partial").is_dir():  # compare writes OUT/partial/ first of all
        raise CLIError(f"--resume: {out} has no interrupted run to resume")
    check_destination(out, force=force, resume=resume)
    check_writable(out)
    runs = []  # the offline sequence vmaps the replicates; the closed loop runs episodes side by side
    for n, e in fitted.items():
        runs.append((n, e, {"planning": False, "populations": replicates if e.jittable else 1}))
        if seeds > 0:
            runs.append((n, e, {"populations": _host_devices() if e.jittable else 1}))
    _check_memory(sc, runs)
    with _progress() as bar, output_errors(out):
        task = bar.add_task(f"{sc.name}: compare", total=None)

        def progress(what, done=None, total=None):
            bar.update(task, description=what, completed=done, total=total)

        table = run_compare(sc, names, out, seeds=seeds, replicates=replicates, force=force,
                            resume=resume, progress=progress, versions=_versions())
        write_plugins_json(out, plugins)  # after run_compare: --force empties out first
    from rich.console import Console

    Console(width=200).print(table)
    typer.echo(f"run directory: {out}  (comparison.json, report: {out / 'report.html'})")


@app.command()
def calibrate(
    engine: str = typer.Option(..., help="engine to calibrate: pf-paper, pf-bayes, smc, nuts, grid, "
                               "or a plugin's"),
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
    plugin: list[str] = _plugin_option(),  # noqa: B008
):
    """Simulation-based calibration (Talts et al. 2018) of one engine: rank ECDF band test per site,
    Holm–Bonferroni over the sites at 1%; 'inconclusive' below the replications that give power
    0.8 against a halved posterior sd; per-chain theta0 mode masses (mode-locking)."""
    _setup_jax()
    from probgrasp.plugins import write_plugins_json
    from probgrasp.rundir import check_destination, check_writable, staged_run_dir, write_json

    plugins = _plugins(plugin)
    sc = _load(scenario, seed=seed, particles=particles)
    (name,) = _engine_names(engine, "--engine", single=True)
    if replications < 2:  # small R is allowed: its verdict is then inconclusive, not calibrated
        raise CLIError(f"--replications: must be >= 2, got {replications}")
    if draws < 1:
        raise CLIError(f"--draws: must be >= 1, got {draws}")
    if attempts not in (1, 2):
        raise CLIError(f"--attempts: must be 1 or 2, got {attempts}")
    check_destination(out, force=force)
    fitted = _check_engines_fit([name], sc, "--engine")
    check_writable(out)
    chunk = min(replications, 250) if fitted[name].jittable else 1  # run_sbc's vmapped chunk
    _check_memory(sc, [(name, fitted[name], {"planning": False, "draws": draws, "populations": chunk,
                                             "beliefs": 1})])
    import jax

    from probgrasp.inference.studies.calibration import DEFAULT_GRASPS, run_sbc
    from probgrasp.models import get_model
    from probgrasp.reports.figures import plot_sbc

    with _progress() as bar, staged_run_dir(out, force=force) as stage:
        task = bar.add_task(f"SBC {name} on {sc.name}", total=replications)
        write_plugins_json(stage, plugins)

        def progress(done, total=None, *_):
            bar.update(task, completed=done, total=total or replications)

        result = run_sbc(name, get_model(sc.model), sc, replications=replications, num_draws=draws,
                         grasps=DEFAULT_GRASPS["one" if attempts == 1 else "two"],
                         rng_key=jax.random.key(sc.seed), progress=progress)
        (stage / "scenario.toml").write_text(sc.to_toml())
        from probgrasp.report import build_report
        from probgrasp.reports.datatree import package_versions

        write_json(stage / "sbc.json", {**result.to_dict(), "versions": package_versions()})
        (stage / "figures").mkdir()
        plot_sbc(result, stage / "figures" / "sbc.png")
        build_report(stage)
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
    typer.echo(f"run directory: {out}  (sbc.json, figures/sbc.png, report: {out / 'report.html'})")


def _print_attempts(summary: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    sites = summary["sites"]
    t = Table(title=f"{summary['scenario_name']} / {summary['engine']} / seed {summary['seed']}")
    # p_stable is P(S|G_t) of the grasp just made under the belief after attempt t's update
    # (the stop test); planned_p_stable is the planner's value for it, under the belief before
    for col in ("attempt", "grasp (x, y, θ)", "d1, d2", "belief mean", "belief sd", "P(θ0>0)",
                "planned P(S)", "P(S) after update", "truly stable"):
        t.add_column(col)
    for a in summary["attempts"]:
        t.add_row(
            str(a["attempt"]),
            ", ".join(f"{v:.2f}" for v in a["grasp"]),
            ", ".join(f"{d:.3f}" if h else "miss" for d, h in zip(a["distance"], a["touched"], strict=True)),
            ", ".join(f"{a['belief_mean'][s]:.2f}" for s in sites),
            ", ".join(f"{a['belief_sd'][s]:.2f}" for s in sites),
            f"{a['mass_theta0_positive']:.2f}",
            f"{a['planned_p_stable']:.3f}" if a.get("planned_p_stable") is not None else "—",
            f"{a['p_stable']:.3f}",
            "yes" if a["true_outcome"] else "no",
        )
    Console(width=160).print(t)
    verdict = "stable" if summary["stable"] else "NOT stable within the attempt cap"
    typer.echo(f"{verdict} after {summary['n_attempts']} attempt(s); truly stable at the true pose: "
               f"{'yes' if summary['truly_stable'] else 'no'}")


@app.command()
def report(
    run_dir: Path = typer.Argument(  # noqa: B008
        help="a run directory written by demo/compare/calibrate/infer, or a grasp session directory"),
    plugin: list[str] = _plugin_option(),  # noqa: B008
):
    """Rebuild report.html and report.md from a saved run directory alone.

    The plugins recorded in RUN_DIR/plugins.json are loaded first (after any --plugin given,
    which may stand in for a recorded file that has moved).
    """
    if not run_dir.is_dir():
        raise CLIError(f"RUN_DIR: {run_dir} is not a directory")
    _setup_jax()  # before a plugin imports jax
    from probgrasp.plugins import load_recorded_plugins

    _plugins(plugin)
    load_recorded_plugins(run_dir, replacements=bool(plugin),
                          warn=lambda msg: typer.echo(f"warning: {msg}", err=True))
    if (run_dir / "session.json").is_file():  # a grasp session: its views from the committed steps
        from probgrasp.session import GraspSession, session_lock

        with session_lock(run_dir):
            GraspSession.load(run_dir).refresh_views()
    from probgrasp.report import build_report

    html, md = build_report(run_dir)
    typer.echo(f"wrote {html} and {md}")


@app.command()
def scenarios(plugin: list[str] = _plugin_option()):  # noqa: B008
    """List the shipped scenarios, the registered grasp models and the registered engines."""
    _setup_jax()  # before a plugin imports jax
    _plugins(plugin)
    from probgrasp.inference.engines import available_engines
    from probgrasp.models import available_models, load_scenario
    from probgrasp.models.scenario import builtin_scenarios

    for name in builtin_scenarios():
        typer.echo(f"{name:18s} {load_scenario(name).description}")
    typer.echo("models: " + ", ".join(available_models()))
    typer.echo("engines: " + ", ".join(available_engines()))


# commands defined in their own modules register themselves on ``app`` when imported
from probgrasp import cli_models, cli_session, cli_sweep  # noqa: E402,F401


def _full_short_help() -> None:
    """``probgrasp --help`` shows each command's first docstring paragraph in full (Click cuts
    it at the first full stop or 45 characters: "Run the paper's demonstration (Sec.")."""
    import inspect

    commands = list(app.registered_commands)
    for group in app.registered_groups:  # command groups (``session``): their commands too
        commands += group.typer_instance.registered_commands
        if group.short_help is None and group.help:
            group.short_help = " ".join(group.help.split())
    for info in commands:
        if info.short_help is None and info.callback is not None and info.callback.__doc__:
            first = inspect.cleandoc(info.callback.__doc__).split("\n\n")[0]
            info.short_help = " ".join(first.split())


_full_short_help()


def _known_errors():
    from probgrasp.inference.session import SessionError
    from probgrasp.models import MeasurementError, ScenarioError
    from probgrasp.plugins import PluginError
    from probgrasp.rundir import RunDirError

    return (CLIError, ScenarioError, MeasurementError, RunDirError, PluginError, SessionError)


def main(argv=None) -> int:
    """Entry point; returns the exit status (``probgrasp`` console script)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv:
        argv = ["--help"]
    try:
        rv = app(args=argv, standalone_mode=False)
        return rv if isinstance(rv, int) else 0
    except Exit as e:
        return e.exit_code
    except (Abort, KeyboardInterrupt):
        typer.echo("error: interrupted", err=True)
        return 130
    except TyperException as e:
        typer.echo(f"error: {e.format_message()}", err=True)
        return 2
    except Exception as e:  # noqa: BLE001 - the CLI's contract is one line, no traceback
        if os.environ.get("PROBGRASP_DEBUG"):
            raise
        known = isinstance(e, _known_errors())
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        typer.echo(f"error: {msg}" if known else f"error: {type(e).__name__}: {msg} "
                   "(internal error; PROBGRASP_DEBUG=1 shows the traceback)", err=True)
        return 2


def console():  # pragma: no cover - thin wrapper for the console script
    sys.exit(main())


if __name__ == "__main__":  # pragma: no cover
    console()
