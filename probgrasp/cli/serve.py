"""``probgrasp serve``: the grasp sessions of a root directory over HTTP/JSON (:mod:`probgrasp.server`).

The address is checked before any heavy import: a host other than loopback without ``--token``
is refused (one line, exit 2), since anyone who reaches the port could drive the sessions.
"""

from __future__ import annotations

import ipaddress
from pathlib import Path

import typer

from probgrasp.cli.common import CLIError, import_plugins, plugin_option, setup_jax

_LOOPBACK_NAMES = ("localhost",)


def _loopback(host: str) -> bool:
    if host in _LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve anywhere
        return False


def serve(
    host: str = typer.Option("127.0.0.1", help="address to bind (loopback by default; any other "
                             "needs --token)"),
    port: int = typer.Option(8765, help="TCP port", min=1, max=65535),
    root: Path = typer.Option(Path("runs/sessions"), help="directory holding the sessions, ROOT/<name>"),  # noqa: B008
    token: str = typer.Option(None, envvar="PROBGRASP_TOKEN", help="require 'Authorization: Bearer "
                              "TOKEN' on every request (or $PROBGRASP_TOKEN)"),
    plugin: list[str] = plugin_option(),  # noqa: B008
):
    """Serve grasp sessions over HTTP/JSON, engines kept warm: a robot program drives the loop
    with POST /sessions, /sessions/NAME/plan and /sessions/NAME/observe (docs/serve.md)."""
    if not _loopback(host) and not token:
        raise CLIError(f"--host: {host} is not a loopback address; serving on it needs --token (every "
                       "request then needs Authorization: Bearer TOKEN)")
    if token is not None and not token.strip():
        raise CLIError("--token: must not be empty")
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CLIError(f"--root: cannot create {root}: {e.strerror or e}") from None
    if not root.is_dir():
        raise CLIError(f"--root: {root} is not a directory")
    setup_jax()
    plugins = import_plugins(plugin)
    import uvicorn

    from probgrasp.server import SessionServer

    app = SessionServer(root, token=token, plugins=plugins).app()
    typer.echo(f"probgrasp serve: http://{host}:{port} (sessions in {root}; Ctrl-C stops)", err=True)
    uvicorn.run(app, host=host, port=port, log_level="warning", access_log=False)
