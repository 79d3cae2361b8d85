"""The ``probgrasp`` command line."""

from __future__ import annotations

import sys

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False)


@app.callback()
def _root():
    """Probabilistic sensor-based grasping: demo, compare, report, calibrate."""


@app.command()
def demo(
    scenario: str = typer.Option("paper", help="shipped scenario name or TOML file"),
    seed: int = typer.Option(None, help="PRNG seed (default: the scenario's)"),
    out: str = typer.Option(None, help="run directory"),
    force: bool = typer.Option(False, help="overwrite an existing run directory"),
):
    """Simulate one grasp of the paper's scenario and print it."""
    import jax
    import jax.numpy as jnp

    from models import ScenarioError, load_scenario
    from sim import sense

    try:
        sc = load_scenario(scenario)
    except ScenarioError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    key = jax.random.key(sc.seed if seed is None else seed)
    grasp = jnp.zeros(3)
    d, t = sense(key, sc.shape, sc.gripper_model, grasp, jnp.asarray(sc.object.true_pose),
                 sc.sensor.noise_sd, sc.sensor.contact_error)
    typer.echo(f"scenario {sc.name}: grasp {grasp.tolist()} -> distances {d.tolist()} touched {t.tolist()}")


def main():
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
