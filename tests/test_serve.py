"""``probgrasp serve`` against a real server (a subprocess on a free loopback port): the token,
bad bodies, unknown and busy sessions, a server killed mid-step and restarted; the client
imports no JAX; a non-loopback host without a token is refused at start."""

import fcntl
import json
import os
import socket
import subprocess
import sys
import time
import urllib.request

import pytest
from cli_checks import one_line_error

from probgrasp.client import ServerError, SessionClient

TOKEN = "s3cret-for-tests"
PARTICLES = 64  # the session of tests/test_safe_open.py
NEW = {"engine": "pf-bayes", "particles": PARTICLES, "seed": 3}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``probgrasp serve --root ROOT`` in a subprocess; ``start(env)`` waits until it answers."""

    def __init__(self, root):
        self.root, self.proc = root, None

    def start(self, env=None):
        self.port = _free_port()
        self.log = open(self.root.parent / f"serve-{self.port}.log", "w")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "probgrasp", "serve", "--root", str(self.root), "--port", str(self.port),
             "--token", TOKEN], stdout=self.log, stderr=subprocess.STDOUT,
            env={**os.environ, **(env or {})})
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, (self.root.parent / f"serve-{self.port}.log").read_text()
            try:
                self.client().health()
                return self
            except OSError:
                time.sleep(0.2)
        raise AssertionError("the server did not answer within 300 s")

    def client(self, token=TOKEN) -> SessionClient:
        return SessionClient(f"http://127.0.0.1:{self.port}", token=token)

    def stop(self):
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=60)
        self.log.close()


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = Server(tmp_path_factory.mktemp("serve") / "root").start()
    yield s
    s.stop()


def _refused(call, status, *needles) -> str:
    with pytest.raises(ServerError) as e:
        call()
    assert e.value.status == status, (e.value.status, e.value.error)
    for n in needles:
        assert n in e.value.error, (n, e.value.error)
    return e.value.error


def test_token_is_required(server):
    _refused(lambda: server.client(token=None).health(), 401, "authorization")
    _refused(lambda: server.client(token=TOKEN + "x").sessions(), 401, "authorization")
    assert server.client().health()["status"] == "ok"


def test_bad_bodies_name_the_field_and_change_nothing(server, cli):
    c = server.client()
    made = c.create("bodies", **NEW)
    assert made["session"] == "bodies" and made["engine"] == "pf-bayes"
    _refused(lambda: c.create("bodies", **NEW), 409, "already exists")
    _refused(lambda: c.create("../out", **NEW), 400, "name:")
    _refused(lambda: c.create("p", engine="pf-bayes", particles=-3), 400, "particles:")
    _refused(lambda: c.create("e", engine="nope"), 400, "engine:")
    _refused(lambda: c.create("sc", scenario="/etc/passwd"), 400, "scenario:")
    at = {"grasp": [0.0, 0.0, 0.0]}
    _refused(lambda: c._call("POST", "/sessions/bodies/observe", {"d1": "x", "d2": 1.0, **at}), 400, "d1:")
    _refused(lambda: c._call("POST", "/sessions/bodies/observe", {"d1": 1.0, **at}), 400, "d2: missing")
    _refused(lambda: c._call("POST", "/sessions/bodies/observe", {"d1": 1, "d2": 1, "force2": 1}), 400,
             "force2: unknown field")
    _refused(lambda: c.observe("bodies", 1.0, 1.0, touched1=True, grasp=[0, 0, float("nan")]), 400, "grasp:")
    _refused(lambda: c.observe("bodies", 9.0, 1.0, grasp=[0, 0, 0]), 400, "d1:", "stroke")  # models/physics
    _refused(lambda: c.observe("bodies", 1.0, 1.0), 422, "no planned grasp")
    _refused(lambda: c._call("POST", "/sessions/bodies/observe", {"d1": 1, "d2": 1, "pad": "x" * 70_000}),
             413, "body:")
    assert c.show("bodies")["n_attempts"] == 0  # nothing applied
    row = c.observe("bodies", 1.0, 1.2, grasp=[0.0, 0.0, 0.0])
    assert row["attempt"] == 1 and set(row["belief_mean"]) == {"x0", "y0", "theta0"}
    shown = json.loads(cli("session", "show", server.root / "bodies").stdout)  # the CLI reads it
    assert shown["n_attempts"] == 1 and shown["attempts"][0]["distance"] == [1.0, 1.2]
    built = c.health()["engines_built"]
    c.create("same-config", **NEW)  # a second session of the same configuration: no new engine
    assert c.plan("same-config")["attempt"] == 1
    assert c.health()["engines_built"] == built
    assert {"bodies", "same-config"} <= set(c.sessions())


def test_unknown_session_is_404(server):
    c = server.client()
    _refused(lambda: c.plan("nowhere"), 404, "nowhere")
    _refused(lambda: c.show("nowhere"), 404, "nowhere")
    req = urllib.request.Request(f"http://127.0.0.1:{server.port}/nothing",
                                 headers={"Authorization": f"Bearer {TOKEN}"})
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(req, timeout=30)
    assert e.value.code == 404 and "error" in json.loads(e.value.read())


def test_busy_session_is_409(server):
    c = server.client()
    c.create("busy", **NEW)
    fd = os.open(server.root / "busy" / ".lock", os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)  # a `probgrasp session observe` in progress holds the lock
    try:
        _refused(lambda: c.plan("busy"), 409, "busy")
    finally:
        os.close(fd)
    assert c.plan("busy")["attempt"] == 1


def test_non_loopback_host_without_token_is_refused(cli, tmp_path):
    one_line_error(cli("serve", "--host", "0.0.0.0", "--root", tmp_path / "r"), "--host", "--token")
    assert not (tmp_path / "r").exists()


def test_client_imports_no_jax():
    code = ("import sys; from probgrasp.client import SessionClient; "
            "print(sorted(m for m in ('jax', 'numpy') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "[]", out


def test_killed_mid_step_then_restarted_resumes(server):
    """A server killed (SIGKILL) mid-step, just before or just after its commit point, leaves the
    session at the previous or the next step; a restarted server resumes it and the loop goes on
    (last: it restarts the server)."""
    c = server.client()
    c.create("killed", **NEW)
    plan = c.plan("killed")
    for fault, n_after in (("before-commit", 0), ("after-commit", 1)):
        server.stop()
        server.start(env={"PROBGRASP_FAULT": fault})
        with pytest.raises((ConnectionError, urllib.error.URLError)):
            server.client().observe("killed", 1.0, 1.2)
        assert server.proc.wait(timeout=60) == -9
        server.log.close()
        shown = json.loads((server.root / "killed" / "session.json").read_text())
        assert shown["step"] == n_after, fault
    server.start()  # restarted
    c = server.client()
    shown = c.show("killed")
    assert shown["n_attempts"] == 1
    assert shown["attempts"][0]["grasp"] == pytest.approx(plan["grasp"], abs=1e-6)
    nxt = c.plan("killed")
    assert nxt["attempt"] == 2
    assert c.observe("killed", 1.0, 1.1)["attempt"] == 2
